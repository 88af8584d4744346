"""Publish a bag's messages into a running ROS graph (no ``ros2 bag`` here).

Messages are published as the raw CDR bytes stored in the bag
(``publisher.publish(bytes)``): no deserialize/serialize round trip. Flow control is on
by default: with a ``ready`` callable the player goes in lock-step with the consumer
(``"fast"``), without one it paces at the bag's own rate (``"recorded"``), so a consumer
is never flooded (a flood of best-effort images is lost in DDS, not queued). Two paces:

- ``"fast"``: as fast as the consumers take them. Publishing starts once every
  topic has ``wait_for_subscribers`` matched subscriptions; then one message per
  step, limited by ``max_rate_hz`` (messages per second) and, when given, by a
  ``ready(published)`` callable that says whether the consumers have taken what
  was published so far (lock-step; e.g. ``CalibratorNode.ready_for``).
- ``"recorded"``: at the bag's log-time spacing divided by ``rate``.

With ``publish_clock`` a ``rosgraph_msgs/Clock`` holding each message's log time
is published on ``/clock`` before it, for consumers with ``use_sim_time``.
"""

from __future__ import annotations

import importlib
import time
from collections.abc import Callable, Collection, Iterator, Mapping
from pathlib import Path
from typing import Any

from rclpy.context import Context
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import QoSProfile
from rosgraph_msgs.msg import Clock

from calib_ros.core.errors import BagError, InputError
from calib_ros.io.bags import RawMessage, iter_raw, open_bag
from calib_ros.ros.convert import ns_to_time
from calib_ros.ros.qos import CLOCK_QOS, player_qos

PACES = ("fast", "recorded")

#: Most messages one timer step publishes in "fast" pace (keeps the executor responsive).
_MAX_BURST = 20


def message_class(msgtype: str) -> type[Any]:
    """The rclpy message class of a type name such as ``sensor_msgs/msg/Image``.

    Raises:
        BagError: the name is malformed or its package is not installed.
    """
    parts = msgtype.split("/")
    if len(parts) != 3:
        raise BagError(f"message type {msgtype!r} is not of the form pkg/msg/Name")
    pkg, kind, name = parts
    try:
        return getattr(importlib.import_module(f"{pkg}.{kind}"), name)
    except (ImportError, AttributeError) as err:
        raise BagError(f"message type {msgtype} is not installed in this Python "
                       f"({err}); install the ros-jazzy-{pkg.replace('_', '-')} wheel or "
                       "choose other topics") from err


class BagPlayer(Node):
    """A node that replays a bag's topics as raw CDR.

    Args:
        bag: rosbag2 folder, bare .mcap or .db3 file.
        topics: topics to publish (all when None).
        remap: bag topic -> published topic name (others keep their names).
        pace: ``"fast"`` or ``"recorded"`` (module docstring); None (default) = ``"fast"``
            with ``ready``, else ``"recorded"``. ``"fast"`` without ``ready`` publishes
            as fast as DDS takes the messages (a warning says frames may be lost).
        rate: speed factor for ``"recorded"`` (> 0; 2.0 = twice as fast).
        max_rate_hz: upper bound on messages per second for ``"fast"`` (None = no bound).
        ready: for ``"fast"``: called with the number of messages published so far;
            the next message waits until it returns True.
        wait_for_subscribers: matched subscriptions each topic needs before the
            first message (0 = start at once).
        publish_clock: also publish ``/clock`` from the log times.
        loop: start again at the end instead of finishing.
        qos: publisher QoS (default: reliable, depth 10).
        node_name, namespace, context: as for ``rclpy.node.Node``.

    Attributes:
        finished: True once every message was published (never with ``loop``).
        published: messages published so far.

    Raises:
        BagError: unreadable bag, unknown topic, message type not installed.
        InputError: a bad option value.
    """

    def __init__(self, bag: Path | str, *, topics: Collection[str] | None = None,
                 remap: Mapping[str, str] | None = None, pace: str | None = None,
                 rate: float = 1.0,
                 max_rate_hz: float | None = None, ready: Callable[[int], bool] | None = None,
                 wait_for_subscribers: int = 1, publish_clock: bool = False, loop: bool = False,
                 qos: QoSProfile | None = None, node_name: str = "bag_player",
                 namespace: str | None = None, context: Context | None = None) -> None:
        if pace is None:
            pace = "fast" if ready is not None else "recorded"
        if pace not in PACES:
            raise InputError(f"unknown pace {pace!r}; use one of {', '.join(PACES)}")
        if not rate > 0:
            raise InputError(f"rate = {rate}; pass a positive speed factor")
        if max_rate_hz is not None and not max_rate_hz > 0:
            raise InputError(f"max_rate_hz = {max_rate_hz}; pass a positive rate or None")
        if wait_for_subscribers < 0:
            raise InputError(f"wait_for_subscribers = {wait_for_subscribers}; pass 0 or more")
        super().__init__(node_name, namespace=namespace, context=context)
        self._bag = Path(bag)
        info = open_bag(self._bag)
        self._topics = sorted(topics) if topics is not None else sorted(info.topics)
        missing = [t for t in self._topics if t not in info.topics]
        if missing:
            raise BagError(f"{self._bag} has no topic {', '.join(missing)}; it holds "
                           f"{', '.join(sorted(info.topics)) or 'no topics'}")
        remap = dict(remap or {})
        qos = qos or player_qos()
        self._topic_pubs: dict[str, Publisher] = {
            t: self.create_publisher(message_class(info.topics[t].msgtype), remap.get(t, t), qos)
            for t in self._topics}
        self._clock_pub = self.create_publisher(Clock, "/clock", CLOCK_QOS) \
            if publish_clock else None
        self._pace = pace
        if pace == "fast" and ready is None and max_rate_hz is None:
            self.get_logger().warning(
                "pace 'fast' without ready= or max_rate_hz: a consumer slower than the "
                "replay loses frames; pass ready=<node>.ready_for or pace='recorded'")
        self._rate = float(rate)
        self._min_interval_s = 0.0 if max_rate_hz is None else 1.0 / max_rate_hz
        self._ready = ready
        self._wait_for = int(wait_for_subscribers)
        self._loop = loop
        self._iter: Iterator[RawMessage] = iter_raw(self._bag, self._topics)
        self._next: RawMessage | None = next(self._iter, None)
        self._started = False
        self._t0_wall = 0.0
        self._t0_log = 0
        self._last_publish = 0.0
        self.published = 0
        self.finished = self._next is None
        # One timer drives everything: 1 ms steps keep the executor free for consumers.
        self._timer = self.create_timer(0.001, self._step)

    @property
    def pace(self) -> str:
        """The pace in use: ``"fast"`` (lock-step with ``ready``) or ``"recorded"``."""
        return self._pace

    @property
    def topics(self) -> list[str]:
        """The bag topics being published."""
        return list(self._topics)

    def _subscribers_matched(self) -> bool:
        return all(p.get_subscription_count() >= self._wait_for
                   for p in self._topic_pubs.values())

    def _publish(self, message: RawMessage) -> None:
        if self._clock_pub is not None:
            self._clock_pub.publish(Clock(clock=ns_to_time(message.log_time_ns)))
        self._topic_pubs[message.topic].publish(message.data)
        self.published += 1

    def _advance(self) -> None:
        self._next = next(self._iter, None)
        if self._next is None and self._loop:
            self._iter = iter_raw(self._bag, self._topics)
            self._next = next(self._iter, None)
            self._started = False  # re-anchor recorded pace on the new start
        if self._next is None:
            self.finished = True
            self._timer.cancel()

    def _step(self) -> None:
        if self._next is None:
            return
        now = time.monotonic()
        if not self._started:
            if not self._subscribers_matched():
                return
            self._started = True
            self._t0_wall = now
            self._t0_log = self._next.log_time_ns
        if self._pace == "recorded":
            # Publish everything that is due (the timer may fire late).
            while self._next is not None:
                due = self._t0_wall + (self._next.log_time_ns - self._t0_log) * 1e-9 / self._rate
                if due > now:
                    return
                self._publish(self._next)
                self._advance()
            return
        # A burst per step while allowed: the rate bound and ready() are checked per message.
        for _ in range(_MAX_BURST):
            if self._next is None or now - self._last_publish < self._min_interval_s:
                return
            if self._ready is not None and not self._ready(self.published):
                return
            self._publish(self._next)
            self._last_publish = now
            self._advance()

    def destroy_node(self) -> None:
        """Stop the timer, close the bag reader and destroy the node."""
        self._timer.cancel()
        close = getattr(self._iter, "close", None)
        if close is not None:
            close()
        super().destroy_node()


__all__ = ["PACES", "BagPlayer", "message_class"]
