"""SO(3) helpers of the kinematics (METHODS.md section 7).

The left Jacobian's rate, angular rates from rotation-vector derivatives, continuous
rotation vectors and quaternions, as compiled kernels for the window fit's
(:mod:`calib_ros.tracking.local_poly`; the exp and log maps and quaternions of one matrix
on floats are :mod:`calib_ros.core.rotation`'s kernels).

J_l(phi) = I + a(theta) phi^ + b(theta) phi^2, a = (1 - cos theta) / theta^2,
b = (theta - sin theta) / theta^3 (hand-written: scipy has no SO(3) Jacobians);
omega = J_l(phi) phi_dot and alpha = J_l(phi) phi_ddot + (d/dt J_l(phi)) phi_dot (world
frame, R_dot R^T = omega^).

The kernels are hand-written loops on floats, compiled by numba: they serve the window fit,
where numpy's per-call cost on a frame's few rows exceeds the arithmetic many times.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from calib_ros.core.errors import InputError
from calib_ros.core.rotation import (
    left_jacobian,
    quaternion_to_matrix,
    skew,
)
from calib_ros.core.rotation_kernels import _F9

FloatArray = NDArray[np.float64]



@njit("UniTuple(float64, 2)(float64)", cache=True, nogil=True, error_model="numpy")
def _jl_coefficients_kernel(theta2: float) -> tuple[float, float]:
    """a(theta), b(theta) of J_l = I + a phi^ + b phi^2 (series below theta^2 = 1e-6).

    :func:`calib_ros.core.rotation.left_jacobian_coefficients` compiled, for the angular
    rates kernel (a compiled kernel cannot call the Python one).
    """
    if theta2 < 1e-6:  # series (truncation < 1e-13 relative)
        return (0.5 - theta2 / 24.0 + theta2**2 / 720.0,
                1.0 / 6.0 - theta2 / 120.0 + theta2**2 / 5040.0)
    theta = math.sqrt(theta2)
    return (1.0 - math.cos(theta)) / theta2, (theta - math.sin(theta)) / (theta2 * theta)


@njit("UniTuple(float64, 4)(float64)", cache=True, nogil=True, error_model="numpy")
def _jl_rate_coefficients_kernel(theta2: float) -> tuple[float, float, float, float]:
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
    a, b, da, db = _jl_rate_coefficients_kernel(float(phi @ phi))
    P = skew(phi)
    Pd = skew(phi_dot)
    pd = float(phi @ phi_dot)
    return da * pd * P + a * Pd + db * pd * (P @ P) + b * (Pd @ P + P @ Pd)


@njit(f"UniTuple(float64, 6)({_F9})", cache=True, nogil=True, error_model="numpy")
def _angular_rates_kernel(x: float, y: float, z: float, u0: float, u1: float, u2: float,
                          w0: float, w1: float, w2: float) -> tuple[float, ...]:
    """Angular rates omega = J_l(phi) phi_dot, alpha = J_l phi_ddot + J_l' phi_dot (world).

    The coefficients of :func:`left_jacobian` (a, b: series below theta^2 = 1e-6) and of
    :func:`left_jacobian_rate` (b, a'/theta, b'/theta: series below 1e-4), applied as cross
    products (phi^ v = phi x v): hand-written on floats (the window fit's bodies, a few a
    frame, where numpy's per-call cost on (n, 3) arrays exceeds the arithmetic).

    Args:
        x: phi's first component (rad).
        y: phi's second component (rad).
        z: phi's third component (rad).
        u0: phi_dot's first component (rad/s).
        u1: phi_dot's second component (rad/s).
        u2: phi_dot's third component (rad/s).
        w0: phi_ddot's first component (rad/s^2).
        w1: phi_ddot's second component (rad/s^2).
        w2: phi_ddot's third component (rad/s^2).

    Returns:
        omega (rad/s) then alpha (rad/s^2), 3 floats each.
    """
    t2 = x * x + y * y + z * z
    a, b = _jl_coefficients_kernel(t2)
    _, rb, da, db = _jl_rate_coefficients_kernel(t2)
    # c = phi x phi_dot, e = phi x c, f = phi x phi_ddot, g = phi x f
    c0, c1, c2 = y * u2 - z * u1, z * u0 - x * u2, x * u1 - y * u0
    e0, e1, e2 = y * c2 - z * c1, z * c0 - x * c2, x * c1 - y * c0
    f0, f1, f2 = y * w2 - z * w1, z * w0 - x * w2, x * w1 - y * w0
    g0, g1, g2 = y * f2 - z * f1, z * f0 - x * f2, x * f1 - y * f0
    # (d/dt J_l) phi_dot = (a'/theta) pd phi x v + (b'/theta) pd phi x (phi x v)
    #   + b phi_dot x (phi x v), v = phi_dot, pd = phi . phi_dot: the terms a phi_dot x v
    #   and b phi x (phi_dot x v) of left_jacobian_rate vanish for v = phi_dot.
    pd = x * u0 + y * u1 + z * u2
    ka, kb = da * pd, db * pd
    h0, h1, h2 = u1 * c2 - u2 * c1, u2 * c0 - u0 * c2, u0 * c1 - u1 * c0  # phi_dot x c
    return (u0 + a * c0 + b * e0, u1 + a * c1 + b * e1, u2 + a * c2 + b * e2,
            w0 + a * f0 + b * g0 + ka * c0 + kb * e0 + rb * h0,
            w1 + a * f1 + b * g1 + ka * c1 + kb * e1 + rb * h1,
            w2 + a * f2 + b * g2 + ka * c2 + kb * e2 + rb * h2)


@njit("void(float64[:, ::1], int64, int64)", cache=True, nogil=True, error_model="numpy")
def _unwrap_kernel(phi: FloatArray, first: int, last: int) -> None:
    """Make rotation vectors continuous (add 2 pi k along the axis) from row first to last.

    The log map returns angles in [0, pi]; a body turning through 180 degrees relative to
    the reference would jump from +pi to -pi. Each rotation vector of rows first + 1 ..
    last (inclusive, either direction) is replaced, in place, by the equivalent one
    (phi (1 + 2 pi k / |phi|), k = -1, 0, 1) nearest its predecessor. A loop on floats:
    a window's rows, rare (beyond 135 degrees from the reference).
    """
    step = 1 if last >= first else -1
    for i in range(first + step, last + step, step):
        x, y, z = phi[i, 0], phi[i, 1], phi[i, 2]
        theta = math.sqrt(x * x + y * y + z * z)
        if theta > 1e-12:
            best, pick = np.inf, math.nan
            for k in (-1.0, 0.0, 1.0):  # (the first nearest, as min: the first if NaN)
                s = (theta + 2.0 * np.pi * k) / theta
                d = ((x * s - phi[i - step, 0]) ** 2 + (y * s - phi[i - step, 1]) ** 2
                     + (z * s - phi[i - step, 2]) ** 2)
                if d < best or pick != pick:
                    best, pick = d, s
            phi[i, 0], phi[i, 1], phi[i, 2] = x * pick, y * pick, z * pick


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
        return quaternion_to_matrix(a)
    if a.shape == (3, 3):
        # (a non-finite entry makes the determinant NaN or infinite: the test fails too)
        if not abs(_det3(a) - 1.0) <= 1e-6:
            raise InputError("orientation must be a rotation matrix (det +1) or an (x, y, z, "
                             f"w) quaternion, got det {np.linalg.det(a):.6g}")
        return a
    raise InputError(f"orientation must be (3, 3) or a (4,) quaternion, got shape {a.shape}")


__all__ = ["left_jacobian", "left_jacobian_rate"]
