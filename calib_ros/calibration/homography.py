"""Plane-to-image homographies (METHODS.md section 2).

The DLT is our own code (normalized, Hartley) because the seeds' closed forms need
it and it is a few lines; the geometric refinement uses scipy's
Levenberg-Marquardt (``least_squares(method="lm")``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from calib_ros.core.errors import DegenerateGeometryError, NotEnoughViewsError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True, eq=False)
class Homography:
    """s [u, v, 1]^T = H [X, Y, 1]^T.

    Attributes:
        H: (3, 3) homography, normalized so that ||H||_F = 1 and H[2, 2] >= 0.
        rms_px: RMS of the geometric transfer error in the image (px).
    """

    H: FloatArray
    rms_px: float


def hartley_normalization(points: FloatArray) -> FloatArray:
    """(3, 3) similarity moving (N, 2) points to zero mean, mean distance sqrt(2)."""
    mean = points.mean(axis=0)
    dist = np.linalg.norm(points - mean, axis=1).mean()
    if not dist > 0:
        raise DegenerateGeometryError("all points coincide; a homography needs spread points")
    s = np.sqrt(2.0) / dist
    if not (np.isfinite(s) and np.isfinite(mean).all()):
        raise DegenerateGeometryError(f"the points span {dist:g} (coordinates too small or "
                                      "too large to normalize); give them in pixels")
    return np.array([[s, 0.0, -s * mean[0]], [0.0, s, -s * mean[1]], [0.0, 0.0, 1.0]])


def _apply(H: FloatArray, xy: FloatArray) -> FloatArray:
    p = xy @ H[:, :2].T + H[:, 2]
    return p[:, :2] / p[:, 2:3]


def dlt_homography(plane_xy: FloatArray, image_uv: FloatArray) -> FloatArray:
    """Normalized DLT: h = right singular vector of L (METHODS.md section 2).

    Args:
        plane_xy: (N, 2) points on the target plane (m), N >= 4.
        image_uv: (N, 2) their images (px).

    Returns:
        (3, 3) homography with ||H||_F = 1.
    """
    plane_xy = np.asarray(plane_xy, float)
    image_uv = np.asarray(image_uv, float)
    n = len(plane_xy)
    if n < 4 or len(image_uv) != n:
        raise NotEnoughViewsError(f"a homography needs at least 4 point pairs, got {n}")
    Tw = hartley_normalization(plane_xy)
    Ti = hartley_normalization(image_uv)
    X = _apply(Tw, plane_xy)
    u = _apply(Ti, image_uv)
    L = np.zeros((2 * n, 9))
    L[0::2, 0:2] = -X
    L[0::2, 2] = -1.0
    L[0::2, 6:8] = u[:, :1] * X
    L[0::2, 8] = u[:, 0]
    L[1::2, 3:5] = -X
    L[1::2, 5] = -1.0
    L[1::2, 6:8] = u[:, 1:2] * X
    L[1::2, 8] = u[:, 1]
    _, sv, Vt = np.linalg.svd(L, full_matrices=False)
    if sv[-2] < 1e-12 * sv[0]:
        raise DegenerateGeometryError("points are collinear; the homography is undetermined")
    Hn = Vt[-1].reshape(3, 3)
    H = np.linalg.inv(Ti) @ Hn @ Tw
    return _normalize(H)


def _normalize(H: FloatArray) -> FloatArray:
    H = H / np.linalg.norm(H)
    return -H if H[2, 2] < 0 else H


def fit_homography(plane_xy: FloatArray, image_uv: FloatArray, *,
                   refine: bool = True) -> Homography:
    """DLT, then Levenberg-Marquardt on the image transfer error.

    Args:
        plane_xy: (N, 2) plane points (m).
        image_uv: (N, 2) image points (px).
        refine: minimize sum ||uv - H(xy)||^2 after the DLT.
    """
    plane_xy = np.asarray(plane_xy, float)
    image_uv = np.asarray(image_uv, float)
    H0 = dlt_homography(plane_xy, image_uv)
    if refine and len(plane_xy) > 4:
        # Optimize in normalized coordinates so the 9 entries have similar scales.
        Tw = hartley_normalization(plane_xy)
        Ti = hartley_normalization(image_uv)
        Xn = _apply(Tw, plane_xy)
        un = _apply(Ti, image_uv)
        Hn0 = Ti @ H0 @ np.linalg.inv(Tw)
        Hn0 = Hn0 / np.linalg.norm(Hn0)

        Xh = np.column_stack([Xn, np.ones(len(Xn))])

        def residual(h: FloatArray) -> FloatArray:
            return (_apply(h.reshape(3, 3), Xn) - un).ravel()

        def jacobian(h: FloatArray) -> FloatArray:
            # u = (h1 . X) / (h3 . X), v = (h2 . X) / (h3 . X), X = [x, y, 1]
            H = h.reshape(3, 3)
            w = Xh @ H[2]
            p = _apply(H, Xn)
            J = np.zeros((2 * len(Xn), 9))
            J[0::2, 0:3] = Xh / w[:, None]
            J[0::2, 6:9] = -p[:, :1] * Xh / w[:, None]
            J[1::2, 3:6] = Xh / w[:, None]
            J[1::2, 6:9] = -p[:, 1:2] * Xh / w[:, None]
            return J

        sol = least_squares(residual, Hn0.ravel(), jac=jacobian, method="lm", xtol=1e-15,
                            ftol=1e-15, gtol=1e-15, max_nfev=200)
        H0 = _normalize(np.linalg.inv(Ti) @ sol.x.reshape(3, 3) @ Tw)
    err = _apply(H0, plane_xy) - image_uv
    return Homography(H0, float(np.sqrt(np.mean(np.sum(err**2, axis=1)))))


__all__ = ["Homography", "dlt_homography", "fit_homography", "hartley_normalization"]
