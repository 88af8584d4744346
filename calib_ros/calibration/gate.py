"""The quality gate's thresholds: what a calibration must meet to be published or written.

The gate judges evidence, not heuristics (METHODS.md section 11): it refuses degenerate
geometry (too few views, no tilted view), a fit that does not fit (RMS, epipolar error),
and a calibration whose propagated uncertainty is too large where the image is used (the
sigma of the projected pixel over the whole image, eq. 11.1, from the view-clustered
covariance, eq. 11.2; the stereo baseline and rotation sigmas). Coverage of x, y, size and
skew is advice with remedies, never a refusal.

Kept apart from :mod:`calib_ros.calibration.calibrate` (which evaluates the gate and re-exports
:class:`QualityGate`) so that command-line defaults can be read without importing the
solver, which ``calib-ros calibrate --bag`` imports while its detection workers run.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

from calib_ros.core.errors import InputError


@dataclass(frozen=True, slots=True)
class QualityGate:
    """Thresholds a calibration must meet to be published or written.

    Defaults: every real and rendered set the project has that OpenCV calibrates to
    < 0.3 px passes (the shared real stereo set, its halves of 14 views, the sample
    bags), the shipped poor sequences (``bags/fronto_chessboard``,
    ``bags/corner_chessboard``) are refused; ``bench/bench_uncertainty.py`` prints
    the measures of each beside these limits.

    Attributes:
        enabled: False turns the gate off (results are still measured).
        min_views: fewest views accepted.
        max_rms_px: largest RMS reprojection error accepted.
        max_epipolar_px: largest mean epipolar error accepted (stereo).
        min_tilt_deg: the most tilted view must be tilted at least this much, or
            the focal length is unobservable (fronto-parallel views).
        max_projection_sigma_px: largest worst-over-the-image sigma of the projected
            pixel accepted (eq. 11.1), per camera.
        max_projection_sigma_median_px: largest median-over-the-image sigma of the
            projected pixel accepted, per camera.
        max_rel_sigma_baseline: largest sigma(|T|) / |T| accepted (stereo).
        max_sigma_rotation_deg: largest sigma of the rig rotation about any axis
            accepted (stereo, degrees).
        min_coverage: coverage progress per axis (x, y, size, skew), 0..1, below which
            advice is given (ROS camera_calibration's bars); never a refusal.
        projection_grid: (nu, nv) grid of the projection sigma over the image.
    """

    enabled: bool = True
    min_views: int = 8
    max_rms_px: float = 1.0
    max_epipolar_px: float = 1.0
    min_tilt_deg: float = 15.0
    max_projection_sigma_px: float = 6.0
    max_projection_sigma_median_px: float = 3.0
    max_rel_sigma_baseline: float = 0.01
    max_sigma_rotation_deg: float = 0.5
    min_coverage: tuple[float, float, float, float] = (0.5, 0.5, 0.2, 0.3)
    projection_grid: tuple[int, int] = (16, 12)

    def __post_init__(self) -> None:
        # A NaN threshold makes every comparison false: the check it guards would vanish.
        values = {"min_views": self.min_views, "max_rms_px": self.max_rms_px,
                  "max_epipolar_px": self.max_epipolar_px, "min_tilt_deg": self.min_tilt_deg,
                  "max_projection_sigma_px": self.max_projection_sigma_px,
                  "max_projection_sigma_median_px": self.max_projection_sigma_median_px,
                  "max_rel_sigma_baseline": self.max_rel_sigma_baseline,
                  "max_sigma_rotation_deg": self.max_sigma_rotation_deg,
                  **{f"min_coverage[{i}]": v for i, v in enumerate(self.min_coverage)}}
        for name, value in values.items():
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise InputError(f"quality gate threshold {name} = {value!r} must be a finite "
                                 "number >= 0; give a number (or turn the gate off)")

    def limits(self, measures: Iterable[str]) -> dict[str, dict[str, float | str]]:
        """The limit of each named measure the gate judges or advises on.

        Args:
            measures: measure names, as :func:`calib_ros.calibration.calibrate.gate_measures`
                gives them (``left_`` / ``right_`` prefixed per camera in stereo).

        Returns:
            ``{name: {"limit": value, "kind": "min" | "max" | "advised_min"}}``; measures
            the gate does not judge (e.g. ``coverage_cells``, ``sigma_cx_px``) are absent.
        """
        table: dict[str, tuple[float, str]] = {
            "views": (self.min_views, "min"), "max_tilt_deg": (self.min_tilt_deg, "min"),
            "rms_px": (self.max_rms_px, "max"), "epipolar_px": (self.max_epipolar_px, "max"),
            "projection_sigma_median_px": (self.max_projection_sigma_median_px, "max"),
            "projection_sigma_worst_px": (self.max_projection_sigma_px, "max"),
            "rel_sigma_baseline": (self.max_rel_sigma_baseline, "max"),
            "sigma_rotation_deg": (self.max_sigma_rotation_deg, "max")}
        for axis, thr in zip(("x", "y", "size", "skew"), self.min_coverage, strict=True):
            table[f"coverage_{axis}"] = (thr, "advised_min")
        out: dict[str, dict[str, float | str]] = {}
        for key in measures:
            base = key.split("_", 1)[1] if key.startswith(("left_", "right_")) else key
            if base in table:
                out[key] = {"limit": float(table[base][0]), "kind": table[base][1]}
        return out


__all__ = ["QualityGate"]
