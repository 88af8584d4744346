"""The ROS-free state of the live calibrator: detect, keep views, measure progress, solve.

The node owns the ROS side (messages, threads, services); this class owns the
calibration side, so it can be tested and benchmarked without a graph. It only
composes the core: :func:`calib_ros.calibration.detection.detect`,
:class:`calib_ros.calibration.selection.ViewSelector`, :mod:`calib_ros.calibration.coverage`
and :func:`calib_ros.calibration.calibrate.calibrate_stereo`. Thread safety: one lock
guards the kept views; detection runs outside it.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from calib_ros.calibration import coverage as coverage_mod
from calib_ros.calibration.calibrate import CalibrationOptions, QualityGate, calibrate_stereo
from calib_ros.calibration.detection import DetectorOptions, detect
from calib_ros.calibration.selection import ViewSelector
from calib_ros.core.observations import Detection
from calib_ros.core.results import StereoCalibration
from calib_ros.core.targets import Target

if TYPE_CHECKING:
    from calib_ros.calibration.model_choice import ModelChoice

StereoView = tuple[Detection, Detection]


@dataclass(frozen=True, slots=True, kw_only=True)
class Progress:
    """Coverage of the kept views (ROS camera_calibration's four bars).

    Attributes:
        views: stereo views kept.
        x, y, size, skew: coverage progress per axis, 0..1 (the worse camera's).
        sharpness: median sharpness of the kept views (NaN when none), 1/px.
        ready: enough views and every axis at its threshold.
        hints: what to do next (one short sentence each).
    """

    views: int
    x: float
    y: float
    size: float
    skew: float
    sharpness: float
    ready: bool
    hints: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class FrameOutcome:
    """What one stereo frame gave.

    Attributes:
        found_left, found_right: the target was detected in that image.
        kept: the pair was kept as a view.
        reason: why it was not kept ("" when kept).
    """

    found_left: bool
    found_right: bool
    kept: bool
    reason: str = ""


_AXES = ("x", "y", "size", "skew")
_GRID = (8, 6)  # (cols, rows) of the coverage grid, as the selector's

_HINTS = {
    "x": "move the board across the whole image width",
    "y": "move the board across the whole image height",
    "size": "move the board nearer and farther",
    "skew": "tilt the board more (20-45 deg)",
}


class ViewCollector:
    """Collects stereo views and calibrates from them.

    The selector keeps every informative pair in its pool; progress is measured on
    the pool incrementally (per kept view: its (x, y, size, skew) and grid cells per
    camera, then ``Coverage.from_parts``), and a solve uses the selector's
    well-spread subset of ``max_views``.

    Args:
        target: the calibration target.
        detector: detector options.
        calibration: solver options (model, robust, quality gate).
        min_views: views needed before :attr:`Progress.ready`.
        max_views: views a solve uses at most (the selector picks which).
        max_motion_px, min_sharpness: the selector's motion and blur limits.
    """

    def __init__(self, target: Target, *, detector: DetectorOptions,
                 calibration: CalibrationOptions, min_views: int, max_views: int,
                 max_motion_px: float = 2.0, min_sharpness: float = 0.1) -> None:
        self.target = target
        self.max_motion_px = float(max_motion_px)
        self.min_sharpness = float(min_sharpness)
        self.detector = detector
        self.options = calibration
        self.min_views = int(min_views)
        self.max_views = int(max_views)
        self._lock = threading.Lock()
        #: with ``model="auto"``: the choice of the last :meth:`solve`
        self.model_choice: ModelChoice | None = None
        self.reset()

    @staticmethod
    def options_from(*, model: str, robust: bool, gate: QualityGate) -> CalibrationOptions:
        """CalibrationOptions for the node's parameters (a fisheye estimates all of k1..k4).

        ``model="auto"`` is kept as it is: :meth:`solve` chooses the model from the views
        (:func:`calib_ros.calibration.model_choice.choose_model`).
        """
        if model in ("equidistant", "auto"):
            from calib_ros.core.camera import ParameterMask

            return CalibrationOptions(model=model, robust=robust, gate=gate,
                                      mask=ParameterMask(fix_distortion=()))
        return CalibrationOptions(model=model, robust=robust, gate=gate)

    def detect_pair(self, gray_left: NDArray[np.uint8], gray_right: NDArray[np.uint8], *,
                    stamp_left_ns: int, stamp_right_ns: int,
                    ) -> tuple[Detection | None, Detection | None]:
        """Detect the target in both images (no lock: safe alongside :meth:`progress`)."""
        det_l = detect(gray_left, self.target, options=self.detector, stamp_ns=stamp_left_ns)
        det_r = detect(gray_right, self.target, options=self.detector, stamp_ns=stamp_right_ns)
        return det_l, det_r

    def offer(self, det_left: Detection | None, det_right: Detection | None) -> FrameOutcome:
        """Offer a pair to the selector; kept pairs update the progress."""
        with self._lock:
            verdict = self._selector.offer(det_left, det_right)
            found = (det_left is not None, det_right is not None)
            if not verdict.kept or det_left is None or det_right is None:
                reason = verdict.reason.value if verdict.reason is not None else ""
                return FrameOutcome(*found, False, reason)
            for side, det in enumerate((det_left, det_right)):
                # The selector measured the left view already (verdict.measures).
                m = verdict.measures if side == 0 and verdict.measures is not None else \
                    coverage_mod.view_measures(det, self.target)
                self._measures[side].append(m.as_array())
                self._cells[side] |= coverage_mod.grid_cells(det, grid=_GRID)
                if np.isfinite(det.sharpness):
                    self._sharpness.append(det.sharpness)
            self._progress = self._measure()
        return FrameOutcome(*found, True)

    def _measure(self) -> Progress:
        n = self._selector.n_kept
        if n == 0:
            return Progress(
                views=0,
                x=0.0,
                y=0.0,
                size=0.0,
                skew=0.0,
                sharpness=float("nan"),
                ready=False,
                hints=("show the board to both cameras",),
            )
        per_side = [
            coverage_mod.Coverage.from_parts(np.array(self._measures[side]), self._cells[side])
            for side in (0, 1)
        ]
        axes = {a: min(c.progress[i] for c in per_side) for i, a in enumerate(_AXES)}
        thresholds = dict(zip(_AXES, self.options.gate.min_coverage, strict=True))
        hints: list[str] = []
        if any(axes[a] < thresholds[a] for a in _AXES):
            worst = min(per_side, key=lambda c: min(c.progress))
            hints = list(worst.hints()) or [_HINTS[a] for a in _AXES if axes[a] < thresholds[a]]
        if n < self.min_views:
            hints.insert(0, f"collect {self.min_views - n} more views")
        sharp = float(np.median(self._sharpness)) if self._sharpness else float("nan")
        return Progress(
            views=n,
            x=axes["x"],
            y=axes["y"],
            size=axes["size"],
            skew=axes["skew"],
            sharpness=sharp,
            ready=not hints,
            hints=tuple(hints),
        )

    def progress(self) -> Progress:
        """Progress of the kept views."""
        with self._lock:
            return self._progress

    def views(self) -> list[StereoView]:
        """The well-spread subset (at most ``max_views``) a solve would use."""
        with self._lock:
            chosen = self._selector.views(self._selector.select(self.max_views))
        return [(left, right) for left, right in chosen if right is not None]

    def drop_counts(self) -> dict[str, int]:
        """Frames the selector did not keep, by reason."""
        with self._lock:
            return {reason.value: n for reason, n in self._selector.counts().items() if n}

    def solve(self, views: Sequence[StereoView] | None = None) -> StereoCalibration:
        """Calibrate from ``views`` (default: :meth:`views`).

        Raises:
            RefusedError: too few views, degenerate geometry, or the quality gate.
        """
        views = self.views() if views is None else list(views)
        options = self.options
        if options.model == "auto":
            from calib_ros.calibration.model_choice import choose_model

            choice = choose_model([[a for a, _ in views], [b for _, b in views]], self.target,
                                  options_for=lambda m: self.options_from(
                                      model=m, robust=options.robust, gate=options.gate))
            self.model_choice = choice
            options = self.options_from(model=choice.model, robust=options.robust,
                                        gate=options.gate)
        return calibrate_stereo(views, self.target, options=options)

    def reset(self) -> None:
        """Forget every view."""
        with self._lock:
            self._selector = ViewSelector(
                self.target,
                stereo=True,
                max_views=self.max_views,
                max_motion_px=self.max_motion_px,
                min_sharpness=self.min_sharpness,
            )
            self._measures: tuple[list[NDArray[np.float64]], list[NDArray[np.float64]]] = ([], [])
            self._cells = [np.zeros(_GRID[::-1], bool), np.zeros(_GRID[::-1], bool)]
            self._sharpness: list[float] = []
            self._progress = self._measure()


__all__ = ["FrameOutcome", "Progress", "StereoView", "ViewCollector"]
