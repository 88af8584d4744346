"""Stereo rig: initial extrinsics from per-view poses, rectification (REP 104) and
the epipolar error as ROS camera_calibration reports it.

Rectification is OpenCV's ``stereoRectify`` with ``CALIB_ZERO_DISPARITY``
(well kept, and what ROS drivers expect); corners are undistorted with our own
Newton inversion (:func:`calib_ros.core.camera.undistort_normalized`), which is
exact where OpenCV's default five fixed-point iterations are not.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import NotEnoughViewsError, SolverError
from calib_ros.core.rotation import average_rotations, rotvec_to_matrix

FloatArray = NDArray[np.float64]


def rig_from_poses(rvecs_left: FloatArray, tvecs_left: FloatArray, rvecs_right: FloatArray,
                   tvecs_right: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Robust average of per-view rig estimates (METHODS.md 6.5).

    Per view R_B = R_r R_l^T and T_B = T_r - R_B T_l.

    Args:
        rvecs_left, tvecs_left: (V, 3) target poses in the left camera.
        rvecs_right, tvecs_right: (V, 3) target poses in the right camera, same views.

    Returns:
        (R, T): x_right = R x_left + T. Rotation: quaternion (Markley) mean; translation:
        component-wise median of T_r - R t_l with the averaged R (robust to a bad view).
    """
    if len(rvecs_left) == 0:
        raise NotEnoughViewsError("no view seen by both cameras: the rig is undetermined")
    Rl = rotvec_to_matrix(np.asarray(rvecs_left, float))
    Rr = rotvec_to_matrix(np.asarray(rvecs_right, float))
    Rb = np.einsum("nij,nkj->nik", Rr, Rl)
    R = average_rotations(Rb)
    T = np.median(np.asarray(tvecs_right) - np.asarray(tvecs_left) @ R.T, axis=0)
    return R, T


@dataclass(frozen=True, slots=True, eq=False)
class Rectification:
    """Rectifying rotations and projections (REP 104; P2[0, 3] = -fx' * baseline)."""

    R1: FloatArray
    R2: FloatArray
    P1: FloatArray
    P2: FloatArray
    Q: FloatArray


def rectify(left: CameraModel, right: CameraModel, R: FloatArray, T: FloatArray, *,
            alpha: float = 0.0) -> Rectification:
    """``cv2.stereoRectify`` with zero disparity at infinity.

    Args:
        alpha: 0 keeps only valid pixels (ROS camera_calibration's default), 1 keeps all.
    """
    try:
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
            left.K, left.D, right.K, right.D, left.image_size, np.asarray(R, float),
            np.asarray(T, float).reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha)
    except cv2.error as err:
        raise SolverError(f"stereo rectification failed: {err}") from err
    return Rectification(R1, R2, P1, P2, Q)


def rectify_points(camera: CameraModel, R_rect: FloatArray, P_rect: FloatArray,
                   uv: FloatArray) -> FloatArray:
    """(N, 2) raw pixels to rectified pixels: undistort, rotate by R_rect, project by P_rect."""
    xy = camera.undistort_points(np.asarray(uv, float))
    rays = np.column_stack([xy, np.ones(len(xy))]) @ np.asarray(R_rect).T
    p = rays @ np.asarray(P_rect)[:, :3].T
    return p[:, :2] / p[:, 2:3]


@dataclass(frozen=True, slots=True, eq=False)
class EpipolarError:
    """Vertical disparity after rectification.

    Attributes:
        per_view_px: (V,) RMS of y_left - y_right per view.
        mean_px: mean of ``per_view_px`` (ROS camera_calibration's "epipolar error").
        rms_px: RMS over all points of all views.
    """

    per_view_px: FloatArray
    mean_px: float
    rms_px: float


def epipolar_error(left: CameraModel, right: CameraModel, rect: Rectification,
                   views: Sequence[tuple[FloatArray, FloatArray]]) -> EpipolarError:
    """Epipolar error of corresponding points (same target points) in each stereo view.

    Args:
        views: per view, (uv_left (N, 2), uv_right (N, 2)) of the same N points.
    """
    per_view = []
    all_dy = []
    for uv_l, uv_r in views:
        if len(uv_l) == 0:
            continue
        yl = rectify_points(left, rect.R1, rect.P1, uv_l)[:, 1]
        yr = rectify_points(right, rect.R2, rect.P2, uv_r)[:, 1]
        dy = yl - yr
        dy = dy[np.isfinite(dy)]
        if len(dy):
            per_view.append(float(np.sqrt(np.mean(dy**2))))
            all_dy.append(dy)
    if not per_view:
        raise NotEnoughViewsError("no stereo view with common points to measure epipolar error")
    dy_all = np.concatenate(all_dy)
    return EpipolarError(np.array(per_view), float(np.mean(per_view)),
                         float(np.sqrt(np.mean(dy_all**2))))


__all__ = [
    "EpipolarError",
    "Rectification",
    "epipolar_error",
    "rectify",
    "rectify_points",
    "rig_from_poses",
]
