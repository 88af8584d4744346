"""The Triangulator's compiled path on pinhole rigs without skew (numba).

:class:`calib_ros.core.triangulate.Triangulator`'s three steps (undistort, ray geometry,
eq. 3's linear estimate, then the per-point Levenberg-Marquardt of METHODS.md section 8)
as one kernel, :func:`_triangulate_kernel`, with the same steps, damping and stopping rule
as the numpy path of :func:`calib_ros.core.triangulate.refine_points`. Hand-written loops:
a frame's few points, where numpy's per-call cost exceeds the arithmetic. A module of its
own, imported by the first pinhole Triangulator: calibration uses
:mod:`calib_ros.core.triangulate` without numba.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from calib_ros.core.pinhole_kernels import _lens_pixel_kernel, _undistort_points_kernel

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@njit("void(float64[:, ::1], float64[::1])", cache=True, nogil=True, error_model="numpy")
def _solve3_kernel(H: FloatArray, b: FloatArray) -> None:
    """Solve the (3, 3) system H x = b in place (``b`` becomes x; ``H`` its LU factors).

    Gaussian elimination with partial pivoting (LAPACK's getrf/getrs order: multipliers
    by the pivot's reciprocal), for :func:`_triangulate_kernel`'s per-point steps.
    """
    for j in range(3):
        p = j
        for i in range(j + 1, 3):
            if abs(H[i, j]) > abs(H[p, j]):
                p = i
        if p != j:
            for c in range(3):
                H[j, c], H[p, c] = H[p, c], H[j, c]
            b[j], b[p] = b[p], b[j]
        inv = 1.0 / H[j, j]
        for i in range(j + 1, 3):
            H[i, j] *= inv
            for c in range(j + 1, 3):
                H[i, c] -= H[i, j] * H[j, c]
            b[i] -= H[i, j] * b[j]
    for j in range(2, -1, -1):
        for c in range(j + 1, 3):
            b[j] -= H[j, c] * b[c]
        b[j] /= H[j, j]


@njit("boolean(float64[:, :, ::1], float64[:, ::1], float64[:, ::1], float64[:, :, ::1], "
      "float64[:, ::1], float64[::1], int64, float64[::1], float64[::1], float64[:, ::1], "
      "float64[:, ::1])", cache=True, nogil=True, error_model="numpy")
def _reprojection_kernel(uv: FloatArray, lens: FloatArray, D: FloatArray, R: FloatArray,
                         t: FloatArray, w: FloatArray, i: int, X: FloatArray, f: FloatArray,
                         J: FloatArray, r: FloatArray) -> bool:
    """Point ``i``'s whitened residuals ``f`` (2M,) and Jacobian ``J`` (2M, 3) at ``X``.

    :func:`_residuals_and_jacobian_cv`'s model for one point (cv2.projectPoints' lens,
    ``core.camera._lens_pixel_kernel``, chained with R_k) and its raw residuals ``r``
    (M, 2); NaN where the point is at or behind a camera. Returns whether all are finite.
    """
    M = uv.shape[0]
    finite = True
    for c in range(M):
        Xc0 = R[c, 0, 0] * X[0] + R[c, 0, 1] * X[1] + R[c, 0, 2] * X[2] + t[c, 0]
        Xc1 = R[c, 1, 0] * X[0] + R[c, 1, 1] * X[1] + R[c, 1, 2] * X[2] + t[c, 1]
        Xc2 = R[c, 2, 0] * X[0] + R[c, 2, 1] * X[1] + R[c, 2, 2] * X[2] + t[c, 2]
        if Xc2 <= 0:
            for a in range(2):
                r[c, a] = f[2 * c + a] = np.nan
                J[2 * c + a, :] = np.nan
            finite = False
            continue
        iz = 1.0 / Xc2
        x, y = Xc0 * iz, Xc1 * iz
        pu, pv, a00, a01, a10, a11 = _lens_pixel_kernel(x, y, lens[c, 0], lens[c, 1],
                                                        lens[c, 2], lens[c, 3], D[c])
        r[c, 0], r[c, 1] = pu - uv[c, i, 0], pv - uv[c, i, 1]
        # d u / d X_c = A [[1, 0, -x], [0, 1, -y]] / z, then d X_c / d X = R_k
        g0 = (a00 * iz, a01 * iz, -(a00 * x + a01 * y) * iz)
        g1 = (a10 * iz, a11 * iz, -(a10 * x + a11 * y) * iz)
        for m in range(3):
            J[2 * c, m] = w[c] * (g0[0] * R[c, 0, m] + g0[1] * R[c, 1, m] + g0[2] * R[c, 2, m])
            J[2 * c + 1, m] = w[c] * (g1[0] * R[c, 0, m] + g1[1] * R[c, 1, m]
                                      + g1[2] * R[c, 2, m])
        f[2 * c], f[2 * c + 1] = w[c] * r[c, 0], w[c] * r[c, 1]
        finite = finite and math.isfinite(f[2 * c]) and math.isfinite(f[2 * c + 1])
    return finite


@njit("void(float64[:, ::1], float64[::1], float64[:, ::1], float64[::1])", cache=True,
      nogil=True, error_model="numpy")
def _normal_kernel(J: FloatArray, f: FloatArray, H: FloatArray, g: FloatArray) -> None:
    """H = J^T J (3, 3) and g = J^T f (3,) of one point."""
    for a in range(3):
        g[a] = 0.0
        for b in range(3):
            H[a, b] = 0.0
        for k in range(J.shape[0]):
            g[a] += J[k, a] * f[k]
            for b in range(3):
                H[a, b] += J[k, a] * J[k, b]


@njit("float64(float64[:, ::1], float64[:, ::1], float64[:, :, ::1], int64, float64[:, ::1])",
      cache=True, nogil=True, error_model="numpy")
def _parallax_kernel(nx: FloatArray, ny: FloatArray, P_inv: FloatArray, i: int,
                     d: FloatArray) -> float:
    """Point ``i``'s largest pairwise ray angle (rad; NaN passes): :func:`_parallax`.

    Args:
        nx: (M, N) undistorted normalized x per camera.
        ny: (M, N) y.
        P_inv: (M, 3, 3) the rays' matrices.
        i: the point.
        d: (M, 3) scratch: the rays.
    """
    M = nx.shape[0]
    for c in range(M):
        for j in range(3):
            d[c, j] = nx[c, i] * P_inv[c, j, 0] + ny[c, i] * P_inv[c, j, 1] + P_inv[c, j, 2]
        norm = math.sqrt(d[c, 0] * d[c, 0] + d[c, 1] * d[c, 1] + d[c, 2] * d[c, 2])
        for j in range(3):
            d[c, j] /= norm
    best = 0.0
    for a in range(M):
        for c in range(a + 1, M):
            x0 = d[a, 1] * d[c, 2] - d[a, 2] * d[c, 1]
            x1 = d[a, 2] * d[c, 0] - d[a, 0] * d[c, 2]
            x2 = d[a, 0] * d[c, 1] - d[a, 1] * d[c, 0]
            ang = math.atan2(math.sqrt(x0 * x0 + x1 * x1 + x2 * x2),
                             abs(d[a, 0] * d[c, 0] + d[a, 1] * d[c, 1] + d[a, 2] * d[c, 2]))
            if best == best and (ang != ang or ang > best):  # (np.maximum: NaN stays)
                best = ang
    return best


@njit("void(float64[:, ::1], float64[::1], float64[::1], float64[::1])", cache=True,
      nogil=True, error_model="numpy")
def _least_squares_kernel(A: FloatArray, b: FloatArray, x: FloatArray, v: FloatArray) -> None:
    """The least-squares solution ``x`` of A x = b by Householder QR (``A``, ``b`` overwritten).

    ``v``: (rows,) scratch (the reflector).
    """
    n_rows, n_cols = A.shape
    for m in range(n_cols):
        sq = 0.0
        for j in range(m, n_rows):
            sq += A[j, m] * A[j, m]
        alpha = -math.sqrt(sq) if A[m, m] > 0 else math.sqrt(sq)
        vv = 0.0
        for j in range(m, n_rows):
            v[j] = A[j, m]
        v[m] -= alpha
        for j in range(m, n_rows):
            vv += v[j] * v[j]
        if vv == 0.0:
            continue
        for col in range(m, n_cols):
            dot = 0.0
            for j in range(m, n_rows):
                dot += v[j] * A[j, col]
            tau = 2.0 * dot / vv
            for j in range(m, n_rows):
                A[j, col] -= tau * v[j]
        dot = 0.0
        for j in range(m, n_rows):
            dot += v[j] * b[j]
        tau = 2.0 * dot / vv
        for j in range(m, n_rows):
            b[j] -= tau * v[j]
    for m in range(n_cols - 1, -1, -1):
        acc = b[m]
        for col in range(m + 1, n_cols):
            acc -= A[m, col] * x[col]
        x[m] = acc / A[m, m]


@njit("void(float64[:, ::1], float64[:, ::1], float64[:, :, ::1], float64[:, ::1], int64, "
      "float64[::1], float64[:, ::1], float64[:, ::1])", cache=True, nogil=True,
      error_model="numpy")
def _linear_kernel(nx: FloatArray, ny: FloatArray, R: FloatArray, t: FloatArray, i: int,
                   X: FloatArray, A: FloatArray, work: FloatArray) -> None:
    """Point ``i`` by eq. 3 in normalized coordinates into ``X`` (3,): :func:`_linear`.

    Rows c_k n_k - R_k r = t_k, the columns equilibrated (exact: unscaled afterwards),
    solved by Householder least squares. ``A``: (3M, 3 + M) and ``work``: (4, 3M)
    scratch.
    """
    M = nx.shape[0]
    nc = 3 + M
    b, scale, sol, v = work[0], work[1], work[2], work[3]
    A[:] = 0.0
    for c in range(M):
        for j in range(3):
            for m in range(3):
                A[3 * c + j, m] = -R[c, j, m]
            b[3 * c + j] = t[c, j]
        A[3 * c, 3 + c], A[3 * c + 1, 3 + c], A[3 * c + 2, 3 + c] = nx[c, i], ny[c, i], 1.0
    for m in range(nc):
        sq = 0.0
        for j in range(3 * M):
            sq += A[j, m] * A[j, m]
        scale[m] = math.sqrt(sq)
        for j in range(3 * M):
            A[j, m] /= scale[m]
    _least_squares_kernel(A, b, sol, v)
    for j in range(3):
        X[j] = sol[j] / scale[j]


@njit("boolean(float64[:, :, ::1], float64[:, ::1], float64[:, ::1], float64[:, :, ::1], "
      "float64[:, ::1], float64[::1], int64, float64[::1], float64[::1], float64[:, ::1], "
      "float64[:, ::1], float64[::1], float64[:, ::1], float64[::1], float64[::1], "
      "float64[:, ::1], float64[:, ::1])", cache=True, nogil=True, error_model="numpy")
def _lm_step_kernel(uv: FloatArray, lens: FloatArray, D: FloatArray, R: FloatArray,
                    t: FloatArray, w: FloatArray, i: int, X: FloatArray, f: FloatArray,
                    J: FloatArray, r: FloatArray, cost: FloatArray, H: FloatArray,
                    state: FloatArray, work: FloatArray, J_try: FloatArray,
                    r_try: FloatArray) -> bool:
    """One Levenberg-Marquardt step of point ``i`` (:func:`_refine`'s), its state in place.

    Args:
        uv: (M, N, 2) raw pixels.
        lens: (M, 4) fx, fy, cx, cy.
        D: (M, 8) distortion coefficients.
        R: (M, 3, 3) camera rotations.
        t: (M, 3) translations (m).
        w: (M,) whitening weights.
        i: the point.
        X: (3,) its estimate.
        f: (2M,) its whitened residuals there.
        J: (2M, 3) their Jacobian.
        r: (M, 2) its raw residuals (px).
        cost: (1,) f^T f.
        H: (3, 3) J^T J.
        state: (6,) the gradient J^T f (3), the damping mu, xtol and step_tol.
        work: (15 + 2M,) scratch.
        J_try: (2M, 3) scratch.
        r_try: (M, 2) scratch.

    Returns:
        Whether the step is below ``step_tol`` standard deviations or ``xtol``.
    """
    M = uv.shape[0]
    Hd = work[:9].reshape((3, 3))
    h, X_try, f_try = work[9:12], work[12:15], work[15:15 + 2 * M]
    Hd[:] = H
    for a in range(3):
        Hd[a, a] += state[3]
        h[a] = -state[a]
    _solve3_kernel(Hd, h)
    for a in range(3):
        X_try[a] = X[a] + h[a]
    _reprojection_kernel(uv, lens, D, R, t, w, i, X_try, f_try, J_try, r_try)
    c_try = 0.0
    for k in range(2 * M):
        c_try += f_try[k] * f_try[k]
    if math.isfinite(c_try) and c_try <= cost[0]:
        X[:] = X_try
        f[:] = f_try
        J[:] = J_try
        r[:] = r_try
        cost[0] = c_try
        _normal_kernel(J, f, H, state[:3])
        state[3] /= 3.0
    else:
        state[3] *= 4.0
    step2 = 0.0
    for a in range(3):
        for c in range(3):
            step2 += h[a] * H[a, c] * h[c]
    if step2 <= state[5] * state[5]:
        return True
    hn = math.sqrt(h[0] * h[0] + h[1] * h[1] + h[2] * h[2])
    xn = math.sqrt(X[0] * X[0] + X[1] * X[1] + X[2] * X[2])
    return hn <= state[4] * (xn + state[4])


@njit("int64(float64[:, :, ::1], float64[:, ::1], float64[:, ::1], float64[:, :, ::1], "
      "float64[:, ::1], float64[::1], int64[::1], int64, float64, float64, float64[:, ::1], "
      "float64[:, :, ::1], float64[::1], int64[::1])", cache=True, nogil=True, error_model="numpy")
def _refine_kernel(uv: FloatArray, lens: FloatArray, D: FloatArray, R: FloatArray,
                   t: FloatArray, w: FloatArray, keep: IntArray, max_iterations: int,
                   step_tol: float, xtol: float, X_out: FloatArray, C_out: FloatArray,
                   rms_out: FloatArray, status: IntArray) -> int:
    """:func:`_refine` of the points ``keep`` from ``X_out``, all together (its stopping rule).

    Every point steps (:func:`_lm_step_kernel`) until every last step is small; then the
    covariance (J^T J)^-1 and the RMS reprojection error. Returns the iterations done, -1
    when an initial residual is not finite (those points' status set to 3).
    """
    M, K = uv.shape[0], len(keep)
    X = np.empty((K, 3))
    f = np.empty((K, 2 * M))
    J = np.empty((K, 2 * M, 3))
    r = np.empty((K, M, 2))
    H = np.empty((K, 3, 3))
    cost = np.empty((K, 1))
    state = np.empty((K, 6))  # g (3), mu, xtol, step_tol
    work = np.empty(15 + 2 * M)  # (_lm_step_kernel's scratch)
    J_try = np.empty((2 * M, 3))
    r_try = np.empty((M, 2))
    finite = True
    for p in range(K):
        X[p] = X_out[keep[p]]
        if not _reprojection_kernel(uv, lens, D, R, t, w, keep[p], X[p], f[p], J[p], r[p]):
            status[keep[p]] = 3
            finite = False
            continue
        cost[p, 0] = 0.0
        for k in range(2 * M):
            cost[p, 0] += f[p, k] * f[p, k]
        _normal_kernel(J[p], f[p], H[p], state[p, :3])
        state[p, 3] = 1e-6 * max(H[p, 0, 0], H[p, 1, 1], H[p, 2, 2])
        state[p, 4], state[p, 5] = xtol, step_tol
    if not finite:
        return -1
    iterations = 0
    for iterations in range(1, max_iterations + 1):  # noqa: B007 (returned)
        done = True
        for p in range(K):
            done &= _lm_step_kernel(uv, lens, D, R, t, w, keep[p], X[p], f[p], J[p], r[p],
                                    cost[p], H[p], state[p], work, J_try, r_try)
        if done:
            break
    e = np.empty(3)
    for p in range(K):
        i = keep[p]
        X_out[i] = X[p]
        for c in range(3):  # the covariance (J^T J)^-1, column by column
            Hd = H[p].copy()
            e[:] = 0.0
            e[c] = 1.0
            _solve3_kernel(Hd, e)
            C_out[i, :, c] = e
        ss = 0.0
        for c in range(M):
            ss += r[p, c, 0] * r[p, c, 0] + r[p, c, 1] * r[p, c, 1]
        rms_out[i] = math.sqrt(ss / M)
    return iterations


@njit("int64(float64[:, :, ::1], float64[:, ::1], float64[:, ::1], float64[:, :, ::1], "
      "float64[:, ::1], float64[:, :, ::1], float64[::1], float64, int64, float64, float64, "
      "float64[:, ::1], float64[:, :, ::1], float64[::1], int64[::1], float64[::1])",
      cache=True, nogil=True, error_model="numpy")
def _triangulate_kernel(uv: FloatArray, lens: FloatArray, D: FloatArray, R: FloatArray,
                        t: FloatArray, P_inv: FloatArray, w: FloatArray, min_parallax: float,
                        max_iterations: int, step_tol: float, xtol: float, X_out: FloatArray,
                        C_out: FloatArray, rms_out: FloatArray, status: IntArray,
                        parallax: FloatArray) -> int:
    """:meth:`Triangulator.__call__` on pinhole cameras without skew (OpenCV's lens model).

    Per point: the initial undistortion (cv2.undistortPoints, 20 steps or 1e-10 px,
    ``core.camera._undistort_points_kernel``), the ray parallax (:func:`_parallax_kernel`),
    eq. 3 in normalized coordinates (:func:`_linear_kernel`), the in-front test, then
    :func:`_refine`'s Levenberg-Marquardt over the kept points together
    (:func:`_refine_kernel`: the same steps, damping and stopping rule), the covariance
    (J^T J)^-1 and the RMS reprojection error (METHODS.md section 7, eq. 3; section 8).
    Hand-written loops: numpy's per-call cost on a frame's few points (some hundred calls
    per triangulation) exceeds the arithmetic.

    Args:
        uv: (M, N, 2) raw pixels.
        lens: (M, 4) fx, fy, cx, cy.
        D: (M, 8) distortion coefficients.
        R: (M, 3, 3) camera rotations, x_cam = R x + t.
        t: (M, 3) translations (m).
        P_inv: (M, 3, 3) inverses of R (the rays' matrices).
        w: (M,) whitening weights 1 / sigma.
        min_parallax: points with rays closer to parallel are degenerate (rad).
        max_iterations: Levenberg-Marquardt iterations at most.
        step_tol: the step tolerance (standard deviations).
        xtol: the relative step tolerance (m).
        X_out: (N, 3) out: the points (rows of kept points only).
        C_out: (N, 3, 3) out: their covariances (J^T J)^-1 (whitened units).
        rms_out: (N,) out: their RMS reprojection errors (px).
        status: (N,) out: 0 kept, 1 degenerate parallax, 2 behind a camera, 3 an initial
            residual not finite.
        parallax: (N,) out: the largest ray angle (rad).

    Returns:
        The Levenberg-Marquardt iterations done, -1 when an initial residual is not
        finite (status 3).
    """
    M, N = uv.shape[0], uv.shape[1]
    nx = np.empty((M, N))
    ny = np.empty((M, N))
    for c in range(M):
        _undistort_points_kernel(uv[c], 0, N, lens[c], D[c], 20, 1e-10, nx[c], ny[c])
    keep = np.empty(N, np.int64)
    d = np.empty((M, 3))  # (the kernels' scratch)
    A = np.empty((3 * M, 3 + M))
    work = np.empty((4, 3 * M))
    K = 0
    for i in range(N):
        parallax[i] = _parallax_kernel(nx, ny, P_inv, i, d)
        status[i] = 1
        if not parallax[i] >= min_parallax:
            continue
        _linear_kernel(nx, ny, R, t, i, X_out[i], A, work)
        status[i] = 0
        for c in range(M):
            if not (X_out[i, 0] * R[c, 2, 0] + X_out[i, 1] * R[c, 2, 1]
                    + X_out[i, 2] * R[c, 2, 2] + t[c, 2]) > 0:
                status[i] = 2
        if status[i] == 0:
            keep[K] = i
            K += 1
    return _refine_kernel(uv, lens, D, R, t, w, keep[:K], max_iterations, step_tol, xtol,
                          X_out, C_out, rms_out, status)
