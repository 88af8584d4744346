"""Console-script entry points of the nodes (``calibrator_node``, ``tracker_node``).

Light on purpose: the node modules import rclpy, OpenCV and scipy, which takes seconds on a
loaded machine, and a Ctrl-C in that time must stop the program as cleanly as a Ctrl-C while
the node spins (exit 0, no traceback), the way :func:`calib_ros.ros.scripting.run_node_main`
handles a Ctrl-C while the node is being built or spinning.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence


def _run(module: str, args: Sequence[str] | None) -> int:
    try:
        main = importlib.import_module(module).main
        return int(main(args))
    except KeyboardInterrupt:
        return 0


def calibrator_main(args: Sequence[str] | None = None) -> int:
    """``calibrator_node``: :func:`calib_ros.ros.calibrator_node.main`."""
    return _run("calib_ros.ros.calibrator_node", args)


def tracker_main(args: Sequence[str] | None = None) -> int:
    """``tracker_node``: :func:`calib_ros.ros.tracker_node.main`."""
    return _run("calib_ros.ros.tracker_node", args)


__all__ = ["calibrator_main", "tracker_main"]
