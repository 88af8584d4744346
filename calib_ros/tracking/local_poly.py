"""The local polynomial fit of a kinematics window (METHODS.md section 7).

Value, rate and acceleration of position and orientation with their variances, for one body
or several bodies on the same stamps (the estimator's docstring in
:mod:`calib_ros.tracking.kinematics`). The operators of a stamp pattern are built once in
numpy and cached (:func:`_chain`); the per-frame fit is compiled loops (numba,
:func:`_fit_windows_kernel`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numba import njit
from numpy.typing import NDArray

from calib_ros.core.errors import NotEnoughSamplesError
from calib_ros.core.rotation import matrix_to_quaternion
from calib_ros.core.rotation_kernels import _exp_kernel, _log_kernel, _quaternion_kernel
from calib_ros.tracking.so3 import _angular_rates_kernel, _unwrap_kernel

FloatArray = NDArray[np.float64]


@lru_cache(maxsize=64)
def _design(tau_bytes: bytes, degree: int) -> tuple[FloatArray, float, float, FloatArray]:
    """Least-squares operators of the window's polynomial fit, cached per stamp pattern.

    The design matrix V_ij = (tau_i / h)^j depends only on the time offsets tau (s) of
    the window's stamps from the query, which repeat frame after frame at a steady frame
    rate (so V and its SVD are built once per pattern, not per body and frame).

    Two fits share V: the uniform one (rates and values) and the one weighted by the
    Epanechnikov kernel w_i = 1 - (tau_i / H)^2 (accelerations, METHODS.md eq. 21), H
    half a mean sample spacing beyond the farthest sample, so every sample has a weight.

    Args:
        tau_bytes: the (n,) float64 time offsets tau (s), as bytes (the cache key).
        degree: polynomial degree.

    Returns:
        ``(ops, h, ratio, g)``: the operators stacked, (2 (degree + 1) + n, n): the
        pseudo-inverse V^+, the residual maker I - V V^+ and the weighted fit's
        (V^T W V)^-1 V^T W; the scale h = max |tau| (s); the ratio of the smallest to the
        largest singular value of V; g (2, degree + 1), the coefficient variances per unit
        residual variance of each fit: diag((V^T V)^-1) and the weighted fit's row sums
        of squares (its noise is not weighted by W: uniform, as the residuals say).
    """
    tau = np.frombuffer(tau_bytes, np.float64)
    h = float(np.max(np.abs(tau)))
    p = degree + 1
    zero = np.zeros((2 * p + len(tau), len(tau)))
    if not h > 0:
        return zero, h, 0.0, np.zeros((2, p))
    u = tau / h
    V = u[:, None] ** np.arange(p)[None, :]
    U, sv, Wt = np.linalg.svd(V, full_matrices=False)
    ratio = float(sv[-1] / sv[0])
    if not ratio > 0:
        return zero, h, ratio, np.zeros((2, p))
    pinv = (Wt.T / sv) @ U.T
    resid = np.eye(len(tau)) - V @ pinv
    # Epanechnikov weights (hand-written: scipy's savgol_filter is uniform and needs
    # regular stamps); H / h = 1 + half the mean spacing, in units of h
    H = 1.0 + (u.max() - u.min()) / (2.0 * max(len(u) - 1, 1))
    w = 1.0 - (u / H) ** 2
    VW = V.T * w
    pinv_w = np.linalg.lstsq(VW @ V, VW, rcond=None)[0]
    ops = np.concatenate([pinv, resid, pinv_w])
    g = np.stack([np.sum(pinv**2, axis=1), np.sum(pinv_w**2, axis=1)])
    ops.setflags(write=False)
    g.setflags(write=False)
    return ops, h, ratio, g


@dataclass(frozen=True, slots=True, eq=False)
class _Plan:
    """Everything of a window's fit that depends on its stamps only (:func:`_plan`).

    Attributes:
        ops: (k, n) the linear operators on the samples Y (n, 6), stacked: value, rate (/ h),
            acceleration (the kernel-weighted fit's, 2 c2 / h^2), then the residual maker
            I - V V^+ (n rows, only when n > degree + 1). One product ops @ Y gives them all.
        h: max |tau| (s); 0: every stamp the same.
        ratio: smallest to largest singular value of V.
        gain: (3,) coefficient variances per unit residual variance of the value, the rate
            and the acceleration (diag((V^T V)^-1)[0], [1] / h^2, the weighted fit's
            4 g_w[2] / h^4).
        ref: the sample nearest the query (argmin |tau|).
    """

    ops: FloatArray
    h: float
    ratio: float
    gain: FloatArray
    ref: int


@lru_cache(maxsize=64)
def _plan(tau_bytes: bytes, degree: int) -> _Plan:
    """The fit's operators of one stamp pattern (:class:`_Plan`), cached like :func:`_design`.

    Folding the fits' operators into one matrix (their scales included) leaves one product
    per window fit instead of several and the scalings done once per pattern; only the
    rounding changes (the order of the arithmetic).
    """
    tau = np.frombuffer(tau_bytes, np.float64)
    n = len(tau)
    p = degree + 1
    ops, h, ratio, g = _design(tau_bytes, degree)
    if not (h > 0 and ratio > 0):
        return _Plan(ops, h, ratio, np.zeros(3), 0)
    rows = [ops[0], ops[1] / h, 2.0 * ops[p + n + 2] / h**2]
    if n > p:
        rows.extend(ops[p:p + n])
    out = np.array(rows)
    gain = np.array([g[0, 0], g[0, 1] / h**2, 4.0 * g[1, 2] / h**4])
    out.setflags(write=False)
    gain.setflags(write=False)
    return _Plan(out, h, ratio, gain, int(np.argmin(np.abs(tau))))


@lru_cache(maxsize=64)
def _bias_operator(tau_bytes: bytes, start: int, stop: int, degree: int
                   ) -> FloatArray | None:
    """Operators of the truncation biases of the window's rate and acceleration (eq. 21b).

    The window's fit of degree p reproduces polynomials of degree p exactly; its rate and
    acceleration operators r (rows of :func:`_plan`) turn the terms it neglects,
    c_k tau^k for k > p, into the biases

        b = sum_{k = p+1}^{p+4} c_k sum_i r_i tau_i^k,

    with the coefficients c_k from a pilot fit of degree p + 4 over the pilot samples (the
    window and its neighbours, twice the window: :func:`~calib_ros.tracking.kinematics.
    _rows_kernel`), whose wider span estimates them with far less noise than the window
    itself could (the plug-in estimate of a local polynomial's bias, Fan and Gijbels 1996,
    chapter 4). Four terms: on a near-symmetric window odd powers bias the rate and even
    ones the acceleration, and a pilot's highest coefficient of a parity absorbs the next
    one of that parity, so each derivative gets its leading term and the first
    correction. Where the pilot samples do not determine degree p + 4, degree p + 2 (the
    leading terms alone). The bias is linear in the samples, so b = G Y with G (2, N)
    cached here.

    Args:
        tau_bytes: the (N,) float64 offsets (s) of the pilot samples from the query, as
            bytes (the cache key).
        start: the window's first row among the pilot samples.
        stop: one past the window's last row.
        degree: the window fit's degree p.

    Returns:
        G (2, N): the rate's and the acceleration's bias operators; None when the pilot
        samples do not determine a degree-(p + 2) fit either (too few or too clustered):
        the bias is then unknown, not zero (the fit gives no derivatives, eq. 21b).
    """
    tau = np.frombuffer(tau_bytes, np.float64)
    win = np.ascontiguousarray(tau[start:stop])
    plan = _plan(win.tobytes(), degree)
    for hi in (degree + 4, degree + 2):
        if len(tau) < hi + 2 or not (plan.h > 0 and plan.ratio >= 1e-6):
            continue  # (one residual degree of freedom at least)
        ops_p, h_p, ratio_p, _ = _design(tau_bytes, hi)
        if not (h_p > 0 and ratio_p >= 1e-6):
            continue
        k = np.arange(degree + 1, hi + 1)
        coef = ops_p[k] / h_p ** k[:, None]  # (hi - p, N): c_{p+1} .. c_hi (s^-k)
        moments = plan.ops[1:3] @ win[:, None] ** k[None, :]  # (2, hi - p)
        G = moments @ coef
        G.setflags(write=False)
        return G
    return None


@dataclass(frozen=True, slots=True, eq=False)
class _Chain:
    """Every operator of one window fit with its pilot (:func:`_chain`): a function of the stamps.

    Attributes:
        plan: the window's :class:`_Plan`.
        G: (2, N) the truncation-bias operators of the rate and the acceleration over the
            pilot samples (:func:`_bias_operator`); None where the pilot does not
            determine them.
        squares: (5, N) the squares of the value, rate and acceleration rows of
            ``plan.ops`` (zero outside the window) and of G: the poses' variances through
            them (eq. 21c; the biases' estimates, eq. 21b), one product.
        gain: (5,) the variances of those five per unit residual variance (``plan.gain``
            and the row sums of the squares of G).
    """

    plan: _Plan
    G: FloatArray | None
    squares: FloatArray
    gain: FloatArray


@lru_cache(maxsize=64)
def _chain(tau_bytes: bytes, start: int, stop: int, degree: int) -> _Chain:
    """The operators of a window fit and its pilot, cached per stamp pattern.

    At a steady frame rate the offsets of the pilot samples from the query repeat frame
    after frame (a few patterns: the stamps' rounding), so one lookup per fit replaces the
    per-frame work of :func:`_plan` and :func:`_bias_operator` (their lookups, the
    window's bytes) and the squares of their operators (eqs. 21b, 21c).

    Args:
        tau_bytes: the (N,) float64 offsets (s) of the pilot samples from the query, as
            bytes (the cache key).
        start: the window's first row among the pilot samples.
        stop: one past the window's last row.
        degree: the window fit's degree.

    Returns:
        The :class:`_Chain`.
    """
    tau = np.frombuffer(tau_bytes, np.float64)
    plan = _plan(np.ascontiguousarray(tau[start:stop]).tobytes(), degree)
    G = _bias_operator(tau_bytes, start, stop, degree)
    squares = np.zeros((5, len(tau)))
    squares[:3, start:stop] = np.square(plan.ops[:3])
    if G is not None:
        squares[3:] = np.square(G)
    gain = np.concatenate([plan.gain, np.sum(squares[3:], axis=1)])
    for a in (squares, gain):
        a.setflags(write=False)
    return _Chain(plan, G, squares, gain)


#: The columns of a body's row of :func:`_fit_windows_kernel`'s output: position (3),
#: R (9, row-major), quaternion (4), velocity, acceleration, angular velocity and
#: acceleration (3 each), variances (6, 3) and residual variances (3, 6), row-major.
_COLUMNS = {"p": slice(0, 3), "R": slice(3, 12), "q": slice(12, 16), "v": slice(16, 19),
            "a": slice(19, 22), "omega": slice(22, 25), "alpha": slice(25, 28),
            "var": slice(28, 46), "s2": slice(46, 64)}
_WIDTH = 64
#: Where BodyKinematics.variances' rows (position, rotation, velocity, acceleration,
#: angular velocity, angular acceleration) are in a fit's (term, 6) noise rows: terms
#: (value, rate, acceleration) and blocks (position, rotation).
_VAR_TERM = np.array([0, 0, 1, 2, 1, 2])
_VAR_BLOCK = np.array([0, 1, 0, 0, 1, 1])
#: Squared angle beyond which a window's rotation vectors are unwrapped (135 degrees).
_FAR2 = (0.75 * np.pi) ** 2
#: No sample variances (:func:`_fit_windows_kernel`'s ``var``), no previous quaternion.
_NO_VARIANCES = np.empty((1, 0, 6))
_NO_QUATERNION = np.full(4, np.nan)


def _ro(ndim: int, layout: str = "A") -> str:
    """A read-only float64 array type of a numba signature (mutable arrays match it too)."""
    return f"Array(float64, {ndim}, '{layout}', readonly=True)"


@njit(f"void({_ro(3)}, {_ro(2)}, int64, float64[:, ::1])", cache=True, nogil=True,
      error_model="numpy")
def _samples_kernel(Rs: FloatArray, ts: FloatArray, ref: int, Y: FloatArray) -> None:
    """One body's samples y_i = (position, phi_i), phi_i = log(R_i R_ref^T) (section 7).

    The rotation vectors relative to the reference (the sample nearest the query), made
    continuous (:func:`~calib_ros.tracking.so3._unwrap_kernel`) where one is beyond 135
    degrees. Loops on floats, compiled (the window fit's, :func:`_fit_windows_kernel`).

    Args:
        Rs: (N, 3, 3) orientations (body to world).
        ts: (N, 3) positions (m).
        ref: the reference's row.
        Y: (N, 6) written: the samples.
    """
    N = Rs.shape[0]
    Rr = Rs[ref]
    phi = np.empty((N, 3))
    far = False
    for i in range(N):
        Ri = Rs[i]
        # R_i R_ref^T, row-major
        m0 = Ri[0, 0] * Rr[0, 0] + Ri[0, 1] * Rr[0, 1] + Ri[0, 2] * Rr[0, 2]
        m1 = Ri[0, 0] * Rr[1, 0] + Ri[0, 1] * Rr[1, 1] + Ri[0, 2] * Rr[1, 2]
        m2 = Ri[0, 0] * Rr[2, 0] + Ri[0, 1] * Rr[2, 1] + Ri[0, 2] * Rr[2, 2]
        m3 = Ri[1, 0] * Rr[0, 0] + Ri[1, 1] * Rr[0, 1] + Ri[1, 2] * Rr[0, 2]
        m4 = Ri[1, 0] * Rr[1, 0] + Ri[1, 1] * Rr[1, 1] + Ri[1, 2] * Rr[1, 2]
        m5 = Ri[1, 0] * Rr[2, 0] + Ri[1, 1] * Rr[2, 1] + Ri[1, 2] * Rr[2, 2]
        m6 = Ri[2, 0] * Rr[0, 0] + Ri[2, 1] * Rr[0, 1] + Ri[2, 2] * Rr[0, 2]
        m7 = Ri[2, 0] * Rr[1, 0] + Ri[2, 1] * Rr[1, 1] + Ri[2, 2] * Rr[1, 2]
        m8 = Ri[2, 0] * Rr[2, 0] + Ri[2, 1] * Rr[2, 1] + Ri[2, 2] * Rr[2, 2]
        x, y, z = _log_kernel(m0, m1, m2, m3, m4, m5, m6, m7, m8)
        phi[i, 0], phi[i, 1], phi[i, 2] = x, y, z
        far = far or x * x + y * y + z * z > _FAR2
    if far:  # rare: > 135 deg from the reference
        _unwrap_kernel(phi, ref, N - 1)
        _unwrap_kernel(phi, ref, 0)
    for i in range(N):
        for j in range(3):
            Y[i, j] = ts[i, j]
            Y[i, 3 + j] = phi[i, j]


@njit(f"boolean({_ro(2)}, {_ro(2)}, {_ro(1)}, float64[::1])", cache=True, nogil=True,
      error_model="numpy")
def _pose_kernel(Rr: FloatArray, Z: FloatArray, previous_q: FloatArray,
                 out: FloatArray) -> bool:
    """Position, orientation, quaternion, rates of one body from its fit (section 7).

    R = exp(phi0^) R_ref, its unit quaternion of the sign nearest the previous one (w >= 0
    without), omega = J_l(phi0) phi0_dot and alpha = J_l phi0_ddot + J_l' phi0_dot; on
    floats, compiled (:func:`_fit_windows_kernel`'s).

    Args:
        Rr: (3, 3) the reference rotation R_ref.
        Z: (3, 6) value, rate and acceleration of (position, rotation vector).
        previous_q: (4,) the previous quaternion (NaN: none).
        out: (64,) the body's row of :data:`_COLUMNS`, written but for the variances.

    Returns:
        Whether R is orthonormal to 1e-13 (else its quaternion is Markley's normalized
        candidate, not scipy's of the orthogonalized matrix).
    """
    for k in range(3):
        out[k] = Z[0, k]
        out[16 + k] = Z[1, k]
        out[19 + k] = Z[2, k]
    rates = _angular_rates_kernel(Z[0, 3], Z[0, 4], Z[0, 5], Z[1, 3], Z[1, 4], Z[1, 5],
                                  Z[2, 3], Z[2, 4], Z[2, 5])
    for k in range(6):
        out[22 + k] = rates[k]
    e = _exp_kernel(Z[0, 3], Z[0, 4], Z[0, 5])
    for j in range(3):
        for k in range(3):
            out[3 + 3 * j + k] = (e[3 * j] * Rr[0, k] + e[3 * j + 1] * Rr[1, k]
                                  + e[3 * j + 2] * Rr[2, k])
    R = out[3:12]
    qx, qy, qz, qw = _quaternion_kernel(R[0], R[1], R[2], R[3], R[4], R[5], R[6], R[7], R[8])
    p = previous_q
    if qx * p[0] + qy * p[1] + qz * p[2] + qw * p[3] < 0:  # (NaN: no previous, w >= 0)
        qx, qy, qz, qw = -qx, -qy, -qz, -qw
    out[12], out[13], out[14], out[15] = qx, qy, qz, qw
    orthonormal = True
    for j in range(3):  # the rows' Gram matrix against the identity
        for k in range(j, 3):
            g = R[3 * j] * R[3 * k] + R[3 * j + 1] * R[3 * k + 1] + R[3 * j + 2] * R[3 * k + 2]
            orthonormal = orthonormal and not abs(g - (1.0 if j == k else 0.0)) > 1e-13
    return orthonormal


@njit(f"void({_ro(2)}, int64, int64, int64, {_ro(2, 'C')}, {_ro(2, 'C')}, float64[:, ::1], "
      "float64[::1], float64[:, ::1])", cache=True, nogil=True, error_model="numpy")
def _linear_kernel(Y: FloatArray, start: int, stop: int, p: int, ops: FloatArray,
                   G: FloatArray, Z: FloatArray, s2: FloatArray, bias: FloatArray) -> None:
    """The linear part of one body's window fit (METHODS.md eqs. 21, 21b).

    Value, rate and acceleration of the window's rows through the plan's operators (the
    acceleration the kernel-weighted fit's, eq. 21), the residual variance s^2 (RSS /
    (n - p), NaN where n = p) and the truncation biases b = G y. Loops on floats,
    compiled (:func:`_fit_windows_kernel`'s); each sum in the order of its samples, the
    columns inner.

    Args:
        Y: (N, 6) the samples (position, rotation vector).
        start: the window's first row among the N.
        stop: one past its last row.
        p: degree + 1.
        ops: the plan's operators (:class:`_Plan`).
        G: (2, N) the truncation-bias operators (:func:`_bias_operator`).
        Z: (3, 6) written: value, rate, acceleration.
        s2: (6,) written: the residual variances.
        bias: (2, 6) written: the rate's and the acceleration's bias estimates.
    """
    n = stop - start
    Z[:] = 0.0
    for r in range(n):
        for t in range(3):
            w = ops[t, r]
            for j in range(6):
                Z[t, j] += w * Y[start + r, j]
    if n > p:
        s2[:] = 0.0
        e = np.empty(6)
        for r in range(n):
            e[:] = 0.0
            for c in range(n):
                w = ops[3 + r, c]
                for j in range(6):
                    e[j] += w * Y[start + c, j]
            for j in range(6):
                s2[j] += e[j] * e[j]
        for j in range(6):
            s2[j] /= n - p
    else:
        s2[:] = np.nan
    bias[:] = 0.0
    for i in range(Y.shape[0]):
        for t in range(2):
            w = G[t, i]
            for j in range(6):
                bias[t, j] += w * Y[i, j]


@njit(f"void({_ro(2)}, {_ro(2, 'C')}, {_ro(1, 'C')}, {_ro(1)}, {_ro(2)}, float64[::1])",
      cache=True, nogil=True, error_model="numpy")
def _variances_kernel(var: FloatArray, squares: FloatArray, gain: FloatArray,
                      s2: FloatArray, bias: FloatArray, out: FloatArray) -> None:
    """One body's variances of its window fit (METHODS.md eqs. 21b, 21c).

    The noise of value, rate, acceleration and of the bias estimates: sum_i P_i^2 v_i from
    the poses' variances where they are all finite, else s^2 sum_i P_i^2 (eq. 21c); the
    squared bias estimates, at least their own noise (NaN kept), added to the rates' and
    accelerations' (eq. 21b). Loops on floats, compiled (:func:`_fit_windows_kernel`'s).

    Args:
        var: (N, 6) the poses' variances (NaN: none), or an empty array (none given).
        squares: (5, N) :attr:`_Chain.squares`.
        gain: (5,) :attr:`_Chain.gain`.
        s2: (6,) the residual variances.
        bias: (2, 6) the rate's and the acceleration's bias estimates.
        out: (64,) the body's row of :data:`_COLUMNS`: its variances and residual
            variances written.
    """
    N = squares.shape[1]
    known = var.shape[0] == N
    for i in range(var.shape[0]):
        for j in range(6):
            known = known and math.isfinite(var[i, j])
    noise = np.empty((5, 6))
    if known:  # eq. 21c: the poses' own variances through the operators
        noise[:] = 0.0
        for i in range(N):
            for q in range(5):
                w = squares[q, i]
                for j in range(6):
                    noise[q, j] += w * var[i, j]
    else:  # or the residual variance for each
        for q in range(5):
            for j in range(6):
                noise[q, j] = s2[j] * gain[q]
    for j in range(6):
        out[46 + j] = s2[j]
        # eq. 21b: the squared bias estimate, at least its own variance (NaN kept)
        for t in range(2):
            b2, floor = bias[t, j] * bias[t, j], noise[3 + t, j]
            b2 = np.nan if math.isnan(b2) or math.isnan(floor) else max(b2, floor)
            out[52 + 6 * t + j] = b2
            noise[1 + t, j] += b2
    for qq in range(6):  # BodyKinematics.variances' rows
        for c in range(3):
            out[28 + 3 * qq + c] = noise[_VAR_TERM[qq], 3 * _VAR_BLOCK[qq] + c]


@njit(f"int64({_ro(4)}, {_ro(3)}, {_ro(3)}, int64, int64, int64, int64, {_ro(2, 'C')}, "
      f"{_ro(2, 'C')}, {_ro(2, 'C')}, {_ro(1, 'C')}, {_ro(2)}, float64[:, ::1])",
      cache=True, nogil=True, error_model="numpy")
def _fit_windows_kernel(Rs: FloatArray, ts: FloatArray, var: FloatArray, start: int,
                        stop: int, ref: int, p: int, ops: FloatArray, G: FloatArray,
                        squares: FloatArray, gain: FloatArray, previous: FloatArray,
                        out: FloatArray) -> int:
    """The window fits of B bodies on the same stamps (METHODS.md eqs. 21, 21b, 21c).

    Per body: the samples y_i = (position, phi_i) (:func:`_samples_kernel`), the fit's
    linear part (:func:`_linear_kernel`), its variances (:func:`_variances_kernel`), its
    pose, quaternion and angular rates (:func:`_pose_kernel`). Hand-written loops,
    compiled: numpy's per-call cost on a frame's few rows (some forty calls on arrays of a
    few bodies and a dozen samples) exceeded the arithmetic many times.

    Args:
        Rs: (B, N, 3, 3) orientations of the pilot samples (body to world).
        ts: (B, N, 3) positions (m).
        var: (B, N, 6) the poses' variances (position m^2, rotation rad^2; NaN: none),
            or :data:`_NO_VARIANCES` (none given).
        start: the window's first row among the N.
        stop: one past its last row.
        ref: the row of the reference rotation (the sample nearest the query).
        p: degree + 1.
        ops: the plan's operators (:class:`_Plan`): value, rate, acceleration rows and
            (n > p) the residual maker, over the window's rows.
        G: (2, N) the truncation-bias operators (:func:`_bias_operator`).
        squares: (5, N) :attr:`_Chain.squares`.
        gain: (5,) :attr:`_Chain.gain`.
        previous: (B, 4) each body's previous quaternion (NaN: none).
        out: (B, 64) written: the results in the columns of :data:`_COLUMNS`.

    Returns:
        The number of fitted rotations not orthonormal to 1e-13 (their quaternions are
        then Markley's normalized candidate, not scipy's of the orthogonalized matrix).
    """
    B, N = Rs.shape[0], Rs.shape[1]
    Y = np.empty((N, 6))
    Z = np.empty((3, 6))  # value, rate, acceleration
    s2 = np.empty(6)
    bias = np.empty((2, 6))
    odd = 0
    for b in range(B):
        _samples_kernel(Rs[b], ts[b], ref, Y)
        _linear_kernel(Y, start, stop, p, ops, G, Z, s2, bias)
        _variances_kernel(var[b] if var.shape[0] == B else var[0], squares, gain, s2, bias,
                          out[b])
        odd += 0 if _pose_kernel(Rs[b, ref], Z, previous[b], out[b]) else 1
    return odd


def _fit_window(t_s: FloatArray, Rs: FloatArray, ts: FloatArray, t_query_s: float,
                degree: int, min_samples: int, span: tuple[int, int] | None = None,
                sample_var: FloatArray | None = None, previous: FloatArray | None = None
                ) -> tuple[FloatArray, ...]:
    """Local polynomial fit of one window: :func:`_fit_windows` for one body."""
    out = _fit_windows(t_s, Rs[None], ts[None], t_query_s, degree, min_samples, span,
                       None if sample_var is None else sample_var[None],
                       None if previous is None else previous[None])
    return tuple(o[0] for o in out)


def _fit_windows(t_s: FloatArray, Rs: FloatArray, ts: FloatArray, t_query_s: float,
                 degree: int, min_samples: int, span: tuple[int, int] | None = None,
                 sample_var: FloatArray | None = None, previous: FloatArray | None = None
                 ) -> tuple[FloatArray, ...]:
    """Local polynomial fits of B bodies' windows on the same stamps, at once.

    Args:
        t_s: (N,) sample times (s): the pilot samples (the window and its neighbours,
            :func:`_bias_operator`).
        Rs: (B, N, 3, 3) orientations (body to world).
        ts: (B, N, 3) positions (m).
        t_query_s: time of the estimate (s).
        degree: polynomial degree, as the estimator's.
        min_samples: fewest samples of a fit, as the estimator's.
        span: the window's rows ``(start, stop)`` among the N samples (default all: the
            pilot is the window itself).
        sample_var: (B, N, 6) variances of each sample's position (m^2) and rotation
            (rad^2, about the world axes), the diagonals of the poses' covariances; None,
            or a body with one not finite: the window's residual variance stands for
            every sample's (METHODS.md eq. 21c).
        previous: (B, 4) each body's previous quaternion (x, y, z, w; a row of NaN: none),
            whose sign the fitted one keeps; None: w >= 0.

    Returns:
        (B, ...) arrays: position (3), R (3, 3), quaternion (4), v, a, omega, alpha (3),
        variances (6, 3) and residual variances (3, 6), as :class:`BodyKinematics`' fields
        (views of one array). The variances' rotation rows take J_l(phi0) ~ I (phi0 is the
        offset from the sample nearest the query: one frame's rotation at most), so rates
        of phi stand for omega and alpha in their uncertainty.

    Raises:
        NotEnoughSamplesError: too few samples, or stamps that do not determine the fit.
    """
    start, stop = (0, len(t_s)) if span is None else span
    n = stop - start
    if n < min_samples:
        raise NotEnoughSamplesError(
            f"{n} poses in the window, {min_samples} needed for a degree-{degree} fit; "
            "widen window_s, lower the degree, or wait for more frames")
    tau_all = np.ascontiguousarray(t_s - t_query_s if t_query_s else t_s, dtype=np.float64)
    chain = _chain(tau_all.tobytes(), start, stop, degree)
    plan = chain.plan
    if not plan.h > 0:
        raise NotEnoughSamplesError("all poses in the window have the same stamp")
    # rank < degree + 1 (lstsq's rcond) implies a ratio below 1e-6 for any practical n.
    if plan.ratio < 1e-6:
        raise NotEnoughSamplesError(
            f"the {n} stamps in the window do not determine a degree-{degree} polynomial "
            "(too clustered); widen window_s or lower the degree")
    if chain.G is None:  # eq. 21b: a bias the pilot cannot bound is unknown, not zero
        raise NotEnoughSamplesError(
            f"{len(t_s)} poses around the window, {degree + 4} needed to bound a "
            f"degree-{degree} fit's truncation bias (eq. 21b); wait for more frames or "
            "widen window_s")
    B = len(Rs)
    if previous is None:
        previous = np.broadcast_to(_NO_QUATERNION, (B, 4))
    out = np.empty((B, _WIDTH))
    odd = _fit_windows_kernel(Rs, ts, _NO_VARIANCES if sample_var is None else sample_var,
                              start, stop, start + plan.ref, degree + 1, plan.ops, chain.G,
                              chain.squares, chain.gain, previous, out)
    c = _COLUMNS
    R, q = out[:, c["R"]].reshape(B, 3, 3), out[:, c["q"]]
    if odd:  # a rotation not orthonormal to 1e-13 (the poses' own): scipy's quaternion
        for k in range(B):
            near = previous[k] if np.isfinite(previous[k]).all() else None
            q[k] = matrix_to_quaternion(R[k], near=near)
    return (out[:, c["p"]], R, q, out[:, c["v"]], out[:, c["a"]], out[:, c["omega"]],
            out[:, c["alpha"]], out[:, c["var"]].reshape(B, 6, 3),
            out[:, c["s2"]].reshape(B, 3, 6))
