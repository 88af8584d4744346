"""Velocities and accelerations of a tracked body for inverse dynamics (METHODS.md section 7).

Multibody inverse dynamics needs, per body and instant, the position r and orientation A
and their first and second time derivatives. Differentiation amplifies noise, so they come
from a smoothing estimator: a local polynomial (Savitzky-Golay-like) fit over a sliding
window in *seconds*, by least squares on the actual stamps, so irregular stamps and
dropped frames need no special case:

    y(t_q + tau) ~ c0 + c1 tau + c2 tau^2 (+ c3 tau^3),   value c0, rate c1, accel 2 c2.

Orientations are handled on the rotation group, never by differencing Euler angles: each
sample's orientation is expressed as a rotation vector relative to the window's reference
rotation R_ref (the sample nearest the query), R_i = exp(phi_i^) R_ref (log map, unwrapped
so that phi stays continuous through 180 degrees), phi(t) is fitted like a position, and

    omega = J_l(phi) phi_dot                                 (world frame, R_dot R^T = omega^)
    alpha = omega_dot = J_l(phi) phi_ddot + (d/dt J_l(phi)) phi_dot

with J_l the left Jacobian of SO(3), J_l(phi) = I + a(theta) phi^ + b(theta) phi^2,
a = (1 - cos theta) / theta^2, b = (theta - sin theta) / theta^3 (hand-written: scipy has
no SO(3) Jacobians). Body-frame rates are R^T omega and R^T alpha.

Modes: ``causal`` (window [t_q - W, t_q], for live use: no delay, more variance) and
``centered`` (window [t_q - W/2, t_q + W/2], for offline export, or live with a delay of
W/2; a side with no pose beyond W/8 of t_q, a gap, stretches to 3W/4; with still no pose
beyond W/8 on both sides it refuses: a lopsided fit extrapolates like a causal one).
Input orientations may be rotation matrices or quaternions of either sign; output
quaternions are kept sign-continuous (Euler parameters for a multibody code).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from itertools import islice

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from calib_ros.core.errors import InputError, NotEnoughSamplesError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

MODES = ("causal", "centered")


@dataclass(frozen=True, slots=True, eq=False)
class BodyKinematics:
    """Pose and its derivatives at one instant, all in the world frame.

    Attributes:
        stamp_ns: time of the estimate (ns, the image stamps' clock).
        position: (3,) body origin (m).
        R: (3, 3) orientation, body to world.
        quaternion: (4,) the same as (x, y, z, w), sign-continuous along a trajectory.
        velocity: (3,) m/s.
        acceleration: (3,) m/s^2.
        angular_velocity: (3,) omega in the world frame (R_dot R^T = omega^), rad/s.
        angular_acceleration: (3,) d omega / dt in the world frame, rad/s^2.
        n_samples: number of poses in the window.
        mode: ``causal`` or ``centered``.
        variances: (6, 3) variances of position (m^2), rotation (rad^2, small rotation
            about the world axes), velocity, acceleration, angular velocity and angular
            acceleration, per world axis: the least-squares coefficient variances of the
            window fit, sigma_j^2 (V^T V)^-1, with sigma_j^2 the residual variance of
            component j (RSS / (n - degree - 1)); NaN where n = degree + 1 (no residual).
        residual_variances: (3, 6): row 0 those sigma_j^2 (position x, y, z in m^2,
            rotation vector x, y, z in rad^2); rows 1 and 2 the squared truncation biases
            of the rates and of the accelerations, estimated by the difference with a fit
            of higher degree (the next odd degree for rates, the next even one for
            accelerations; 0 when the window is too small for it), added to the rate and
            acceleration variances.
    """

    stamp_ns: int
    position: FloatArray
    R: FloatArray
    quaternion: FloatArray
    velocity: FloatArray
    acceleration: FloatArray
    angular_velocity: FloatArray
    angular_acceleration: FloatArray
    n_samples: int
    mode: str
    variances: FloatArray | None = None
    residual_variances: FloatArray | None = None

    @property
    def angular_velocity_body(self) -> FloatArray:
        """(3,) omega in the body frame, R^T omega (rad/s)."""
        return self.R.T @ self.angular_velocity

    @property
    def angular_acceleration_body(self) -> FloatArray:
        """(3,) angular acceleration in the body frame, R^T alpha (rad/s^2)."""
        return self.R.T @ self.angular_acceleration


@dataclass(frozen=True, slots=True, eq=False)
class KinematicsTrajectory:
    """Batch estimates (:func:`estimate_trajectory`), world frame, one row per estimate.

    Attributes:
        stamps_ns: (M,) stamps of the estimates made.
        positions, velocities, accelerations: (M, 3) m, m/s, m/s^2.
        rotations: (M, 3, 3) body to world.
        quaternions: (M, 4) (x, y, z, w), sign-continuous.
        angular_velocities, angular_accelerations: (M, 3) world frame, rad/s, rad/s^2.
        n_samples: (M,) poses used per estimate.
        skipped: (stamp_ns, reason) of the query stamps where no estimate was possible.
        variances: (M, 6, 3) as :attr:`BodyKinematics.variances`, the residual variance
            pooled over the estimates within one window of each (more degrees of freedom
            than one window gives, for the same noise level).
    """

    stamps_ns: IntArray
    positions: FloatArray
    rotations: FloatArray
    quaternions: FloatArray
    velocities: FloatArray
    accelerations: FloatArray
    angular_velocities: FloatArray
    angular_accelerations: FloatArray
    n_samples: IntArray
    skipped: tuple[tuple[int, str], ...] = ()
    variances: FloatArray | None = None

    @property
    def sigmas(self) -> FloatArray:
        """(M, 6, 3) standard deviations (square roots of :attr:`variances`; NaN if none)."""
        if self.variances is None:
            return np.full((len(self.stamps_ns), 6, 3), np.nan)
        return np.sqrt(self.variances)


def _hat(v: FloatArray) -> FloatArray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _jl_coefficients(theta2: float) -> tuple[float, float]:
    """a(theta), b(theta) of J_l = I + a phi^ + b phi^2 (series below theta^2 = 1e-6)."""
    if theta2 < 1e-6:  # series (truncation < 1e-13 relative)
        return (0.5 - theta2 / 24.0 + theta2**2 / 720.0,
                1.0 / 6.0 - theta2 / 120.0 + theta2**2 / 5040.0)
    theta = math.sqrt(theta2)
    return (1.0 - math.cos(theta)) / theta2, (theta - math.sin(theta)) / (theta2 * theta)


def _jl_rate_coefficients(theta2: float) -> tuple[float, float, float, float]:
    """a, b, a'/theta, b'/theta of :func:`left_jacobian_rate` (series below theta^2 = 1e-4)."""
    if theta2 < 1e-4:  # series: the closed forms cancel catastrophically near 0
        return (0.5 - theta2 / 24.0 + theta2**2 / 720.0,
                1.0 / 6.0 - theta2 / 120.0 + theta2**2 / 5040.0,
                -1.0 / 12.0 + theta2 / 180.0 - theta2**2 / 6720.0,
                -1.0 / 60.0 + theta2 / 1260.0 - theta2**2 / 60480.0)
    theta = math.sqrt(theta2)
    s, c = math.sin(theta), math.cos(theta)
    return ((1.0 - c) / theta2, (theta - s) / (theta2 * theta),
            (theta * s - 2.0 * (1.0 - c)) / theta2**2,
            (theta * (1.0 - c) - 3.0 * (theta - s)) / (theta2**2 * theta))


def left_jacobian(phi: FloatArray) -> FloatArray:
    """(3, 3) left Jacobian of SO(3): d/dt exp(phi^) = (J_l(phi) phi_dot)^ exp(phi^)."""
    a, b = _jl_coefficients(float(phi @ phi))
    P = _hat(phi)
    return np.eye(3) + a * P + b * (P @ P)


def left_jacobian_rate(phi: FloatArray, phi_dot: FloatArray) -> FloatArray:
    """(3, 3) d/dt J_l(phi(t)) for a given phi_dot (hand-written derivative of the closed form).

    dJ/dt = (a'/theta)(phi . phi_dot) phi^ + a phi_dot^ + (b'/theta)(phi . phi_dot) phi^2
            + b (phi_dot^ phi^ + phi^ phi_dot^),
    a'/theta = (theta sin theta - 2 (1 - cos theta)) / theta^4,
    b'/theta = (theta (1 - cos theta) - 3 (theta - sin theta)) / theta^5.
    """
    a, b, da, db = _jl_rate_coefficients(float(phi @ phi))
    P = _hat(phi)
    Pd = _hat(phi_dot)
    pd = float(phi @ phi_dot)
    return da * pd * P + a * Pd + db * pd * (P @ P) + b * (Pd @ P + P @ Pd)


Vec3 = tuple[float, float, float]


def _cross(u: Vec3, v: Vec3) -> Vec3:
    return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])


def _angular_rates(phi: FloatArray, phi_d: FloatArray, phi_dd: FloatArray
                   ) -> tuple[FloatArray, FloatArray]:
    """omega = J_l(phi) phi_dot and alpha = J_l(phi) phi_ddot + (d/dt J_l) phi_dot.

    The same coefficients as :func:`left_jacobian` and :func:`left_jacobian_rate`, applied
    as cross products (phi^ v = phi x v) on Python floats: saves the ~15 us of building
    and multiplying five small numpy matrices per estimate (the tracker's per-frame path).
    """
    p: Vec3 = tuple(phi.tolist())  # type: ignore[assignment]
    pdot: Vec3 = tuple(phi_d.tolist())  # type: ignore[assignment]
    pdd: Vec3 = tuple(phi_dd.tolist())  # type: ignore[assignment]
    theta2 = p[0] * p[0] + p[1] * p[1] + p[2] * p[2]
    a, b = _jl_coefficients(theta2)
    p_d = _cross(p, pdot)
    pp_d = _cross(p, p_d)
    p_dd = _cross(p, pdd)
    pp_dd = _cross(p, p_dd)
    omega = [pdot[i] + a * p_d[i] + b * pp_d[i] for i in range(3)]
    jl_dd = [pdd[i] + a * p_dd[i] + b * pp_dd[i] for i in range(3)]
    # (d/dt J_l) phi_dot = (a'/theta) pd phi x v + (b'/theta) pd phi x (phi x v)
    #   + b phid x (phi x v), v = phi_dot: the terms a phid x v and b phi x (phid x v) of
    #   left_jacobian_rate vanish for v = phi_dot.
    _, rb, da, db = _jl_rate_coefficients(theta2)
    pd = p[0] * pdot[0] + p[1] * pdot[1] + p[2] * pdot[2]
    d_p_d = _cross(pdot, p_d)
    alpha = [jl_dd[i] + da * pd * p_d[i] + db * pd * pp_d[i] + rb * d_p_d[i] for i in range(3)]
    return np.array(omega), np.array(alpha)


def _unwrap_rotvecs(phi: FloatArray, order: IntArray) -> FloatArray:
    """Make rotation vectors continuous (add 2 pi k along the axis) visiting ``order``.

    The log map returns angles in [0, pi]; a body turning through 180 degrees relative to
    the reference would jump from +pi to -pi. Each rotation vector is replaced by the
    equivalent one (phi (1 + 2 pi k / |phi|)) nearest its predecessor.
    """
    out = phi.copy()
    prev = out[order[0]]
    for i in order[1:]:
        theta = np.linalg.norm(out[i])
        if theta > 1e-12:
            axis = out[i] / theta
            cands = [axis * (theta + 2.0 * np.pi * k) for k in (-1, 0, 1)]
            out[i] = min(cands, key=lambda c: float(np.sum((c - prev) ** 2)))
        prev = out[i]
    return out


def _check_options(window_s: float, degree: int, mode: str) -> None:
    if mode not in MODES:
        raise InputError(f"mode must be one of {MODES}, got {mode!r}")
    if degree not in (2, 3):
        raise InputError(f"degree must be 2 or 3 (a local polynomial that has an "
                         f"acceleration), got {degree!r}")
    if not (np.isfinite(window_s) and window_s > 0):
        raise InputError(f"window_s must be a positive number of seconds, got {window_s!r}")


def _log_batch(M: FloatArray) -> FloatArray:
    """(n, 3) rotation vectors of (n, 3, 3) rotations (SO(3) log map).

    Closed form theta / (2 sin theta) vex(M - M^T), with its series near 0; the rare
    rotations within 1e-3 rad of 180 degrees (where the closed form loses digits) go to
    scipy. Written out because scipy's validating conversion dominated the per-frame cost
    of the tracker's kinematics.
    """
    tr = M[:, 0, 0] + M[:, 1, 1] + M[:, 2, 2]
    theta = np.arccos(np.clip(0.5 * (tr - 1.0), -1.0, 1.0))
    # vex(M - M^T) by one fancy index (saves a stack of three differences).
    v = (M - M.transpose(0, 2, 1))[:, _VEX_ROWS, _VEX_COLS]
    small = theta < 1e-4
    # sin(theta) replaced by 1 where the series is used: no 0 / 0, so no np.errstate
    # context (which cost as much as the arithmetic here).
    k = np.where(small, 0.5 + theta**2 / 12.0,
                 theta / (2.0 * np.where(small, 1.0, np.sin(theta))))
    phi = v * k[:, None]
    near_pi = theta > np.pi - 1e-3
    if near_pi.any():
        phi[near_pi] = Rotation.from_matrix(M[near_pi]).as_rotvec()
    return phi


#: Index of vex(S) = [S21, S02, S10] in a (3, 3) matrix.
_VEX_ROWS, _VEX_COLS = np.array([2, 0, 1]), np.array([1, 2, 0])


@lru_cache(maxsize=64)
def _design(tau_bytes: bytes, degree: int) -> tuple[FloatArray, float, float, FloatArray]:
    """Least-squares operator of the window's polynomial fit, cached per stamp pattern.

    The design matrix V_ij = (tau_i / h)^j depends only on the time offsets tau (s) of
    the window's stamps from the query, which repeat frame after frame at a steady frame
    rate: caching saves building V and its SVD (lstsq) per body and frame. Returns
    (V^+, h, ratio, g): the pseudo-inverse (degree + 1, n), the scale h = max |tau|, the
    ratio of the smallest to the largest singular value of V and g = diag((V^T V)^-1)
    (degree + 1,), the coefficient variances per unit residual variance.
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
        t_s: (n,) sample times (s). Rs: (B, n, 3, 3) orientations. ts: (B, n, 3) positions.
        t_query_s: time of the estimate (s). degree, min_samples: as the estimator.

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
    phi = _log_batch((Rs @ R_ref[:, None].transpose(0, 1, 3, 2)).reshape(-1, 3, 3)
                     ).reshape(B, n, 3)
    far = np.max(np.einsum("bij,bij->bi", phi, phi), axis=1) > (0.75 * np.pi) ** 2
    for k in np.flatnonzero(far):  # rare: > 135 deg from the reference
        phi[k] = _unwrap_rotvecs(phi[k], np.arange(ref, n))
        phi[k] = _unwrap_rotvecs(phi[k], np.arange(ref, -1, -1))
    Y = np.concatenate([ts, phi], axis=2)  # (B, n, 6)
    coef = np.einsum("pn,bnk->bpk", pinv, Y)  # lstsq of V coef = Y, without its SVD
    value = coef[:, 0]
    rate = coef[:, 1] / h
    accel = 2.0 * coef[:, 2] / h**2
    R = Rotation.from_rotvec(value[:, 3:]).as_matrix() @ R_ref
    omega = np.empty((B, 3))
    alpha = np.empty((B, 3))
    for k in range(B):
        omega[k], alpha[k] = _angular_rates(value[k, 3:], rate[k, 3:], accel[k, 3:])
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
    var = np.empty((B, 6, 3))
    var[:, 0], var[:, 1] = s2[:, :3] * g[0], s2[:, 3:] * g[0]
    var[:, 2] = s2[:, :3] * g[1] / h**2 + b2[:, :3]
    var[:, 4] = s2[:, 3:] * g[1] / h**2 + b2[:, 3:]
    var[:, 3] = s2[:, :3] * 4.0 * g[2] / h**4 + c2[:, :3]
    var[:, 5] = s2[:, 3:] * 4.0 * g[2] / h**4 + c2[:, 3:]
    return (value[:, :3], R, rate[:, :3], accel[:, :3], omega, alpha, var,
            np.stack([s2, b2, c2], axis=1))


def _det3(a: FloatArray) -> float:
    """Determinant of a (3, 3) matrix by the rule of Sarrus (a third of np.linalg.det's cost)."""
    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = a.tolist()
    return a0 * (b1 * c2 - b2 * c1) - a1 * (b0 * c2 - b2 * c0) + a2 * (b0 * c1 - b1 * c0)


def _as_matrix(R_or_q: FloatArray) -> FloatArray:
    a = np.asarray(R_or_q, float)
    if a.shape == (4,):
        if not np.isfinite(a).all() or not np.linalg.norm(a) > 0:
            raise InputError(f"quaternion {a.tolist()} is not a finite non-zero (x, y, z, w)")
        return Rotation.from_quat(a).as_matrix()
    if a.shape == (3, 3):
        if not np.isfinite(a).all() or abs(_det3(a) - 1.0) > 1e-6:
            raise InputError("orientation must be a rotation matrix (det +1) or an (x, y, z, "
                             f"w) quaternion, got det {np.linalg.det(a):.6g}")
        return a
    raise InputError(f"orientation must be (3, 3) or a (4,) quaternion, got shape {a.shape}")


def _quaternion(R: FloatArray) -> FloatArray:
    """(x, y, z, w) of a rotation matrix: scipy's ``Rotation.from_matrix(R).as_quat()``.

    The same algorithm (Markley 2008: the largest of the diagonal and the trace picks the
    formula; the same sign) on Python floats, for a matrix orthonormal to 1e-13 (scipy
    then skips its orthogonalization too); any other goes to scipy. Saves ~25 us of
    scipy's validation per estimate.
    """
    m = R.tolist()
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = m
    for i in range(3):
        for j in range(i, 3):
            g = m[i][0] * m[j][0] + m[i][1] * m[j][1] + m[i][2] * m[j][2]
            if abs(g - (1.0 if i == j else 0.0)) > 1e-13:
                return Rotation.from_matrix(R).as_quat()
    tr = m00 + m11 + m22
    decision = [m00, m11, m22, tr]
    choice = decision.index(max(decision))
    if choice == 0:
        q = [1.0 - tr + 2.0 * m00, m10 + m01, m20 + m02, m21 - m12]
    elif choice == 1:
        q = [m10 + m01, 1.0 - tr + 2.0 * m11, m21 + m12, m02 - m20]
    elif choice == 2:
        q = [m20 + m02, m21 + m12, 1.0 - tr + 2.0 * m22, m10 - m01]
    else:
        q = [m21 - m12, m02 - m20, m10 - m01, 1.0 + tr]
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return np.array(q) / norm


def _continuous_quaternion(R: FloatArray, previous: FloatArray | None) -> FloatArray:
    q = _quaternion(R)
    if previous is not None and q @ previous < 0:
        q = -q
    return q


class KinematicsEstimator:
    """Sliding-window local-polynomial estimator over one body's stamped pose history.

    Args:
        window_s: window length (s); 0.2 to 0.4 s suits 30 Hz tracking of human motion.
        degree: polynomial degree (2: velocity and acceleration; 3: less bias, more noise).
        mode: ``causal`` (live, no delay) or ``centered`` (delay window_s / 2).
        min_samples: poses needed in a window (default degree + 2).
        max_gap_s: refuse an estimate when no pose lies within this time of the query
            (a lost body is reported, not extrapolated); default window_s / 4.
        max_samples: bound of the history (poses older than 4 window_s are dropped too,
            so estimates more than 3.5 window_s before the latest pose are refused).
    """

    def __init__(self, *, window_s: float = 0.25, degree: int = 2, mode: str = "causal",
                 min_samples: int | None = None, max_gap_s: float | None = None,
                 max_samples: int = 512) -> None:
        _check_options(window_s, degree, mode)
        self.window_s = float(window_s)
        self.degree = int(degree)
        self.mode = mode
        self.min_samples = degree + 2 if min_samples is None else max(int(min_samples),
                                                                      degree + 1)
        self.max_gap_s = window_s / 4.0 if max_gap_s is None else float(max_gap_s)
        self._stamps: deque[int] = deque(maxlen=max_samples)
        self._R: deque[FloatArray] = deque(maxlen=max_samples)
        self._t: deque[FloatArray] = deque(maxlen=max_samples)
        self._last_q: FloatArray | None = None

    def __len__(self) -> int:
        return len(self._stamps)

    def clear(self) -> None:
        """Forget the history (e.g. after the body was lost)."""
        self._stamps.clear()
        self._R.clear()
        self._t.clear()
        self._last_q = None

    def add(self, stamp_ns: int, R: FloatArray, t: FloatArray) -> None:
        """Append a pose: orientation as (3, 3) matrix or (x, y, z, w) quaternion, t in m.

        Raises:
            InputError: a stamp not after the previous one, or a malformed pose.
        """
        stamp_ns = int(stamp_ns)
        if self._stamps and stamp_ns <= self._stamps[-1]:
            raise InputError(f"stamp {stamp_ns} ns is not after the previous pose's "
                             f"{self._stamps[-1]} ns; add poses in time order")
        t = np.asarray(t, float).reshape(3)
        if not np.isfinite(t).all():
            raise InputError(f"position {t.tolist()} is not finite")
        self._stamps.append(stamp_ns)
        self._R.append(_as_matrix(R))
        self._t.append(t)
        # Drop history older than 4 windows (estimates are for recent times).
        horizon = stamp_ns - int(4e9 * self.window_s)
        while self._stamps[0] < horizon:
            self._stamps.popleft()
            self._R.popleft()
            self._t.popleft()

    def estimate(self, stamp_ns: int | None = None) -> BodyKinematics:
        """Estimate at ``stamp_ns``: by default the latest pose (causal) or the latest time
        whose centered window is complete (centered: latest - window_s / 2).

        Raises:
            NotEnoughSamplesError: too few poses in the window, none near the query (body
                lost), or (centered) none after the query time yet.
        """
        if not self._stamps:
            raise NotEnoughSamplesError("no poses yet")
        stamps = np.fromiter(self._stamps, np.int64, len(self._stamps))
        if stamp_ns is None:
            stamp_ns = int(stamps[-1]) - (int(5e8 * self.window_s)
                                          if self.mode == "centered" else 0)
        k = _estimate_at(stamps, self._R, self._t, int(stamp_ns), self.window_s,
                         self.degree, self.mode, self.min_samples, self.max_gap_s,
                         self._last_q)
        self._last_q = k.quaternion
        return k


def _estimate_at(stamps: IntArray, Rs: Sequence[FloatArray], ts: Sequence[FloatArray],
                 stamp_ns: int, window_s: float, degree: int, mode: str, min_samples: int,
                 max_gap_s: float, last_q: FloatArray | None) -> BodyKinematics:
    i0, i1 = _window_bounds(stamps, stamp_ns, window_s, mode, max_gap_s)
    t_s = (stamps[i0:i1] - stamp_ns).astype(float) * 1e-9
    R_win, t_win = _window(Rs, i0, i1), _window(ts, i0, i1)
    p, R, v, a, omega, alpha, var, s2 = _fit_window(t_s, R_win, t_win, 0.0, degree,
                                                    min_samples)
    return BodyKinematics(int(stamp_ns), p, R, _continuous_quaternion(R, last_q), v, a,
                          omega, alpha, i1 - i0, mode, var, s2)


def _window_bounds(stamps: IntArray, stamp_ns: int, window_s: float, mode: str,
                   max_gap_s: float) -> tuple[int, int]:
    """Rows [i0, i1) of the window of an estimate at ``stamp_ns`` (class docstring).

    Raises:
        NotEnoughSamplesError: no pose near the query, or a lopsided centered window.
    """
    w_ns = round(window_s * 1e9)
    if mode == "causal":
        lo, hi = stamp_ns - w_ns, stamp_ns
    else:
        lo, hi = stamp_ns - w_ns // 2, stamp_ns + w_ns // 2
    i0 = int(np.searchsorted(stamps, lo, "left"))
    i1 = int(np.searchsorted(stamps, hi, "right"))
    sel = stamps[i0:i1]
    if mode == "centered" and len(sel):
        # A gap on one side: that side of the window stretches to 3/4 window_s, so a
        # window straddling a short occlusion still has poses past it.
        if sel[0] > stamp_ns - w_ns // 8:
            i0 = int(np.searchsorted(stamps, stamp_ns - 3 * w_ns // 4, "left"))
        if sel[-1] < stamp_ns + w_ns // 8:
            i1 = int(np.searchsorted(stamps, stamp_ns + 3 * w_ns // 4, "right"))
        sel = stamps[i0:i1]
    if len(sel) == 0 or np.min(np.abs(sel - stamp_ns)) > max_gap_s * 1e9:
        raise NotEnoughSamplesError(
            f"no pose within {max_gap_s:.3f} s of {stamp_ns} ns (body lost or not yet "
            "seen); not extrapolating")
    if mode == "centered" and not (sel[0] <= stamp_ns - w_ns // 8
                                   and sel[-1] >= stamp_ns + w_ns // 8):
        # A lopsided "centered" fit extrapolates (larger bias); say so rather than guess.
        # A gap inside the window is fine: the fit uses the samples there are, and its
        # variances grow as the samples thin out.
        raise NotEnoughSamplesError(
            f"centered window at {stamp_ns} ns needs poses at least window_s / 8 on both "
            f"sides of it (start/end of the data, or a gap); wait {window_s / 2:.3f} s or "
            "use mode='causal'")
    return i0, i1


def estimate_many(estimators: Sequence[KinematicsEstimator], stamp_ns: int
                  ) -> list[BodyKinematics | NotEnoughSamplesError]:
    """:meth:`KinematicsEstimator.estimate` of several bodies at one stamp.

    Bodies whose windows hold the same stamps (bodies tracked in the same frames, the
    usual case) and the same options are fitted together (:func:`_fit_windows`), one
    set of array operations for all; the result is the same as one estimate per body.

    Returns:
        Per estimator, its BodyKinematics or the NotEnoughSamplesError it would raise.
    """
    out: list[BodyKinematics | NotEnoughSamplesError] = [NotEnoughSamplesError("")] * \
        len(estimators)
    groups: dict[tuple[bytes, float, int, str, int], list[tuple[int, int, int]]] = {}
    stamp_arrays = []
    for j, e in enumerate(estimators):
        stamps = np.fromiter(e._stamps, np.int64, len(e._stamps))
        stamp_arrays.append(stamps)
        if not len(stamps):
            out[j] = NotEnoughSamplesError("no poses yet")
            continue
        try:
            i0, i1 = _window_bounds(stamps, int(stamp_ns), e.window_s, e.mode, e.max_gap_s)
        except NotEnoughSamplesError as err:
            out[j] = err
            continue
        key = (stamps[i0:i1].tobytes(), e.window_s, e.degree, e.mode, e.min_samples)
        groups.setdefault(key, []).append((j, i0, i1))
    for (_, _, degree, mode, min_samples), members in groups.items():
        j0, i0, i1 = members[0]
        t_s = (stamp_arrays[j0][i0:i1] - int(stamp_ns)).astype(float) * 1e-9
        Rs = np.stack([_window(estimators[j]._R, a, b) for j, a, b in members])
        ts = np.stack([_window(estimators[j]._t, a, b) for j, a, b in members])
        try:
            fits = _fit_windows(t_s, Rs, ts, 0.0, degree, min_samples)
        except NotEnoughSamplesError as err:
            for j, _, _ in members:
                out[j] = err
            continue
        for m, (j, a, b) in enumerate(members):
            e = estimators[j]
            p, R, v, acc, omega, alpha, var, s2 = (f[m] for f in fits)
            k = BodyKinematics(int(stamp_ns), p, R, _continuous_quaternion(R, e._last_q), v,
                               acc, omega, alpha, b - a, mode, var, s2)
            e._last_q = k.quaternion
            out[j] = k
    return out


def _window(items: Sequence[FloatArray], i0: int, i1: int) -> FloatArray:
    """items[i0:i1] stacked: a slice of an array (trajectory), or the estimator's deque read
    once from its start (islice; indexing a deque element by element costs more)."""
    if isinstance(items, np.ndarray):
        return items[i0:i1]
    return np.array(list(islice(items, i0, i1)))


def estimate_trajectory(stamps_ns: Sequence[int] | IntArray, Rs: FloatArray, ts: FloatArray,
                        *, window_s: float = 0.25, degree: int = 2, mode: str = "centered",
                        query_stamps_ns: Sequence[int] | IntArray | None = None,
                        min_samples: int | None = None,
                        max_gap_s: float | None = None) -> KinematicsTrajectory:
    """Offline kinematics of a whole pose history (the same fit as the estimator).

    Args:
        stamps_ns: (N,) strictly increasing stamps (ns).
        Rs: (N, 3, 3) orientations (body to world) or (N, 4) quaternions (x, y, z, w).
        ts: (N, 3) positions (m).
        window_s, degree, mode, min_samples, max_gap_s: as :class:`KinematicsEstimator`.
        query_stamps_ns: where to estimate (default: at every pose's stamp).

    Returns:
        KinematicsTrajectory; query stamps without an estimate are listed in ``skipped``
        with the reason.
    """
    _check_options(window_s, degree, mode)
    stamps = np.asarray(stamps_ns, np.int64).reshape(-1)
    Rs = np.asarray(Rs, float)
    ts = np.asarray(ts, float).reshape(-1, 3)
    if Rs.ndim == 2 and Rs.shape[1] == 4:
        Rs = Rotation.from_quat(Rs).as_matrix()
    if len(Rs) != len(stamps) or len(ts) != len(stamps) or Rs.shape[1:] != (3, 3):
        raise InputError(f"need as many rotations (N, 3, 3) and positions (N, 3) as stamps "
                         f"({len(stamps)}), got {Rs.shape} and {ts.shape}")
    if np.any(np.diff(stamps) <= 0):
        raise InputError("stamps_ns must be strictly increasing; sort the poses and drop "
                         "duplicates")
    queries = stamps if query_stamps_ns is None else np.asarray(query_stamps_ns, np.int64)
    min_samples = degree + 2 if min_samples is None else max(int(min_samples), degree + 1)
    max_gap_s = window_s / 4.0 if max_gap_s is None else float(max_gap_s)
    out: list[BodyKinematics] = []
    skipped: list[tuple[int, str]] = []
    last_q = None
    for q in queries:
        try:
            k = _estimate_at(stamps, Rs, ts, int(q), window_s, degree, mode, min_samples,
                             max_gap_s, last_q)
        except NotEnoughSamplesError as err:
            skipped.append((int(q), str(err)))
            continue
        last_q = k.quaternion
        out.append(k)

    def col(name: str, shape: tuple[int, ...]) -> FloatArray:
        return np.array([getattr(k, name) for k in out]).reshape(len(out), *shape)

    out_stamps = np.array([k.stamp_ns for k in out], np.int64)
    return KinematicsTrajectory(
        out_stamps, col("position", (3,)), col("R", (3, 3)),
        col("quaternion", (4,)), col("velocity", (3,)), col("acceleration", (3,)),
        col("angular_velocity", (3,)), col("angular_acceleration", (3,)),
        np.array([k.n_samples for k in out], np.int64), tuple(skipped),
        _pooled_variances(out_stamps, col("variances", (6, 3)),
                          col("residual_variances", (3, 6)), window_s))


def _pooled_variances(stamps: IntArray, var: FloatArray, s2: FloatArray,
                      window_s: float) -> FloatArray:
    """Per estimate, the variances with the residual variance pooled over +- window_s.

    Each window's residual variance s2 has only n - degree - 1 degrees of freedom; the
    noise level changes slowly along a trajectory, so the mean s2 of the estimates within
    one window of each replaces its own: var * mean(s2) / s2 (var = s2 x the estimate's
    design factor, which stays its own).

    Args:
        stamps: (M,) estimate stamps (ns). var: (M, 6, 3). s2: (M, 2, 6) residual
            variances and rate biases (:attr:`BodyKinematics.residual_variances`); the
            bias terms stay each estimate's own.
    """
    if not len(stamps):
        return var
    s2, b2, c2 = s2[:, 0], s2[:, 1], s2[:, 2]
    var = var.copy()
    var[:, 2] -= b2[:, :3]  # the bias terms are the window's own, not pooled
    var[:, 4] -= b2[:, 3:]
    var[:, 3] -= c2[:, :3]
    var[:, 5] -= c2[:, 3:]
    w = round(window_s * 1e9)
    lo = np.searchsorted(stamps, stamps - w, "left")
    hi = np.searchsorted(stamps, stamps + w, "right")
    finite = np.isfinite(s2) & (s2 > 0)
    csum = np.concatenate([np.zeros((1, 6)), np.cumsum(np.where(finite, s2, 0.0), axis=0)])
    ccnt = np.concatenate([np.zeros((1, 6)), np.cumsum(finite, axis=0)])
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = (csum[hi] - csum[lo]) / (ccnt[hi] - ccnt[lo]) / s2  # (M, 6)
    scale = np.where(np.isfinite(scale), scale, 1.0)
    out = var.copy()
    out[:, (0, 2, 3)] *= scale[:, None, :3]
    out[:, (1, 4, 5)] *= scale[:, None, 3:]
    out[:, 2] += b2[:, :3]
    out[:, 4] += b2[:, 3:]
    out[:, 3] += c2[:, :3]
    out[:, 5] += c2[:, 3:]
    return out


__all__ = [
    "MODES",
    "BodyKinematics",
    "KinematicsEstimator",
    "KinematicsTrajectory",
    "estimate_many",
    "estimate_trajectory",
    "left_jacobian",
    "left_jacobian_rate",
]
