"""A synthetic stereo rig: two :class:`CameraModel` and the pose of the right camera.

Conventions (docs/ARCHITECTURE.md): ``x_right = R x_left + T`` (metres), optical
frames per REP 103 (x right, y down, z forward). The default rig looks like a small
USB stereo camera: 640 x 480, 12 cm baseline along +x of the left optical frame,
barrel distortion, the right camera rotated by about one degree.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import InputError
from calib_ros.core.rotation import rotvec_to_matrix

FloatArray = NDArray[np.float64]

LEFT_FRAME_ID = "left_camera_optical_frame"
RIGHT_FRAME_ID = "right_camera_optical_frame"


@dataclass(frozen=True, slots=True, eq=False)
class StereoRig:
    """Two cameras and the pose of the right one in the left one.

    Attributes:
        left: left camera model.
        right: right camera model.
        R: (3, 3) rotation, ``x_right = R x_left + T``.
        T: (3,) translation (m), same equation; about (-baseline, 0, 0).
        left_frame_id: optical frame id of the left camera.
        right_frame_id: optical frame id of the right camera.
    """

    left: CameraModel
    right: CameraModel
    R: FloatArray
    T: FloatArray
    left_frame_id: str = LEFT_FRAME_ID
    right_frame_id: str = RIGHT_FRAME_ID

    def __post_init__(self) -> None:
        R = np.array(self.R, dtype=float).reshape(3, 3)
        T = np.array(self.T, dtype=float).ravel()
        if T.shape != (3,) or not (np.isfinite(R).all() and np.isfinite(T).all()):
            raise InputError(f"stereo T must be 3 finite numbers (m), got {self.T!r}")
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
            raise InputError(f"stereo R is not a rotation matrix: {R.tolist()}")
        if np.linalg.norm(T) <= 0:
            raise InputError("stereo T is zero: the two cameras must not share a centre")
        R.setflags(write=False)
        T.setflags(write=False)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "T", T)

    @property
    def baseline(self) -> float:
        """Distance between the optical centres (m)."""
        return float(np.linalg.norm(self.T))

    def right_pose(self, R_left_target: FloatArray,
                   t_left_target: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Pose of a target in the right camera from its pose in the left one.

        Args:
            R_left_target: (3, 3) rotation, ``x_left = R_left_target x_target + t``.
            t_left_target: (3,) translation (m).

        Returns:
            (R_right_target (3, 3), t_right_target (3,)) with
            ``x_right = R_right_target x_target + t_right_target``.
        """
        R_rl = self.R
        return R_rl @ np.asarray(R_left_target, float), \
            R_rl @ np.asarray(t_left_target, float) + self.T


def default_left_camera() -> CameraModel:
    """Return the default left camera: 640 x 480, fx ~ 630 px, plumb_bob barrel distortion.

    Its principal point is a few pixels off centre.
    """
    K = np.array([[631.5, 0.0, 322.6], [0.0, 629.8, 237.4], [0.0, 0.0, 1.0]], dtype=float)
    D = np.array([-0.252, 0.104, 0.00045, -0.00062, 0.0], dtype=float)
    return CameraModel((640, 480), K, D, "plumb_bob")


def default_right_camera() -> CameraModel:
    """Like :func:`default_left_camera`, with slightly different numbers."""
    K = np.array([[626.2, 0.0, 317.1], [0.0, 625.1, 242.8], [0.0, 0.0, 1.0]], dtype=float)
    D = np.array([-0.243, 0.095, -0.00038, 0.00051, 0.0], dtype=float)
    return CameraModel((640, 480), K, D, "plumb_bob")


def fisheye_camera(fov_deg: float, *, image_size: tuple[int, int] = (640, 480),
                   D: tuple[float, float, float, float] = (0.012, -0.006, 0.0015, -0.0002),
                   offset_px: tuple[float, float] = (3.2, -2.1)) -> CameraModel:
    """An ``equidistant`` (fisheye) camera whose horizontal field is ``fov_deg``.

    The focal is f = (w / 2) / theta_d(fov / 2) (METHODS.md eq. 1f), so the lens's image
    circle of that field spans the image width and is cut by the top and bottom edges
    (the corners see up to (diagonal / width) x fov / 2 off axis).

    Args:
        fov_deg: horizontal field of view, degrees.
        image_size: (width, height), pixels.
        D: the four equidistant coefficients k1..k4.
        offset_px: principal point offset from the image centre, (x, y) pixels.

    Raises:
        InputError: a field outside (0, 360) degrees, or one the coefficients cannot image
            (the image corners beyond the model's theta_max).
    """
    from calib_ros.core.camera import _fisheye_poly, fisheye_max_theta

    if not (np.isfinite(fov_deg) and 0 < fov_deg < 360):
        raise InputError(f"--fov must be a field of view in degrees in (0, 360), got {fov_deg}")
    w, h = image_size
    half = np.radians(fov_deg) / 2
    t_max = fisheye_max_theta(np.asarray(D, float))
    corner = half * np.hypot(w, h) / w
    if corner > t_max:
        raise InputError(
            f"a {fov_deg:g} deg fisheye on {w}x{h} sees {np.degrees(corner):.0f} deg off axis "
            f"in the image corners, beyond the model's range of {np.degrees(t_max):.0f} deg "
            "(theta_d must increase): use a smaller --fov")
    f = (w / 2) / float(_fisheye_poly(np.array(half), np.asarray(D, float))[0])
    K = np.array([[f, 0.0, (w - 1) / 2 + offset_px[0]],
                  [0.0, 1.002 * f, (h - 1) / 2 + offset_px[1]], [0.0, 0.0, 1.0]], dtype=float)
    return CameraModel(image_size, K, np.asarray(D, dtype=float), "equidistant")


def fisheye_rig(fov_deg: float, *, baseline_m: float = 0.12) -> StereoRig:
    """Return two fisheye cameras (:func:`fisheye_camera`, slightly different) side by side.

    Args:
        fov_deg: horizontal field of view of both cameras, degrees.
        baseline_m: distance between the optical centres, metres (along +x of the left).

    Raises:
        InputError: an invalid field of view or baseline.
    """
    left = fisheye_camera(fov_deg)
    right = fisheye_camera(fov_deg, D=(0.010, -0.005, 0.0012, -0.00015), offset_px=(-2.4, 1.7))
    R, T = stereo_extrinsics(baseline_m=baseline_m)
    return StereoRig(left, right, R, T)


def stereo_extrinsics(*, baseline_m: float = 0.12,
                      rotvec_rad: tuple[float, float, float] = (0.004, -0.015, 0.006),
                      ) -> tuple[FloatArray, FloatArray]:
    """Return R, T of a right camera at ``baseline_m`` along +x of the left optical frame.

    The right centre is ``c = (baseline_m, 0, 0)`` in the left frame, so
    ``T = -R c`` (x_right = R x_left + T).

    Args:
        baseline_m: distance between the optical centres, metres.
        rotvec_rad: rotation of the right camera from the left (rotation vector, rad).

    Returns:
        (R (3, 3), T (3,) in metres).

    Raises:
        InputError: a baseline that is not a positive length.
    """
    if not (np.isfinite(baseline_m) and baseline_m > 0):
        raise InputError(f"baseline must be a positive length in metres, got {baseline_m}")
    R = rotvec_to_matrix(np.asarray(rotvec_rad, float))
    return R, -R @ np.array([baseline_m, 0.0, 0.0])


def default_rig() -> StereoRig:
    """The default rig: 12 cm baseline, about 0.95 degree relative rotation."""
    R, T = stereo_extrinsics()
    return StereoRig(default_left_camera(), default_right_camera(), R, T)


def rig_from_config(config: Mapping[str, object], *, base: StereoRig | None = None) -> StereoRig:
    """Build a rig from the ``left``, ``right`` and ``stereo`` keys of a rig YAML or truth file.

    Any subset of keys may be given (also within a camera, e.g. only ``K``); the
    rest comes from ``base`` (default: :func:`default_rig`). ``stereo`` takes ``R``
    (9 numbers, row-major) and ``T`` (3 numbers, m), or ``baseline`` alone (then R
    and T are those of :func:`stereo_extrinsics` with that baseline).

    Args:
        config: the YAML mapping.
        base: the rig the missing keys come from (default: :func:`default_rig`).

    Raises:
        InputError: for malformed values, naming the key.
    """
    from calib_ros.io.truth import camera_from_mapping

    base = base or default_rig()
    left, left_id = base.left, base.left_frame_id
    right, right_id = base.right, base.right_frame_id
    if "left" in config:
        left, left_id = camera_from_mapping(config["left"], key="left", base=left,
                                            base_frame_id=left_id)
    if "right" in config:
        right, right_id = camera_from_mapping(config["right"], key="right", base=right,
                                              base_frame_id=right_id)
    R, T = base.R, base.T
    stereo = config.get("stereo")
    if stereo is not None:
        if not isinstance(stereo, Mapping):
            raise InputError(f"'stereo' must be a mapping with R and T, got {stereo!r}")
        try:
            if "R" not in stereo and "T" not in stereo and "baseline" in stereo:
                R, T = stereo_extrinsics(baseline_m=float(stereo["baseline"]))
            if "R" in stereo:
                R = np.array(stereo["R"], dtype=float).reshape(3, 3)
            if "T" in stereo:
                T = np.array(stereo["T"], dtype=float).reshape(3)
        except (TypeError, ValueError) as err:
            raise InputError(
                f"'stereo' needs R as 9 numbers and T as 3 numbers (m): {err}"
            ) from None
    return StereoRig(left, right, R, T, left_id, right_id)


__all__ = [
    "LEFT_FRAME_ID",
    "RIGHT_FRAME_ID",
    "StereoRig",
    "default_left_camera",
    "default_rig",
    "default_right_camera",
    "fisheye_camera",
    "fisheye_rig",
    "rig_from_config",
    "stereo_extrinsics",
]
