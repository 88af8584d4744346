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

The window fit is :mod:`calib_ros.tracking.local_poly`, the SO(3) helpers
:mod:`calib_ros.tracking.so3`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np
from numba import njit
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from calib_ros.core.errors import InputError, NotEnoughSamplesError
from calib_ros.tracking.local_poly import _fit_window, _fit_windows
from calib_ros.tracking.so3 import _as_matrix, left_jacobian, left_jacobian_rate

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
            acceleration, per world axis (METHODS.md eqs. 21b, 21c): the noise through
            the window fit's operators, from the poses' covariances where they were
            given (sum_i P_i^2 C_i,jj), else from the window's residual variance
            sigma_j^2 (RSS / (n - degree - 1); NaN where n = degree + 1), plus for the
            rates and accelerations their squared truncation bias (at least the
            variance of its estimate).
        residual_variances: (3, 6): row 0 those sigma_j^2 (position x, y, z in m^2,
            rotation vector x, y, z in rad^2); rows 1 and 2 the squared truncation biases
            of the rates and of the accelerations (eq. 21b: the four terms the fit
            neglects first, from a pilot fit of degree + 4 over twice the window, at
            least the variance of that estimate; 0 when the pilot samples do not
            determine it), added to the rate and acceleration variances.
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


#: BodyKinematics' field setters in field order (its slots' descriptors: :func:`_kinematics`).
_KINEMATICS_SETTERS = tuple(getattr(BodyKinematics, f.name).__set__
                            for f in fields(BodyKinematics))


def _kinematics(stamp_ns: int, position: FloatArray, R: FloatArray, quaternion: FloatArray,
                velocity: FloatArray, acceleration: FloatArray, angular_velocity: FloatArray,
                angular_acceleration: FloatArray, n_samples: int, mode: str,
                variances: FloatArray, residual_variances: FloatArray) -> BodyKinematics:
    """``BodyKinematics(...)`` (its arguments), the fields set through the slots' descriptors.

    A frozen dataclass's ``__init__`` sets each field through ``object.__setattr__``, twice
    the cost of the slots' own setters (some 1.5 us more for these twelve fields; the
    tracker's kinematics stage makes one per body and frame). The class has no
    ``__post_init__``; ``test_core_kinematics`` checks both constructions agree.
    """
    k = object.__new__(BodyKinematics)
    (set_stamp, set_position, set_R, set_quaternion, set_velocity, set_acceleration,
     set_angular_velocity, set_angular_acceleration, set_n, set_mode, set_variances,
     set_residual_variances) = _KINEMATICS_SETTERS
    set_stamp(k, stamp_ns)
    set_position(k, position)
    set_R(k, R)
    set_quaternion(k, quaternion)
    set_velocity(k, velocity)
    set_acceleration(k, acceleration)
    set_angular_velocity(k, angular_velocity)
    set_angular_acceleration(k, angular_acceleration)
    set_n(k, n_samples)
    set_mode(k, mode)
    set_variances(k, variances)
    set_residual_variances(k, residual_variances)
    return k


@dataclass(frozen=True, slots=True, eq=False)
class KinematicsTrajectory:
    """Batch estimates (:func:`estimate_trajectory`), world frame, one row per estimate.

    Attributes:
        stamps_ns: (M,) stamps of the estimates made.
        positions: (M, 3) body origins (m).
        velocities: (M, 3) m/s.
        accelerations: (M, 3) m/s^2.
        rotations: (M, 3, 3) body to world.
        quaternions: (M, 4) (x, y, z, w), sign-continuous.
        angular_velocities: (M, 3) world frame, rad/s.
        angular_accelerations: (M, 3) world frame, rad/s^2.
        n_samples: (M,) poses used per estimate.
        skipped: (stamp_ns, reason) of the query stamps where no estimate was possible.
        variances: (M, 6, 3) as :attr:`BodyKinematics.variances`: from the poses'
            covariances where they were given, else with the residual variance pooled
            over the estimates within one window of each (more degrees of freedom than
            one window gives, for the same noise level).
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


def _check_options(window_s: float, degree: int, mode: str) -> None:
    if mode not in MODES:
        raise InputError(f"mode must be one of {MODES}, got {mode!r}")
    if degree not in (2, 3):
        raise InputError(f"degree must be 2 or 3 (a local polynomial that has an "
                         f"acceleration), got {degree!r}")
    if not (np.isfinite(window_s) and window_s > 0):
        raise InputError(f"window_s must be a positive number of seconds, got {window_s!r}")




class KinematicsEstimator:
    """Sliding-window local-polynomial estimator over one body's stamped pose history.

    Args:
        window_s: window length (s); 0.2 to 0.4 s suits 30 Hz tracking of human motion.
        degree: polynomial degree (2: velocity and acceleration; 3: less bias, more noise).
        mode: ``causal`` (live, no delay) or ``centered`` (delay window_s / 2).
        min_samples: poses needed in a window (default degree + 2; the bias bound of
            METHODS.md eq. 21b needs degree + 4 poses within its pilot span besides).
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
        self._history = _History(int(max_samples))
        self._horizon_ns = int(4e9 * self.window_s)

    @property
    def _stamps(self) -> IntArray:
        """(n,) stamps of the history (ns), oldest first (a view: read, don't keep)."""
        return self._history.stamps

    @property
    def _R(self) -> FloatArray:
        """(n, 3, 3) orientations of the history (a view)."""
        return self._history.R

    @property
    def _t(self) -> FloatArray:
        """(n, 3) positions of the history (a view)."""
        return self._history.t

    def __len__(self) -> int:
        return len(self._history)

    def clear(self) -> None:
        """Forget the history (e.g. after the body was lost)."""
        self._history.clear()

    def add(self, stamp_ns: int, R: FloatArray, t: FloatArray,
            covariance: FloatArray | None = None) -> None:
        """Append a pose of the body.

        Args:
            stamp_ns: the pose's stamp (ns), after the previous one.
            R: orientation (body to world), a (3, 3) matrix or an (x, y, z, w) quaternion.
            t: (3,) position (m).
            covariance: (6, 6) the pose's covariance, position (m) then rotation (rad,
                about the world axes), as :attr:`~calib_ros.tracking.frames.BodyResult.
                covariance`; its diagonal gives the derivatives' noise variances (METHODS.md
                eq. 21c) where every pose of a fit has one, else their residual variance.

        Raises:
            InputError: a stamp not after the previous one, or a malformed pose.
        """
        t = np.asarray(t, float).reshape(3)
        if not np.isfinite(t).all():
            raise InputError(f"position {t.tolist()} is not finite")
        if covariance is not None:
            _pose_variances(covariance)  # (checked)
            covariance = np.asarray(covariance, float)
        self._append(int(stamp_ns), _as_matrix(R), t, covariance)

    def _append(self, stamp_ns: int, R: FloatArray, t: FloatArray,
                covariance: FloatArray | None = None) -> None:
        """:meth:`add` of a pose known to be valid: (3, 3) rotation, finite (3,) position.

        (The tracker's kinematics stage: its poses come from its fits; the checks of
        :meth:`add` would cost more than the append.) ``covariance``: the pose's (6, 6)
        float64 covariance (its diagonal is kept), or None.

        Raises:
            InputError: a stamp not after the previous one.
        """
        h = self._history
        last = h.last_stamp()
        if last is not None and stamp_ns <= last:
            raise InputError(f"stamp {stamp_ns} ns is not after the previous pose's "
                             f"{last} ns; add poses in time order")
        # (history older than 4 windows is dropped: estimates are for recent times)
        h.append(stamp_ns, R, t, covariance, stamp_ns - self._horizon_ns)

    def estimate(self, stamp_ns: int | None = None) -> BodyKinematics:
        """Estimate the kinematics at ``stamp_ns``.

        Args:
            stamp_ns: query time (ns); by default the latest pose (causal) or the latest
                time whose centered window is complete (centered: latest - window_s / 2).

        Returns:
            BodyKinematics at that time, world frame.

        Raises:
            NotEnoughSamplesError: too few poses in the window, none near the query (body
                lost), or (centered) none after the query time yet.
        """
        if not len(self._history):
            raise NotEnoughSamplesError("no poses yet")
        stamps = self._stamps
        if stamp_ns is None:
            stamp_ns = int(stamps[-1]) - (int(5e8 * self.window_s)
                                          if self.mode == "centered" else 0)
        h = self._history
        k = _estimate_at(stamps, self._R, self._t, int(stamp_ns), self.window_s,
                         self.degree, self.mode, self.min_samples, self.max_gap_s, h.q,
                         h.var)
        h.q[:] = k.quaternion
        return k


class _JointStorage:
    """The arrays of several bodies' histories side by side (row k: body k's).

    The estimators of :func:`joint_estimators`: while every append is one of all of them
    at once (:func:`append_all`), their histories hold the same stamps in the same columns
    (``in_step``), so the windows of all of them are one view and one set of bounds
    (:func:`estimate_many`) and one frame's poses one write per array.

    Attributes:
        st: (B, cap) stamps (ns).
        R: (B, cap, 3, 3) orientations.
        t: (B, cap, 3) positions (m).
        var: (B, cap, 6) pose variances (NaN: none given).
        q: (B, 4) each body's last estimated quaternion (NaN: none), whose sign the next
            keeps.
        members: the B estimators, row order.
        in_step: every history is as the first one (the same stamps in the same columns);
            cleared by any append or clear of one history alone.
    """

    __slots__ = ("R", "in_step", "members", "q", "st", "t", "var")

    def __init__(self, n: int, cap: int) -> None:
        self.st = np.empty((n, cap), np.int64)
        self.R = np.empty((n, cap, 3, 3))
        self.t = np.empty((n, cap, 3))
        self.var = np.empty((n, cap, 6))
        self.q = np.full((n, 4), np.nan)
        self.members: tuple[KinematicsEstimator, ...] = ()
        self.in_step = True


class _History:
    """A body's pose history in preallocated arrays: the ring buffer of the estimator.

    Appends write in place and every window is a contiguous slice (no per-frame copy of
    a deque into arrays); when the arrays are full, the kept poses move to the front once
    (capacity twice the bound: amortized one copy per pose). ``q``: the (4,) quaternion of
    the last estimate from it (NaN: none), whose sign the next keeps.
    """

    def __init__(self, max_samples: int, joint: _JointStorage | None = None,
                 row: int = 0) -> None:
        self.max_samples = max(int(max_samples), 1)
        cap = 2 * self.max_samples
        #: the joint arrays this history is row ``row`` of (:func:`joint_estimators`), or
        #: None (its own arrays)
        self.joint = joint if joint is not None and joint.st.shape[1] == cap else None
        if self.joint is not None:
            j = self.joint
            self._st, self._R, self._t, self._var = j.st[row], j.R[row], j.t[row], j.var[row]
            self.q = j.q[row]
        else:
            self._st = np.empty(cap, np.int64)
            self._R = np.empty((cap, 3, 3))
            self._t = np.empty((cap, 3))
            self._var = np.empty((cap, 6))  # pose variances (NaN: none given)
            self.q = np.full(4, np.nan)
        self._a = 0  # rows [_a, _b) hold the history
        self._b = 0

    def __len__(self) -> int:
        return self._b - self._a

    def clear(self) -> None:
        self._a = self._b = 0
        self.q[:] = np.nan
        if self.joint is not None:
            self.joint.in_step = False

    def last_stamp(self) -> int | None:
        return int(self._st[self._b - 1]) if self._b > self._a else None

    def append(self, stamp_ns: int, R: FloatArray, t: FloatArray,
               covariance: FloatArray | None, horizon_ns: int) -> None:
        """Append a pose (:func:`_append_kernel`).

        Args:
            stamp_ns: its stamp (ns), after the last one.
            R: (3, 3) float64 orientation.
            t: (3,) float64 position (m).
            covariance: (6, 6) float64 covariance (its diagonal is kept), or None.
            horizon_ns: the oldest stamp kept (ns).
        """
        if self._b == len(self._st):  # full: the kept poses to the front
            self._a = self._b - min(self._b - self._a, self.max_samples - 1)
            self.move_to_front()
        self._a, self._b = _append_kernel(
            self._st[None], self._R[None], self._t[None], self._var[None], self._a,
            self._b, stamp_ns, R[None], t[None],
            _NO_COVARIANCE if covariance is None else covariance[None], self.max_samples,
            horizon_ns)
        if self.joint is not None:
            self.joint.in_step = False

    def move_to_front(self) -> None:
        """Move the poses to rows [0, n) (the arrays' other rows are free)."""
        a, b = self._a, self._b
        if a:
            n = b - a
            self._st[:n] = self._st[a:b]
            self._R[:n] = self._R[a:b]
            self._t[:n] = self._t[a:b]
            self._var[:n] = self._var[a:b]
            self._a, self._b = 0, n

    @property
    def stamps(self) -> IntArray:
        return self._st[self._a:self._b]

    @property
    def R(self) -> FloatArray:
        return self._R[self._a:self._b]

    @property
    def t(self) -> FloatArray:
        return self._t[self._a:self._b]

    @property
    def var(self) -> FloatArray:
        return self._var[self._a:self._b]


def joint_estimators(n: int, *, window_s: float, degree: int, mode: str,
                     max_samples: int = 512) -> list[KinematicsEstimator]:
    """``n`` estimators of the same options whose histories are rows of joint arrays.

    (The tracker's kinematics stage: its bodies are mostly tracked in the same frames;
    :func:`append_all` then appends to all at once and :func:`estimate_many` fits them
    from views of the joint arrays. Each estimator still works alone.)

    Args:
        n: number of bodies.
        window_s: window length (s), as :class:`KinematicsEstimator`.
        degree: polynomial degree, as :class:`KinematicsEstimator`.
        mode: ``causal`` or ``centered``, as :class:`KinematicsEstimator`.
        max_samples: bound of each history, as :class:`KinematicsEstimator`.

    Returns:
        The estimators, row order.
    """
    out = [KinematicsEstimator(window_s=window_s, degree=degree, mode=mode,
                               max_samples=max_samples) for _ in range(n)]
    if out:
        joint = _JointStorage(n, 2 * out[0]._history.max_samples)
        joint.members = tuple(out)
        for k, e in enumerate(out):
            e._history = _History(max_samples, joint, k)
    return out


def _in_step(estimators: Sequence[KinematicsEstimator]) -> _JointStorage | None:
    """The joint storage of ``estimators`` if they are its members, in order and in step."""
    j = estimators[0]._history.joint if estimators else None
    return j if j is not None and j.in_step and tuple(estimators) == j.members else None


def append_all(estimators: Sequence[KinematicsEstimator], stamp_ns: int,
               Rs: Sequence[FloatArray], ts: Sequence[FloatArray],
               covariances: Sequence[FloatArray]) -> bool:
    """:meth:`KinematicsEstimator._append` of one pose per estimator at one stamp, at once.

    Done when the estimators are those of :func:`joint_estimators`, in their order, their
    histories in step (or holding the same stamps: they are then moved to the same
    columns, once) and the stamp after their last one: the poses are one write per array
    and the history's bounds are found once, leaving each history as its
    :meth:`~KinematicsEstimator._append` would. Otherwise nothing is done (False: the
    caller appends one by one).

    Args:
        estimators: the estimators.
        stamp_ns: the poses' stamp (ns).
        Rs: per estimator, its (3, 3) rotation.
        ts: per estimator, its finite (3,) position (m).
        covariances: per estimator, the (6, 6) covariance of its pose (its diagonal is
            kept, as :meth:`KinematicsEstimator.add`'s).

    Returns:
        Whether the poses were appended.
    """
    j = estimators[0]._history.joint if estimators else None
    if j is None or tuple(estimators) != j.members:
        return False
    hs = [e._history for e in estimators]
    h0 = hs[0]
    if not j.in_step:
        if not _line_up(hs):
            return False
        j.in_step = True
    a, b = h0._a, h0._b
    if b == len(h0._st) or (b > a and not stamp_ns > int(h0._st[b - 1])):
        return False  # (full, or time went backwards: one by one)
    # the bounds as KinematicsEstimator._append leaves them (the bound, the horizon of 4
    # windows), the same for all
    a, b = _append_kernel(j.st, j.R, j.t, j.var, a, b, stamp_ns, np.array(Rs), np.array(ts),
                          np.array(covariances), h0.max_samples,
                          stamp_ns - estimators[0]._horizon_ns)
    for h in hs:
        h._a, h._b = a, b
    return True


#: No covariance given (:func:`_append_kernel`'s: a NaN diagonal).
_NO_COVARIANCE = np.full((1, 6, 6), np.nan)


@njit("UniTuple(int64, 2)(int64[:, ::1], float64[:, :, :, ::1], float64[:, :, ::1], "
      "float64[:, :, ::1], int64, int64, int64, Array(float64, 3, 'A', readonly=True), "
      "Array(float64, 2, 'A', readonly=True), Array(float64, 3, 'A', readonly=True), int64, "
      "int64)", cache=True, nogil=True, error_model="numpy")
def _append_kernel(st: IntArray, R: FloatArray, t: FloatArray, var: FloatArray, a: int,
                   b: int, stamp_ns: int, R_new: FloatArray, t_new: FloatArray,
                   cov_new: FloatArray, max_samples: int, horizon_ns: int
                   ) -> tuple[int, int]:
    """Append one pose per history at column ``b`` of their arrays; their new bounds.

    The histories' rows [a, b) hold their poses (the same columns for all: one history,
    or the joint arrays of histories in step); the pose is written at b, the newest
    ``max_samples`` are kept (a deque's maxlen) and those stamped before ``horizon_ns``
    dropped. Loops on floats, compiled: a frame's few poses, where numpy's per-call cost
    (a write per array and a search) exceeded the work.

    Args:
        st: (B, cap) stamps (ns).
        R: (B, cap, 3, 3) orientations.
        t: (B, cap, 3) positions (m).
        var: (B, cap, 6) pose variances (the covariances' diagonals; NaN: none given).
        a: the first row held.
        b: one past the last (< cap).
        stamp_ns: the new poses' stamp (ns), after the last one.
        R_new: (B, 3, 3) their orientations.
        t_new: (B, 3) their positions (m).
        cov_new: (B, 6, 6) their covariances (NaN: none given).
        max_samples: the most poses kept.
        horizon_ns: the oldest stamp kept (ns).

    Returns:
        ``(a, b)``: the rows held after the append.
    """
    for k in range(st.shape[0]):
        st[k, b] = stamp_ns
        for i in range(3):
            t[k, b, i] = t_new[k, i]
            for j in range(3):
                R[k, b, i, j] = R_new[k, i, j]
        for i in range(6):
            var[k, b, i] = cov_new[k, i, i]
    b += 1
    a = max(a, b - max_samples)
    if st[0, a] < horizon_ns:
        a += int(np.searchsorted(st[0, a:b], horizon_ns, side="left"))
    return a, b


def _line_up(hs: list[_History]) -> bool:
    """Put histories that hold the same stamps in the same columns (True), or say they don't.

    Histories of bodies tracked in different frames (one was lost a moment) hold the same
    stamps again once the gap is older than their horizon, but in other columns; they are
    moved to the front (as a full history is), once.
    """
    raw = hs[0].stamps.tobytes()
    if any(h.stamps.tobytes() != raw for h in hs[1:]):
        return False
    a, b = hs[0]._a, hs[0]._b
    if any(h._a != a or h._b != b for h in hs[1:]):
        for h in hs:
            h.move_to_front()
    return True


def _estimate_at(stamps: IntArray, Rs: FloatArray, ts: FloatArray, stamp_ns: int,
                 window_s: float, degree: int, mode: str, min_samples: int,
                 max_gap_s: float, last_q: FloatArray | None,
                 sample_var: FloatArray | None = None) -> BodyKinematics:
    """One body's estimate at ``stamp_ns`` from its history (arrays of N poses).

    Args:
        stamps: (N,) stamps (ns), increasing.
        Rs: (N, 3, 3) orientations.
        ts: (N, 3) positions (m).
        stamp_ns: the query (ns).
        window_s: the window (s), as :class:`KinematicsEstimator`.
        degree: polynomial degree.
        mode: ``causal`` or ``centered``.
        min_samples: fewest poses of a window.
        max_gap_s: farthest pose from the query (s).
        last_q: the previous estimate's quaternion (its sign kept), or None.
        sample_var: (N, 6) the poses' variances (NaN: none), or None.

    Raises:
        NotEnoughSamplesError: as :meth:`KinematicsEstimator.estimate`.
    """
    i0, i1, j0, j1, t_s = _rows(stamps, stamp_ns, window_s, mode, max_gap_s)
    p, R, q, v, a, omega, alpha, var, s2 = _fit_window(
        t_s, Rs[j0:j1], ts[j0:j1], 0.0, degree, min_samples, (i0 - j0, i1 - j0),
        None if sample_var is None else sample_var[j0:j1], last_q)
    return _kinematics(int(stamp_ns), p, R, q, v, a, omega, alpha, i1 - i0, mode, var, s2)


def _pose_variances(covariance: FloatArray) -> FloatArray:
    """(6,) the diagonal of a (6, 6) pose covariance, checked.

    Raises:
        InputError: not a (6, 6) covariance with a finite, non-negative diagonal.
    """
    c = np.asarray(covariance, float)
    d = np.diagonal(c).copy() if c.shape == (6, 6) else None
    if d is None or not (np.isfinite(d).all() and (d >= 0).all()):
        raise InputError(f"a pose covariance must be (6, 6) with a finite, non-negative "
                         f"diagonal, got shape {c.shape}")
    return d


@njit("Tuple((int64, int64, int64, int64, int64, float64[::1]))(Array(int64, 1, 'A', "
      "readonly=True), int64, int64, boolean, float64)", cache=True, nogil=True,
      error_model="numpy")
def _rows_kernel(stamps: IntArray, stamp_ns: int, w_ns: int, centered: bool,
                 max_gap_ns: float) -> tuple[int, int, int, int, int, FloatArray]:
    """The rows of the window of an estimate at ``stamp_ns`` and of its pilot (eq. 21b).

    The window (the class docstring): [t_q - W, t_q] (causal) or [t_q - W/2, t_q + W/2]
    (centered; a side with no pose beyond W/8 of t_q stretches to 3W/4); the pilot twice
    the window: the poses within W of the query (centered) or within 2 W before it
    (causal), and at least the window's rows. Binary searches and a scan of the window,
    compiled: a frame's few bounds, where numpy's per-call cost (some eight searches and
    array operations) exceeded the work. With the pilot samples' offsets from the query.

    Args:
        stamps: (N,) the history's stamps (ns), increasing.
        stamp_ns: the query (ns).
        w_ns: the window W (ns).
        centered: the mode is ``centered`` (else causal).
        max_gap_ns: the farthest the nearest pose may be from the query (ns).

    Returns:
        ``(status, i0, i1, j0, j1, t_s)``: status 0 (rows [i0, i1) the window's, [j0, j1)
        the pilot's, t_s (j1 - j0,) their offsets from the query in seconds), 1 (no pose
        within max_gap_ns of the query) or 2 (a lopsided centered window: no pose beyond
        W/8 on one side).
    """
    none = np.empty(0)
    n = len(stamps)
    if not centered:
        i0 = int(np.searchsorted(stamps, stamp_ns - w_ns, side="left"))
        # (a query at or after the latest pose, the tracker's: every pose is before it)
        i1 = n if n and stamps[n - 1] <= stamp_ns else \
            int(np.searchsorted(stamps, stamp_ns, side="right"))
        # the window's stamps are sorted and none after the query: the nearest is the last
        if i1 == i0 or stamp_ns - stamps[i1 - 1] > max_gap_ns:
            return 1, 0, 0, 0, 0, none
        lo, hi = stamp_ns - 2 * w_ns, stamp_ns
    else:
        i0 = int(np.searchsorted(stamps, stamp_ns - w_ns // 2, side="left"))
        i1 = int(np.searchsorted(stamps, stamp_ns + w_ns // 2, side="right"))
        if i1 > i0:
            # A gap on one side: that side of the window stretches to 3/4 window_s, so a
            # window straddling a short occlusion still has poses past it.
            if stamps[i0] > stamp_ns - w_ns // 8:
                i0 = int(np.searchsorted(stamps, stamp_ns - 3 * w_ns // 4, side="left"))
            if stamps[i1 - 1] < stamp_ns + w_ns // 8:
                i1 = int(np.searchsorted(stamps, stamp_ns + 3 * w_ns // 4, side="right"))
        if i1 == i0:
            return 1, 0, 0, 0, 0, none
        nearest = abs(stamps[i0] - stamp_ns)
        for i in range(i0 + 1, i1):
            nearest = min(nearest, abs(stamps[i] - stamp_ns))
        if nearest > max_gap_ns:
            return 1, 0, 0, 0, 0, none
        if not (stamps[i0] <= stamp_ns - w_ns // 8 and stamps[i1 - 1] >= stamp_ns + w_ns // 8):
            return 2, 0, 0, 0, 0, none
        lo, hi = stamp_ns - w_ns, stamp_ns + w_ns
    j0 = min(i0, int(np.searchsorted(stamps, lo, side="left")))
    j1 = max(i1, int(np.searchsorted(stamps, hi, side="right")))
    t_s = np.empty(j1 - j0)
    for i in range(j0, j1):
        t_s[i - j0] = (stamps[i] - stamp_ns) * 1e-9
    return 0, i0, i1, j0, j1, t_s


def _rows(stamps: IntArray, stamp_ns: int, window_s: float, mode: str, max_gap_s: float
          ) -> tuple[int, int, int, int, FloatArray]:
    """``(i0, i1, j0, j1, t_s)``: the window's and the pilot's rows, the pilot's offsets (s).

    (:func:`_rows_kernel`.)

    Raises:
        NotEnoughSamplesError: no pose near the query, or a lopsided centered window.
    """
    status, i0, i1, j0, j1, t_s = _rows_kernel(stamps, stamp_ns, round(window_s * 1e9),
                                               mode == "centered", max_gap_s * 1e9)
    if status == 1:
        raise NotEnoughSamplesError(
            f"no pose within {max_gap_s:.3f} s of {stamp_ns} ns (body lost or not yet seen); "
            "not extrapolating")
    if status == 2:
        # A lopsided "centered" fit extrapolates (larger bias); say so rather than guess.
        # A gap inside the window is fine: the fit uses the samples there are, and its
        # variances grow as the samples thin out.
        raise NotEnoughSamplesError(
            f"centered window at {stamp_ns} ns needs poses at least window_s / 8 on both "
            f"sides of it (start/end of the data, or a gap); wait {window_s / 2:.3f} s or "
            "use mode='causal'")
    return i0, i1, j0, j1, t_s


def estimate_many(estimators: Sequence[KinematicsEstimator], stamp_ns: int
                  ) -> list[BodyKinematics | NotEnoughSamplesError]:
    """:meth:`KinematicsEstimator.estimate` of several bodies at one stamp.

    Bodies whose windows hold the same stamps (bodies tracked in the same frames, the
    usual case) and the same options are fitted together (:func:`_fit_windows`), one
    kernel call for all; the result is the same as one estimate per body.
    The estimators of :func:`joint_estimators` in step (:func:`append_all`) are one such
    group found without looking at the bodies one by one: one set of bounds, and their
    windows views of the joint arrays.

    Args:
        estimators: the bodies' estimators.
        stamp_ns: the query time of every estimate (ns).

    Returns:
        Per estimator, its BodyKinematics or the NotEnoughSamplesError it would raise.
    """
    stamp_ns = int(stamp_ns)
    j = _in_step(estimators)
    if j is not None:
        return _estimate_in_step(estimators, j, stamp_ns)
    out: list[BodyKinematics | NotEnoughSamplesError] = [NotEnoughSamplesError("")] * \
        len(estimators)
    groups: dict[tuple[bytes, int, int, float, int, str, int],
                 tuple[FloatArray, list[tuple[int, int, int]]]] = {}
    # The bounds are a function of the stamps and the options: an estimator whose history
    # holds the same stamps as the previous one's (bodies tracked in the same frames) takes
    # its bounds (one comparison of bytes instead of the searches).
    prev: tuple[bytes, tuple[float, str, float, int, int],
                tuple[int, int, int, int, FloatArray] | NotEnoughSamplesError] | None = None
    for k, e in enumerate(estimators):
        stamps = e._history.stamps
        if not len(stamps):
            out[k] = NotEnoughSamplesError("no poses yet")
            continue
        raw = stamps.tobytes()
        opts = (e.window_s, e.mode, e.max_gap_s, e.degree, e.min_samples)
        if prev is not None and prev[0] == raw and prev[1] == opts:
            bounds = prev[2]
        else:
            bounds = _bounds(stamps, stamp_ns, e)
            prev = (raw, opts, bounds)
        if isinstance(bounds, NotEnoughSamplesError):
            out[k] = bounds
            continue
        i0, i1, p0, p1, t_s = bounds
        key = (raw[8 * p0:8 * p1], i0 - p0, i1 - p0, e.window_s, e.degree, e.mode,
               e.min_samples)
        groups.setdefault(key, (t_s, []))[1].append((k, p0, p1))
    # (a group's options are its first estimator's: the key holds them; its pilot's offsets
    # its first member's)
    for (_, a0, a1, *_), (t_s, members) in groups.items():
        # (np.array of the equal-shaped windows: np.stack's checks cost more)
        Rs = np.array([estimators[k]._R[a:b] for k, a, b in members])
        ts = np.array([estimators[k]._t[a:b] for k, a, b in members])
        var = np.array([estimators[k]._history.var[a:b] for k, a, b in members])
        group = [estimators[k] for k, _, _ in members]
        previous = np.array([e._history.q for e in group])
        kins = _fitted(group, t_s, Rs, ts, var, (a0, a1), stamp_ns, previous)
        for (k, _, _), kin, q in zip(members, kins, previous, strict=True):
            out[k] = kin
            estimators[k]._history.q[:] = q
    return out


def _bounds(stamps: IntArray, stamp_ns: int, e: KinematicsEstimator
            ) -> tuple[int, int, int, int, FloatArray] | NotEnoughSamplesError:
    """:func:`_rows` of an estimator's options, or why there are none."""
    try:
        return _rows(stamps, stamp_ns, e.window_s, e.mode, e.max_gap_s)
    except NotEnoughSamplesError as err:
        return err


def _estimate_in_step(estimators: Sequence[KinematicsEstimator], j: _JointStorage,
                      stamp_ns: int) -> list[BodyKinematics | NotEnoughSamplesError]:
    """:func:`estimate_many` of the members of ``j`` in step: one fit from views of ``j``."""
    e0 = estimators[0]
    h0 = e0._history
    stamps = h0.stamps
    if not len(stamps):
        return [NotEnoughSamplesError("no poses yet") for _ in estimators]
    bounds = _bounds(stamps, stamp_ns, e0)
    if isinstance(bounds, NotEnoughSamplesError):
        return [bounds] * len(estimators)
    i0, i1, p0, p1, t_s = bounds
    c0, c1 = h0._a + p0, h0._a + p1
    return _fitted(estimators, t_s, j.R[:, c0:c1], j.t[:, c0:c1], j.var[:, c0:c1],
                   (i0 - p0, i1 - p0), stamp_ns, j.q)


def _fitted(estimators: Sequence[KinematicsEstimator], t_s: FloatArray, Rs: FloatArray,
            ts: FloatArray, var: FloatArray, span: tuple[int, int], stamp_ns: int,
            previous: FloatArray) -> list[BodyKinematics | NotEnoughSamplesError]:
    """The window fits of bodies on the same stamps (:func:`_fit_windows`) as their results.

    Args:
        estimators: the bodies' estimators (their options are the first one's).
        t_s: (N,) the pilot samples' offsets from the query (s).
        Rs: (B, N, 3, 3) orientations.
        ts: (B, N, 3) positions (m).
        var: (B, N, 6) pose variances (NaN: none given).
        span: the window's rows among the N.
        stamp_ns: the query (ns).
        previous: (B, 4) the bodies' last quaternions (NaN: none), whose signs the new
            ones keep; updated in place to the new ones.

    Returns:
        Per body, its BodyKinematics, or the error.
    """
    e0 = estimators[0]
    try:
        fits = _fit_windows(t_s, Rs, ts, 0.0, e0.degree, e0.min_samples, span, var, previous)
    except NotEnoughSamplesError as err:
        return [err] * len(estimators)
    previous[:] = fits[2]
    n, mode = span[1] - span[0], e0.mode
    # (the rows of the fit's arrays by iteration: cheaper than indexing each; zip not strict:
    # its check of the arrays' ends, one StopIteration each, doubles its cost)
    return [_kinematics(stamp_ns, p, R, q, v, acc, omega, alpha, n, mode, var_k, s2)
            for p, R, q, v, acc, omega, alpha, var_k, s2 in zip(*fits, strict=False)]


def estimate_trajectory(stamps_ns: Sequence[int] | IntArray, Rs: FloatArray, ts: FloatArray,
                        *, window_s: float = 0.25, degree: int = 2, mode: str = "centered",
                        query_stamps_ns: Sequence[int] | IntArray | None = None,
                        min_samples: int | None = None,
                        max_gap_s: float | None = None,
                        covariances: FloatArray | None = None) -> KinematicsTrajectory:
    """Offline kinematics of a whole pose history (the same fit as the estimator).

    Args:
        stamps_ns: (N,) strictly increasing stamps (ns).
        Rs: (N, 3, 3) orientations (body to world) or (N, 4) quaternions (x, y, z, w).
        ts: (N, 3) positions (m).
        window_s: window length (s), as :class:`KinematicsEstimator`.
        degree: polynomial degree, as :class:`KinematicsEstimator`.
        mode: ``"causal"`` or ``"centered"``, as :class:`KinematicsEstimator`.
        min_samples: fewest samples of a fit (default degree + 2), as the estimator's.
        max_gap_s: largest gap between samples (s; default window_s / 4), as the
            estimator's.
        query_stamps_ns: where to estimate (default: at every pose's stamp).
        covariances: (N, 6, 6) the poses' covariances (position in m, rotation in rad
            about the world axes, as :attr:`~calib_ros.tracking.frames.BodyResult.
            covariance`): the derivatives' noise variances from them (METHODS.md eq. 21c);
            None: from the windows' pooled residual variances.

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
    sample_var = None
    if covariances is not None:
        C = np.asarray(covariances, float)
        if C.shape != (len(stamps), 6, 6):
            raise InputError(f"need one (6, 6) covariance per pose ({len(stamps)}), got "
                             f"{C.shape}")
        sample_var = np.array([_pose_variances(c) for c in C]).reshape(-1, 6)
    queries = stamps if query_stamps_ns is None else np.asarray(query_stamps_ns, np.int64)
    min_samples = degree + 2 if min_samples is None else max(int(min_samples), degree + 1)
    max_gap_s = window_s / 4.0 if max_gap_s is None else float(max_gap_s)
    out: list[BodyKinematics] = []
    skipped: list[tuple[int, str]] = []
    last_q = None
    for q in queries:
        try:
            k = _estimate_at(stamps, Rs, ts, int(q), window_s, degree, mode, min_samples,
                             max_gap_s, last_q, sample_var)
        except NotEnoughSamplesError as err:
            skipped.append((int(q), str(err)))
            continue
        last_q = k.quaternion
        out.append(k)

    def col(name: str, shape: tuple[int, ...]) -> FloatArray:
        return np.array([getattr(k, name) for k in out]).reshape(len(out), *shape)

    out_stamps = np.array([k.stamp_ns for k in out], np.int64)
    var = col("variances", (6, 3))
    if sample_var is None:  # from residual variances: pooled (the poses' own are not)
        var = _pooled_variances(out_stamps, var, col("residual_variances", (3, 6)),
                                window_s)
    return KinematicsTrajectory(
        out_stamps, col("position", (3,)), col("R", (3, 3)),
        col("quaternion", (4,)), col("velocity", (3,)), col("acceleration", (3,)),
        col("angular_velocity", (3,)), col("angular_acceleration", (3,)),
        np.array([k.n_samples for k in out], np.int64), tuple(skipped), var)


def _pooled_variances(stamps: IntArray, var: FloatArray, s2: FloatArray,
                      window_s: float) -> FloatArray:
    """Per estimate, the variances with the residual variance pooled over +- window_s.

    Each window's residual variance s2 has only n - degree - 1 degrees of freedom; the
    noise level changes slowly along a trajectory, so the mean s2 of the estimates within
    one window of each replaces its own: var * mean(s2) / s2 (var = s2 x the estimate's
    design factor, which stays its own).

    Args:
        stamps: (M,) estimate stamps (ns), increasing.
        var: (M, 6, 3) variances of the estimates (:attr:`BodyKinematics.variances`).
        s2: (M, 3, 6) residual variances and the bias terms
            (:attr:`BodyKinematics.residual_variances`); the bias terms stay each
            estimate's own.
        window_s: half-width of the pooling interval (s).

    Returns:
        (M, 6, 3) variances with the pooled residual variance.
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
