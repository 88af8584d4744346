"""Compose nodes in one Python process without launch files (there is no launch wheel here).

Example::

    from calib_ros.ros.scripting import ros_session
    from calib_ros.ros.player import BagPlayer
    from calib_ros.ros.calibrator_node import CalibratorNode

    with ros_session() as s:
        calib = s.add(CalibratorNode, namespace="/stereo",
                      parameters={"cols": 9, "rows": 6, "square": 0.03, "max_motion_px": 50.0})
        player = s.add(BagPlayer, bag="bags/stereo_chessboard", ready=calib.ready_for)
        s.spin_until(lambda: calib.calibration is not None or (player.finished and calib.idle),
                     timeout_s=60)
        print(calib.calibration.baseline_m if calib.calibration else calib.status().gate)

Each session has its own ``rclpy.Context`` (so sessions, tests and threads do not
share global state) and one ``SingleThreadedExecutor``: two nodes in one
single-threaded executor moved 2300-2800 frames/s here, while the multi-threaded
executor was 2.5-3x slower and once stalled (docs/ROS_FACTS.md). Closing destroys the
nodes (newest first), shuts the executor down and calls ``try_shutdown`` on the
context, also after an exception or a SIGTERM (which shuts the context early).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeVar

import rclpy
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node

from calib_ros.core.errors import InputError

N = TypeVar("N", bound=Node)


class RosSession:
    """Nodes sharing one context and one single-threaded executor (see module docstring).

    Args:
        domain_id: ROS domain id (0..232); None = ``ROS_DOMAIN_ID`` or 0.
        args: ROS command-line arguments for the context (e.g.
            ``["--ros-args", "--params-file", "config/calibrator.yaml"]``).

    Raises:
        InputError: a domain id outside 0..232 (larger ids fail in Fast DDS).
    """

    def __init__(self, *, domain_id: int | None = None,
                 args: Sequence[str] | None = None) -> None:
        if domain_id is not None and not 0 <= int(domain_id) <= 232:
            raise InputError(f"domain id {domain_id} is outside 0..232; pick one in that range")
        self.context = Context()
        init_kwargs: dict[str, Any] = {"context": self.context,
                                       "args": list(args) if args is not None else []}
        if domain_id is not None:
            init_kwargs["domain_id"] = int(domain_id)
        rclpy.init(**init_kwargs)
        self.context.calib_ros_args = list(init_kwargs["args"])  # type: ignore[attr-defined]  # ours, on rclpy's Context
        self.executor = SingleThreadedExecutor(context=self.context)
        self.nodes: list[Node] = []
        self._closed = False

    def add(self, factory: Callable[..., N], /, **kwargs: Any) -> N:
        """Create a node in this session and add it to the executor.

        Args:
            factory: a Node subclass (or function) accepting ``context=`` and ``kwargs``.
            **kwargs: passed on to ``factory``.

        Returns:
            The node.
        """
        node = factory(context=self.context, **kwargs)
        self.executor.add_node(node)
        self.nodes.append(node)
        return node

    def node(self, name: str, **kwargs: Any) -> Node:
        """A plain helper node (for ad-hoc publishers, subscriptions, clients)."""
        return self.add(Node, node_name=name, **kwargs)

    @property
    def ok(self) -> bool:
        """False once the context was shut down (close, SIGTERM, Ctrl-C)."""
        return not self._closed and self.context.ok()

    def spin_once(self, timeout_s: float = 0.01) -> None:
        """Run at most one ready callback (waits up to ``timeout_s``)."""
        self.executor.spin_once(timeout_sec=timeout_s)

    def spin_for(self, duration_s: float) -> None:
        """Spin for ``duration_s`` seconds (returns early if the context shuts down)."""
        end = time.monotonic() + duration_s
        while self.ok and time.monotonic() < end:
            self._spin_step(min(0.05, max(0.0, end - time.monotonic())))

    def spin_until(self, condition: Callable[[], bool], *, timeout_s: float,
                   poll_s: float = 0.05) -> bool:
        """Spin until ``condition()`` holds, the timeout passes or the context shuts down.

        Args:
            condition: checked after each callback (and every ``poll_s`` when idle).
            timeout_s: seconds to wait at most.
            poll_s: longest wait for a callback between checks.

        Returns:
            Whether the condition held.
        """
        end = time.monotonic() + timeout_s
        while True:
            if condition():
                return True
            remaining = end - time.monotonic()
            if remaining <= 0 or not self.ok:
                return False
            self._spin_step(min(poll_s, remaining))

    def _spin_step(self, timeout_s: float) -> None:
        try:
            self.executor.spin_once(timeout_sec=timeout_s)
        except ExternalShutdownException:
            self._closed = True

    def close(self) -> None:
        """Destroy the nodes (newest first), shut down executor and context. Idempotent."""
        if self._closed and not self.nodes:
            return
        self._closed = True
        try:
            while self.nodes:
                node = self.nodes.pop()
                with contextlib.suppress(Exception):
                    self.executor.remove_node(node)
                node.destroy_node()
            self.executor.shutdown(timeout_sec=1.0)
        finally:
            self.context.try_shutdown()

    def __enter__(self) -> RosSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@contextlib.contextmanager
def ros_session(*, domain_id: int | None = None,
                args: Sequence[str] | None = None) -> Iterator[RosSession]:
    """A :class:`RosSession` that is closed on exit (also on exceptions)."""
    session = RosSession(domain_id=domain_id, args=args)
    try:
        yield session
    finally:
        session.close()


def run_node_main(make_node: Callable[[Context], Node], args: Sequence[str] | None,
                  help_text: str = "") -> int:
    """The body of a node's console script (``calibrator_node``, ``tracker_node``).

    ROS arguments (``--ros-args -r __ns:=/stereo --params-file f.yaml``) are read from
    ``args`` (default ``sys.argv``); ``-h``/``--help`` outside the ROS arguments prints
    ``help_text`` and returns 0 without starting a node; the node runs in its own context
    with the process's signals, so SIGINT/SIGTERM shut it down and the function returns 0;
    a configuration error (:class:`CalibError`) is one ``error: ...`` line and its exit
    code.
    """
    import sys

    from rclpy.signals import SignalHandlerOptions
    from rclpy.utilities import remove_ros_args

    from calib_ros.core.errors import CalibError

    argv = list(sys.argv if args is None else args)
    own = remove_ros_args(args=argv)[1:]
    if any(a in ("-h", "--help") for a in own):
        print(help_text.strip() or "see the module documentation")
        return 0
    if own:
        print(f"error: unknown argument(s) {' '.join(own)}; node options are ROS parameters: "
              "--ros-args -p name:=value or --params-file FILE (see --help)", file=sys.stderr)
        return 1
    context = Context()
    rclpy.init(args=argv, context=context, signal_handler_options=SignalHandlerOptions.ALL)
    context.calib_ros_args = argv  # type: ignore[attr-defined]  # for file parameters
    node: Node | None = None
    try:
        try:
            node = make_node(context)
        except CalibError as err:
            print(f"error: {err}", file=sys.stderr)
            return err.exit_code
        except KeyboardInterrupt:  # Ctrl-C while starting: stop as cleanly as while spinning
            return 0
        except Exception:
            # SIGINT/SIGTERM shut the context down while the node was being built: its next
            # rcl call fails with "context is not valid". That is a stop, not a failure.
            if not context.ok():
                return 0
            raise
        try:  # Ctrl-C may also land while the executor is being made
            executor = SingleThreadedExecutor(context=context)
            executor.add_node(node)
            executor.spin()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except Exception:
            if context.ok():
                raise
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        context.try_shutdown()


__all__ = ["RosSession", "ros_session", "run_node_main"]
