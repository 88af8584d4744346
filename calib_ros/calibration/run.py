"""The records of a calibration run.

How to solve (:class:`SolveSettings`), the views gathered from an input
(:class:`CollectedInput`) and what a run produced (:class:`CalibrationRun`).
:mod:`calib_ros.calibration.api` makes them; :mod:`calib_ros.calibration.export` writes them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from calib_ros.calibration.detection import DetectorOptions
from calib_ros.calibration.gate import QualityGate
from calib_ros.calibration.views import CollectedViews
from calib_ros.core.camera import ParameterMask
from calib_ros.core.errors import InputError, QualityGateError
from calib_ros.core.results import MonoCalibration, StereoCalibration
from calib_ros.core.targets import Target

if TYPE_CHECKING:
    from calib_ros.calibration.calibrate import CalibrationOptions
    from calib_ros.calibration.model_choice import ModelChoice

Calibration = StereoCalibration | MonoCalibration


@dataclass(frozen=True, slots=True, kw_only=True)
class SolveSettings:
    """How to solve (the same for every input).

    Attributes:
        model: ``plumb_bob``, ``rational_polynomial`` or ``equidistant`` (fisheye), the
            REP 104 names, or ``auto``: chosen from the views
            (:func:`calib_ros.calibration.model_choice.choose_model`; the run's
            ``model_choice`` says which and why, its ``settings`` hold the chosen name).
        fix: distortion coefficients held at 0 (None: ``k3`` for plumb_bob, none for the
            others).
        free_skew: estimate the skew (default held at 0).
        equal_focal: estimate one focal length fx = fy.
        robust: outlier rejection (soft-L1 pass, views and corners dropped).
        gate: quality gate thresholds; ``QualityGate(enabled=False)`` keeps every result.
        max_views: views kept for the solve (a well-spread subset).
        rect_half_fov_deg: equidistant stereo: half field of view kept across the width of
            the rectified images (P focal = (w/2) / tan(rect_half_fov_deg)).
        folds: k of the k-fold cross-validation (None: 5 from 10 views on, else off;
            0: off).
        cross_validation: compute the out-of-sample figures (cross-validation, halves);
            None: for image files and sessions, and for bags only when ``folds`` is given
            (on a long recording the k re-solves would cost more than the whole rest).
    """

    model: str = "plumb_bob"
    fix: tuple[str, ...] | None = None
    free_skew: bool = False
    equal_focal: bool = False
    robust: bool = True
    gate: QualityGate = field(default_factory=QualityGate)
    max_views: int = 60
    rect_half_fov_deg: float = 65.0
    folds: int | None = None
    cross_validation: bool | None = None

    def options(self) -> CalibrationOptions:
        """The engine's options (imports the solver).

        Raises:
            InputError: ``model`` is ``auto`` (choose it first:
                :func:`calib_ros.calibration.model_choice.choose_model`, then
                ``dataclasses.replace(settings, model=choice.model)``, as
                :func:`calib_ros.calibration.api.solve` does).
        """
        from calib_ros.calibration.calibrate import CalibrationOptions

        if self.model == "auto":
            raise InputError("model 'auto' must be resolved to a model before solving "
                             "(calib_ros.calibration.model_choice.choose_model)")

        fix = self.fix if self.fix is not None else (
            ("k3",) if self.model == "plumb_bob" else ())
        return CalibrationOptions(model=self.model, mask=ParameterMask(
            fix_skew=not self.free_skew, equal_focal=self.equal_focal,
            fix_distortion=tuple(fix)), robust=self.robust, gate=self.gate,
            rect_half_fov_deg=self.rect_half_fov_deg)

    def detector(self, *, stills: bool) -> DetectorOptions:
        """The detector for this lens model.

        Image files (``stills``) get the thorough search, streams the coarse-to-fine one;
        fisheye lenses the sector-based detector
        (:func:`~calib_ros.calibration.fisheye.fisheye_detector`).

        Args:
            stills: the input is image files (no motion, no stream hints).

        Returns:
            The detector options.
        """
        options = DetectorOptions(thorough=True) if stills else DetectorOptions(
            coarse_scale=0.5)
        # auto detects as for a fisheye: sb finds the boards at a fisheye's edge, and on
        # straight grid lines the curvature correction leaves only the corners' noise
        if self.model in ("equidistant", "auto"):
            from calib_ros.calibration.fisheye import fisheye_detector
            return fisheye_detector(options)
        return options


@dataclass(frozen=True, slots=True, kw_only=True)
class CalibrationRun:
    """One run of the pipeline.

    Attributes:
        result: the calibration (stereo, or one camera). When ``refused`` is set it failed
            the quality gate: inspect it, do not use it.
        views: the views the solve used (``views.stats`` counts what was read, detected,
            kept and dropped, per reason).
        target: the calibration target.
        source: where the views came from (JSON-able).
        measures: what the quality gate measured.
        refused: the gate's refusal (reasons with remedies), None when accepted.
        truth_errors: errors against a synthetic bag's truth.yaml (``compare_truth``).
        timing_s: ``detect``, ``solve`` (and ``total``) wall times.
        settings: the solve settings used.
        advice: coverage advice with remedies (never a refusal), e.g. "cover the left edge".
        cross_validation: out-of-sample figures (``folds``, ``reprojection_px``,
            ``epipolar_px``, ``halves``), None when off or too few views.
        image_paths: image inputs: the (left, right) files of every input pair, indexed
            by the views' ``stamp_ns``; None for bags and sessions.
        warnings: what looks implausible but is not refused (e.g. a baseline of 8 m, a
            square given in millimetres).
        model_choice: with ``model="auto"``: the model chosen and why (``settings.model``
            is the chosen one); None otherwise.
    """

    result: Calibration
    views: CollectedViews
    target: Target
    source: dict[str, Any]
    measures: dict[str, Any]
    refused: QualityGateError | None
    truth_errors: dict[str, Any] | None
    timing_s: dict[str, float]
    settings: SolveSettings
    advice: tuple[str, ...] = ()
    cross_validation: dict[str, Any] | None = None
    image_paths: tuple[tuple[Path, Path | None], ...] | None = None
    warnings: tuple[str, ...] = ()
    model_choice: ModelChoice | None = None

    @property
    def accepted(self) -> bool:
        """The quality gate accepted the result (or was disabled)."""
        return self.refused is None

    @property
    def stereo(self) -> bool:
        """The result is a stereo calibration."""
        return isinstance(self.result, StereoCalibration)


@dataclass(frozen=True, slots=True, kw_only=True)
class CollectedInput:
    """Views gathered from an input, before the solve.

    Attributes:
        views: the selected views and the counts of what was read, kept and dropped.
        target: the calibration target.
        source: where the views came from (JSON-able).
        truth: the bag's truth.yaml mapping, when it was asked for (``compare_truth``).
        elapsed_s: wall time spent gathering.
        image_paths: image inputs: the (left, right) files of every input pair, indexed by
            the views' ``stamp_ns`` (image files get their index as stamp).
    """

    views: CollectedViews
    target: Target
    source: dict[str, Any]
    truth: Mapping[str, Any] | None = None
    elapsed_s: float = 0.0
    image_paths: tuple[tuple[Path, Path | None], ...] | None = None


__all__ = ["Calibration", "CalibrationRun", "CollectedInput", "SolveSettings"]
