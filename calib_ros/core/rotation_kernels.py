"""Rotation maps of one vector or matrix on floats, compiled (numba) for the tracker's kernels.

The exp and log maps and Markley's quaternion of :mod:`calib_ros.core.rotation`
(METHODS.md section 4) as scalar code: the tracker's per-frame kernels (predicted starts,
the kinematics window fit) call them on a frame's few bodies, where numpy's per-call cost
exceeds the arithmetic. A module of its own so that calibration, which imports
:mod:`calib_ros.core.rotation` everywhere, never imports numba (0.3 s of start-up, and the
kernels' cache loads).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from calib_ros.core.rotation import _exp_of_floats

FloatArray = NDArray[np.float64]

#: Signatures of the kernels on floats: 3 and 9 floats (a vector, a row-major matrix).
_F3 = ", ".join(["float64"] * 3)
_F9 = ", ".join(["float64"] * 9)

#: :func:`calib_ros.core.rotation._exp_of_floats` compiled: exp(r^), row-major.
_exp_kernel = njit(f"UniTuple(float64, 9)({_F3})", cache=True, nogil=True,
                   error_model="numpy")(_exp_of_floats)


@njit(f"UniTuple(float64, 4)({_F9})", cache=True, nogil=True, error_model="numpy")
def _quaternion_kernel(m00: float, m01: float, m02: float, m10: float, m11: float,
                       m12: float, m20: float, m21: float, m22: float) -> tuple[float, ...]:
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation matrix given row-major.

    Markley's algorithm (the largest of the diagonal and the trace picks the formula), as
    :func:`calib_ros.core.rotation.matrix_to_quaternion` on an orthonormal matrix; a matrix
    that is not orthonormal gives its normalized candidate.
    """
    tr = m00 + m11 + m22
    if m00 >= m11 and m00 >= m22 and m00 >= tr:  # (the first largest, as argmax)
        q0, q1, q2, q3 = 1.0 - tr + 2.0 * m00, m10 + m01, m20 + m02, m21 - m12
    elif m11 >= m22 and m11 >= tr:
        q0, q1, q2, q3 = m10 + m01, 1.0 - tr + 2.0 * m11, m21 + m12, m02 - m20
    elif m22 >= tr:
        q0, q1, q2, q3 = m20 + m02, m21 + m12, 1.0 - tr + 2.0 * m22, m10 - m01
    else:
        q0, q1, q2, q3 = m21 - m12, m02 - m20, m10 - m01, 1.0 + tr
    norm = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    if q3 < 0:
        norm = -norm
    return q0 / norm, q1 / norm, q2 / norm, q3 / norm


@njit(f"UniTuple(float64, 3)({_F9})", cache=True, nogil=True, error_model="numpy")
def _log_kernel(f00: float, f01: float, f02: float, f10: float, f11: float, f12: float,
                f20: float, f21: float, f22: float) -> tuple[float, float, float]:
    """The rotation vector (SO(3) log, |phi| <= pi) of a rotation matrix given row-major.

    :func:`calib_ros.core.rotation.matrix_to_rotvec`'s method on floats: the closed form
    theta / (2 sin theta) vex(R - R^T) (its series below theta = 1e-4), beyond 2.5 rad
    through the unit quaternion, 2 atan2(|v|, w) v / |v|.
    """
    theta = math.acos(min(max(0.5 * (f00 + f11 + f22 - 1.0), -1.0), 1.0))
    if theta > 2.5:
        x, y, z, w = _quaternion_kernel(f00, f01, f02, f10, f11, f12, f20, f21, f22)
        s = math.sqrt(x * x + y * y + z * z)
        k = 2.0 * math.atan2(s, w) / s
        return x * k, y * k, z * k
    k = 0.5 + theta**2 / 12.0 if theta < 1e-4 else theta / (2.0 * math.sin(theta))
    return (f21 - f12) * k, (f02 - f20) * k, (f10 - f01) * k


@njit("UniTuple(float64, 3)(float64[:, ::1], float64[:, ::1])", cache=True, nogil=True,
      error_model="numpy")
def _log_of_product_kernel(Ra: FloatArray, Rb: FloatArray) -> tuple[float, float, float]:
    """log(Ra Rb^T) (rad): :func:`~calib_ros.core.rotation.matrix_to_rotvec` of one product.

    Its closed form (series below 1e-4 rad) and, beyond 2.5 rad, its unit quaternion path
    (the largest of the four diagonal candidates), written out for one matrix, for the
    tracker's per-frame kernels (its predicted starts).
    """
    f = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            f[i, j] = Ra[i, 0] * Rb[j, 0] + Ra[i, 1] * Rb[j, 1] + Ra[i, 2] * Rb[j, 2]
    return _log_kernel(f[0, 0], f[0, 1], f[0, 2], f[1, 0], f[1, 1], f[1, 2], f[2, 0], f[2, 1],
                       f[2, 2])


@njit("void(float64, float64, float64, float64[:, ::1], float64[:, ::1])", cache=True,
      nogil=True, error_model="numpy")
def _exp_times_kernel(x: float, y: float, z: float, R: FloatArray, out: FloatArray) -> None:
    """exp(r^) R into ``out`` (3, 3), r = (x, y, z) (rad) (:func:`_exp_kernel`, then R)."""
    e = _exp_kernel(x, y, z)
    for i in range(3):
        for j in range(3):
            out[i, j] = e[3 * i] * R[0, j] + e[3 * i + 1] * R[1, j] + e[3 * i + 2] * R[2, j]
