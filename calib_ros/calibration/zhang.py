"""Zhang's closed-form calibration (METHODS.md section 3, errata fixed).

Our own code: OpenCV's calibrateCamera hides its initialization, and the
trihedral and vanishing-point methods reuse these pieces.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from calib_ros.core.errors import DegenerateGeometryError, NotEnoughViewsError
from calib_ros.core.pose import extrinsics_from_homographies

FloatArray = NDArray[np.float64]


def v_ij(H: FloatArray, i: int, j: int) -> FloatArray:
    """The 6-vector with h_i^T B h_j = v_ij^T b (columns i, j of H; 0-based)."""
    hi = H[:, i]
    hj = H[:, j]
    return np.array([
        hi[0] * hj[0],
        hi[0] * hj[1] + hi[1] * hj[0],
        hi[1] * hj[1],
        hi[2] * hj[0] + hi[0] * hj[2],
        hi[2] * hj[1] + hi[1] * hj[2],
        hi[2] * hj[2],
    ])


def constraint_rows(H: FloatArray) -> FloatArray:
    """(2, 6) rows [v12^T; (v11 - v22)^T] of eq. (2) for one homography."""
    return np.stack([v_ij(H, 0, 1), v_ij(H, 0, 0) - v_ij(H, 1, 1)])


def intrinsics_from_b(b: FloatArray) -> FloatArray:
    """K from b = [B11, B12, B22, B13, B23, B33] (METHODS.md section 3).

    Uses u0 = gamma v0 / beta - B13 alpha^2 / lambda and gamma = -B12 alpha^2 beta / lambda
    (the printed sources divide by alpha and square B12: both wrong).

    Raises:
        DegenerateGeometryError: when B is not positive definite up to sign (the
            views do not determine K: too few or too similar orientations).
    """
    b = np.asarray(b, float)
    if b[0] < 0:
        b = -b
    B11, B12, B22, B13, B23, B33 = b
    den = B11 * B22 - B12**2
    if not (B11 > 0 and den > 0):
        raise DegenerateGeometryError(
            "the views do not determine the intrinsics (B is not positive definite): "
            "tilt the board more, in different directions"
        )
    v0 = (B12 * B13 - B11 * B23) / den
    lam = B33 - (B13**2 + v0 * (B12 * B13 - B11 * B23)) / B11
    if not lam / B11 > 0:
        raise DegenerateGeometryError(
            "the views do not determine the focal length (lambda <= 0): "
            "tilt the board more, in different directions"
        )
    alpha = np.sqrt(lam / B11)
    beta = np.sqrt(lam * B11 / den)
    gamma = -B12 * alpha**2 * beta / lam
    u0 = gamma * v0 / beta - B13 * alpha**2 / lam
    return np.array([[alpha, gamma, u0], [0.0, beta, v0], [0.0, 0.0, 1.0]])


def solve_b(rows: FloatArray, *, zero_skew: bool = False) -> FloatArray:
    """Vector b: the right singular vector of V for its smallest singular value (eq. 2)."""
    V = np.asarray(rows, float)
    if zero_skew:
        V = np.vstack([V, [0.0, 1.0, 0.0, 0.0, 0.0, 0.0]])
    needed = 5 if zero_skew else 6
    if len(V) < needed:
        raise NotEnoughViewsError(
            f"Zhang's closed form needs {needed} equations, got {len(V)}: "
            "use at least 3 views (2 with zero skew)"
        )
    _, sv, Vt = np.linalg.svd(V)
    # The second-smallest singular value must separate from the smallest one.
    if sv[-2] < 1e-9 * sv[0]:
        raise DegenerateGeometryError(
            "the views are too similar to determine the intrinsics "
            "(all near fronto-parallel or parallel to each other): tilt the board more"
        )
    return Vt[-1]


def _pixel_conditioner(image_size: tuple[int, int]) -> FloatArray:
    """Affine map of pixels to about [-1, 1]: conditions V (K' = N K)."""
    w, h = image_size
    s = 2.0 / max(w, h)
    return np.array([[s, 0.0, -s * w / 2], [0.0, s, -s * h / 2], [0.0, 0.0, 1.0]])


def intrinsics_from_homographies(homographies: Sequence[FloatArray], *,
                                 image_size: tuple[int, int] | None = None,
                                 zero_skew: bool | None = None) -> FloatArray:
    """K from n >= 3 homographies (n = 2 with zero skew), METHODS.md eq. (2).

    Args:
        homographies: (3, 3) plane-to-pixel homographies, one per view/plane.
        image_size: (width, height); when given, pixels are first scaled to about
            [-1, 1] (K' = N K, then K = N^-1 K') which conditions V.
        zero_skew: add the row [0 1 0 0 0 0]; default: only when n = 2.

    Returns:
        (3, 3) camera matrix.
    """
    Hs = [np.asarray(H, float) for H in homographies]
    N = _pixel_conditioner(image_size) if image_size is not None else np.eye(3)
    rows = []
    for H in Hs:
        Hc = N @ H
        rows.append(constraint_rows(Hc / np.linalg.norm(Hc)))
    if zero_skew is None:
        zero_skew = len(Hs) == 2
    b = solve_b(np.concatenate(rows) if rows else np.zeros((0, 6)), zero_skew=zero_skew)
    K = np.linalg.inv(N) @ intrinsics_from_b(b)
    return K / K[2, 2]


def extrinsics_from_homography(K: FloatArray, H: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Pose of the target plane in one view (:func:`extrinsics_from_homographies`).

    Returns:
        (R_cam_target (3, 3), t_cam_target (3,)) with x_cam = R x_target + t.
    """
    R, t = extrinsics_from_homographies(K, np.asarray(H, float)[None])
    return R[0], t[0]


__all__ = [
    "constraint_rows",
    "extrinsics_from_homographies",
    "extrinsics_from_homography",
    "intrinsics_from_b",
    "intrinsics_from_homographies",
    "solve_b",
    "v_ij",
]
