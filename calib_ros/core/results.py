"""Result types of the calibration engine (frozen dataclasses over numpy arrays).

``CameraInfoData`` is the ROS-free twin of ``sensor_msgs/CameraInfo`` (REP 104):
the ROS adapters and the YAML writer both build from it, so there is one place
where K, D, R and P of a calibrated camera are assembled.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from calib_ros.core.camera import CameraModel
from calib_ros.core.rotation import skew

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True, eq=False, kw_only=True)
class CameraInfoData:
    """Everything ``sensor_msgs/CameraInfo`` holds about a calibrated camera.

    Attributes:
        width, height: image size (px).
        distortion_model: ``plumb_bob`` or ``rational_polynomial``.
        D: distortion coefficients.
        K: (3, 3) intrinsic matrix.
        R: (3, 3) rectification rotation (identity for a mono camera).
        P: (3, 4) projection matrix of the rectified image; for the right camera
            of a stereo pair P[0, 3] = -fx' * baseline (REP 104 Tx).
        camera_name: name written to YAML files.
    """

    width: int
    height: int
    distortion_model: str
    D: FloatArray
    K: FloatArray
    R: FloatArray
    P: FloatArray
    camera_name: str = "camera"

    @staticmethod
    def from_camera(camera: CameraModel, *, R: FloatArray | None = None,
                    P: FloatArray | None = None, camera_name: str = "camera") -> CameraInfoData:
        """Mono camera: R = I and P = [K | 0] (the camera matrix as estimated)."""
        if P is None:
            P = np.hstack([camera.K, np.zeros((3, 1))])
        return CameraInfoData(
            width=camera.image_size[0],
            height=camera.image_size[1],
            distortion_model=camera.distortion_model,
            D=np.array(camera.D),
            K=np.array(camera.K),
            R=np.eye(3) if R is None else np.asarray(R, float),
            P=np.asarray(P, float),
            camera_name=camera_name,
        )

    @property
    def camera(self) -> CameraModel:
        """The camera model of this camera_info."""
        return CameraModel((self.width, self.height), self.K, self.D, self.distortion_model)


@dataclass(frozen=True, slots=True, eq=False, kw_only=True)
class MonoCalibration:
    """One calibrated camera.

    Attributes:
        camera: the estimated model.
        rms_px: RMS reprojection error over inlier points (px).
        sigma: one standard deviation of each estimated parameter, by name
            (``fx, fy, cx, cy, skew, k1, k2, p1, p2, k3, ...``), same units.
        per_view_rms_px: (V,) RMS per view (px).
        rvecs, tvecs: (V, 3) pose of the target in the camera per view
            (x_cam = R(rvec) x_target + tvec, metres).
        outliers: number of points down-weighted as outliers by the robust loss.
        n_points: number of image points used.
        view_stamps_ns: (V,) stamps of the views used.
        init_method: the closed form that seeded the refinement (``zhang``, ...).
        sigma_model: standard deviations under white pixel noise alone (METHODS.md 8);
            ``sigma`` is the view-clustered one (eq. 11.2).
        covariance_names: names of the intrinsics that ``covariance`` covers.
        covariance: (k, k) covariance of those intrinsics (eq. 11.2; units as ``sigma``
            squared), None when not computed.
    """

    camera: CameraModel
    rms_px: float
    sigma: dict[str, float]
    per_view_rms_px: FloatArray
    rvecs: FloatArray
    tvecs: FloatArray
    outliers: int = 0
    n_points: int = 0
    view_stamps_ns: tuple[int, ...] = ()
    init_method: str = "zhang"
    sigma_model: dict[str, float] = field(default_factory=dict)
    covariance_names: tuple[str, ...] = ()
    covariance: FloatArray | None = None

    @property
    def n_views(self) -> int:
        """Number of views of the calibration."""
        return len(self.per_view_rms_px)

    def camera_info(self, camera_name: str = "camera") -> CameraInfoData:
        """The camera_info record of the calibrated camera, named ``camera_name``."""
        return CameraInfoData.from_camera(self.camera, camera_name=camera_name)


@dataclass(frozen=True, slots=True, eq=False, kw_only=True)
class StereoCalibration:
    """A calibrated stereo rig.

    Attributes:
        left, right: each camera's calibration (poses are those of the joint fit).
        R, T: right camera from left: x_right = R x_left + T (T in metres).
        rms_px: RMS reprojection error over both cameras.
        sigma_baseline_m: standard deviation of |T|.
        sigma_rotation_rad: standard deviation of the rig rotation (per axis, rad).
        sigma_T_m: (3,) standard deviations of T.
        R1, R2, P1, P2: rectification rotations and rectified projections (REP 104).
        epipolar_px: mean over views of the per-view RMS of y_left - y_right after
            rectification (ROS camera_calibration's definition).
        epipolar_rms_px: RMS of y_left - y_right over all points.
        per_view_epipolar_px: (V,) per-view epipolar RMS.
        sigma_baseline_model_m, sigma_rotation_model_rad: the same under white pixel
            noise alone (METHODS.md 8); the fields above are view-clustered (eq. 11.2).
    """

    left: MonoCalibration
    right: MonoCalibration
    R: FloatArray
    T: FloatArray
    rms_px: float
    sigma_baseline_m: float
    sigma_rotation_rad: FloatArray
    sigma_T_m: FloatArray
    R1: FloatArray
    R2: FloatArray
    P1: FloatArray
    P2: FloatArray
    epipolar_px: float
    epipolar_rms_px: float
    per_view_epipolar_px: FloatArray = field(default_factory=lambda: np.zeros(0))
    sigma_baseline_model_m: float = float("nan")
    sigma_rotation_model_rad: FloatArray = field(default_factory=lambda: np.full(3, np.nan))

    @property
    def baseline_m(self) -> float:
        """Baseline length |T|, m."""
        return float(np.linalg.norm(self.T))

    @property
    def E(self) -> FloatArray:
        """Essential matrix: x_right^T E x_left = 0 for normalized rays."""
        return skew(self.T) @ self.R

    @property
    def F(self) -> FloatArray:
        """Fundamental matrix: u_right^T F u_left = 0 (undistorted pixels)."""
        Kl, Kr = self.left.camera.K, self.right.camera.K
        return np.linalg.inv(Kr).T @ self.E @ np.linalg.inv(Kl)

    def camera_info(self, side: str, camera_name: str | None = None) -> CameraInfoData:
        """CameraInfoData of ``left`` or ``right`` with the rectification R and P."""
        if side == "left":
            return CameraInfoData.from_camera(
                self.left.camera, R=self.R1, P=self.P1, camera_name=camera_name or "left"
            )
        if side == "right":
            return CameraInfoData.from_camera(
                self.right.camera, R=self.R2, P=self.P2, camera_name=camera_name or "right"
            )
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")


__all__ = ["CameraInfoData", "MonoCalibration", "StereoCalibration"]
