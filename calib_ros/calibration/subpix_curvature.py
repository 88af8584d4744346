"""The bias of ``cv2.cornerSubPix`` on chessboard corners whose grid lines are curved.

``cornerSubPix`` finds the point q that every gradient in its window is orthogonal to
(the gradient at an edge pixel p is normal to the edge, so ``g(p) . (q - p) = 0`` holds
for all p on a straight edge through q). Through a fisheye, or a lens with strong
distortion, the two grid lines of a corner are curves: the tangent of a curve
``c + rho t + (kappa / 2) rho^2 n`` at arc length rho misses c by ``(kappa / 2) rho^2``
on the curve's convex side, on both arms, so the refined corner is pulled to the convex
side by about ``(kappa / 2) <rho^2>`` over the window: the lines of a fisheye image bow
away from the principal point, and its corners are pulled outwards (``bench/bench_fisheye.py``,
classic detector: about 0.012 px on average at 150 and 190 degrees), a smooth field that
the calibration partly absorbs into the focal length and the distortion.

:func:`curvature_bias` measures that pull for each corner instead of modelling it: two
synthetic patches of an X-junction at the corner's sub-pixel position and with its
window are refined by the same ``cornerSubPix`` call, one with the grid lines' tangents
and curvatures (from the detected grid: the second difference of three consecutive
corners along each line), one with the straight tangents; their difference is the
curvature's share of the refinement error (the pixel-grid effects common to both cancel).
On straight lines (a pinhole without distortion) the correction is only what the
corners' noise puts into their second differences (none for an exact grid).
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.special import erf

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Edge profile of the synthetic patches: standard deviation (px) of the smoothing of a
#: step edge (a pixel's box filter, sigma^2 = 1/12, and a defocus of about 0.6 to 0.8 px).
PATCH_EDGE_SIGMA_PX = 0.8
#: Curvature corrections are skipped where ``|kappa| * half_window^2`` (px) of both lines
#: is below this (straight lines: the two patches are the same image).
MIN_BOW_PX = 1e-3


def _second_difference(points: FloatArray, j: int) -> FloatArray | None:
    """Return the second derivative (per px of arc) of a polyline at its inner point j.

    Args:
        points: (N, 2) consecutive corners, pixels.
        j: an inner index, 1 <= j <= N - 2.

    Returns:
        (2,) vector, or None for a missing (NaN) or repeated corner.
    """
    p0, p1, p2 = points[j - 1], points[j], points[j + 1]
    d1 = float(np.linalg.norm(p1 - p0))
    d2 = float(np.linalg.norm(p2 - p1))
    if not (np.isfinite(d1) and np.isfinite(d2) and d1 > 0 and d2 > 0):
        return None
    return np.asarray(2.0 * ((p2 - p1) / d2 - (p1 - p0) / d1) / (d1 + d2), dtype=float)


def _line_derivatives(points: FloatArray, k: int) -> tuple[FloatArray, FloatArray] | None:
    """Return the unit tangent and the second derivative (per px of arc) of a grid line.

    Args:
        points: (N, 2) consecutive corners of one row or column, pixels.
        k: the corner of interest. At either end, the second derivative of its inner
            neighbour is used (the line's curvature changes slowly from corner to corner).

    Returns:
        (tangent (2,), second derivative (2,)), or None with fewer than 3 corners or a
        missing (NaN) or repeated corner.
    """
    n = len(points)
    if n < 3:
        return None
    j = min(max(k, 1), n - 2)
    second = _second_difference(points, j)
    if second is None:
        return None
    if k == j:
        tangent = points[j + 1] - points[j - 1]
    elif k == 0:
        tangent = points[1] - points[0]
    else:
        tangent = points[-1] - points[-2]
    norm = float(np.linalg.norm(tangent))
    if not (np.isfinite(norm) and norm > 0):
        return None
    return tangent / norm, second


def _patch(size: int, centre: FloatArray, lines: list[tuple[FloatArray, float]],
           sigma: float) -> NDArray[np.float32]:
    """Return a synthetic X-junction patch, grey levels 0..255.

    Args:
        size: patch side, pixels (pixel (0, 0) is the centre of the top-left pixel).
        centre: (2,) the corner in patch pixels.
        lines: the two lines as (unit tangent, curvature towards the left normal, 1/px).
        sigma: edge smoothing, px.
    """
    v, u = np.mgrid[0:size, 0:size].astype(np.float64)
    du, dv = u - centre[0], v - centre[1]
    value = np.ones_like(du)
    for t, kappa in lines:
        along = t[0] * du + t[1] * dv
        across = -t[1] * du + t[0] * dv
        value = value * erf((across - 0.5 * kappa * along**2) / (np.sqrt(2.0) * sigma))
    return (127.5 * (1.0 + value)).astype(np.float32)


def _refined(patch: NDArray[np.float32], start: FloatArray, half_window: int,
             criteria: tuple[int, int, float]) -> FloatArray:
    """Return ``cornerSubPix``'s result on a patch from ``start``.

    Args:
        patch: the synthetic image.
        start: (2,) initial corner, patch pixels.
        half_window: the refinement's half-window, px.
        criteria: the refinement's termination criteria.
    """
    pt = np.asarray(start, np.float32).reshape(1, 1, 2).copy()
    cv2.cornerSubPix(patch, pt, (int(half_window), int(half_window)), (-1, -1), criteria)
    return pt.reshape(2).astype(np.float64)


def curvature_bias(grid: FloatArray, half_windows: IntArray,
                   criteria: tuple[int, int, float], *,
                   sigma: float = PATCH_EDGE_SIGMA_PX) -> FloatArray:
    """Return the pull of ``cornerSubPix`` on each corner due to its grid lines' curvature.

    Args:
        grid: (R, C, 2) refined corners, pixels, NaN where missing.
        half_windows: (R, C) the half-windows they were refined with, px.
        criteria: the refinement's termination criteria.
        sigma: edge smoothing of the synthetic patches, px.

    Returns:
        (R, C, 2) biases, pixels (refined minus true corner, as far as the curvature goes);
        zero where a line has fewer than 3 corners or a missing neighbour, or both lines
        are straight within ``MIN_BOW_PX``.
    """
    rows, cols = grid.shape[:2]
    out = np.zeros((rows, cols, 2))
    for r in range(rows):
        for c in range(cols):
            hw = int(half_windows[r, c])
            found = [_line_derivatives(grid[r], c), _line_derivatives(grid[:, c], r)]
            if not np.isfinite(grid[r, c]).all() or any(f is None for f in found):
                continue
            lines = []
            for t, second in (f for f in found if f is not None):
                lines.append((t, float(-t[1] * second[0] + t[0] * second[1])))
            if max(abs(kappa) for _, kappa in lines) * hw**2 < MIN_BOW_PX:
                continue
            size = 2 * hw + 9
            frac = grid[r, c] - np.round(grid[r, c])
            centre = np.array([size // 2, size // 2], float) + frac
            curved = _refined(_patch(size, centre, lines, sigma), centre, hw, criteria)
            straight = _refined(_patch(size, centre, [(t, 0.0) for t, _ in lines], sigma),
                                centre, hw, criteria)
            out[r, c] = curved - straight
    return out


__all__ = ["MIN_BOW_PX", "PATCH_EDGE_SIGMA_PX", "curvature_bias"]
