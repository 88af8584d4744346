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
W/2; it needs poses at least W/4 before and after t_q, else it refuses: a lopsided fit
extrapolates like a causal one). Input orientations may be rotation matrices or
quaternions of either sign; output quaternions are kept sign-continuous (Euler parameters
for a multibody code).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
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


def _hat(v: FloatArray) -> FloatArray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def left_jacobian(phi: FloatArray) -> FloatArray:
    """(3, 3) left Jacobian of SO(3): d/dt exp(phi^) = (J_l(phi) phi_dot)^ exp(phi^)."""
    theta2 = float(phi @ phi)
    if theta2 < 1e-6:  # series (truncation < 1e-13 relative)
        a = 0.5 - theta2 / 24.0 + theta2**2 / 720.0
        b = 1.0 / 6.0 - theta2 / 120.0 + theta2**2 / 5040.0
    else:
        theta = np.sqrt(theta2)
        a = (1.0 - np.cos(theta)) / theta2
        b = (theta - np.sin(theta)) / (theta2 * theta)
    P = _hat(phi)
    return np.eye(3) + a * P + b * (P @ P)


def left_jacobian_rate(phi: FloatArray, phi_dot: FloatArray) -> FloatArray:
    """(3, 3) d/dt J_l(phi(t)) for a given phi_dot (hand-written derivative of the closed form).

    dJ/dt = (a'/theta)(phi . phi_dot) phi^ + a phi_dot^ + (b'/theta)(phi . phi_dot) phi^2
            + b (phi_dot^ phi^ + phi^ phi_dot^),
    a'/theta = (theta sin theta - 2 (1 - cos theta)) / theta^4,
    b'/theta = (theta (1 - cos theta) - 3 (theta - sin theta)) / theta^5.
    """
    theta2 = float(phi @ phi)
    if theta2 < 1e-4:  # series: the closed forms cancel catastrophically near 0
        a = 0.5 - theta2 / 24.0 + theta2**2 / 720.0
        b = 1.0 / 6.0 - theta2 / 120.0 + theta2**2 / 5040.0
        da = -1.0 / 12.0 + theta2 / 180.0 - theta2**2 / 6720.0
        db = -1.0 / 60.0 + theta2 / 1260.0 - theta2**2 / 60480.0
    else:
        theta = np.sqrt(theta2)
        s, c = np.sin(theta), np.cos(theta)
        a = (1.0 - c) / theta2
        b = (theta - s) / (theta2 * theta)
        da = (theta * s - 2.0 * (1.0 - c)) / theta2**2
        db = (theta * (1.0 - c) - 3.0 * (theta - s)) / (theta2**2 * theta)
    P = _hat(phi)
    Pd = _hat(phi_dot)
    pd = float(phi @ phi_dot)
    return da * pd * P + a * Pd + db * pd * (P @ P) + b * (Pd @ P + P @ Pd)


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
    tr = np.trace(M, axis1=1, axis2=2)
    theta = np.arccos(np.clip(0.5 * (tr - 1.0), -1.0, 1.0))
    v = np.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]],
                 axis=1)
    small = theta < 1e-4
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.where(small, 0.5 + theta**2 / 12.0, theta / (2.0 * np.sin(theta)))
    phi = v * k[:, None]
    near_pi = theta > np.pi - 1e-3
    if near_pi.any():
        phi[near_pi] = Rotation.from_matrix(M[near_pi]).as_rotvec()
    return phi


def _fit_window(t_s: FloatArray, Rs: FloatArray, ts: FloatArray, t_query_s: float,
                degree: int, min_samples: int) -> tuple[FloatArray, ...]:
    """Local polynomial fit of one window; returns position, R, v, a, omega, alpha."""
    n = len(t_s)
    if n < min_samples:
        raise NotEnoughSamplesError(
            f"{n} poses in the window, {min_samples} needed for a degree-{degree} fit; "
            "widen window_s, lower the degree, or wait for more frames")
    tau = t_s - t_query_s
    h = float(np.max(np.abs(tau)))
    if not h > 0:
        raise NotEnoughSamplesError("all poses in the window have the same stamp")
    s = tau / h
    V = s[:, None] ** np.arange(degree + 1)[None, :]
    ref = int(np.argmin(np.abs(tau)))
    R_ref = Rs[ref]
    phi = _log_batch(Rs @ R_ref.T)
    if np.max(np.linalg.norm(phi, axis=1)) > 0.75 * np.pi:  # rare: > 135 deg in a window
        phi = _unwrap_rotvecs(phi, np.arange(ref, n))
        phi = _unwrap_rotvecs(phi, np.arange(ref, -1, -1))
    Y = np.concatenate([ts, phi], axis=1)  # (n, 6)
    coef, _, rank, sv = np.linalg.lstsq(V, Y, rcond=None)
    if rank < degree + 1 or sv[-1] < 1e-6 * sv[0]:
        raise NotEnoughSamplesError(
            f"the {n} stamps in the window do not determine a degree-{degree} polynomial "
            "(too clustered); widen window_s or lower the degree")
    value = coef[0]
    rate = coef[1] / h
    accel = 2.0 * coef[2] / h**2
    phi0, phi_d, phi_dd = value[3:], rate[3:], accel[3:]
    R = cv2.Rodrigues(np.ascontiguousarray(phi0))[0] @ R_ref
    Jl = left_jacobian(phi0)
    omega = Jl @ phi_d
    alpha = Jl @ phi_dd + left_jacobian_rate(phi0, phi_d) @ phi_d
    return value[:3], R, rate[:3], accel[:3], omega, alpha


def _as_matrix(R_or_q: FloatArray) -> FloatArray:
    a = np.asarray(R_or_q, float)
    if a.shape == (4,):
        if not np.isfinite(a).all() or not np.linalg.norm(a) > 0:
            raise InputError(f"quaternion {a.tolist()} is not a finite non-zero (x, y, z, w)")
        return Rotation.from_quat(a).as_matrix()
    if a.shape == (3, 3):
        if not np.isfinite(a).all() or abs(np.linalg.det(a) - 1.0) > 1e-6:
            raise InputError("orientation must be a rotation matrix (det +1) or an (x, y, z, "
                             f"w) quaternion, got det {np.linalg.det(a):.6g}")
        return a
    raise InputError(f"orientation must be (3, 3) or a (4,) quaternion, got shape {a.shape}")


def _continuous_quaternion(R: FloatArray, previous: FloatArray | None) -> FloatArray:
    q = Rotation.from_matrix(R).as_quat()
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
    w_ns = round(window_s * 1e9)
    if mode == "causal":
        lo, hi = stamp_ns - w_ns, stamp_ns
    else:
        lo, hi = stamp_ns - w_ns // 2, stamp_ns + w_ns // 2
    i0 = int(np.searchsorted(stamps, lo, "left"))
    i1 = int(np.searchsorted(stamps, hi, "right"))
    sel = stamps[i0:i1]
    if len(sel) == 0 or np.min(np.abs(sel - stamp_ns)) > max_gap_s * 1e9:
        raise NotEnoughSamplesError(
            f"no pose within {max_gap_s:.3f} s of {stamp_ns} ns (body lost or not yet "
            "seen); not extrapolating")
    if mode == "centered" and not (sel[0] <= stamp_ns - w_ns // 4
                                   and sel[-1] >= stamp_ns + w_ns // 4):
        # A lopsided "centered" fit extrapolates (larger bias); say so rather than guess.
        raise NotEnoughSamplesError(
            f"centered window at {stamp_ns} ns needs poses at least window_s / 4 on both "
            f"sides of it (start/end of the data, or a gap); wait {window_s / 2:.3f} s or "
            "use mode='causal'")
    t_s = (sel - stamp_ns).astype(float) * 1e-9
    R_win = np.stack([Rs[i] for i in range(i0, i1)])
    t_win = np.stack([ts[i] for i in range(i0, i1)])
    p, R, v, a, omega, alpha = _fit_window(t_s, R_win, t_win, 0.0, degree, min_samples)
    return BodyKinematics(int(stamp_ns), p, R, _continuous_quaternion(R, last_q), v, a,
                          omega, alpha, len(sel), mode)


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

    return KinematicsTrajectory(
        np.array([k.stamp_ns for k in out], np.int64), col("position", (3,)), col("R", (3, 3)),
        col("quaternion", (4,)), col("velocity", (3,)), col("acceleration", (3,)),
        col("angular_velocity", (3,)), col("angular_acceleration", (3,)),
        np.array([k.n_samples for k in out], np.int64), tuple(skipped))


__all__ = [
    "MODES",
    "BodyKinematics",
    "KinematicsEstimator",
    "KinematicsTrajectory",
    "estimate_trajectory",
    "left_jacobian",
    "left_jacobian_rate",
]
