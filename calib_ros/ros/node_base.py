"""What the calibrator and tracker nodes share: a worker thread stopped on destruction,
and the status published on /diagnostics with a throttled log line."""

from __future__ import annotations

import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node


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


__all__ = ["WorkerStatusNode"]
