"""Plane-to-image homographies (METHODS.md section 2).

The DLT is our own code (normalized, Hartley) because the seeds' closed forms need
it and it is a few lines; the geometric refinement uses scipy's
Levenberg-Marquardt (``least_squares(method="lm")``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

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
    return _hartley_normalizations(np.asarray(points, float)[None])[0]


def _hartley_normalizations(points: FloatArray) -> FloatArray:
    """:func:`hartley_normalization` of each of (B, N, 2) point sets: (B, 3, 3)."""
    mean = points.mean(axis=1)
    dist = np.linalg.norm(points - mean[:, None], axis=2).mean(axis=1)
    if not (dist > 0).all():
        raise DegenerateGeometryError("all points coincide; a homography needs spread points")
    s = np.sqrt(2.0) / dist
    if not (np.isfinite(s).all() and np.isfinite(mean).all()):
        bad = float(dist[~(np.isfinite(s) & np.isfinite(mean).all(axis=1))][0])
        raise DegenerateGeometryError(f"the points span {bad:g} (coordinates too small or "
                                      "too large to normalize); give them in pixels")
    T = np.zeros((len(points), 3, 3))
    T[:, 0, 0] = T[:, 1, 1] = s
    T[:, :2, 2] = -s[:, None] * mean
    T[:, 2, 2] = 1.0
    return T


def _apply(H: FloatArray, xy: FloatArray) -> FloatArray:
    """Map (..., N, 2) points by (..., 3, 3) homographies."""
    p = xy @ np.swapaxes(H[..., :, :2], -1, -2) + H[..., None, :, 2]
    return p[..., :2] / p[..., 2:3]


def dlt_homography(plane_xy: FloatArray, image_uv: FloatArray) -> FloatArray:
    """Normalized DLT: h = right singular vector of L (METHODS.md section 2).

    Args:
        plane_xy: (N, 2) points on the target plane (m), N >= 4.
        image_uv: (N, 2) their images (px).

    Returns:
        (3, 3) homography with ||H||_F = 1.
    """
    return dlt_homographies([plane_xy], [image_uv])[0]


def dlt_homographies(plane_xy: Sequence[FloatArray],
                     image_uv: Sequence[FloatArray]) -> FloatArray:
    """:func:`dlt_homography` of several views; views of as many points in one batch.

    Args:
        plane_xy: per view, (N_v, 2) points on the target plane (m), N_v >= 4.
        image_uv: per view, (N_v, 2) their images (px).

    Returns:
        (V, 3, 3) homographies with ||H||_F = 1.
    """
    xy = [np.asarray(p, float) for p in plane_xy]
    uv = [np.asarray(u, float) for u in image_uv]
    out = np.empty((len(xy), 3, 3))
    sizes = np.array([len(p) for p in xy])
    for n in np.unique(sizes):
        idx = np.flatnonzero(sizes == n)
        if n < 4 or any(len(uv[i]) != n for i in idx):
            raise NotEnoughViewsError(f"a homography needs at least 4 point pairs, got {n}")
        out[idx] = _dlt_batch(np.stack([xy[i] for i in idx]), np.stack([uv[i] for i in idx]))
    return out


def _dlt_batch(plane_xy: FloatArray, image_uv: FloatArray) -> FloatArray:
    """Normalized DLT of (B, N, 2) plane points and their (B, N, 2) images: (B, 3, 3)."""
    B, n = plane_xy.shape[:2]
    Tw = _hartley_normalizations(plane_xy)
    Ti = _hartley_normalizations(image_uv)
    X = _apply(Tw, plane_xy)
    u = _apply(Ti, image_uv)
    L = np.zeros((B, 2 * n, 9))
    L[:, 0::2, 0:2] = -X
    L[:, 0::2, 2] = -1.0
    L[:, 0::2, 6:8] = u[:, :, :1] * X
    L[:, 0::2, 8] = u[:, :, 0]
    L[:, 1::2, 3:5] = -X
    L[:, 1::2, 5] = -1.0
    L[:, 1::2, 6:8] = u[:, :, 1:2] * X
    L[:, 1::2, 8] = u[:, :, 1]
    _, sv, Vt = np.linalg.svd(L, full_matrices=False)
    if (sv[:, -2] < 1e-12 * sv[:, 0]).any():
        raise DegenerateGeometryError("points are collinear; the homography is undetermined")
    Hn = Vt[:, -1].reshape(B, 3, 3)
    H = np.linalg.inv(Ti) @ Hn @ Tw
    H = H / np.linalg.norm(H, axis=(1, 2))[:, None, None]
    return np.where(H[:, 2:3, 2:3] < 0, -H, H)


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
        # (imported here: the calibration's closed form needs the DLT only, and
        # scipy.optimize costs ~0.1-0.3 s to import)
        from scipy.optimize import least_squares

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


__all__ = ["Homography", "dlt_homographies", "dlt_homography", "fit_homography",
           "hartley_normalization"]
