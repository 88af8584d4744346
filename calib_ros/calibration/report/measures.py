"""The numbers behind the report's figures and tables (ROS-free, no plotting).

Residuals are not stored in the result types: they are recomputed here from the result's
camera, its per-view poses (``rvecs``/``tvecs``, in the order of the views passed to the
solver) and the detections, over all detected points (including the points the robust fit
rejected as outliers, which the result's RMS excludes).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, SupportsFloat

import numpy as np
from numpy.typing import NDArray

from calib_ros.calibration.gate import QualityGate
from calib_ros.calibration.uncertainty import ProjectionSigma, projection_sigma_grid
from calib_ros.core.camera import INTRINSIC_NAMES, CameraModel, distort, distortion_names
from calib_ros.core.errors import InputError
from calib_ros.core.observations import Detection
from calib_ros.core.results import MonoCalibration
from calib_ros.core.rotation import rotvec_to_matrix
from calib_ros.core.targets import Target

FloatArray = NDArray[np.float64]

#: Views whose RMS exceeds this multiple of the median are highlighted.
OUTLIER_VIEW_FACTOR = 2.0


def view_residuals(camera: CameraModel, rvecs: FloatArray, tvecs: FloatArray,
                   detections: Sequence[Detection], target: Target) -> list[FloatArray]:
    """Reprojection residuals (observed - projected) of every detected point, per view.

    Args:
        camera: the calibrated camera.
        rvecs: (V, 3) target rotations in the camera, rotation vectors
            (x_cam = R(rvec) x_target + tvec).
        tvecs: (V, 3) target translations in the camera, m.
        detections: V detections, in the order of the poses.
        target: the target detected.

    Returns:
        V arrays of shape (N_v, 2), px.

    Raises:
        InputError: the number of poses and detections differ.
    """
    if len(rvecs) != len(detections) or len(tvecs) != len(detections):
        raise InputError(f"{len(rvecs)} poses for {len(detections)} views: pass the pairs in "
                         "the order given to the solver")
    out = []
    for rv, tv, det in zip(rvecs, tvecs, detections, strict=True):
        pts = target.points_for_ids(det.point_ids)
        out.append(det.image_points - camera.project_world(rotvec_to_matrix(rv), tv, pts))
    return out


def distortion_displacement(camera: CameraModel, *, step_px: float = 20.0
                            ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Displacement of ideal (distortion-free) pixels by the lens model, on a grid.

    An ideal pixel u = K x (x normalized) is imaged at K distort(x) (METHODS.md eq. 1);
    the displacement is the difference. For an ``equidistant`` (fisheye) camera the ideal
    lens is the pure equidistant one (theta_d = theta, METHODS.md eq. 1f): the field shows
    what k1..k4 add to it, not the (huge) difference from a pinhole.

    Args:
        camera: the calibrated camera.
        step_px: grid spacing over the image (px; at least 2 x 2 points).

    Returns:
        (u, v, d): (Gv, Gu) grids of pixel coordinates and (Gv, Gu, 2) displacement, px.
    """
    w, h = camera.image_size
    u, v = np.meshgrid(np.linspace(0, w - 1, max(2, int(w / step_px) + 1)),
                       np.linspace(0, h - 1, max(2, int(h / step_px) + 1)))
    uv = np.stack([u, v], axis=-1)
    if camera.is_fisheye:
        from calib_ros.core.camera import fisheye_distort, fisheye_unproject

        rays = fisheye_unproject(camera.pixels_to_normalized(uv).reshape(-1, 2), np.zeros(4))
        moved = camera.normalized_to_pixels(fisheye_distort(rays, camera.D)).reshape(uv.shape)
        return u, v, moved - uv
    moved = camera.normalized_to_pixels(distort(camera.pixels_to_normalized(uv), camera.D))
    return u, v, moved - uv


def projection_sigma(cal: MonoCalibration, *, grid: tuple[int, int] = (33, 25)
                     ) -> tuple[ProjectionSigma, bool] | None:
    """Sigma of the projected pixel over the image (METHODS.md eq. 11.1) of a calibration.

    Uses the calibration's intrinsics covariance when it carries one (attributes
    ``covariance`` and ``covariance_names``); otherwise the diagonal covariance of its
    per-parameter sigmas (correlations ignored).

    Args:
        cal: the camera's calibration.
        grid: (columns, rows) of the evaluation grid over the image.

    Returns:
        (sigma map, True when the full covariance was used), or None when the
        calibration holds no uncertainty of any intrinsic.
    """
    from calib_ros.calibration.calibrate import projection_sigma as from_covariance

    full = from_covariance(cal, grid=grid)  # the gate's own computation
    if full is not None:
        return full, True
    known = INTRINSIC_NAMES + distortion_names(cal.camera.distortion_model)
    names = [n for n in known if cal.sigma.get(n)]
    if not names:
        return None
    cov = np.diag([float(cal.sigma[n]) ** 2 for n in names])
    return projection_sigma_grid(cal.camera, cov, names, grid=grid), False


def outlier_views(values: FloatArray) -> NDArray[np.bool_]:
    """Flag the views above :data:`OUTLIER_VIEW_FACTOR` times the median of ``values``.

    Args:
        values: (V,) a per-view measure (non-finite entries are ignored and never flagged).

    Returns:
        (V,) True for the outlier views.
    """
    values = np.asarray(values, float)
    finite = values[np.isfinite(values)]
    med = float(np.median(finite)) if len(finite) else 0.0
    return np.isfinite(values) & (values > OUTLIER_VIEW_FACTOR * med)


def worst_views(values: FloatArray, n: int) -> list[int]:
    """Rank the views by a per-view measure, worst (largest) first.

    Args:
        values: (V,) a per-view measure (non-finite entries are left out).
        n: at most this many views.

    Returns:
        Indices of the ``n`` views with the largest finite ``values``.
    """
    values = np.asarray(values, float)
    order = [int(i) for i in np.argsort(-np.nan_to_num(values, nan=-np.inf))]
    return [i for i in order if np.isfinite(values[i])][:n]


def nice(x: float) -> float:
    """Round down to a 1-2-5 number (1, 2, 5 times a power of ten).

    Args:
        x: a positive finite number.

    Returns:
        The largest 1-2-5 number at most ``x``; 1 for a non-positive or non-finite ``x``.
    """
    if not (x > 0 and math.isfinite(x)):
        return 1.0
    e = math.floor(math.log10(x))
    m = x / 10**e
    return (5.0 if m >= 5 else 2.0 if m >= 2 else 1.0) * 10**e


def gate_thresholds(measures: Mapping[str, Any], gate: QualityGate) -> dict[str, str]:
    """Format the quality gate's limit of each measure as text (``>= 8``, ``<= 1 px``).

    The limits come from :meth:`QualityGate.limits`; coverage limits are advice
    (``advised >= 0.5``).

    Args:
        measures: the calibration's measures by name (as in the report).
        gate: the quality gate.

    Returns:
        The limit text by measure name.
    """
    units = {"max_tilt_deg": " deg", "rms_px": " px", "epipolar_px": " px",
             "projection_sigma_median_px": " px", "projection_sigma_worst_px": " px",
             "sigma_rotation_deg": " deg"}
    ops = {"min": ">=", "max": "<=", "advised_min": "advised >="}
    out: dict[str, str] = {}
    for key, lim in gate.limits(measures).items():
        base = key.split("_", 1)[1] if key.startswith(("left_", "right_")) else key
        out[key] = f"{ops[str(lim['kind'])]} {float(lim['limit']):g}{units.get(base, '')}"
    return out


def gate_passes(value: SupportsFloat | str | None, threshold: str) -> bool | None:
    """Check a measure against a :func:`gate_thresholds` text.

    Args:
        value: the measure (anything ``float`` accepts; other values are not comparable).
        threshold: a limit text such as ``>= 8``, ``<= 1 px`` or ``advised >= 0.5``.

    Returns:
        Whether ``value`` meets the limit; None when either is not a number.
    """
    if value is None:
        return None
    try:
        op, num = threshold.removeprefix("advised ").split()[:2]
        v, t = float(value), float(num)
    except (TypeError, ValueError):
        return None
    return v >= t if op == ">=" else v <= t


__all__ = [
    "OUTLIER_VIEW_FACTOR",
    "distortion_displacement",
    "gate_passes",
    "gate_thresholds",
    "nice",
    "outlier_views",
    "projection_sigma",
    "view_residuals",
    "worst_views",
]
