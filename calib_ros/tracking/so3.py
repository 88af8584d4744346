"""SO(3) helpers of the kinematics (METHODS.md section 7).

The left Jacobian and its rate, angular rates from rotation-vector derivatives, the batched
log map, quaternions.

J_l(phi) = I + a(theta) phi^ + b(theta) phi^2, a = (1 - cos theta) / theta^2,
b = (theta - sin theta) / theta^3 (hand-written: scipy has no SO(3) Jacobians);
omega = J_l(phi) phi_dot and alpha = J_l(phi) phi_ddot + (d/dt J_l(phi)) phi_dot (world
frame, R_dot R^T = omega^).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from calib_ros.core.errors import InputError
from calib_ros.core.rotation import left_jacobian, left_jacobian_coefficients, skew

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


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


def left_jacobian_rate(phi: FloatArray, phi_dot: FloatArray) -> FloatArray:
    """(3, 3) d/dt J_l(phi(t)) for a given phi_dot (hand-written derivative of the closed form).

    dJ/dt = (a'/theta)(phi . phi_dot) phi^ + a phi_dot^ + (b'/theta)(phi . phi_dot) phi^2
            + b (phi_dot^ phi^ + phi^ phi_dot^),
    a'/theta = (theta sin theta - 2 (1 - cos theta)) / theta^4,
    b'/theta = (theta (1 - cos theta) - 3 (theta - sin theta)) / theta^5.

    Args:
        phi: (3,) rotation vector (rad).
        phi_dot: (3,) its time derivative (rad/s).

    Returns:
        (3, 3) dJ_l/dt (1/s).
    """
    a, b, da, db = _jl_rate_coefficients(float(phi @ phi))
    P = skew(phi)
    Pd = skew(phi_dot)
    pd = float(phi @ phi_dot)
    return da * pd * P + a * Pd + db * pd * (P @ P) + b * (Pd @ P + P @ Pd)


Vec3 = tuple[float, float, float]


def _cross(u: Vec3, v: Vec3) -> Vec3:
    return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])


def _angular_rates(phi: FloatArray, phi_d: FloatArray, phi_dd: FloatArray
                   ) -> tuple[FloatArray, FloatArray]:
    """Angular rates omega = J_l(phi) phi_dot and alpha = J_l(phi) phi_ddot + (d/dt J_l) phi_dot.

    The same coefficients as :func:`left_jacobian` and :func:`left_jacobian_rate`, applied
    as cross products (phi^ v = phi x v) on Python floats.

    Args:
        phi: (3,) rotation vector (rad).
        phi_d: (3,) its first time derivative (rad/s).
        phi_dd: (3,) its second time derivative (rad/s^2).

    Returns:
        ``(omega, alpha)``: (3,) angular velocity (rad/s) and acceleration (rad/s^2),
        world frame.
    """
    # Python floats rather than five small numpy matrices per estimate (~15 us saved on
    # the tracker's per-frame path).
    p: Vec3 = tuple(phi.tolist())
    pdot: Vec3 = tuple(phi_d.tolist())
    pdd: Vec3 = tuple(phi_dd.tolist())
    theta2 = p[0] * p[0] + p[1] * p[1] + p[2] * p[2]
    a, b = left_jacobian_coefficients(theta2)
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


def _cross_batch(u: FloatArray, v: FloatArray) -> FloatArray:
    """Row-wise u x v of (n, 3) arrays."""
    # (np.cross's axis handling costs more than this)
    return u[:, _CYC1] * v[:, _CYC2] - u[:, _CYC2] * v[:, _CYC1]


#: Cyclic index shifts of the cross product: (u x v)_i = u_{i+1} v_{i+2} - u_{i+2} v_{i+1}.
_CYC1, _CYC2 = np.array([1, 2, 0]), np.array([2, 0, 1])


def _angular_rates_batch(phi: FloatArray, phi_d: FloatArray, phi_dd: FloatArray
                         ) -> tuple[FloatArray, FloatArray]:
    """:func:`_angular_rates` of (n, 3) rows at once: (n, 3) omega and alpha.

    The same coefficients and series thresholds as :func:`left_jacobian_coefficients` and
    :func:`_jl_rate_coefficients`, as arrays: one set of array operations for all the
    bodies of a frame instead of one Python-float evaluation per body.
    """
    theta2 = np.einsum("ni,ni->n", phi, phi)
    small6, small4 = theta2 < 1e-6, theta2 < 1e-4
    a, b, rb, da, db = _rate_coefficients(theta2, small6, small4)
    # phi's shifted columns once for its four cross products
    u1, u2 = phi[:, _CYC1], phi[:, _CYC2]
    p_d = u1 * phi_d[:, _CYC2] - u2 * phi_d[:, _CYC1]
    pp_d = u1 * p_d[:, _CYC2] - u2 * p_d[:, _CYC1]
    p_dd = u1 * phi_dd[:, _CYC2] - u2 * phi_dd[:, _CYC1]
    pp_dd = u1 * p_dd[:, _CYC2] - u2 * p_dd[:, _CYC1]
    omega = phi_d + a * p_d + b * pp_d
    pd = np.einsum("ni,ni->n", phi, phi_d)
    alpha = (phi_dd + a * p_dd + b * pp_dd + (da * pd)[:, None] * p_d
             + (db * pd)[:, None] * pp_d + rb * _cross_batch(phi_d, p_d))
    return omega, alpha


def _rate_coefficients(theta2: FloatArray, small6: BoolArray, small4: BoolArray
                       ) -> tuple[FloatArray, ...]:
    """a, b (series below theta^2 = 1e-6), rb = b, a'/theta, b'/theta (below 1e-4), as arrays.

    The coefficients of :func:`_angular_rates_batch`: a, b and rb as (n, 1) columns, da and
    db as (n,). A coefficient that every row takes from its series (or every row from its
    closed form) is evaluated that way only: np.where would pick the same values.
    """
    all6, any6 = bool(small6.all()), bool(small6.any())
    all4, any4 = bool(small4.all()), bool(small4.any())
    closed: list[FloatArray] = []

    def closed_forms() -> list[FloatArray]:
        if not closed:
            t2 = np.where(small6, 1.0, theta2) if any6 else theta2  # no 0 / 0 under a series
            th = np.sqrt(t2)
            s, c = np.sin(th), np.cos(th)
            closed.extend(((1.0 - c) / t2, (th - s) / (t2 * th),
                           (th * s - 2.0 * (1.0 - c)) / (t2 * t2),
                           (th * (1.0 - c) - 3.0 * (th - s)) / (t2 * t2 * th)))
        return closed

    def pick(small: BoolArray, every: bool, some: bool, series: FloatArray | None,
             i: int) -> FloatArray:
        cl = None if every else closed_forms()[i]
        if not some:
            assert cl is not None
            return cl
        assert series is not None  # (some rows take the series: it was evaluated)
        return series if cl is None else np.where(small, series, cl)

    a_ser = 0.5 - theta2 / 24.0 + theta2**2 / 720.0 if any6 else None
    b_ser = 1.0 / 6.0 - theta2 / 120.0 + theta2**2 / 5040.0 if any4 else None
    da_ser = -1.0 / 12.0 + theta2 / 180.0 - theta2**2 / 6720.0 if any4 else None
    db_ser = -1.0 / 60.0 + theta2 / 1260.0 - theta2**2 / 60480.0 if any4 else None
    return (pick(small6, all6, any6, a_ser, 0)[:, None],
            pick(small6, all6, any6, b_ser, 1)[:, None],
            pick(small4, all4, any4, b_ser, 1)[:, None],
            pick(small4, all4, any4, da_ser, 2), pick(small4, all4, any4, db_ser, 3))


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


def _log_batch(M: FloatArray) -> FloatArray:
    """(n, 3) rotation vectors of (n, 3, 3) rotations (SO(3) log map).

    Closed form theta / (2 sin theta) vex(M - M^T), with its series near 0; the rare
    rotations within 1e-3 rad of 180 degrees (where the closed form loses digits) go to
    scipy.

    Args:
        M: (n, 3, 3) rotation matrices.

    Returns:
        (n, 3) rotation vectors (rad), |phi| <= pi.
    """
    # Written out: scipy's validating conversion dominated the per-frame cost of the
    # tracker's kinematics.
    tr = M[:, 0, 0] + M[:, 1, 1] + M[:, 2, 2]
    # np.clip's value by two ufuncs (its dispatch costs more on a few rows)
    theta = np.arccos(np.minimum(np.maximum(0.5 * (tr - 1.0), -1.0), 1.0))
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


def _exp_batch(phi: FloatArray) -> FloatArray:
    """(n, 3, 3) rotations of (n, 3) rotation vectors (SO(3) exp map, Rodrigues).

    R = cos(theta) I + (sin(theta) / theta) phi^ + (2 sin^2(theta / 2) / theta^2) phi phi^T,
    with the series of both coefficients near 0 (no cancellation: the half-angle form).

    Args:
        phi: (n, 3) rotation vectors (rad).

    Returns:
        (n, 3, 3) rotation matrices.
    """
    # Written out as _log_batch: scipy's Rotation.from_rotvec(...).as_matrix() costs more
    # than the whole rest of a frame's kinematics fit on a handful of bodies.
    phi = np.asarray(phi, float).reshape(-1, 3)
    theta2 = np.einsum("ni,ni->n", phi, phi)
    theta = np.sqrt(theta2)
    small = theta < 1e-4
    if not small.any():  # the closed forms only (np.where would pick them)
        a = np.sin(theta) / theta
        half = np.sin(0.5 * theta) / theta
        b = 2.0 * half * half
    elif small.all():  # the series only
        a = 1.0 - theta2 / 6.0
        b = 0.5 - theta2 / 24.0
    else:
        safe = np.where(small, 1.0, theta)  # no 0 / 0 (no np.errstate context either)
        a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
        half = np.sin(0.5 * safe) / safe
        b = np.where(small, 0.5 - theta2 / 24.0, 2.0 * half * half)
    R = (b[:, None, None] * phi[:, :, None]) * phi[:, None, :]
    ap = a[:, None] * phi
    c = np.cos(theta)
    R[:, 0, 0] += c
    R[:, 1, 1] += c
    R[:, 2, 2] += c
    R[:, 0, 1] -= ap[:, 2]
    R[:, 1, 0] += ap[:, 2]
    R[:, 0, 2] += ap[:, 1]
    R[:, 2, 0] -= ap[:, 1]
    R[:, 1, 2] -= ap[:, 0]
    R[:, 2, 1] += ap[:, 0]
    return R


#: Index of vex(S) = [S21, S02, S10] in a (3, 3) matrix.
_VEX_ROWS, _VEX_COLS = np.array([2, 0, 1]), np.array([1, 2, 0])


def _det3(a: FloatArray) -> float:
    """Determinant of a (3, 3) matrix by the rule of Sarrus."""
    # (a third of np.linalg.det's cost on one small matrix)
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
    then skips its orthogonalization too); any other goes to scipy.

    Args:
        R: (3, 3) rotation matrix.

    Returns:
        (4,) unit quaternion (x, y, z, w).
    """
    # Python floats: saves ~25 us of scipy's validation per estimate.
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


__all__ = ["left_jacobian", "left_jacobian_rate"]
