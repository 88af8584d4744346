"""The local polynomial fit of a kinematics window (METHODS.md section 7).

Value, rate and acceleration of position and orientation with their variances, for one body
or several bodies on the same stamps (the estimator's docstring in
:mod:`calib_ros.tracking.kinematics`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from calib_ros.core.errors import NotEnoughSamplesError
from calib_ros.core.rotation import (
    _FEW_ROWS,
    _rotvecs_to_matrices,
    matrix_to_rotvec,
    rotvec_to_matrix,
)
from calib_ros.tracking.so3 import _angular_rates_rows, _unwrap_rotvecs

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
    _pilot_bounds`), whose wider span estimates them with far less noise than the window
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


#: Where BodyKinematics.variances (quantity, component) are in a fit's (term, 6) noise
#: rows: position, rotation, velocity, acceleration, angular velocity, angular
#: acceleration are terms (value, rate, acceleration) 0, 0, 1, 2, 1, 2 of blocks
#: (position, rotation) 0, 1, 0, 0, 1, 1; index term x 6 + block x 3 + component.
_VAR_INDEX = (6 * np.array([0, 0, 1, 2, 1, 2]) + 3 * np.array([0, 1, 0, 0, 1, 1]))[:, None] \
    + np.arange(3)
#: A rotation vector none of whose components exceeds this is within 135 degrees
#: (|phi| <= sqrt(3) max |phi_j|), so not unwrapped (a margin of 1e-9 over rounding).
_FAR_COMPONENT = 0.75 * np.pi / np.sqrt(3.0) * (1.0 - 1e-9)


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


def _fit_window(t_s: FloatArray, Rs: FloatArray, ts: FloatArray, t_query_s: float,
                degree: int, min_samples: int, span: tuple[int, int] | None = None,
                sample_var: FloatArray | None = None) -> tuple[FloatArray, ...]:
    """Local polynomial fit of one window: :func:`_fit_windows` for one body."""
    out = _fit_windows(t_s, Rs[None], ts[None], t_query_s, degree, min_samples, span,
                       None if sample_var is None else sample_var[None])
    return tuple(o[0] for o in out)


def _fit_windows(t_s: FloatArray, Rs: FloatArray, ts: FloatArray, t_query_s: float,
                 degree: int, min_samples: int, span: tuple[int, int] | None = None,
                 sample_var: FloatArray | None = None) -> tuple[FloatArray, ...]:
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
            (rad^2, about the world axes), the diagonals of the poses' covariances; None:
            the window's residual variance stands for every sample's (METHODS.md eq. 21c).

    Returns:
        (B, ...) arrays: position (3), R (3, 3), v, a, omega, alpha (3), variances (6, 3)
        and residual variances (3, 6), as :attr:`BodyKinematics.variances` and
        :attr:`BodyKinematics.residual_variances`. The variances' rotation rows take
        J_l(phi0) ~ I (phi0 is the offset from the sample nearest the query: one frame's
        rotation at most), so rates of phi stand for omega and alpha in their uncertainty.

    Raises:
        NotEnoughSamplesError: too few samples, or stamps that do not determine the fit.
    """
    start, stop = (0, len(t_s)) if span is None else span
    n = stop - start
    if n < min_samples:
        raise NotEnoughSamplesError(
            f"{n} poses in the window, {min_samples} needed for a degree-{degree} fit; "
            "widen window_s, lower the degree, or wait for more frames")
    p = degree + 1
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
    G = chain.G
    B, N = len(Rs), len(t_s)
    ref = start + plan.ref
    R_ref = Rs[:, ref]  # (B, 3, 3)
    # R_i R_ref^T: one (3N, 3) @ (3, 3) product per body (not N products of 3 x 3)
    phi = matrix_to_rotvec((Rs.reshape(B, 3 * N, 3) @ R_ref.transpose(0, 2, 1)
                            ).reshape(-1, 3, 3)).reshape(B, N, 3)
    # (|phi| <= sqrt(3) max |phi_j|: the exact test only where that bound exceeds 135 deg)
    if float(np.abs(phi).max()) > _FAR_COMPONENT:
        far = np.einsum("bij,bij->bi", phi, phi).max(axis=1) > (0.75 * np.pi) ** 2
        for k in np.flatnonzero(far):  # rare: > 135 deg from the reference
            phi[k] = _unwrap_rotvecs(phi[k], np.arange(ref, N))
            phi[k] = _unwrap_rotvecs(phi[k], np.arange(ref, -1, -1))
    Y_all = np.concatenate([ts, phi], axis=2)  # (B, N, 6)
    # value, rate, acceleration (the kernel-weighted fit, METHODS.md eq. 21) and the
    # residuals: one product (_Plan.ops; the pilot's columns apart: zeros there would
    # change the sums' rounding)
    Z = plan.ops @ Y_all[:, start:stop]  # (B, k, 6)
    value, rate, accel = Z[:, 0], Z[:, 1], Z[:, 2]
    # the rotation vector's value, rate and acceleration as floats once: the exp map
    # (rotvec_to_matrix's few rows) and the angular rates of the bodies, written out
    rot = Z[:, :3, 3:].tolist()  # (B, 3, 3)
    exp = _rotvecs_to_matrices([r[0] for r in rot]) if B <= _FEW_ROWS else None
    R = (rotvec_to_matrix(value[:, 3:]) if exp is None else
         np.array(exp).reshape(B, 3, 3)) @ R_ref
    omega, alpha = _angular_rates_rows(rot)
    # s2 (residual variance) and the rate's and acceleration's squared truncation biases,
    # each (B, 6)
    s2_b2_c2 = np.empty((B, 3, 6))
    if n > p:
        res = Z[:, 3:]
        s2_b2_c2[:, 0] = np.einsum("bij,bij->bj", res, res) / (n - p)
    else:
        s2_b2_c2[:, 0] = np.nan
    # (eq. 21b: the terms the fit neglects, from the pilot; the residual variance does
    # not show them)
    bias2 = np.square(G @ Y_all, out=s2_b2_c2[:, 1:])
    # noise variances of value, rate, acceleration and of the bias estimates (B, 5, 6),
    # eq. 21c: the poses' own variances through the linear operators, or every sample's
    # variance the window's s2
    # (einsum's sums, as before: a matmul would change the rounding)
    noise = s2_b2_c2[:, :1] * chain.gain[:, None] if sample_var is None else \
        np.einsum("ki,bij->bkj", chain.squares, sample_var)
    # the bias term: the squared estimate, at least the estimate's own variance (a bias
    # not above its estimate's noise is known only to that size; eq. 21b)
    np.maximum(bias2, noise[:, 3:], out=bias2)
    noise[:, 1:3] += bias2
    # in BodyKinematics' rows (quantity, component): one gather of (B, term, block x 3)
    var = noise.reshape(B, 30)[:, _VAR_INDEX]
    return value[:, :3], R, rate[:, :3], accel[:, :3], omega, alpha, var, s2_b2_c2
