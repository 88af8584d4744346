"""QoS profiles of calib_ros's nodes.

- :data:`IMAGE_QOS` (subscriptions to images): BEST_EFFORT, KEEP_LAST, small depth.
  A best-effort subscription matches both best-effort and reliable publishers; a
  reliable one silently receives nothing from a best-effort camera driver (the
  classic failure of ROS camera_calibration; measured in docs/ROS_FACTS.md). A small
  depth keeps the newest frames: old frames are worth nothing to a calibrator.
- :data:`LATCHED_QOS` (camera_info and extrinsics we publish once): RELIABLE +
  TRANSIENT_LOCAL, depth 1, so a subscriber created later still receives the last
  message; subscribers must use the same profile (a VOLATILE late subscriber gets
  nothing).
- :data:`CLOCK_QOS`: what rclpy's TimeSource subscribes /clock with (depth 1,
  best effort); our publisher is reliable depth 1, which that subscription accepts.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

#: Subscriptions to camera images: receives from best-effort and reliable publishers.
IMAGE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=5,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)

#: Publications (and subscriptions) of calibration results: late joiners get the last one.
LATCHED_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

#: Publications of annotated images for people: reliable (rqt_image_view and Foxglove
#: subscribe reliable or best effort), newest only.
ANNOTATED_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

#: Publisher of /clock (rosgraph_msgs/Clock) for use_sim_time consumers.
CLOCK_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)


def player_qos(depth: int = 10, *, best_effort: bool = False) -> QoSProfile:
    """QoS of a bag player's publishers: reliable (lossless replay) unless asked otherwise."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )


__all__ = ["ANNOTATED_QOS", "CLOCK_QOS", "IMAGE_QOS", "LATCHED_QOS", "player_qos"]
