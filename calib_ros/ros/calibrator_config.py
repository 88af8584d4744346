"""Parameters of the calibrator node, frozen into :class:`CalibratorConfig`.

Every field of the dataclass is a ROS parameter of the same name (board and model
parameters carry the CLI flag names). Values are read once at start-up: the
parameters are read-only afterwards (restart the node to change them), so the
node never runs with half-applied settings.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node

from calib_ros.core.errors import InputError
from calib_ros.core.targets import BOARD_TYPES
from calib_ros.io.camera_yaml import check_camera_name

MODELS = ("plumb_bob", "rational_polynomial", "equidistant", "auto")

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

C = TypeVar("C", bound="DataclassInstance")


@dataclass(frozen=True, slots=True, kw_only=True)
class CalibratorConfig:
    """Settings of :class:`~calib_ros.ros.calibrator_node.CalibratorNode`.

    Attributes (each is also the ROS parameter name):
        board, cols, rows, square, marker, dictionary: the target (as ``calib-ros
            calibrate``: inner corners, square and marker side in metres).
        model: distortion model, ``plumb_bob``, ``rational_polynomial`` or ``equidistant``
            (fisheye), or ``auto`` (chosen at each solve from the views, logged with the
            reason: :func:`calib_ros.calibration.model_choice.choose_model`).
        robust: robust fit: soft-L1 loss, outliers dropped and reported, then least
            squares on the inliers.
        detector: chessboard detector ``auto``, ``classic`` or ``sb``.
        coarse_scale: detect on the image scaled by this factor first (0.05..1).
        left_topic, right_topic: image topics (relative to the namespace; a name
            ending in ``/compressed`` subscribes sensor_msgs/CompressedImage).
        swap: the ``left_topic`` images come from the right camera: exchange the two
            topics (a rig whose right camera is not at +x of the left one is refused).
        slop: largest left/right stamp difference of a pair, s (0 = exact).
        max_pending: unpaired images kept per side.
        queue_size: stereo frames waiting for the detector (1 = latest-frame-wins).
        auto_calibrate: solve when coverage suffices; keep collecting if refused.
        min_views, max_views: views needed before solving / kept at most.
        auto_retry_views: new views needed before another automatic attempt.
        max_motion_px: drop views whose corners moved more than this since the previous
            frame (px per frame at 30 Hz for a 640-px-wide image, scaled up for wider
            ones; motion blur, unsynchronized cameras).
        min_sharpness: drop views less sharp than this (1/px; see core.detection).
        gate_max_rms_px, gate_max_epipolar_px: quality-gate thresholds, px.
        gate_min_tilt_deg: the most tilted view must be tilted this much, deg.
        gate_min_coverage_x, _y, _size, _skew: least coverage progress per axis (0..1);
            also what ``auto_calibrate`` waits for.
        output_dir: where ``save`` writes YAML files and the session ("" = refuse).
        left_frame_id, right_frame_id: optical frames for headers and extrinsics;
            "" = the images' header.frame_id (``left_camera_optical_frame`` /
            ``right_camera_optical_frame`` when the images carry none).
        left_camera_name, right_camera_name: names written into YAML files.
        commit_to_driver: after a successful calibration, call the driver's
            set_camera_info services (asynchronously, never required), as ROS
            camera_calibration does on commit.
        driver_left_service, driver_right_service: those services' names (relative to
            the namespace: a camera_info_manager driver in the same namespace serves
            ``left/set_camera_info`` and ``right/set_camera_info``).
        driver_timeout_s: how long to wait for a driver service to appear.
        serve_set_camera_info: serve ``~/left/set_camera_info`` and
            ``~/right/set_camera_info`` ourselves (driver-less setups; private names, so
            they cannot collide with a driver's); off by default.
        publish_tf_static: also publish the extrinsics on /tf_static (tf2_msgs/TFMessage).
        annotate_rate_hz: most annotated images per second and side (by image stamps),
            published on ``~/left/annotated`` and ``~/right/annotated`` only while
            subscribed.
        status_topic: DiagnosticArray topic.
        status_period_s, log_period_s: status publication and log line periods, s.
        solve_timeout_s: how long the ``calibrate`` service waits for the solve, s.
    """

    board: str = "chessboard"
    cols: int = 9
    rows: int = 6
    square: float = 0.025
    marker: float = 0.0
    dictionary: str = "DICT_5X5_100"
    model: str = "plumb_bob"
    robust: bool = True
    detector: str = "auto"
    coarse_scale: float = 1.0
    left_topic: str = "left/image_raw"
    right_topic: str = "right/image_raw"
    swap: bool = False
    slop: float = 0.005
    max_pending: int = 30
    queue_size: int = 1
    auto_calibrate: bool = True
    min_views: int = 15
    max_views: int = 40
    auto_retry_views: int = 5
    max_motion_px: float = 2.0
    min_sharpness: float = 0.1
    gate_max_rms_px: float = 1.0
    gate_max_epipolar_px: float = 1.0
    gate_min_tilt_deg: float = 15.0
    gate_min_coverage_x: float = 0.5
    gate_min_coverage_y: float = 0.5
    gate_min_coverage_size: float = 0.2
    gate_min_coverage_skew: float = 0.3
    output_dir: str = ""
    left_frame_id: str = ""
    right_frame_id: str = ""
    left_camera_name: str = "left"
    right_camera_name: str = "right"
    commit_to_driver: bool = False
    driver_left_service: str = "left/set_camera_info"
    driver_right_service: str = "right/set_camera_info"
    driver_timeout_s: float = 5.0
    serve_set_camera_info: bool = False
    publish_tf_static: bool = True
    annotate_rate_hz: float = 5.0
    status_topic: str = "/diagnostics"
    status_period_s: float = 1.0
    log_period_s: float = 5.0
    solve_timeout_s: float = 300.0

    def __post_init__(self) -> None:
        problems = [*self._target_problems(), *self._number_problems(), *self._name_problems()]
        if problems:
            raise InputError("calibrator parameters: " + "; ".join(problems))

    def _target_problems(self) -> list[str]:
        """What is wrong with the board and lens model parameters."""
        problems: list[str] = []
        if self.board not in BOARD_TYPES:
            problems.append(f"board {self.board!r} is unknown; use one of {', '.join(BOARD_TYPES)}")
        if self.cols < 2 or self.rows < 2:
            problems.append(f"cols x rows = {self.cols} x {self.rows}; a board needs at least "
                            "2 x 2 inner corners")
        if not (math.isfinite(self.square) and self.square > 0):
            problems.append(f"square = {self.square}; give the square side in metres (> 0)")
        if self.board == "charuco" and not (0 < self.marker < self.square):
            problems.append(f"marker = {self.marker}; a ChArUco marker side must be in "
                            f"(0, square = {self.square}) metres")
        if self.model not in MODELS:
            problems.append(f"model {self.model!r} is unknown; use one of {', '.join(MODELS)}")
        return problems

    def _number_problems(self) -> list[str]:
        """What is wrong with the numeric parameters (counts, thresholds, periods)."""
        problems: list[str] = []
        if not (math.isfinite(self.slop) and self.slop >= 0):
            problems.append(f"slop = {self.slop} s; pass 0 (exact stamps) or a positive time")
        for name in ("max_pending", "queue_size", "min_views", "max_views", "auto_retry_views"):
            if getattr(self, name) < 1:
                problems.append(f"{name} = {getattr(self, name)}; pass at least 1")
        if self.min_views > self.max_views:
            problems.append(f"min_views = {self.min_views} > max_views = {self.max_views}; "
                            "raise max_views")
        if not (math.isfinite(self.min_sharpness) and self.min_sharpness >= 0):
            problems.append(f"min_sharpness = {self.min_sharpness}; pass 0 (off) or more")
        for name in ("max_motion_px", "gate_max_rms_px", "gate_max_epipolar_px", "driver_timeout_s",
                     "status_period_s", "log_period_s", "solve_timeout_s", "coarse_scale",
                     "annotate_rate_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                problems.append(f"{name} = {v}; pass a positive number")
        for name in ("gate_min_coverage_x", "gate_min_coverage_y", "gate_min_coverage_size",
                     "gate_min_coverage_skew"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v <= 1):
                problems.append(f"{name} = {v}; coverage thresholds are in 0..1")
        if not (math.isfinite(self.gate_min_tilt_deg) and 0 <= self.gate_min_tilt_deg < 90):
            problems.append(f"gate_min_tilt_deg = {self.gate_min_tilt_deg}; pass 0..90 deg")
        return problems

    def _name_problems(self) -> list[str]:
        """What is wrong with the frame ids and camera names."""
        problems: list[str] = []
        if self.left_frame_id and self.left_frame_id == self.right_frame_id:
            problems.append(f"left_frame_id and right_frame_id are both {self.left_frame_id!r}; "
                            "give each camera its own optical frame")
        for name in ("left_camera_name", "right_camera_name"):
            try:  # the names are written into files under output_dir: refuse '..', '/x'
                check_camera_name(getattr(self, name))
            except InputError as err:
                problems.append(f"{name}: {err}")
        return problems

    @property
    def min_coverage(self) -> tuple[float, float, float, float]:
        """(x, y, size, skew) coverage thresholds."""
        return (self.gate_min_coverage_x, self.gate_min_coverage_y, self.gate_min_coverage_size,
                self.gate_min_coverage_skew)

    @property
    def image_topics(self) -> tuple[str, str]:
        """(left, right) image topics, exchanged when ``swap``."""
        pair = (self.left_topic, self.right_topic)
        return (pair[1], pair[0]) if self.swap else pair

    @property
    def slop_ns(self) -> int:
        """``slop`` in ns."""
        return round(self.slop * 1e9)


_DESCRIPTIONS = {
    "board": "target type: chessboard or charuco",
    "cols": "inner corners per row",
    "rows": "inner corners per column",
    "square": "square side, m",
    "marker": "ChArUco marker side, m",
    "dictionary": "ChArUco ArUco dictionary name",
    "model": "distortion model: plumb_bob, rational_polynomial, equidistant (fisheye) or "
             "auto (chosen from the views at each solve)",
    "slop": "largest left/right stamp difference of a pair, s (0 = exact)",
    "auto_calibrate": "solve when coverage suffices; keep collecting if the gate refuses",
    "output_dir": "folder for the save service (YAML files and session)",
    "commit_to_driver": "call the driver's set_camera_info after a successful calibration",
    "swap": "the left_topic images come from the right camera: exchange the topics",
    "left_frame_id": "left optical frame ('' = the images' header.frame_id)",
    "right_frame_id": "right optical frame ('' = the images' header.frame_id)",
    "serve_set_camera_info": "serve ~/left/set_camera_info and ~/right/set_camera_info",
    "annotate_rate_hz": "annotated images per second and side, while subscribed",
}


def _coerce(name: str, default: Any, value: Any) -> Any:
    """The parameter value as the dataclass field's type (ints accepted for floats)."""
    kind = type(default)
    if kind is bool:
        if isinstance(value, bool):
            return value
    elif kind is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif kind is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif kind is str and isinstance(value, str):
        return value
    raise InputError(f"parameter {name} = {value!r} ({type(value).__name__}); "
                     f"it must be a {kind.__name__} (default {default!r})")


def declare_fields(node: Node, config_type: type[C], descriptions: Mapping[str, str], *,
                   prepare: Callable[[dict[str, Any]], dict[str, Any]] | None = None) -> C:
    """Declare a frozen dataclass's fields as ROS parameters and build it from their values.

    Every field of ``config_type`` becomes a read-only parameter of the same name
    (default = the field's default); the values pass through ``prepare`` first (e.g. to
    resolve file paths).

    Args:
        node: the node that declares the parameters.
        config_type: the frozen dataclass.
        descriptions: parameter name -> description (the name when missing).
        prepare: optional transformation of the values before construction.

    Returns:
        The config built from the parameter values.

    Raises:
        InputError: a value of the wrong type, or the dataclass's own validation.
    """
    values: dict[str, Any] = {}
    for f in dataclasses.fields(config_type):
        default = f.default
        descriptor = ParameterDescriptor(description=descriptions.get(f.name, f.name),
                                         read_only=True, dynamic_typing=True)
        param = node.declare_parameter(f.name, default, descriptor)
        values[f.name] = _coerce(f.name, default, param.value)
    return config_type(**(prepare(values) if prepare is not None else values))


def parameter_help(config_type: type[Any], descriptions: Mapping[str, str]) -> str:
    """One line per parameter of ``config_type``: name, default, description."""
    lines = []
    for f in dataclasses.fields(config_type):
        text = descriptions.get(f.name, "")
        lines.append(f"  {f.name} (default {f.default!r})" + (f": {text}" if text else ""))
    return "\n".join(lines)


def declare_config(node: Node) -> CalibratorConfig:
    """Declare every :class:`CalibratorConfig` field as a read-only parameter and read it.

    Raises:
        InputError: a value of the wrong type or out of range (all problems in one message).
    """
    return declare_fields(node, CalibratorConfig, _DESCRIPTIONS)


__all__ = ["MODELS", "CalibratorConfig", "declare_config", "declare_fields", "parameter_help"]
