"""Calibration from one image of a general non-coplanar target (METHODS.md section 4).

Direct linear transform of the 3x4 projection matrix P from >= 6 3-D/2-D
correspondences (each point gives two rows in the 12 entries of P), with Hartley
normalization of both point sets; RQ decomposition of P's left 3x3 into K R
(``scipy.linalg.rq``) with the signs fixed so that alpha, beta > 0 and det R = +1;
t = K^-1 p4; then the same refinement as the trihedral method
(:func:`calib_ros.calibration.trihedral.refine_single_image`).

The DLT itself is hand-written (a few lines, and OpenCV's ``calibrateCamera`` does not
expose it for non-planar targets without an initial K).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from calib_ros.calibration.homography import hartley_normalization
from calib_ros.calibration.trihedral import (
    PointCalibration,
    check_correspondences,
    clean_camera_matrix,
    image_size_from_points,
    refine_single_image,
)
from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import DegenerateGeometryError, InputError, NotEnoughPointsError

FloatArray = NDArray[np.float64]

#: Smallest number of correspondences for the 11 degrees of freedom of P.
MIN_POINTS = 6
#: Points whose thinnest spread is below this fraction of the widest are coplanar.
COPLANAR_RATIO = 1e-4


def _normalization_3d(points: FloatArray) -> FloatArray:
    """(4, 4) similarity moving (N, 3) points to zero mean, mean distance sqrt(3)."""
    mean = points.mean(axis=0)
    dist = np.linalg.norm(points - mean, axis=1).mean()
    s = np.sqrt(3.0) / dist if dist > 0 else np.inf
    if not np.isfinite(s) or not np.isfinite(mean).all():
        raise DegenerateGeometryError(
            f"the 3-D points span {dist:g} m (coordinates from {points.min():g} to "
            f"{points.max():g}): too small or too large to normalize; give them in metres")
    T = np.eye(4) * s
    T[3, 3] = 1.0
    T[:3, 3] = -s * mean
    return T


def check_non_coplanar(object_points: FloatArray) -> None:
    """Raise unless the (N, 3) points span 3-D space.

    Raises:
        NotEnoughPointsError: fewer than 6 points.
        DegenerateGeometryError: the points are coplanar (or collinear).
    """
    obj = np.asarray(object_points, float)
    if len(obj) < MIN_POINTS:
        raise NotEnoughPointsError(
            f"{len(obj)} points are too few for the DLT of the 3x4 projection matrix; "
            f"need at least {MIN_POINTS} non-coplanar points")
    sv = np.linalg.svd(obj - obj.mean(axis=0), compute_uv=False)
    if not sv[0] > 0 or sv[2] < COPLANAR_RATIO * sv[0]:
        raise DegenerateGeometryError(
            f"the {len(obj)} points are coplanar: the DLT of P is degenerate for a planar "
            "target; use the trihedral or Zhang method")


def dlt_projection(object_points: FloatArray, image_points: FloatArray) -> FloatArray:
    """Normalized DLT of P (METHODS.md section 4).

    Rows per point, with X = [X, Y, Z, 1]: [X^T, 0, -u X^T] and [0, X^T, -v X^T];
    p = right singular vector of the stacked rows for the smallest singular value.

    Args:
        object_points: (N, 3) world points, N >= 6, not coplanar.
        image_points: (N, 2) pixels.

    Returns:
        (3, 4) P with ||P||_F = 1 and det(P[:, :3]) > 0 (so P = lambda K [R | t], lambda > 0).

    Raises:
        NotEnoughPointsError, DegenerateGeometryError: see :func:`check_non_coplanar`.
    """
    obj, img = check_correspondences(object_points, image_points)
    check_non_coplanar(obj)
    Tw = _normalization_3d(obj)
    Ti = hartley_normalization(img)
    n = len(obj)
    Xh = np.column_stack([obj, np.ones(n)]) @ Tw.T
    uh = np.column_stack([img, np.ones(n)]) @ Ti.T
    u = uh[:, :2] / uh[:, 2:3]
    L = np.zeros((2 * n, 12))
    L[0::2, 0:4] = Xh
    L[0::2, 8:12] = -u[:, :1] * Xh
    L[1::2, 4:8] = Xh
    L[1::2, 8:12] = -u[:, 1:2] * Xh
    try:  # economy SVD: Vt is 12 x 12 whatever N (the full U would be 2N x 2N)
        _, sv, Vt = np.linalg.svd(L, full_matrices=False)
    except np.linalg.LinAlgError as err:
        raise DegenerateGeometryError(f"the DLT system cannot be solved ({err}); check that "
                                      "the coordinates are finite and of sensible size") from None
    if sv[-2] < 1e-10 * sv[0]:
        raise DegenerateGeometryError(
            "the point configuration does not determine P (a one-parameter family fits): "
            "spread the points over more of the target")
    P = np.linalg.inv(Ti) @ Vt[-1].reshape(3, 4) @ Tw
    P /= np.linalg.norm(P)
    if np.linalg.det(P[:, :3]) < 0:
        P = -P
    return P


def decompose_projection(P: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """K, R, t from P = lambda K [R | t] (RQ decomposition of the left 3x3).

    Signs: diag(K) > 0 (alpha, beta > 0 in the ROS convention), det R = +1 (P's overall
    sign is flipped if needed), t = K^-1 p4 in the same scale.

    Returns:
        (K (3, 3) with K[2, 2] = 1, R (3, 3), t (3,)), x_cam = R x_world + t.
    """
    P = np.asarray(P, float)
    if np.linalg.det(P[:, :3]) < 0:
        P = -P
    Kr, R = scipy.linalg.rq(P[:, :3])
    S = np.diag(np.sign(np.diag(Kr)))
    Kr = Kr @ S
    R = S @ R
    t = np.linalg.solve(Kr, P[:, 3])
    K = Kr / Kr[2, 2]
    return K, R, t


def calibrate_dlt(object_points: FloatArray, image_points: FloatArray, *,
                  image_size: tuple[int, int] | None = None, fix_skew: bool = False,
                  free_distortion: Sequence[str] = (), labels: Sequence[str] | None = None,
                  refine: bool = True) -> PointCalibration:
    """Calibrate one camera from one image of known non-coplanar 3-D points.

    Args:
        object_points: (N, 3) world points (any units; t comes out in them), N >= 6.
        image_points: (N, 2) pixels (origin top-left, v down).
        image_size: (width, height); default: the smallest image holding all points.
        fix_skew: gamma = 0 in the refinement.
        free_distortion: distortion coefficients to estimate (needs >= 30 points).
        labels: optional (N,) group labels for per-group RMS (e.g. plane names).
        refine: run the nonlinear refinement.

    Raises:
        NotEnoughPointsError: fewer than 6 points.
        DegenerateGeometryError: coplanar points, or the points are not in front of the
            camera in the decomposed pose.
    """
    obj, img = check_correspondences(object_points, image_points)
    P = dlt_projection(obj, img)
    K0, R0, t0 = decompose_projection(P)
    depth = obj @ R0[2] + t0[2]
    if np.count_nonzero(depth > 0) < len(obj) / 2:
        raise DegenerateGeometryError(
            "the DLT places the points behind the camera: check that u, v and X, Y, Z are "
            "paired correctly")
    K0 = clean_camera_matrix(K0, fix_skew=fix_skew)
    size = image_size if image_size is not None else image_size_from_points(img, K0)
    try:
        camera0 = CameraModel(size, K0)
    except InputError as err:
        raise DegenerateGeometryError(f"the DLT gave an invalid camera: {err}") from err
    if labels is not None and len(labels) != len(obj):
        raise InputError(f"{len(labels)} labels for {len(obj)} points")
    if not refine:
        resid = camera0.project_world(R0, t0, obj) - img
        dist = np.linalg.norm(resid, axis=1)
        rms = float(np.sqrt(np.mean(dist**2)))
        return PointCalibration(method="dlt", camera=camera0, R=R0, t=t0, rms_px=rms,
                                max_px=float(dist.max()), per_plane_rms_px={"all": rms}, sigma={},
                                residuals_px=resid, K_initial=K0, R_initial=R0, t_initial=t0,
                                n_points=len(obj))
    return refine_single_image(camera0, obj, img, R0, t0, method="dlt", labels=labels,
                               fix_skew=fix_skew, free_distortion=free_distortion,
                               K_initial=K0)


__all__ = [
    "COPLANAR_RATIO",
    "MIN_POINTS",
    "calibrate_dlt",
    "check_non_coplanar",
    "decompose_projection",
    "dlt_projection",
]
