"""The quality gate's verdict on a calibration: measures, projection sigma, advice.

:func:`gate_measures` measures a result (RMS, views, tilt, projection sigma over the image
(METHODS.md eq. 11.1), baseline and rotation sigmas, epipolar error, coverage), ``_gate``
refuses only what the evidence condemns (:class:`~calib_ros.calibration.gate.QualityGate`
holds the limits), and :func:`gate_advice` turns coverage into remedies, never a refusal.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from calib_ros.calibration.coverage import Coverage, coverage
from calib_ros.calibration.gate import QualityGate
from calib_ros.calibration.uncertainty import ProjectionSigma, projection_sigma_grid
from calib_ros.core.errors import QualityGateError
from calib_ros.core.observations import Detection
from calib_ros.core.results import MonoCalibration, StereoCalibration
from calib_ros.core.rotation import rotvec_to_matrix
from calib_ros.core.targets import Target

FloatArray = NDArray[np.float64]


def max_tilt_deg(rvecs: FloatArray) -> float:
    """Return the largest angle between a view's board normal and the optical axis.

    Args:
        rvecs: (V, 3) board rotations in the camera, rotation vectors (rad).

    Returns:
        The largest tilt over the views, deg.
    """
    R = rotvec_to_matrix(np.asarray(rvecs, float).reshape(-1, 3))
    return float(np.degrees(np.arccos(np.clip(np.abs(R[:, 2, 2]), 0.0, 1.0))).max())


def _coverage(detections: Sequence[Detection], target: Target) -> Coverage:
    """The coverage of one camera's views, with ROS's spans and the default grid."""
    return coverage(detections, target)


def _where(ps: ProjectionSigma) -> str:
    """Where in the image the projection sigma is largest: a corner, an edge or the centre."""
    r, c = np.unravel_index(int(np.nanargmax(ps.sigma_px)), ps.sigma_px.shape)
    nv, nu = ps.sigma_px.shape
    row = "top" if r < nv / 3 else ("bottom" if r >= 2 * nv / 3 else "")
    col = "left" if c < nu / 3 else ("right" if c >= 2 * nu / 3 else "")
    if row and col:
        return f"{row}-{col} corner"
    return f"{row or col} edge" if (row or col) else "centre"


def projection_sigma(cal: MonoCalibration, *, gate: QualityGate | None = None,
                     grid: tuple[int, int] | None = None) -> ProjectionSigma | None:
    """Compute the projection uncertainty of a calibrated camera over its image.

    METHODS.md eq. 11.1, at a reference depth of the median board distance (z of the
    views' ``tvecs``; 1 m when that is not positive).

    Args:
        cal: the camera's calibration (with its intrinsics covariance).
        gate: the gate whose ``projection_grid`` is used when ``grid`` is None
            (default :class:`QualityGate`).
        grid: (columns, rows) of the evaluation grid, or None.

    Returns:
        The projection sigma over the grid, px; None when ``cal`` carries no covariance.
    """
    if cal.covariance is None or not cal.covariance_names:
        return None
    grid = grid or (gate or QualityGate()).projection_grid
    depth = float(np.median(np.asarray(cal.tvecs, float).reshape(-1, 3)[:, 2]))
    return projection_sigma_grid(cal.camera, cal.covariance, cal.covariance_names, grid=grid,
                                 depth_m=depth if depth > 0 else 1.0)


def _gate(gate: QualityGate, *, cameras: Sequence[tuple[str, MonoCalibration]],
          detections: Sequence[Sequence[Detection]], target: Target,
          epipolar_px: float | None, result: object) -> dict[str, float]:
    """Measure and, when enabled, enforce the quality gate. Returns the measures.

    Refused: too few views, no tilted view, RMS or epipolar error too large, projection
    uncertainty too large over the image (eq. 11.1), stereo baseline or rotation sigma
    too large. Coverage is measured for advice only (:func:`gate_advice`).
    """
    measures: dict[str, float] = {}
    reasons: list[str] = []
    for (name, cal), dets in zip(cameras, detections, strict=True):
        p = f"{name}_" if len(cameras) > 1 else ""
        who = f"{name} camera: " if len(cameras) > 1 else ""
        cam = cal.camera
        measures[f"{p}views"] = cal.n_views
        measures[f"{p}rms_px"] = cal.rms_px
        tilt = max_tilt_deg(cal.rvecs)
        measures[f"{p}max_tilt_deg"] = tilt
        ps = projection_sigma(cal, gate=gate)
        if ps is not None:
            measures[f"{p}projection_sigma_median_px"] = ps.median_px
            measures[f"{p}projection_sigma_worst_px"] = ps.worst_px
        measures[f"{p}rel_sigma_fx"] = cal.sigma.get("fx", 0.0) / cam.fx
        measures[f"{p}sigma_cx_px"] = cal.sigma.get("cx", 0.0)
        measures[f"{p}sigma_cy_px"] = cal.sigma.get("cy", 0.0)
        cover = _coverage(dets, target)
        for axis, v in zip(("x", "y", "size", "skew"), cover.progress, strict=True):
            measures[f"{p}coverage_{axis}"] = v  # advice only
        measures[f"{p}coverage_cells"] = cover.cell_fraction
        if cal.n_views < gate.min_views:
            reasons.append(f"{who}only {cal.n_views} views (need {gate.min_views}); "
                           "collect more views")
        if tilt < gate.min_tilt_deg:
            reasons.append(
                f"{who}all views are within {tilt:.1f} deg of fronto-parallel (need "
                f"{gate.min_tilt_deg:.0f}): the focal length is unobservable; tilt the board "
                "20-45 deg left/right and up/down")
        if cal.rms_px > gate.max_rms_px:
            reasons.append(f"{who}RMS reprojection error {cal.rms_px:.3f} px exceeds "
                           f"{gate.max_rms_px} px: check the board dimensions and focus")
        if ps is not None and (ps.worst_px > gate.max_projection_sigma_px
                               or ps.median_px > gate.max_projection_sigma_median_px):
            hints = "; ".join(cover.hints()) or "add tilted views near and far"
            reasons.append(
                f"{who}projection uncertainty too large: sigma {ps.worst_px:.2f} px at the "
                f"{_where(ps)} of the image (need <= {gate.max_projection_sigma_px:g}), median "
                f"{ps.median_px:.2f} px (need <= {gate.max_projection_sigma_median_px:g}); "
                f"show the board near the {_where(ps)} and across the image; {hints}")
    if epipolar_px is not None:
        measures["epipolar_px"] = epipolar_px
        if epipolar_px > gate.max_epipolar_px:
            reasons.append(f"epipolar error {epipolar_px:.3f} px exceeds "
                           f"{gate.max_epipolar_px} px: check the cameras are synchronized")
    if isinstance(result, StereoCalibration):
        rel = result.sigma_baseline_m / max(result.baseline_m, 1e-12)
        rot = float(np.degrees(np.max(result.sigma_rotation_rad)))
        measures["rel_sigma_baseline"] = rel
        measures["sigma_rotation_deg"] = rot
        if rel > gate.max_rel_sigma_baseline:
            reasons.append(f"baseline uncertain: sigma {100 * rel:.2f} % of "
                           f"{1000 * result.baseline_m:.2f} mm (need <= "
                           f"{100 * gate.max_rel_sigma_baseline:g} %): add views seen by both "
                           "cameras at several distances, tilted")
        if rot > gate.max_sigma_rotation_deg:
            reasons.append(f"rig rotation uncertain: sigma {rot:.3f} deg (need <= "
                           f"{gate.max_sigma_rotation_deg:g}): add views seen by both "
                           "cameras across the whole image")
    if gate.enabled and reasons:
        raise QualityGateError("calibration refused by the quality gate: " + "; ".join(reasons),
                               reasons=tuple(reasons), measures=measures, result=result)
    return measures


def gate_advice(detections: Sequence[Sequence[Detection]], target: Target, *,
                gate: QualityGate | None = None,
                names: Sequence[str] = ("left", "right")) -> tuple[str, ...]:
    """Coverage advice with remedies (never a refusal): the axes below ``gate.min_coverage``.

    Args:
        detections: per camera, the detections used.
        target: the target seen.
        gate: thresholds of the advice (default :class:`QualityGate`).
        names: camera names (used when there are several cameras).

    Returns:
        One advice line per camera with a weak axis (empty when coverage is good).
    """
    gate = gate or QualityGate()
    out: list[str] = []
    for name, dets in zip(names, detections, strict=False):
        cover = _coverage(dets, target)
        weak = [f"{axis} {v:.2f} (advised {thr:.2f})"
                for axis, v, thr in zip(("x", "y", "size", "skew"), cover.progress,
                                        gate.min_coverage, strict=True) if v < thr]
        if weak:
            who = f"{name} camera: " if len(detections) > 1 else ""
            out.append(f"{who}coverage {', '.join(weak)}: " + "; ".join(cover.hints()))
    return tuple(out)


def gate_measures(result: StereoCalibration | MonoCalibration,
                  detections: Sequence[Sequence[Detection]], target: Target) -> dict[str, float]:
    """Compute the quality-gate measures of an existing result, without enforcing the gate.

    Args:
        result: a mono or stereo calibration.
        detections: per camera (one for mono, left and right for stereo), the detections
            used, in the result's view order.
        target: the target detected.

    Returns:
        The gate's measures by name (as :class:`QualityGateError` reports them).
    """
    gate = QualityGate(enabled=False)
    if isinstance(result, StereoCalibration):
        return _gate(gate, cameras=[("left", result.left), ("right", result.right)],
                     detections=detections, target=target, epipolar_px=result.epipolar_px,
                     result=result)
    return _gate(gate, cameras=[("camera", result)], detections=detections, target=target,
                 epipolar_px=None, result=result)


__all__ = ["gate_advice", "gate_measures", "max_tilt_deg", "projection_sigma"]
