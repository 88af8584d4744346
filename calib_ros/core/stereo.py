"""Stereo rig geometry.

Initial extrinsics from per-view poses, rectification (REP 104) and the epipolar error
as ROS camera_calibration reports it.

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
from calib_ros.core.errors import InputError, NotEnoughViewsError, SolverError
from calib_ros.core.rotation import average_rotations, rotvec_to_matrix

FloatArray = NDArray[np.float64]


def rig_from_poses(rvecs_left: FloatArray, tvecs_left: FloatArray, rvecs_right: FloatArray,
                   tvecs_right: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Robust average of per-view rig estimates (METHODS.md 6.5).

    Per view R_B = R_r R_l^T and T_B = T_r - R_B T_l.

    Args:
        rvecs_left: (V, 3) target rotation vectors in the left camera.
        tvecs_left: (V, 3) target translations in the left camera.
        rvecs_right: (V, 3) target rotation vectors in the right camera, same views.
        tvecs_right: (V, 3) target translations in the right camera, same views.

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


#: Default half field of view (deg) kept across the width of a rectified fisheye image.
RECT_HALF_FOV_DEG = 65.0


def rectify(left: CameraModel, right: CameraModel, R: FloatArray, T: FloatArray, *,
            alpha: float = 0.0, rect_half_fov_deg: float = RECT_HALF_FOV_DEG) -> Rectification:
    """``cv2.stereoRectify`` with zero disparity at infinity.

    Fisheye (``equidistant``) cameras: the rectifying rotations R1, R2 are those of
    ``cv2.stereoRectify`` (they depend on R and T only), and the rectified pinhole P1, P2
    has the focal f' = (w / 2) / tan(phi) that maps the half field
    phi = min(rect_half_fov_deg, the narrower camera's horizontal half field) to the image
    edges, with the principal point at the image centre (a pinhole cannot keep 90 degrees
    or more, and ``alpha`` has no meaning there); P2[0, 3] = f' Tx (REP 104).

    Args:
        left: left camera.
        right: right camera.
        R: (3, 3) rig rotation, x_right = R x_left + T.
        T: (3,) rig translation.
        alpha: 0 keeps only valid pixels (ROS camera_calibration's default), 1 keeps all.
        rect_half_fov_deg: fisheye only: the half field (deg, 1 to 85) kept across the
            rectified width; larger keeps more of the view at a lower rectified resolution.

    Returns:
        The rectifying rotations, projections and Q.

    Raises:
        InputError: ``rect_half_fov_deg`` outside [1, 85].
        SolverError: OpenCV failed.
    """
    if left.is_fisheye or right.is_fisheye:
        return _rectify_fisheye(left, right, R, T, rect_half_fov_deg)
    try:
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
            left.K, left.D, right.K, right.D, left.image_size, np.asarray(R, float),
            np.asarray(T, float).reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha)
    except cv2.error as err:
        raise SolverError(f"stereo rectification failed: {err}") from err
    return Rectification(*(np.asarray(m, dtype=np.float64) for m in (R1, R2, P1, P2, Q)))


def _rectify_fisheye(left: CameraModel, right: CameraModel, R: FloatArray, T: FloatArray,
                     rect_half_fov_deg: float) -> Rectification:
    """REP 104 rectification of fisheye cameras (see :func:`rectify`)."""
    if not (np.isfinite(rect_half_fov_deg) and 1.0 <= rect_half_fov_deg <= 85.0):
        raise InputError(f"rectified half field of view {rect_half_fov_deg} deg must be in "
                         "[1, 85] (a pinhole image cannot keep 90 degrees)")
    w, h = left.image_size
    try:
        R1, R2, _, _, _, _, _ = cv2.stereoRectify(
            np.eye(3), np.zeros(5), np.eye(3), np.zeros(5), (w, h), np.asarray(R, float),
            np.asarray(T, float).reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0.0)
    except cv2.error as err:
        raise SolverError(f"stereo rectification failed: {err}") from err
    half = np.radians(rect_half_fov_deg)
    for cam in (left, right):
        cw = cam.image_size[0]
        edges = cam.unproject(np.array([[0.0, cam.cy], [cw - 1.0, cam.cy]]))
        if np.isfinite(edges).all():
            half = min(half, float(np.arccos(np.clip(edges[:, 2], -1, 1)).min()))
    f = (w / 2) / np.tan(half)
    cx, cy = (w - 1) / 2, (h - 1) / 2
    P1 = np.array([[f, 0.0, cx, 0.0], [0.0, f, cy, 0.0], [0.0, 0.0, 1.0, 0.0]])
    P2 = P1.copy()
    Tx = float((R2 @ np.asarray(T, float).reshape(3))[0])
    P2[0, 3] = f * Tx
    Q = np.array([[1.0, 0.0, 0.0, -cx], [0.0, 1.0, 0.0, -cy], [0.0, 0.0, 0.0, f],
                  [0.0, 0.0, -1.0 / Tx, 0.0]])
    return Rectification(*(np.asarray(m, dtype=np.float64) for m in (R1, R2, P1, P2, Q)))


def rectify_points(camera: CameraModel, R_rect: FloatArray, P_rect: FloatArray,
                   uv: FloatArray) -> FloatArray:
    """(N, 2) raw pixels to rectified pixels: undistort, rotate by R_rect, project by P_rect.

    NaN for points whose ray is at or behind the rectified camera's plane (fisheye).
    """
    if camera.is_fisheye:
        rays = camera.unproject(np.asarray(uv, float)) @ np.asarray(R_rect).T
    else:
        xy = camera.undistort_points(np.asarray(uv, float))
        rays = np.column_stack([xy, np.ones(len(xy))]) @ np.asarray(R_rect).T
    p = rays @ np.asarray(P_rect)[:, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        return p[:, :2] / np.where(p[:, 2:3] > 0, p[:, 2:3], np.nan)


def rectify_map(camera: CameraModel, R_rect: FloatArray, P_rect: FloatArray
                ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Raw-image coordinates of every rectified pixel, for ``cv2.remap`` (any lens model).

    A rectified pixel (u, v) is the ray R_rect^T P_rect[:, :3]^-1 [u, v, 1] of the raw camera,
    projected by :meth:`CameraModel.project` (eq. 1 or eq. 1f): what ROS's image_proc computes
    (``cv2.initUndistortRectifyMap`` / ``cv2.fisheye.initUndistortRectifyMap``), written here
    so a fisheye's rays beyond 90 degrees and the skew term are exact.

    Returns:
        (map_x, map_y): (H, W) float32, -1 where the ray is not imaged.
    """
    w, h = camera.image_size
    U, V = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    pix = np.stack([U.ravel(), V.ravel(), np.ones(U.size)], axis=1)
    rays = pix @ np.linalg.inv(np.asarray(P_rect)[:, :3]).T @ np.asarray(R_rect)
    uv = camera.project(rays)
    uv32 = np.where(np.isfinite(uv), uv, -1.0).astype(np.float32)
    return uv32[:, 0].reshape(h, w), uv32[:, 1].reshape(h, w)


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

    Fisheye cameras: only points that land inside both rectified images count (a fisheye
    sees far beyond the rectified pinhole's field, where its rows stretch without bound).

    Args:
        left: left camera.
        right: right camera.
        rect: their rectification (:func:`rectify`).
        views: per view, (uv_left (N, 2), uv_right (N, 2)) of the same N points.

    Returns:
        Per-view and overall epipolar errors, px.
    """
    per_view = []
    all_dy = []
    fisheye = left.is_fisheye or right.is_fisheye
    w, h = left.image_size
    views = [(uv_l, uv_r) for uv_l, uv_r in views if len(uv_l)]
    if views:  # every view's points rectified at once (the same per-point map)
        pl_all = rectify_points(left, rect.R1, rect.P1, np.concatenate([v[0] for v in views]))
        pr_all = rectify_points(right, rect.R2, rect.P2, np.concatenate([v[1] for v in views]))
        ends = np.cumsum([len(v[0]) for v in views])[:-1]
        rectified = list(zip(np.split(pl_all, ends), np.split(pr_all, ends), strict=True))
    else:
        rectified = []
    for pl, pr in rectified:
        dy = pl[:, 1] - pr[:, 1]
        if fisheye:
            inside = np.ones(len(dy), bool)
            for p in (pl, pr):
                inside &= (p[:, 0] >= 0) & (p[:, 0] <= w - 1) & (p[:, 1] >= 0) & (p[:, 1] <= h - 1)
            dy = dy[inside]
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
    "RECT_HALF_FOV_DEG",
    "EpipolarError",
    "Rectification",
    "epipolar_error",
    "rectify",
    "rectify_map",
    "rectify_points",
    "rig_from_poses",
]
