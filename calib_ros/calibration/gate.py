"""The quality gate's thresholds: what a calibration must meet to be published or written.

Kept apart from :mod:`calib_ros.calibration.calibrate` (which evaluates the gate and re-exports
:class:`QualityGate`) so that command-line defaults can be read without importing the
solver (scipy), which ``calib-ros calibrate --bag`` imports while its detection workers run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from calib_ros.core.errors import InputError


@dataclass(frozen=True, slots=True)
class QualityGate:
    """Thresholds a calibration must meet to be published or written.

    Attributes:
        enabled: False turns the gate off (results are still measured).
        min_views: fewest views accepted.
        max_rms_px: largest RMS reprojection error accepted.
        max_epipolar_px: largest mean epipolar error accepted (stereo).
        min_tilt_deg: the most tilted view must be tilted at least this much, or
            the focal length is unobservable (fronto-parallel views).
        min_coverage: least coverage progress per axis (x, y, size, skew), 0..1, as
            ROS camera_calibration's bars.
        max_rel_sigma_focal: largest sigma(fx) / fx accepted.
        max_sigma_principal_px: largest sigma of cx, cy accepted.
    """

    enabled: bool = True
    min_views: int = 8
    max_rms_px: float = 1.0
    max_epipolar_px: float = 1.0
    min_tilt_deg: float = 15.0
    min_coverage: tuple[float, float, float, float] = (0.5, 0.5, 0.2, 0.3)
    max_rel_sigma_focal: float = 0.02
    max_sigma_principal_px: float = 10.0

    def __post_init__(self) -> None:
        # A NaN threshold makes every comparison false: the check it guards would vanish.
        values = {"min_views": self.min_views, "max_rms_px": self.max_rms_px,
                  "max_epipolar_px": self.max_epipolar_px, "min_tilt_deg": self.min_tilt_deg,
                  "max_rel_sigma_focal": self.max_rel_sigma_focal,
                  "max_sigma_principal_px": self.max_sigma_principal_px,
                  **{f"min_coverage[{i}]": v for i, v in enumerate(self.min_coverage)}}
        for name, value in values.items():
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise InputError(f"quality gate threshold {name} = {value!r} must be a finite "
                                 "number >= 0; give a number (or turn the gate off)")


__all__ = ["QualityGate"]
