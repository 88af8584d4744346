"""Console-script entry points of the nodes (``calibrator_node``, ``tracker_node``).

Light on purpose: the node modules import rclpy, OpenCV and scipy, which takes seconds on a
loaded machine, and a Ctrl-C in that time must stop the program as cleanly as a Ctrl-C while
the node spins (exit 0, no traceback; one during the imports stops the program when they
end), the way :func:`calib_ros.ros.scripting.run_node_main`
handles a Ctrl-C while the node is being built or spinning.
"""

from __future__ import annotations

import importlib
import signal
from collections.abc import Sequence
from types import FrameType


def _run(module: str, args: Sequence[str] | None) -> int:
    # A Ctrl-C during the imports is deferred to their end: raised inside an extension
    # module's initialisation (numpy's C core importing datetime, seen here) it surfaces
    # as an ImportError with a traceback instead of a KeyboardInterrupt.
    interrupted = False

    def defer(signum: int, frame: FrameType | None) -> None:
        nonlocal interrupted
        interrupted = True

    previous = signal.signal(signal.SIGINT, defer)
    try:
        main = importlib.import_module(module).main
    finally:
        signal.signal(signal.SIGINT, previous)
    if interrupted:
        return 0
    try:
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
