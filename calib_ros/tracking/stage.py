"""The kinematics stage of a tracker: one estimator per body, fitted together per frame.

Shared by :class:`~calib_ros.tracking.tracker.Tracker` and
:class:`~calib_ros.tracking.monocular.MonocularTracker` (step 5 of the tracker's module
docstring; the estimator is :mod:`calib_ros.tracking.kinematics`).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import fields

import numpy as np
from numpy.typing import NDArray

from calib_ros.core.errors import InputError, NotEnoughSamplesError
from calib_ros.tracking.frames import TRACKED, BodyResult, TrackerOptions
from calib_ros.tracking.kinematics import (
    BodyKinematics,
    append_all,
    estimate_many,
    joint_estimators,
)

FloatArray = NDArray[np.float64]

#: Frame stamps kept for the centered-mode query (covers window_s / 2 at up to 2 kHz x 1 s).
_STAMP_MEMORY = 1024


class KinematicsStage:
    """The kinematics stage of a tracker: one estimator per body and the frame stamps.

    Shared by :class:`Tracker` and :class:`~calib_ros.tracking.monocular.MonocularTracker`
    (step 5 of the module docstring).

    Args:
        n_bodies: bodies tracked.
        options: the tracker's options (window_s, degree, mode).
    """

    def __init__(self, n_bodies: int, options: TrackerOptions) -> None:
        self.options = options
        # (histories side by side: bodies tracked in the same frames are appended and
        # fitted as one, append_all and estimate_many)
        self._estimators = joint_estimators(n_bodies, window_s=options.window_s,
                                            degree=options.degree, mode=options.mode)
        self._frame_stamps: deque[int] = deque(maxlen=_STAMP_MEMORY)

    def reset(self) -> None:
        """Forget the pose histories."""
        for e in self._estimators:
            e.clear()
        self._frame_stamps.clear()

    def step(self, stamp_ns: int, fits: Sequence[BodyResult]) -> list[BodyResult]:
        """Attach the kinematics to the frame's body results.

        The bodies' fits are done together where their windows agree (``estimate_many``).

        Args:
            stamp_ns: the frame's stamp (ns).
            fits: the frame's body results, in the tracker's body order.

        Returns:
            The same results (tracker order) with their kinematics, or the reason there
            are none.
        """
        stamp_ns = int(stamp_ns)
        if self._frame_stamps and stamp_ns < self._frame_stamps[-1]:
            self._frame_stamps.clear()  # time went backwards (bag loop, clock reset)
        self._frame_stamps.append(stamp_ns)
        query = self._query_stamp(stamp_ns)
        out = list(fits)
        todo: list[int] = []
        # every body tracked, with a covariance: their poses at once where their histories
        # are in step (append_all), else one by one below
        every = _every_pose(fits)
        appended = every is not None and append_all(self._estimators, stamp_ns, *every)
        for k, r in enumerate(fits):
            if r.tracked:
                if not appended:
                    self._append(k, stamp_ns, r)
            elif self.options.mode == "causal":
                out[k] = _with_kinematics(r, None, "body lost: no kinematics (not extrapolated)")
                continue
            if query is None:
                out[k] = _with_kinematics(r, None, f"centered: no frame "
                                          f"{self.options.window_s / 2:g} s old yet")
                continue
            todo.append(k)
        if todo and query is not None:  # (todo is empty without a query)
            kins = estimate_many([self._estimators[k] for k in todo], query)
            for k, kin in zip(todo, kins, strict=True):
                out[k] = _with_kinematics(fits[k], None, str(kin)) \
                    if isinstance(kin, NotEnoughSamplesError) else \
                    _with_kinematics(fits[k], kin, "")
        return out

    def _append(self, k: int, stamp_ns: int, r: BodyResult) -> None:
        """Append body ``k``'s tracked pose to its history, alone."""
        # (a tracked result's pose: a rotation and a finite position, from a fit)
        R, t = r.pose()
        # (the covariance's diagonal: the derivatives' noise, METHODS.md eq. 21c)
        est = self._estimators[k]
        try:
            est._append(stamp_ns, R, t, r.covariance)
        except InputError:
            est.clear()  # time went backwards (bag loop, clock reset): start over
            est._append(stamp_ns, R, t, r.covariance)

    def _query_stamp(self, stamp_ns: int) -> int | None:
        """Time of this frame's kinematics, an image time.

        The frame itself (causal), or the newest frame at least window_s / 2 older
        (centered).

        Args:
            stamp_ns: the frame's stamp (ns).

        Returns:
            The query stamp (ns), or None while no frame is old enough (centered).
        """
        if self.options.mode == "causal":
            return stamp_ns
        limit = stamp_ns - int(5e8 * self.options.window_s)
        for s in reversed(self._frame_stamps):
            if s <= limit:
                return s
        return None


def _every_pose(fits: Sequence[BodyResult]
                ) -> tuple[list[FloatArray], list[FloatArray], list[FloatArray]] | None:
    """The rotations, positions and covariances of the results, if every one has them."""
    Rs, ts, covs = [], [], []
    for r in fits:
        R, t, c = r.R_world_body, r.t_world_body, r.covariance
        if r.status != TRACKED or R is None or t is None or c is None:
            return None
        Rs.append(R)
        ts.append(t)
        covs.append(c)
    return (Rs, ts, covs) if fits else None


#: BodyResult's field setters in field order (its slots' descriptors: _with_kinematics).
_RESULT_SETTERS = tuple(getattr(BodyResult, f.name).__set__ for f in fields(BodyResult))


def _with_kinematics(r: BodyResult, kin: BodyKinematics | None, reason: str) -> BodyResult:
    """A copy of ``r`` with ``kin`` as its kinematics and ``reason`` as their reason.

    (The fields set through BodyResult's slots' descriptors: a frozen dataclass's
    ``__init__`` sets each through ``object.__setattr__``, twice the cost, some 1.5 us
    more for its thirteen, once per body and frame. It has no ``__post_init__``; the
    stage's test checks the copy against the constructor's.)
    """
    out = object.__new__(BodyResult)
    (set_name, set_status, set_reason, set_R, set_t, set_covariance, set_n_points,
     set_rejected_ids, set_rms, set_chi2, set_kinematics, set_kinematics_reason,
     set_single_camera) = _RESULT_SETTERS
    set_name(out, r.name)
    set_status(out, r.status)
    set_reason(out, r.reason)
    set_R(out, r.R_world_body)
    set_t(out, r.t_world_body)
    set_covariance(out, r.covariance)
    set_n_points(out, r.n_points)
    set_rejected_ids(out, r.rejected_ids)
    set_rms(out, r.rms_m)
    set_chi2(out, r.chi2)
    set_kinematics(out, kin)
    set_kinematics_reason(out, reason)
    set_single_camera(out, r.single_camera)
    return out


__all__ = ["KinematicsStage"]
