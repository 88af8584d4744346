"""What the calibrator and tracker nodes share.

A worker thread stopped on destruction, and the status published on /diagnostics with a
throttled log line.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from typing import Any, Concatenate, ParamSpec, TypeVar, cast

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node

from calib_ros.core.errors import ImageFormatError


class WorkerStatusNode(Node):
    """A Node with ``self._worker`` (a FrameWorker) and a DiagnosticArray status topic.

    Subclasses create ``self._status_pub`` and set ``self._last_log`` in ``__init__``,
    and have a ``config`` with ``log_period_s``.
    """

    _worker: Any
    _status_pub: Any
    _last_log: float
    config: Any

    def _publish_status(self, status: DiagnosticStatus, line: str) -> None:
        """Publish one DiagnosticStatus, and log ``line`` at most every log_period_s."""
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._status_pub.publish(array)
        now = time.monotonic()
        if now - self._last_log >= self.config.log_period_s:
            self._last_log = now
            self.get_logger().info(line)

    def destroy_node(self) -> None:
        """Stop the worker thread, then destroy the node."""
        worker = getattr(self, "_worker", None)
        if worker is not None:
            worker.stop()
        super().destroy_node()


_F = TypeVar("_F", bound=Callable[..., Any])
_P = ParamSpec("_P")
_R = TypeVar("_R")


def guarded_callback(kind: str = "callback_error") -> Callable[
        [Callable[Concatenate[Any, _P], _R]], Callable[Concatenate[Any, _P], _R | None]]:
    """Decorate a subscription callback method so that no exception leaves it.

    An exception escaping an rclpy callback ends ``spin`` and so the node; here it is
    counted as a bad message of ``kind`` in ``self._bad`` (shown as ``bad_<kind>`` on
    /diagnostics) and logged once, and the node keeps running.

    Args:
        kind: the bad-message count an exception other than ImageFormatError goes to
            (an ImageFormatError counts as ``malformed``).

    Returns:
        The decorator; the decorated method returns None after an exception.
    """
    def wrap(fn: Callable[Concatenate[Any, _P], _R]) -> Callable[Concatenate[Any, _P], _R | None]:
        @functools.wraps(fn)
        def inner(self: Any, *args: _P.args, **kwargs: _P.kwargs) -> _R | None:
            try:
                return fn(self, *args, **kwargs)
            except ImageFormatError as err:  # e.g. a stamp with nanosec >= 1e9
                self._bad.report("malformed", f"{fn.__name__}: {err}")
                return None
            except Exception as err:  # the node must survive any message
                self._bad.report(kind, f"{fn.__name__}: {type(err).__name__}: {err}")
                return None
        return inner
    return wrap


def guarded_service(fn: _F) -> _F:
    """Decorate a service callback ``(self, ..., request, response)`` so every call is answered.

    An exception becomes ``success = False`` with the reason (``message`` for
    std_srvs/Trigger, ``status_message`` for SetCameraInfo) instead of a caller waiting
    forever.

    Args:
        fn: the service callback method.

    Returns:
        The wrapped callback, of the same signature.
    """
    @functools.wraps(fn)
    def inner(self: Any, *args: Any) -> Any:
        try:
            return fn(self, *args)
        except Exception as err:  # answer the caller whatever happened
            response = args[-1]
            response.success = False
            text = f"refused: {type(err).__name__}: {err}"
            for field in ("message", "status_message"):
                if hasattr(response, field):
                    setattr(response, field, text)
            self._bad.report("service_error", f"{fn.__name__}: {text}")
            return response
    return cast(_F, inner)  # functools.wraps keeps fn's signature; mypy cannot see it


def service_qos() -> Any:
    """QoS of the state-changing services.

    Reliable, with a request queue deep enough that a burst of parallel calls is queued
    and answered, not dropped (the default depth of 10 lets the middleware discard
    requests, whose callers then wait forever).

    Returns:
        The rclpy QoSProfile.
    """
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=SERVICE_QUEUE_DEPTH,
                      reliability=ReliabilityPolicy.RELIABLE)


#: Requests a service queues before the middleware drops the oldest.
SERVICE_QUEUE_DEPTH = 1000


__all__ = ["SERVICE_QUEUE_DEPTH", "WorkerStatusNode", "guarded_callback", "guarded_service",
           "service_qos"]
