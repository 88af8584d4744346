"""Rotation parametrizations (METHODS.md section 4).

Rotation vectors, Gibbs (Rodrigues) parameters, unit quaternions, and rotation averaging.

Rotation vectors come from OpenCV's Rodrigues (one vector) and numpy (stacks, and the
inverse: see :func:`matrix_to_rotvec`), quaternions from numpy (scipy's algorithm; scipy's
``Rotation`` for matrices that are not orthonormal and the inverse). These are the one
implementation of each map: the tracker's kinematics and pose fits use them too.
Gibbs parameters are not in scipy and are written here:

    A = I + 2 / (1 + g^T g) (g~ + g~ g~)
    g = vex(A - A^T) / (1 + trace(A))      (the printed source divides by trace(A): wrong)

Gibbs parameters are singular at 180 degrees: :func:`matrix_to_gibbs` raises
rather than returning NaN or huge values.

scipy's ``Rotation`` (quaternions) is imported on first use: ``scipy.spatial.transform``
takes 0.2-0.3 s to import (``python -X importtime``: it loads ``scipy.spatial`` and
``scipy.sparse``), which every command-line verb would otherwise pay at start-up.
"""

from __future__ import annotations

import math
from functools import cache
from typing import TYPE_CHECKING

import cv2
import numpy as np
from numpy.typing import NDArray

from calib_ros.core.errors import DegenerateGeometryError

if TYPE_CHECKING:
    from scipy.spatial.transform import Rotation

FloatArray = NDArray[np.float64]

#: Beyond this rotation angle (rad) Gibbs parameters are refused (tan(theta/2) > ~1e4).
GIBBS_MAX_ANGLE_RAD = np.pi - 2e-4


@cache
def _rotation() -> type[Rotation]:
    """``scipy.spatial.transform.Rotation``, imported on the first call."""
    from scipy.spatial.transform import Rotation

    return Rotation


def skew(v: FloatArray) -> FloatArray:
    """(3, 3) skew matrix v~ with v~ w = v x w."""
    x, y, z = np.asarray(v, float)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _hat_basis() -> FloatArray:
    """(3, 9) B with (v @ B).reshape(3, 3) = v~ (the skew matrix of v) for rows v."""
    B = np.zeros((3, 3, 3))
    B[0, 2, 1], B[0, 1, 2] = 1.0, -1.0
    B[1, 0, 2], B[1, 2, 0] = 1.0, -1.0
    B[2, 1, 0], B[2, 0, 1] = 1.0, -1.0
    return B.reshape(3, 9)


#: (3, 9) basis of the skew matrices: (v @ HAT).reshape(-1, 3, 3) = v~ row by row.
HAT = _hat_basis()
HAT.setflags(write=False)


def skew_rows(v: FloatArray) -> FloatArray:
    """(N, 3, 3) skew matrices of (N, 3) vectors (:func:`skew` row by row).

    One product with the basis :data:`HAT` (exact: each entry is one vector component
    times 1 or -1, the others times 0).
    """
    out: FloatArray = (np.asarray(v, float).reshape(-1, 3) @ HAT).reshape(-1, 3, 3)
    return out


def vex(S: FloatArray) -> FloatArray:
    """Inverse of :func:`skew`: [S32, S13, S21]."""
    return np.array([S[2, 1], S[0, 2], S[1, 0]])


def rotvec_to_matrix(rotvec: FloatArray) -> FloatArray:
    """(..., 3) rotation vectors (axis * angle, rad) to (..., 3, 3) matrices (SO(3) exp).

    A single vector goes through OpenCV's Rodrigues (about 20x cheaper than scipy's
    validating constructor, which dominated small per-frame fits); a stack through
    Rodrigues' formula in its half-angle form in numpy,
    R = cos t I + (sin t / t) r~ + (2 sin^2(t / 2) / t^2) r r^T, with the series of both
    coefficients below t = 1e-4 (no cancellation; a stack of up to :data:`_FEW_ROWS` rows
    on Python floats, the same formula). scipy's ``Rotation`` is not used:
    importing it loads ``scipy.spatial`` and ``scipy.sparse``, 0.2-0.3 s that the
    calibration would pay at start-up, and its validation costs more than the tracker's
    whole kinematics fit of a frame.
    """
    r = np.asarray(rotvec, float)
    if r.shape == (3,):
        return np.asarray(cv2.Rodrigues(np.ascontiguousarray(r))[0], dtype=np.float64)
    phi = r.reshape(-1, 3)
    if len(phi) <= _FEW_ROWS:
        few = _rotvecs_to_matrices(phi.tolist())
        if few is not None:
            return np.array(few).reshape(*r.shape[:-1], 3, 3)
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
    R = (b[:, None] * phi)[:, :, None] * phi[:, None, :]
    R += ((a[:, None] * phi) @ HAT).reshape(-1, 3, 3)
    R += np.cos(theta)[:, None, None] * _EYE3
    return R.reshape(*r.shape[:-1], 3, 3)


#: Stacks of at most this many rows are mapped on Python floats: a few microseconds a
#: row against some twenty numpy calls for the stack (the tracker's few bodies a frame).
_FEW_ROWS = 8


def _exp_of_floats(x: float, y: float, z: float) -> tuple[float, ...]:
    """exp(r^) of r = (x, y, z) (rad) on floats, row-major: :func:`rotvec_to_matrix`'s formula.

    Rodrigues' formula in its half-angle form, R = cos t I + (sin t / t) r~ +
    (2 sin^2(t / 2) / t^2) r r^T, with the series of both coefficients below t = 1e-4. Plain
    Python, so that calibration imports no numba; the tracker's per-frame kernels compile
    this same function (:mod:`calib_ros.core.rotation_kernels`).
    """
    theta2 = x * x + y * y + z * z
    theta = math.sqrt(theta2)
    if theta < 1e-4:
        a, b = 1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0
    else:
        a = math.sin(theta) / theta
        half = math.sin(0.5 * theta) / theta
        b = 2.0 * half * half
    c = math.cos(theta)
    bx, by, bz, ax, ay, az = b * x, b * y, b * z, a * x, a * y, a * z
    return (bx * x + c, bx * y - az, bx * z + ay,
            by * x + az, by * y + c, by * z - ax,
            bz * x - ay, bz * y + ax, bz * z + c)


def _rotvecs_to_matrices(rows: list[list[float]]) -> list[float] | None:
    """:func:`rotvec_to_matrix`'s stack formula on Python floats, row by row.

    The numpy path's formula (its values to rounding, 1e-15: numpy's einsum may sum the
    squares in another order), for the few rows where numpy's per-call cost exceeds the
    arithmetic; the matrices' entries in one flat list, row-major (an array of a flat list
    costs a third of one of nested lists); None when a row is not finite (``math.sin``
    raises on an infinite angle: numpy then does the stack, NaN for that row as before).
    """
    out: list[float] = []
    for x, y, z in rows:
        if not math.isfinite(x * x + y * y + z * z):
            return None
        out += _exp_of_floats(x, y, z)
    return out


_EYE3 = np.eye(3)
#: Index of vex(S) = [S21, S02, S10] in a (3, 3) matrix.
_VEX_ROWS, _VEX_COLS = np.array([2, 0, 1]), np.array([1, 2, 0])


def _unit_quaternions(f: FloatArray) -> FloatArray:
    """(N, 4) unit quaternions (x, y, z, w), w >= 0, of (N, 3, 3) rotation matrices.

    Each from its largest of the four diagonal candidates (w from the trace, or x, y, z
    from a diagonal entry): accurate at every angle, 180 degrees included; a matrix that is
    not exactly orthonormal gives its normalized candidate (as scipy does).
    """
    r00, r01, r02 = f[:, 0, 0], f[:, 0, 1], f[:, 0, 2]
    r10, r11, r12 = f[:, 1, 0], f[:, 1, 1], f[:, 1, 2]
    r20, r21, r22 = f[:, 2, 0], f[:, 2, 1], f[:, 2, 2]
    tr = r00 + r11 + r22
    # (x, y, z, w) candidates, each exact; the one with the largest leading term is used
    cands = np.stack([
        np.stack([1.0 - tr + 2.0 * r00, r10 + r01, r20 + r02, r21 - r12], axis=1),
        np.stack([r01 + r10, 1.0 - tr + 2.0 * r11, r21 + r12, r02 - r20], axis=1),
        np.stack([r02 + r20, r12 + r21, 1.0 - tr + 2.0 * r22, r10 - r01], axis=1),
        np.stack([r21 - r12, r02 - r20, r10 - r01, 1.0 + tr], axis=1)], axis=1)
    choice = np.argmax(np.stack([r00, r11, r22, tr], axis=1), axis=1)
    q = cands[np.arange(len(f)), choice]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q


def matrix_to_rotvec(R: FloatArray) -> FloatArray:
    """(..., 3, 3) rotation matrices to (..., 3) rotation vectors (SO(3) log), |r| <= pi.

    The closed form theta / (2 sin theta) vex(R - R^T), theta = arccos((tr R - 1) / 2),
    with its series below theta = 1e-4 (a few ulps: the arccos' error eps / sin theta
    enters k = theta / (2 sin theta) as eps (sin - theta cos) / (theta sin^2), below 3 eps
    up to 2.5 rad; up to :data:`_FEW_ROWS` matrices on Python floats); beyond 2.5 rad
    (where it grows as 1 / sin^2) through the unit quaternion of the matrix
    (:func:`_unit_quaternions`), 2 atan2(|v|, w) v / |v|.
    Hand-written in numpy: OpenCV's Rodrigues loses precision near 180 degrees (4e-6 rad
    at pi - 3e-6, where board poses often are) and scipy's ``Rotation`` costs 0.2-0.3 s
    to import and more than the tracker's kinematics fit of a frame to validate.
    """
    M = np.asarray(R, float)
    f = M.reshape(-1, 3, 3)
    if len(f) <= _FEW_ROWS:
        few = _matrices_to_rotvecs(f.tolist())
        if few is not None:
            return np.array(few).reshape(*M.shape[:-2], 3)
    tr = f[:, 0, 0] + f[:, 1, 1] + f[:, 2, 2]
    # np.clip's value by two ufuncs (its dispatch costs more on a few rows)
    theta = np.arccos(np.minimum(np.maximum(0.5 * (tr - 1.0), -1.0), 1.0))
    v = (f - f.transpose(0, 2, 1))[:, _VEX_ROWS, _VEX_COLS]  # vex(R - R^T) (one index)
    small = theta < 1e-4
    if not small.any():  # the closed form only (np.where would pick it: the same values)
        k = theta / (2.0 * np.sin(theta))
    else:  # sin(theta) replaced by 1 where the series is used: no 0 / 0, no np.errstate
        k = np.where(small, 0.5 + theta**2 / 12.0,
                     theta / (2.0 * np.where(small, 1.0, np.sin(theta))))
    phi = v * k[:, None]
    near_pi = theta > 2.5
    if near_pi.any():
        q = _unit_quaternions(f[near_pi])
        s = np.linalg.norm(q[:, :3], axis=1)
        phi[near_pi] = q[:, :3] * (2.0 * np.arctan2(s, q[:, 3]) / s)[:, None]
    return phi.reshape(*M.shape[:-2], 3)


def _matrices_to_rotvecs(mats: list[list[list[float]]]) -> list[list[float]] | None:
    """:func:`matrix_to_rotvec`'s closed form on Python floats, matrix by matrix.

    The numpy path's closed form (its values to rounding), for the few matrices where
    numpy's per-call cost exceeds the arithmetic (:data:`_FEW_ROWS`); None when one is
    beyond 2.5 rad (the quaternion path's: numpy then does the stack).
    """
    out = []
    for (f00, f01, f02), (f10, f11, f12), (f20, f21, f22) in mats:
        theta = math.acos(min(max(0.5 * (f00 + f11 + f22 - 1.0), -1.0), 1.0))
        if theta > 2.5:
            return None
        k = 0.5 + theta**2 / 12.0 if theta < 1e-4 else theta / (2.0 * math.sin(theta))
        out.append([(f21 - f12) * k, (f02 - f20) * k, (f10 - f01) * k])
    return out


def _markley(m: list[list[float]]) -> list[float] | None:
    """Unit quaternion (x, y, z, w), w >= 0, of a (3, 3) matrix given as nested lists.

    Scipy's algorithm (Markley 2008: the largest of the diagonal and the trace picks the
    formula) on Python floats, for a matrix orthonormal to 1e-13 (scipy then skips its
    orthogonalization too); None for any other.
    """
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = m
    # the rows' Gram matrix against the identity (written out: the loops cost more)
    if (abs(m00 * m00 + m01 * m01 + m02 * m02 - 1.0) > 1e-13
            or abs(m00 * m10 + m01 * m11 + m02 * m12) > 1e-13
            or abs(m00 * m20 + m01 * m21 + m02 * m22) > 1e-13
            or abs(m10 * m10 + m11 * m11 + m12 * m12 - 1.0) > 1e-13
            or abs(m10 * m20 + m11 * m21 + m12 * m22) > 1e-13
            or abs(m20 * m20 + m21 * m21 + m22 * m22 - 1.0) > 1e-13):
        return None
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
    if q[3] < 0:
        norm = -norm
    return [v / norm for v in q]


def matrix_to_quaternion(R: FloatArray, *, near: FloatArray | None = None) -> FloatArray:
    """Rotation matrix (3, 3) to unit quaternion (x, y, z, w), w >= 0 (ROS order).

    :func:`_markley` on Python floats (saves ~25 us of scipy's validation per pose: the
    tracker's per frame); a matrix that is not orthonormal to 1e-13 goes to scipy. A stack
    (..., 3, 3) goes through :func:`_unit_quaternions`.

    Args:
        R: (3, 3) rotation matrix, or a (..., 3, 3) stack.
        near: (4,) a quaternion (one matrix only): the sign is then the one whose dot
            product with it is not negative (a continuous quaternion along a trajectory)
            instead of w >= 0.
    """
    M = np.asarray(R, float)
    if M.shape != (3, 3):
        return _unit_quaternions(M.reshape(-1, 3, 3)).reshape(*M.shape[:-2], 4)
    return np.array(_quaternion_floats(M.tolist(), None if near is None else near.tolist()))


def _quaternion_floats(m: list[list[float]], near: list[float] | None) -> list[float]:
    """:func:`matrix_to_quaternion` of one matrix given as nested lists, as 4 floats.

    (Its arithmetic, for callers that hold the matrix as floats already: a stack read
    once with ``tolist``.)

    Args:
        m: (3, 3) rotation matrix, rows as lists.
        near: (x, y, z, w) the quaternion whose sign to keep (dot product not negative),
            or None (w >= 0).
    """
    q = _markley(m)
    if q is None:
        q = _rotation().from_matrix(np.array(m)).as_quat(canonical=True).tolist()
    if near is not None:
        if q[0] * near[0] + q[1] * near[1] + q[2] * near[2] + q[3] * near[3] < 0:
            q = [-v for v in q]
    return q


def quaternion_to_matrix(q: FloatArray) -> FloatArray:
    """Unit quaternion (x, y, z, w) to rotation matrix."""
    return _rotation().from_quat(np.asarray(q, float)).as_matrix()


def gibbs_to_matrix(g: FloatArray) -> FloatArray:
    """Gibbs parameters g = tan(theta/2) e to a rotation matrix (METHODS.md 4)."""
    g = np.asarray(g, float)
    G = skew(g)
    return np.eye(3) + 2.0 / (1.0 + g @ g) * (G + G @ G)


def matrix_to_gibbs(R: FloatArray) -> FloatArray:
    """Rotation matrix to Gibbs parameters: vex(A - A^T) / (1 + trace(A)).

    Raises:
        DegenerateGeometryError: for rotations within 2e-4 rad of 180 degrees,
            where Gibbs parameters are infinite; use a rotation vector or a
            quaternion there.
    """
    R = np.asarray(R, float)
    angle = np.linalg.norm(matrix_to_rotvec(R))
    if angle > GIBBS_MAX_ANGLE_RAD:
        raise DegenerateGeometryError(
            f"rotation of {np.degrees(angle):.4f} deg is too close to 180 deg for Gibbs "
            "parameters (they are infinite there); use rotation vectors or quaternions"
        )
    return vex(R - R.T) / (1.0 + np.trace(R))


def perpendicular_axes(n: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Two unit axes completing unit vectors ``n`` to right-handed frames (x, y, n).

    x = a x n normalized, with a the y axis, or the x axis where n is within about 26 deg
    of the y axis (so the cross product never vanishes); y = n x x.

    Args:
        n: (..., 3) unit vectors.

    Returns:
        (x, y), each (..., 3).
    """
    n = np.asarray(n, float)
    a = np.where(np.abs(n[..., 1:2]) < 0.9, [0.0, 1.0, 0.0], [1.0, 0.0, 0.0])
    x = np.cross(a, n)
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    return x, np.cross(n, x)


def orthonormalize(M: FloatArray) -> FloatArray:
    """Nearest rotation matrix to M (SVD: U V^T with det = +1); (..., 3, 3) stacks too."""
    U, _, Vt = np.linalg.svd(np.asarray(M, float))
    U = U.copy()
    U[..., :, 2] *= np.sign(np.linalg.det(U @ Vt))[..., None]
    return U @ Vt


def average_rotations(Rs: FloatArray, weights: FloatArray | None = None) -> FloatArray:
    """Robust mean of (N, 3, 3) rotations: Markley's quaternion average.

    The eigenvector of the largest eigenvalue of sum_i w_i q_i q_i^T (the same as scipy's
    ``Rotation.mean``, in numpy so that the calibration does not import scipy).
    """
    q = _unit_quaternions(np.asarray(Rs, float).reshape(-1, 3, 3))
    w = np.ones(len(q)) if weights is None else np.asarray(weights, float).ravel()
    _, vecs = np.linalg.eigh((q * w[:, None]).T @ q)
    x, y, z, s = vecs[:, -1]
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * s), 2 * (x * z + y * s)],
        [2 * (x * y + z * s), 1 - 2 * (x * x + z * z), 2 * (y * z - x * s)],
        [2 * (x * z - y * s), 2 * (y * z + x * s), 1 - 2 * (x * x + y * y)]])


def average_rotations_gibbs(Rs: FloatArray) -> FloatArray:
    """Mean of rotations by averaging their Gibbs parameters (the paper's merge).

    Only meaningful for nearby rotations; :func:`average_rotations` is the robust one.
    """
    g = np.mean([matrix_to_gibbs(R) for R in Rs], axis=0)
    return gibbs_to_matrix(g)


def rotation_angle(R: FloatArray) -> float:
    """Rotation angle in radians of a rotation matrix (0..pi)."""
    return float(np.linalg.norm(matrix_to_rotvec(R)))


# SO(3)'s left Jacobian (hand-written: scipy has no SO(3) Jacobians):
# J_l(phi) = I + a(theta) phi^ + b(theta) phi^2, a = (1 - cos theta) / theta^2,
# b = (theta - sin theta) / theta^3 (METHODS.md section 7).


def left_jacobian_coefficients(theta2: float) -> tuple[float, float]:
    """a(theta), b(theta) of J_l = I + a phi^ + b phi^2 (series below theta^2 = 1e-6)."""
    if theta2 < 1e-6:  # series (truncation < 1e-13 relative)
        return (0.5 - theta2 / 24.0 + theta2**2 / 720.0,
                1.0 / 6.0 - theta2 / 120.0 + theta2**2 / 5040.0)
    theta = math.sqrt(theta2)
    return (1.0 - math.cos(theta)) / theta2, (theta - math.sin(theta)) / (theta2 * theta)


def left_jacobian(phi: FloatArray) -> FloatArray:
    """(3, 3) left Jacobian of SO(3): d/dt exp(phi^) = (J_l(phi) phi_dot)^ exp(phi^).

    Args:
        phi: (3,) rotation vector (rad).

    Returns:
        (3, 3) J_l(phi).
    """
    a, b = left_jacobian_coefficients(float(phi @ phi))
    P = skew(phi)
    return np.eye(3) + a * P + b * (P @ P)


__all__ = [
    "GIBBS_MAX_ANGLE_RAD",
    "HAT",
    "average_rotations",
    "average_rotations_gibbs",
    "gibbs_to_matrix",
    "left_jacobian",
    "left_jacobian_coefficients",
    "matrix_to_gibbs",
    "matrix_to_quaternion",
    "matrix_to_rotvec",
    "orthonormalize",
    "perpendicular_axes",
    "quaternion_to_matrix",
    "rotation_angle",
    "rotvec_to_matrix",
    "skew",
    "skew_rows",
    "vex",
]
