"""Parameters of the tracker node, frozen into :class:`TrackerConfig`.

Every field is a ROS parameter of the same name, read once at start-up and read-only
afterwards (restart the node to change one), as for the calibrator
(:func:`calib_ros.ros.calibrator_config.declare_fields`). File parameters may be
``package://calib_ros/config/bodies.yaml`` or relative to the params file
(:mod:`calib_ros.ros.paths`). ROS parameters cannot be None,
so two fields use an empty or zero value for "not given": ``world_file = ""`` (the left
optical frame is the world) and ``sigma_px = 0.0`` (pixel noise estimated online).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rclpy.node import Node

from calib_ros.core.errors import InputError
from calib_ros.ros.calibrator_config import declare_fields
from calib_ros.ros.paths import params_file_dirs, resolve_file
from calib_ros.tracking.kinematics import MODES


@dataclass(frozen=True, slots=True, kw_only=True)
class TrackerConfig:
    """Settings of :class:`~calib_ros.ros.tracker_node.TrackerNode`.

    Attributes (each is also the ROS parameter name):
        calibration_dir: folder with left.yaml, right.yaml, stereo.yaml (as the calibrator
            saves them); exclusive with ``use_camera_info``.
        use_camera_info: take the calibration from the ``left_camera_info_topic``,
            ``right_camera_info_topic`` (sensor_msgs/CameraInfo) and ``extrinsics_topic``
            (geometry_msgs/TransformStamped, pose of the right optical frame in the left
            one) topics, latched, as a calibrator node named ``calibrator`` in the same
            namespace publishes them (``calibrator/left/camera_info``, ...); a new calibration
            replaces the old one (the pose histories restart).
        bodies_file: bodies YAML (``config/bodies.yaml``); required.
        world_file: world frame YAML (frame_id, t, R or rvec: the world's pose in the left
            camera); "" = the left optical frame is the world.
        left_topic, right_topic: image topics (sensor_msgs/Image; a name ending in
            ``/compressed`` subscribes sensor_msgs/CompressedImage).
        left_camera_info_topic, right_camera_info_topic, extrinsics_topic: calibration
            topics (``use_camera_info`` only).
        slop: largest left/right stamp difference of a pair, s (0 = exact).
        max_pending: unpaired images kept per side.
        queue_size: stereo frames waiting for the tracker (1 = latest-frame-wins).
        window_s, degree, mode: kinematics estimator: local polynomial of ``degree`` (2 or
            3) over ``window_s`` seconds, ``causal`` (live, no delay) or ``centered``
            (twist and accel delayed by window_s / 2, less noise and no lag bias).
        sigma_px: pixel noise of the detected points, px; 0 = estimated online.
        k_sigma: outlier threshold (sigmas) for points and fit residuals.
        max_position_sigma_m: a pose less certain than this is reported lost, m.
        left_frame_id: the left optical frame: the world frame without ``world_file``
            (with ``use_camera_info`` the left CameraInfo's header.frame_id, when set).
        topic_prefix: outputs are ``<topic_prefix>/<body>/pose`` etc. and
            ``<topic_prefix>/points``.
        publish_points: publish all triangulated points as sensor_msgs/PointCloud2.
        publish_tf: publish one transform per tracked body on /tf (tf2_msgs/TFMessage,
            child frame ``<body_frame_prefix><body>``) and the left optical frame in the
            world frame on /tf_static (when a world frame is given).
        body_frame_prefix: prefix of the bodies' tf frame names.
        annotate_rate_hz: most ``~/annotated`` images (left image with points, ids and
            body axes) per second of image stamps, only while subscribed; the bodies'
            visualization_msgs/MarkerArray goes on ``~/markers`` at the same rate.
        status_topic: DiagnosticArray topic.
        status_period_s, log_period_s: status publication and log line periods, s.
    """

    calibration_dir: str = ""
    use_camera_info: bool = False
    bodies_file: str = ""
    world_file: str = ""
    left_topic: str = "left/image_raw"
    right_topic: str = "right/image_raw"
    left_camera_info_topic: str = "calibrator/left/camera_info"
    right_camera_info_topic: str = "calibrator/right/camera_info"
    extrinsics_topic: str = "calibrator/extrinsics"
    slop: float = 0.005
    max_pending: int = 30
    queue_size: int = 1
    window_s: float = 0.25
    degree: int = 2
    mode: str = "causal"
    sigma_px: float = 0.0
    k_sigma: float = 3.0
    max_position_sigma_m: float = 0.05
    left_frame_id: str = "left_camera_optical_frame"
    topic_prefix: str = "tracker"
    publish_points: bool = True
    publish_tf: bool = True
    body_frame_prefix: str = ""
    annotate_rate_hz: float = 5.0
    status_topic: str = "/diagnostics"
    status_period_s: float = 1.0
    log_period_s: float = 5.0

    def __post_init__(self) -> None:
        problems = [*self._file_problems(), *self._setting_problems()]
        if problems:
            raise InputError("tracker parameters: " + "; ".join(problems))

    def _file_problems(self) -> list[str]:
        """What is wrong with the calibration source, bodies and world files."""
        problems: list[str] = []
        if bool(self.calibration_dir) == self.use_camera_info:
            problems.append(
                "give exactly one calibration source: calibration_dir (a folder with "
                "left.yaml, right.yaml, stereo.yaml) or use_camera_info:=true (got "
                f"calibration_dir={self.calibration_dir!r}, use_camera_info="
                f"{self.use_camera_info})")
        if self.calibration_dir and not Path(self.calibration_dir).is_dir():
            problems.append(f"calibration_dir {self.calibration_dir!r} is not a folder")
        if not self.bodies_file:
            problems.append("bodies_file is empty; pass the bodies YAML (see config/bodies.yaml)")
        elif not Path(self.bodies_file).is_file():
            problems.append(f"bodies_file {self.bodies_file!r} does not exist")
        if self.world_file and not Path(self.world_file).is_file():
            problems.append(f"world_file {self.world_file!r} does not exist ('' = left "
                            "optical frame)")
        return problems

    def _setting_problems(self) -> list[str]:
        """What is wrong with the mode, numeric settings and names."""
        problems: list[str] = []
        if self.mode not in MODES:
            problems.append(f"mode {self.mode!r} is unknown; use one of {', '.join(MODES)}")
        if self.degree not in (2, 3):
            problems.append(f"degree = {self.degree}; the local polynomial is of degree 2 or 3")
        if not (math.isfinite(self.slop) and self.slop >= 0):
            problems.append(f"slop = {self.slop} s; pass 0 (exact stamps) or a positive time")
        if not (math.isfinite(self.sigma_px) and self.sigma_px >= 0):
            problems.append(f"sigma_px = {self.sigma_px}; pass 0 (estimated online) or the "
                            "pixel noise in px")
        for name in ("max_pending", "queue_size"):
            if getattr(self, name) < 1:
                problems.append(f"{name} = {getattr(self, name)}; pass at least 1")
        for name in ("window_s", "k_sigma", "max_position_sigma_m", "status_period_s",
                     "log_period_s", "annotate_rate_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                problems.append(f"{name} = {v}; pass a positive number")
        if not self.left_frame_id:
            problems.append("left_frame_id must not be empty")
        if not self.topic_prefix:
            problems.append("topic_prefix must not be empty")
        return problems

    @property
    def slop_ns(self) -> int:
        """``slop`` in ns."""
        return round(self.slop * 1e9)


_DESCRIPTIONS = {
    "calibration_dir": "folder with left.yaml, right.yaml, stereo.yaml",
    "use_camera_info": "take the calibration from the camera_info and extrinsics topics",
    "bodies_file": "bodies YAML (config/bodies.yaml)",
    "world_file": "world frame YAML ('' = the left optical frame)",
    "slop": "largest left/right stamp difference of a pair, s (0 = exact)",
    "queue_size": "stereo frames waiting for the tracker (1 = latest-frame-wins)",
    "window_s": "kinematics window, s",
    "degree": "kinematics local polynomial degree (2 or 3)",
    "mode": "kinematics: causal (live, no delay) or centered (delayed by window_s / 2)",
    "sigma_px": "pixel noise, px (0 = estimated online)",
    "topic_prefix": "outputs are <topic_prefix>/<body>/pose, ... and <topic_prefix>/points",
}


def declare_tracker_config(node: Node) -> TrackerConfig:
    """Declare every :class:`TrackerConfig` field as a read-only parameter and read it.

    Raises:
        InputError: a value of the wrong type or out of range (all problems in one message).
    """
    argv = getattr(node.context, "calib_ros_args", None)
    dirs = params_file_dirs(sys.argv if argv is None else argv)

    def resolve(values: dict[str, Any]) -> dict[str, Any]:
        for name in ("calibration_dir", "bodies_file", "world_file"):
            values[name] = resolve_file(values[name], dirs)
        return values

    return declare_fields(node, TrackerConfig, _DESCRIPTIONS, prepare=resolve)


__all__ = ["TrackerConfig", "declare_tracker_config"]
