"""The inverse-dynamics export of one body's smoothed trajectory (METHODS.md section 7).

A multibody (Newton-Euler) code needs, per body and instant, the pose and its first and
second time derivatives, all from the same fit, in SI units. From a
:class:`~calib_ros.tracking.kinematics.KinematicsTrajectory` (the local-polynomial fit of
the pose history) this module derives:

- Euler parameters e = (e0, e1, e2, e3), scalar first, sign-continuous along the
  trajectory (never flipped to e0 >= 0), and their rates from the world-frame angular
  velocity omega and acceleration alpha (Hamilton product, e rotates body to world):

      e_dot  = 1/2 [0, omega] (x) e
      e_ddot = 1/2 [0, alpha] (x) e + 1/2 [0, omega] (x) e_dot
             = 1/2 [0, alpha] (x) e - 1/4 |omega|^2 e

- omega and alpha in the world frame and in the body frame (R^T omega, R^T alpha);
- the velocity and acceleration of a chosen body point c (body frame: the origin or the
  centre of mass), r = R c:

      v_c = v + omega x r,    a_c = a + alpha x r + omega x (omega x r)

  in the world frame and in the body frame (R^T v_c, R^T a_c);
- per-sample standard deviations: those of the fit (``KinematicsTrajectory.variances``:
  noise and truncation bias, METHODS.md eqs. 21b, 21c)
  and, for the point, v_c and a_c propagated from v, omega (a, alpha) with the
  per-axis variances taken as independent: var(omega x r)_i = sum_j (r^)_ij^2 var(omega_j)
  (the omega x (omega x r) term's uncertainty is second order and left out).

Gravity is a direction in the world frame (unit vector) given by the world frame file or
the caller; it is copied to every sample so a row of the CSV is self-contained.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calib_ros.core.errors import InputError
from calib_ros.tracking.kinematics import KinematicsTrajectory

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Names of the rows of ``KinematicsTrajectory.variances`` (and of :attr:`sigmas` keys).
SIGMA_ROWS = ("position", "rotation", "velocity", "acceleration", "angular_velocity",
              "angular_acceleration")


@dataclass(frozen=True, slots=True, eq=False)
class DynamicsExport:
    """One body's smoothed trajectory for inverse dynamics (world frame, SI units).

    Attributes:
        stamps_ns: (M,) stamps of the estimates (ns).
        positions: (M, 3) smoothed body origin (m).
        rotations: (M, 3, 3) rotations body to world.
        euler: (M, 4) Euler parameters e0..e3 (scalar first), sign-continuous.
        euler_rates: (M, 4) de/dt (1/s).
        euler_accelerations: (M, 4) d2e/dt2 (1/s^2).
        velocities: (M, 3) velocity of the body origin, world (m/s).
        accelerations: (M, 3) acceleration of the body origin, world (m/s^2).
        angular_velocities: (M, 3) angular velocity, world axes (rad/s).
        angular_accelerations: (M, 3) angular acceleration, world axes (rad/s^2).
        angular_velocities_body: (M, 3) angular velocity, body axes (rad/s).
        angular_accelerations_body: (M, 3) angular acceleration, body axes (rad/s^2).
        point_body: (3,) the chosen point in the body frame (m).
        point_positions: (M, 3) the point in the world frame (m).
        point_velocities: (M, 3) velocity of the point, world axes (m/s).
        point_accelerations: (M, 3) acceleration of the point, world axes (m/s^2).
        point_velocities_body: (M, 3) velocity of the point, body axes (m/s).
        point_accelerations_body: (M, 3) acceleration of the point, body axes (m/s^2).
        gravity: (3,) unit gravity direction in the world frame, or None if not given.
        sigmas: standard deviations (M, 3) per world axis: ``position``, ``rotation``
            (rad, about the world axes), ``velocity``, ``acceleration``,
            ``angular_velocity``, ``angular_acceleration``, ``point_velocity``,
            ``point_acceleration`` (NaN where unknown: no pose covariances and no
            residual left by the fit).
    """

    stamps_ns: IntArray
    positions: FloatArray
    rotations: FloatArray
    euler: FloatArray
    euler_rates: FloatArray
    euler_accelerations: FloatArray
    velocities: FloatArray
    accelerations: FloatArray
    angular_velocities: FloatArray
    angular_accelerations: FloatArray
    angular_velocities_body: FloatArray
    angular_accelerations_body: FloatArray
    point_body: FloatArray
    point_positions: FloatArray
    point_velocities: FloatArray
    point_accelerations: FloatArray
    point_velocities_body: FloatArray
    point_accelerations_body: FloatArray
    gravity: FloatArray | None
    sigmas: dict[str, FloatArray]

    def __len__(self) -> int:
        return len(self.stamps_ns)


def pure_product(w: FloatArray, e: FloatArray) -> FloatArray:
    """Hamilton product [0, w] (x) e, row by row.

    Args:
        w: (M, 3) vectors.
        e: (M, 4) quaternions, scalar first.

    Returns:
        (M, 4) scalar first: (-w . e_v, e0 w + w x e_v).
    """
    ev = e[:, 1:]
    return np.concatenate([-np.einsum("ij,ij->i", w, ev)[:, None],
                           e[:, :1] * w + np.cross(w, ev)], axis=1)


def euler_parameters(quaternions_xyzw: FloatArray) -> FloatArray:
    """Scalar-first Euler parameters of (x, y, z, w) quaternions, continuous in sign.

    Each row's sign is chosen nearest the previous row (continuous through 180 degrees).

    Args:
        quaternions_xyzw: (M, 4) unit quaternions (x, y, z, w).

    Returns:
        (M, 4) Euler parameters (e0, e1, e2, e3), scalar first.
    """
    q = np.asarray(quaternions_xyzw, float).reshape(-1, 4)
    e = np.concatenate([q[:, 3:], q[:, :3]], axis=1)
    for i in range(1, len(e)):
        if e[i] @ e[i - 1] < 0:
            e[i] = -e[i]
    return e


def _cross_variance(r: FloatArray, var: FloatArray) -> FloatArray:
    """(M, 3) per-axis variance of w x r for independent per-axis var(w), r exact."""
    x, y, z = r[:, 0] ** 2, r[:, 1] ** 2, r[:, 2] ** 2
    vx, vy, vz = var[:, 0], var[:, 1], var[:, 2]
    return np.stack([z * vy + y * vz, z * vx + x * vz, y * vx + x * vy], axis=1)


def _to_body_variance(R: FloatArray, var: FloatArray) -> FloatArray:
    """(M, 3) diag(R^T diag(var) R) per row."""
    return np.einsum("mji,mj->mi", R**2, var)


def dynamics_export(traj: KinematicsTrajectory, *, point_body: FloatArray | None = None,
                    gravity: FloatArray | None = None) -> DynamicsExport:
    """The export of a smoothed trajectory (module docstring).

    Args:
        traj: the kinematics of one body (world frame).
        point_body: (3,) the point whose velocity and acceleration are wanted, in the body
            frame (m); default the body origin.
        gravity: (3,) gravity direction in the world frame (normalized here), or None.

    Raises:
        InputError: a malformed point or a zero gravity vector.
    """
    c = np.zeros(3) if point_body is None else np.asarray(point_body, float).reshape(-1)
    if c.shape != (3,) or not np.isfinite(c).all():
        raise InputError(f"point_body must be 3 finite numbers (m, body frame), got {point_body!r}")
    g = None
    if gravity is not None:
        g = np.asarray(gravity, float).reshape(-1)
        if g.shape != (3,) or not np.isfinite(g).all() or not np.linalg.norm(g) > 0:
            raise InputError(f"gravity must be 3 finite numbers, not all zero (a direction "
                             f"in the world frame), got {gravity!r}")
        g = g / np.linalg.norm(g)
    R = traj.rotations
    w, al = traj.angular_velocities, traj.angular_accelerations
    e = euler_parameters(traj.quaternions)
    e_dot = 0.5 * pure_product(w, e)
    e_ddot = 0.5 * pure_product(al, e) + 0.5 * pure_product(w, e_dot)
    r = R @ c
    vc = traj.velocities + np.cross(w, r)
    ac = traj.accelerations + np.cross(al, r) + np.cross(w, np.cross(w, r))
    var = traj.variances if traj.variances is not None else np.full((len(R), 6, 3), np.nan)
    var = var.reshape(len(R), 6, 3)
    sig = {name: np.sqrt(var[:, k]) for k, name in enumerate(SIGMA_ROWS)}
    sig["point_velocity"] = np.sqrt(var[:, 2] + _cross_variance(r, var[:, 4]))
    sig["point_acceleration"] = np.sqrt(var[:, 3] + _cross_variance(r, var[:, 5]))
    Rt = R.transpose(0, 2, 1)

    def body(a: FloatArray) -> FloatArray:
        return np.einsum("mij,mj->mi", Rt, a)

    return DynamicsExport(
        traj.stamps_ns, traj.positions, R, e, e_dot, e_ddot, traj.velocities,
        traj.accelerations, w, al, body(w), body(al), c, traj.positions + r, vc, ac,
        body(vc), body(ac), g, sig)


def rate_covariance(variances: FloatArray | None, kind: str) -> FloatArray:
    """The (36,) row-major 6x6 covariance of a geometry_msgs Twist or Accel.

    Diagonal: linear then angular variances; all zeros but element 0 = -1 (the ROS
    "unknown" convention) when a variance is unknown.

    Args:
        variances: (6, 3) kinematics variances in :data:`SIGMA_ROWS` order, or None
            (unknown).
        kind: ``twist`` (velocities) or ``accel`` (accelerations).

    Returns:
        (36,) covariance, row-major.
    """
    rows = (2, 4) if kind == "twist" else (3, 5)
    d = np.full(6, np.nan) if variances is None else np.concatenate(
        [np.asarray(variances, float)[rows[0]], np.asarray(variances, float)[rows[1]]])
    if not np.isfinite(d).all():
        c = np.zeros(36)
        c[0] = -1.0
        return c
    return np.diag(d).ravel()


def body_frame_sigma(R: FloatArray, sigma_world: FloatArray) -> FloatArray:
    """(M, 3) standard deviations of a body-frame vector R^T x from per-world-axis ones.

    Args:
        R: (M, 3, 3) rotations body to world.
        sigma_world: (M, 3) standard deviations of x per world axis (independent axes).

    Returns:
        (M, 3) standard deviations per body axis, same units as ``sigma_world``.
    """
    return np.sqrt(_to_body_variance(R, np.asarray(sigma_world, float) ** 2))


__all__ = ["SIGMA_ROWS", "DynamicsExport", "body_frame_sigma", "dynamics_export",
           "euler_parameters", "pure_product", "rate_covariance"]
