"""The pinhole lens without skew as compiled scalar code (numba), for the tracker's kernels.

OpenCV's rational lens model (METHODS.md section 1; :mod:`calib_ros.core.camera`'s
``distort`` in numpy): :func:`_lens_pixel_kernel` (cv2.projectPoints' pixel and
d u / d (x, y)) and :func:`_undistort_points_kernel` (cv2.undistortPoints' fixed-point
iteration), both in OpenCV's order of operations and tested against it to 1e-9 px over the
image. Hand-written because OpenCV's per-call cost on a frame's few points exceeds the
arithmetic; a module of its own so that calibration, which imports
:mod:`calib_ros.core.camera` everywhere, never imports numba.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numba import njit
from numpy.typing import NDArray

from calib_ros.core.camera import CameraModel, _full_coefficients

FloatArray = NDArray[np.float64]


def lens_arrays(cameras: Sequence[CameraModel]) -> tuple[FloatArray, FloatArray]:
    """The cameras' lenses as the kernels take them: (M, 4) fx, fy, cx, cy and (M, 8) k.

    ``k`` is OpenCV's rational model's k1, k2, p1, p2, k3, k4, k5, k6 (zeros beyond the
    camera's own coefficients); the cameras are zero-skew pinholes.
    """
    lens = np.array([[c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2]] for c in cameras], float)
    k = np.array([_full_coefficients(np.asarray(c.D, float)) for c in cameras])
    return lens, k


@njit("UniTuple(float64, 6)(float64, float64, float64, float64, float64, float64, "
      "float64[::1])", cache=True, nogil=True, error_model="numpy")
def _lens_pixel_kernel(x: float, y: float, fx: float, fy: float, cx: float, cy: float,
                       k: FloatArray) -> tuple[float, float, float, float, float, float]:
    """Pixel (u, v) of the normalized point (x, y) and d(u, v) / d(x, y) (a00, a01, a10, a11).

    The pinhole lens of METHODS.md section 1 (OpenCV's rational model, zero skew; ``k`` the
    8 coefficients k1, k2, p1, p2, k3, k4, k5, k6), in cv2.projectPoints' order of
    operations. Hand-written (numba): a kernel's call per point instead of
    cv2.projectPoints' per camera, whose full Jacobian (every intrinsic and distortion
    coefficient) costs more than a tracker frame's whole undistortion (tested against cv2
    to 1e-9 px over the image, ``test_tracking_batch_pose``).
    """
    k1, k2, p1, p2, k3, k4, k5, k6 = k[0], k[1], k[2], k[3], k[4], k[5], k[6], k[7]
    r2 = x * x + y * y
    r4 = r2 * r2
    r6 = r4 * r2
    a1 = 2 * x * y
    a2 = r2 + 2 * x * x
    a3 = r2 + 2 * y * y
    cdist = 1 + k1 * r2 + k2 * r4 + k3 * r6
    icdist2 = 1.0 / (1 + k4 * r2 + k5 * r4 + k6 * r6)
    radial = cdist * icdist2
    xd = x * cdist * icdist2 + p1 * a1 + p2 * a2
    yd = y * cdist * icdist2 + p1 * a3 + p2 * a1
    # d radial / d r2, then d(xd, yd) / d(x, y)
    dradial = (k1 + 2 * k2 * r2 + 3 * k3 * r4) * icdist2 \
        - cdist * icdist2 * icdist2 * (k4 + 2 * k5 * r2 + 3 * k6 * r4)
    dxx = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x
    dxy = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
    dyy = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x
    return xd * fx + cx, yd * fy + cy, fx * dxx, fx * dxy, fy * dxy, fy * dyy


@njit("void(float64[:, ::1], int64, int64, float64[::1], float64[::1], int64, float64, "
      "float64[::1], float64[::1])", cache=True, nogil=True, error_model="numpy")
def _undistort_points_kernel(uv: FloatArray, start: int, stop: int, lens: FloatArray,
                             k: FloatArray, iterations: int, eps: float, x: FloatArray,
                             y: FloatArray) -> None:
    """cv2.undistortPoints of rows [start, stop) of ``uv`` (one camera), into ``x``, ``y``.

    OpenCV's fixed-point iteration in its order of operations (the same values): at most
    ``iterations`` steps, and with ``eps`` > 0 (its EPS criterion) none once the pixel
    error of the point is below ``eps`` px; a step whose radial factor turns negative
    keeps the start. Each step a loop over the rows (independent: the processor overlaps
    them, where one row's chain of divisions would wait on itself). Hand-written (numba):
    OpenCV's per-call cost on a frame's few points exceeds the arithmetic.

    Args:
        uv: (P, 2) pixels.
        start: the camera's first row.
        stop: the row after its last.
        lens: (4,) fx, fy, cx, cy of the camera (zero skew).
        k: (8,) its distortion coefficients.
        iterations: steps at most.
        eps: the EPS criterion (px); 0: none.
        x: (stop - start,) out: undistorted normalized x.
        y: (stop - start,) out: undistorted normalized y.
    """
    fx, fy, cx, cy = lens[0], lens[1], lens[2], lens[3]
    ifx, ify = 1.0 / fx, 1.0 / fy
    m = stop - start
    x0 = np.empty(m)
    y0 = np.empty(m)
    active = np.ones(m, np.bool_)
    for i in range(m):
        x0[i] = x[i] = (uv[start + i, 0] - cx) * ifx
        y0[i] = y[i] = (uv[start + i, 1] - cy) * ify
    for _ in range(iterations):
        for i in range(m):
            if not active[i]:
                continue
            xi, yi = x[i], y[i]
            r2 = xi * xi + yi * yi
            icdist = (1 + ((k[7] * r2 + k[6]) * r2 + k[5]) * r2) / \
                (1 + ((k[4] * r2 + k[1]) * r2 + k[0]) * r2)
            if icdist < 0:  # (OpenCV's guard: the start kept)
                x[i], y[i] = x0[i], y0[i]
                active[i] = False
                continue
            delta_x = 2 * k[2] * xi * yi + k[3] * (r2 + 2 * xi * xi)
            delta_y = k[2] * (r2 + 2 * yi * yi) + 2 * k[3] * xi * yi
            x[i] = (x0[i] - delta_x) * icdist
            y[i] = (y0[i] - delta_y) * icdist
            if eps > 0:
                pu, pv, _, _, _, _ = _lens_pixel_kernel(x[i], y[i], fx, fy, cx, cy, k)
                du, dv = pu - uv[start + i, 0], pv - uv[start + i, 1]
                if math.sqrt(du * du + dv * dv) < eps:
                    active[i] = False
