"""The local polynomial fit of a kinematics window (METHODS.md section 7).

Value, rate and acceleration of position and orientation with their variances, for one body
or several bodies on the same stamps (the estimator's docstring in
:mod:`calib_ros.tracking.kinematics`).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from calib_ros.core.errors import NotEnoughSamplesError
from calib_ros.core.rotation import matrix_to_rotvec, rotvec_to_matrix
from calib_ros.tracking.so3 import _angular_rates_batch, _unwrap_rotvecs

FloatArray = NDArray[np.float64]


@lru_cache(maxsize=64)
def _design(tau_bytes: bytes, degree: int) -> tuple[FloatArray, float, float, FloatArray]:
    """Least-squares operator of the window's polynomial fit, cached per stamp pattern.

    The design matrix V_ij = (tau_i / h)^j depends only on the time offsets tau (s) of
    the window's stamps from the query, which repeat frame after frame at a steady frame
    rate (so V and its SVD are built once per pattern, not per body and frame).

    Args:
        tau_bytes: the (n,) float64 time offsets tau (s), as bytes (the cache key).
        degree: polynomial degree.

    Returns:
        ``(V^+, h, ratio, g)``: the pseudo-inverse (degree + 1, n), the scale
        h = max |tau| (s), the ratio of the smallest to the largest singular value of V
        and g = diag((V^T V)^-1) (degree + 1,), the coefficient variances per unit
        residual variance.
    """
    tau = np.frombuffer(tau_bytes, np.float64)
    h = float(np.max(np.abs(tau)))
    zero = np.zeros((degree + 1, len(tau)))
    if not h > 0:
        return zero, h, 0.0, np.zeros(degree + 1)
    V = (tau / h)[:, None] ** np.arange(degree + 1)[None, :]
    U, sv, Wt = np.linalg.svd(V, full_matrices=False)
    ratio = float(sv[-1] / sv[0])
    if not ratio > 0:
        return zero, h, ratio, np.zeros(degree + 1)
    pinv = (Wt.T / sv) @ U.T
    g = np.sum(pinv**2, axis=1)  # diag(V^+ V^+T) = diag((V^T V)^-1)
    # The residual maker I - V V^+ rides along in pinv's cache slot: stacked below it.
    resid = np.eye(len(tau)) - V @ pinv
    both = np.concatenate([pinv, resid])
    both.setflags(write=False)
    g.setflags(write=False)
    return both, h, ratio, g


def _fit_window(t_s: FloatArray, Rs: FloatArray, ts: FloatArray, t_query_s: float,
                degree: int, min_samples: int) -> tuple[FloatArray, ...]:
    """Local polynomial fit of one window: :func:`_fit_windows` for one body."""
    out = _fit_windows(t_s, Rs[None], ts[None], t_query_s, degree, min_samples)
    return tuple(o[0] for o in out)


def _fit_windows(t_s: FloatArray, Rs: FloatArray, ts: FloatArray, t_query_s: float,
                 degree: int, min_samples: int) -> tuple[FloatArray, ...]:
    """Local polynomial fits of B bodies' windows on the same stamps, at once.

    Args:
        t_s: (n,) sample times (s).
        Rs: (B, n, 3, 3) orientations (body to world).
        ts: (B, n, 3) positions (m).
        t_query_s: time of the estimate (s).
        degree: polynomial degree, as the estimator's.
        min_samples: fewest samples of a fit, as the estimator's.

    Returns:
        (B, ...) arrays: position (3), R (3, 3), v, a, omega, alpha (3), variances (6, 3)
        and residual variances (3, 6), as :attr:`BodyKinematics.variances` and
        :attr:`BodyKinematics.residual_variances`. The variances' rotation rows take
        J_l(phi0) ~ I (phi0 is the offset from the sample nearest the query: one frame's
        rotation at most), so rates of phi stand for omega and alpha in their uncertainty.

    Raises:
        NotEnoughSamplesError: too few samples, or stamps that do not determine the fit.
    """
    n = len(t_s)
    if n < min_samples:
        raise NotEnoughSamplesError(
            f"{n} poses in the window, {min_samples} needed for a degree-{degree} fit; "
            "widen window_s, lower the degree, or wait for more frames")
    tau = np.ascontiguousarray(t_s - t_query_s, dtype=np.float64)
    key = tau.tobytes()
    both, h, ratio, g = _design(key, degree)
    p = degree + 1
    pinv, resid_op = both[:p], both[p:]
    if not h > 0:
        raise NotEnoughSamplesError("all poses in the window have the same stamp")
    # rank < degree + 1 (lstsq's rcond) implies a ratio below 1e-6 for any practical n.
    if ratio < 1e-6:
        raise NotEnoughSamplesError(
            f"the {n} stamps in the window do not determine a degree-{degree} polynomial "
            "(too clustered); widen window_s or lower the degree")
    B = len(Rs)
    ref = int(np.argmin(np.abs(tau)))
    R_ref = Rs[:, ref]  # (B, 3, 3)
    phi = matrix_to_rotvec((Rs @ R_ref[:, None].transpose(0, 1, 3, 2)).reshape(-1, 3, 3)
                     ).reshape(B, n, 3)
    far = np.max(np.einsum("bij,bij->bi", phi, phi), axis=1) > (0.75 * np.pi) ** 2
    for k in np.flatnonzero(far) if far.any() else ():  # rare: > 135 deg from the reference
        phi[k] = _unwrap_rotvecs(phi[k], np.arange(ref, n))
        phi[k] = _unwrap_rotvecs(phi[k], np.arange(ref, -1, -1))
    Y = np.concatenate([ts, phi], axis=2)  # (B, n, 6)
    coef = np.einsum("pn,bnk->bpk", pinv, Y)  # lstsq of V coef = Y, without its SVD
    value = coef[:, 0]
    rate = coef[:, 1] / h
    accel = 2.0 * coef[:, 2] / h**2
    R = rotvec_to_matrix(value[:, 3:]) @ R_ref
    omega, alpha = _angular_rates_batch(value[:, 3:], rate[:, 3:], accel[:, 3:])
    if n > p:
        res = np.einsum("mn,bnk->bmk", resid_op, Y)
        s2 = np.einsum("bij,bij->bj", res, res) / (n - p)  # (B, 6) residual variance
    else:
        s2 = np.full((B, 6), np.nan)
    # Truncation bias (the first neglected term, which the residual variance does not
    # show): estimated by the difference with a fit of higher degree whose extra term
    # reaches the quantity (odd terms bias the rate, even ones the acceleration on a
    # near-symmetric window), its square added to the variance.
    b2 = np.zeros((B, 6))
    c2 = np.zeros((B, 6))
    for hi, which in ((degree + 1 if degree % 2 == 0 else degree + 2, 1),
                      (degree + 2 if degree % 2 == 0 else degree + 1, 2)):
        if n <= hi + 1:
            continue
        both_hi, h_hi, ratio_hi, _ = _design(key, hi)
        if ratio_hi < 1e-6:
            continue
        if which == 1:
            b2 = (both_hi[1] @ Y / h_hi - rate) ** 2
        else:
            c2 = (2.0 * (both_hi[2] @ Y) / h_hi**2 - accel) ** 2
    # rows (position, rotation) of each quantity at once: s2 as (B, 2, 3) blocks
    var = np.empty((B, 6, 3))
    s2_pr = s2.reshape(B, 2, 3)
    var[:, 0:2] = s2_pr * g[0]
    var[:, 2::2] = s2_pr * g[1] / h**2 + b2.reshape(B, 2, 3)  # velocity, angular velocity
    var[:, 3::2] = s2_pr * 4.0 * g[2] / h**4 + c2.reshape(B, 2, 3)  # the accelerations
    s2_b2_c2 = np.empty((B, 3, 6))  # (np.stack's checks cost more than the copies)
    s2_b2_c2[:, 0], s2_b2_c2[:, 1], s2_b2_c2[:, 2] = s2, b2, c2
    return value[:, :3], R, rate[:, :3], accel[:, :3], omega, alpha, var, s2_b2_c2
