"""One-image (trihedral) calibration of a camera or a stereo rig (METHODS.md 4).

The trihedral target's three boards in one image give the homographies the closed form
needs; the result goes through the same refinement and a reduced quality gate (coverage
and view counts do not apply to a single image).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from calib_ros.calibration.bundle import ViewData, refine
from calib_ros.calibration.calibrate import (
    CalibrationOptions,
    _mono_result,
    _stereo_result,
)
from calib_ros.calibration.gate import QualityGate
from calib_ros.core.camera import DISTORTION_NAMES, CameraModel, ParameterMask, distortion_size
from calib_ros.core.errors import InputError, QualityGateError, SolverError
from calib_ros.core.observations import Detection
from calib_ros.core.results import MonoCalibration, StereoCalibration
from calib_ros.core.rotation import matrix_to_rotvec, rotvec_to_matrix
from calib_ros.core.stereo import epipolar_error, rectify, rig_from_poses
from calib_ros.core.targets import Target


def _single_image_gate(gate: QualityGate, result: MonoCalibration | StereoCalibration) -> None:
    """The quality gate of a one-image calibration: coverage and view counts do not apply."""
    if gate.enabled and result.rms_px > gate.max_rms_px:
        raise QualityGateError(
            f"calibration refused by the quality gate: RMS reprojection error "
            f"{result.rms_px:.3f} px exceeds {gate.max_rms_px} px: check the target "
            "dimensions and that all three boards are flat and square to each other",
            reasons=(f"RMS {result.rms_px:.3f} px > {gate.max_rms_px} px",),
            measures={"rms_px": result.rms_px}, result=result)


def _single_image_mask(mask: ParameterMask, n_points: int) -> ParameterMask:
    """Restrict the user's mask for a one-image calibration.

    At most k1 and k2 stay free, and only with 30 or more points (one image constrains
    little distortion); the rest of the mask is kept.

    Args:
        mask: the user's parameter mask.
        n_points: number of detected points in the image.

    Returns:
        ``mask`` with every distortion term but the free k1, k2 fixed.
    """
    free = {"k1", "k2"} - set(mask.fix_distortion) if n_points >= 30 else set()
    return replace(mask, fix_distortion=tuple(n for n in DISTORTION_NAMES if n not in free))


def calibrate_stereo_trihedral(left: Detection, right: Detection, target: Target, *,
                               options: CalibrationOptions | None = None) -> StereoCalibration:
    """Calibrate a stereo rig from ONE stereo pair of a trihedral target (METHODS.md 4).

    Each camera is calibrated by :func:`calib_ros.calibration.trihedral.calibrate_trihedral`
    (three homographies, closed-form K, merged pose, refinement); the rig follows from
    the two poses (R = R_r R_l^T, T = t_r - R t_l) and both cameras, k1, k2 and the rig
    are then refined jointly on all points. The poses in the result (``left.rvecs``,
    ``left.tvecs``) are the world (trihedral vertex) frame seen from each camera.

    Args:
        left: the left camera's detection of the trihedral target.
        right: the right camera's detection of the same target pose.
        target: the trihedral target.
        options: model, fixed parameters and quality gate (k1, k2 are free only with 30 or
            more corners in each image; the rest of the distortion stays 0).

    Returns:
        The joint estimate; ``R, T`` map left to right (x_right = R x_left + T).

    Raises:
        InputError: ``target`` is not the trihedral target.
        SolverError: the joint refinement returned no rig.
        QualityGateError: the RMS exceeds the enabled gate's ``max_rms_px``.
    """
    from calib_ros.calibration.trihedral import calibrate_trihedral

    options = options or CalibrationOptions()
    if target.name != "trihedral":
        raise InputError(f"target {target.name!r} is not a trihedral target")
    fits = []
    for det in (left, right):
        obj = target.points_for_ids(det.point_ids)
        fits.append((obj, det, calibrate_trihedral(
            obj, det.image_points, target.face_labels(det.point_ids),
            image_size=det.image_size, fix_skew=options.mask.fix_skew)))
    (obj_l, det_l, cal_l0), (obj_r, det_r, cal_r0) = fits
    R0, T0 = rig_from_poses(matrix_to_rotvec(cal_l0.R)[None], cal_l0.t[None],
                            matrix_to_rotvec(cal_r0.R)[None], cal_r0.t[None])
    n_dist = distortion_size(options.model)
    cams = [CameraModel(d.image_size, c.camera.K, np.zeros(n_dist), options.model)
            for d, c in ((det_l, cal_l0), (det_r, cal_r0))]
    mask = _single_image_mask(options.mask, min(len(det_l), len(det_r)))
    views = [ViewData(obj_l, det_l.image_points, matrix_to_rotvec(cal_l0.R), cal_l0.t)]
    joint = refine(cams, views, right_observations=[(0, obj_r, det_r.image_points)],
                   rig_rvec0=matrix_to_rotvec(R0), rig_T0=T0, mask=mask)
    if joint.rig_rvec is None or joint.rig_T is None or joint.cov_rig is None:
        raise SolverError("stereo refinement returned no rig transform")
    R = rotvec_to_matrix(joint.rig_rvec)
    T = joint.rig_T
    rv_r = matrix_to_rotvec(R @ rotvec_to_matrix(joint.rvecs[0]))[None, :]
    tv_r = (R @ joint.tvecs[0] + T)[None, :]
    cal_l = _mono_result(joint, 0, views, joint.rvecs, joint.tvecs, [left.stamp_ns],
                         "trihedral", 0)
    cal_r = _mono_result(joint, 1, [ViewData(obj_r, det_r.image_points, rv_r[0], tv_r[0])],
                         rv_r, tv_r, [right.stamp_ns], "trihedral", 0)
    cam_l, cam_r = joint.cameras
    rect = rectify(cam_l, cam_r, R, T)
    _, il, ir = np.intersect1d(left.point_ids, right.point_ids, return_indices=True)
    epi = epipolar_error(cam_l, cam_r, rect,
                         [(left.image_points[il], right.image_points[ir])])
    result = _stereo_result(cal_l, cal_r, R, T, rect, epi, joint)
    _single_image_gate(options.gate, result)
    return result


def calibrate_mono_trihedral(detection: Detection, target: Target, *,
                             options: CalibrationOptions | None = None) -> MonoCalibration:
    """Calibrate one camera from ONE image of a trihedral target (METHODS.md 4).

    The pose (``rvecs[0]``, ``tvecs[0]``) maps the world frame of the trihedral vertex to
    the camera. k1, k2 are estimated when the image holds at least 30 corners.

    Args:
        detection: the detection of the trihedral target.
        target: the trihedral target.
        options: model, fixed parameters and quality gate.

    Returns:
        The estimate, with one view.

    Raises:
        InputError: ``target`` is not the trihedral target.
        QualityGateError: the RMS exceeds the enabled gate's ``max_rms_px``.
    """
    from calib_ros.calibration.trihedral import calibrate_trihedral

    options = options or CalibrationOptions()
    if target.name != "trihedral":
        raise InputError(f"target {target.name!r} is not a trihedral target")
    obj = target.points_for_ids(detection.point_ids)
    labels = target.face_labels(detection.point_ids)
    # Closed form and the paper's refinement (no distortion), then the user's mask.
    cal = calibrate_trihedral(obj, detection.image_points, labels,
                              image_size=detection.image_size, fix_skew=options.mask.fix_skew)
    n_dist = distortion_size(options.model)
    cam0 = CameraModel(detection.image_size, cal.camera.K, np.zeros(n_dist), options.model)
    view = ViewData(obj, detection.image_points, matrix_to_rotvec(cal.R), cal.t)
    fit = refine([cam0], [view], mask=_single_image_mask(options.mask, len(detection)))
    result = _mono_result(fit, 0, [view], fit.rvecs, fit.tvecs, [detection.stamp_ns],
                          "trihedral", 0)
    _single_image_gate(options.gate, result)
    return result


__all__ = ["calibrate_mono_trihedral", "calibrate_stereo_trihedral"]
