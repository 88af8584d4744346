"""The public calibration API: detections in, calibrated cameras out.

``calibrate_mono`` and ``calibrate_stereo`` chain the closed form (homographies,
METHODS.md 2; Zhang, METHODS.md 3), the maximum-likelihood bundle adjustment
(:mod:`calib_ros.calibration.bundle`), robust outlier rejection, stereo rectification and
the quality gate. Everything is ROS-free; results are frozen dataclasses.

Robust mode (default): a least-squares fit, then a soft-L1 fit with its scale set
from the residuals' median absolute deviation (MAD), then points whose residual
exceeds ``outlier_sigma`` robust standard deviations of their own view and board point
(METHODS.md eq. 12.1; and at least ``outlier_floor_px``) are dropped and reported, and
a final least-squares fit on the inliers gives the estimate and its covariance.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TypedDict, TypeVar

import numpy as np
from numpy.typing import NDArray

from calib_ros.calibration.bundle import BundleResult, ViewData, refine
from calib_ros.calibration.gate import QualityGate
from calib_ros.calibration.homography import dlt_homographies
from calib_ros.calibration.outliers import (
    _has_outliers,
    _merge_mask,
    _outlier_masks,
    _robust_sigma,
    _split,
    corner_scales,
    inlier_masks,
)
from calib_ros.calibration.verdict import (
    _gate,
    gate_advice,
    gate_measures,
    max_tilt_deg,
    projection_sigma,
)
from calib_ros.calibration.zhang import extrinsics_from_homographies, intrinsics_from_homographies
from calib_ros.core.camera import (
    EQUIDISTANT,
    CameraModel,
    ParameterMask,
    distortion_size,
)
from calib_ros.core.errors import (
    CalibError,
    DegenerateGeometryError,
    InputError,
    NotEnoughViewsError,
    SolverError,
)
from calib_ros.core.observations import Detection
from calib_ros.core.results import MonoCalibration, StereoCalibration
from calib_ros.core.rotation import matrix_to_rotvec, rotvec_to_matrix
from calib_ros.core.stereo import (
    EpipolarError,
    Rectification,
    epipolar_error,
    rectify,
    rig_from_poses,
)
from calib_ros.core.targets import Target

FloatArray = NDArray[np.float64]
_Scalar = TypeVar("_Scalar", bound=np.generic)
_log = logging.getLogger(__name__)

MIN_POINTS_PER_VIEW = 6


@dataclass(frozen=True, slots=True)
class CalibrationOptions:
    """Options of :func:`calibrate_mono` and :func:`calibrate_stereo` (keyword-only use).

    Attributes:
        model: distortion model, ``plumb_bob``, ``rational_polynomial`` or ``equidistant``
            (fisheye, k1..k4: fix none of them with ``mask.fix_distortion=()``).
        mask: parameters held fixed.
        robust: robust loss and explicit outlier rejection.
        outlier_sigma: outlier threshold in robust standard deviations.
        outlier_floor_px: residuals below this are never outliers.
        gate: the quality gate.
    """

    model: str = "plumb_bob"
    mask: ParameterMask = field(default_factory=ParameterMask)
    robust: bool = True
    outlier_sigma: float = 5.0
    outlier_floor_px: float = 0.5
    gate: QualityGate = field(default_factory=QualityGate)
    #: fisheye stereo: half field of view (deg) the rectified pinhole keeps across the width
    #: (:func:`calib_ros.core.stereo.rectify`)
    rect_half_fov_deg: float = 65.0


@dataclass(frozen=True, slots=True, eq=False)
class _MonoFit:
    """Internal: a mono fit with its inlier masks, for the stereo stage."""

    bundle: BundleResult
    views: tuple[ViewData, ...]
    inliers: tuple[NDArray[np.bool_], ...]
    init_method: str
    n_outliers: int


def _image_size(detections: Sequence[Detection]) -> tuple[int, int]:
    """The (width, height) shared by all detections; InputError when they differ."""
    sizes = {d.image_size for d in detections}
    if len(sizes) != 1:
        raise InputError(f"detections come from images of different sizes {sorted(sizes)}; "
                         "calibrate one camera resolution at a time")
    return sizes.pop()


def chessboard_grids(detections: Sequence[Detection], target: Target) -> list[FloatArray]:
    """Return the corner grids of the complete chessboard detections (for vanishing points).

    Args:
        detections: chessboard detections; only those with every corner, in id order, count.
        target: the chessboard target (its first face's pattern).

    Returns:
        One (rows, cols, 2) array of image corners (px) per complete detection.
    """
    pattern = target.faces[0].pattern
    n = pattern.cols * pattern.rows
    grids = []
    for d in detections:
        if len(d) == n and np.array_equal(d.point_ids, np.arange(n)):
            grids.append(d.image_points.reshape(pattern.rows, pattern.cols, 2))
    return grids


def _plausible(K: FloatArray, image_size: tuple[int, int]) -> bool:
    """Whether a closed-form K is sane: focal, principal point and aspect within loose bounds."""
    w, h = image_size
    f = 0.5 * (K[0, 0] + K[1, 1])
    return bool(0.2 * max(w, h) < f < 20 * max(w, h) and 0 < K[0, 2] < w and 0 < K[1, 2] < h
                and 0.5 < K[0, 0] / K[1, 1] < 2)


def _initial_intrinsics(homographies: list[FloatArray], image_size: tuple[int, int],
                        mask: ParameterMask, *, grids: Sequence[FloatArray] = ()
                        ) -> tuple[FloatArray, str]:
    """Zhang's closed form; else Caprile-Torre vanishing points; else a field-of-view guess.

    Zhang's closed form is ill-conditioned with few or similar views; the vanishing-point
    intrinsics (METHODS.md 5, 6) need only one tilted chessboard. The method used is
    returned (and logged) so the result states how it was seeded.
    """
    w, h = image_size
    try:
        K = intrinsics_from_homographies(homographies, image_size=image_size,
                                         zero_skew=mask.fix_skew or len(homographies) == 2)
        if _plausible(K, image_size):
            if mask.fix_skew:
                K[0, 1] = 0.0
            return K, "zhang"
        _log.debug("Zhang's closed form gave an implausible K %s", K.tolist())
    except CalibError as err:
        _log.debug("Zhang's closed form failed (%s)", err)
    if grids:
        from calib_ros.calibration.vanishing import intrinsics_from_vanishing

        try:
            K = intrinsics_from_vanishing(list(grids), image_size).K
            if _plausible(K, image_size):
                _log.info("initial intrinsics from vanishing points (Zhang ill-conditioned)")
                return np.array(K, float), "vanishing"
        except CalibError as err:
            _log.debug("vanishing-point intrinsics failed (%s)", err)
    _log.info("initial intrinsics from a field-of-view guess (closed forms ill-conditioned)")
    f = float(max(w, h))  # a ~53 degree horizontal field of view
    return np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]]), "fov_guess"


def _build_views(detections: Sequence[Detection], target: Target,
                 K: FloatArray | None,
                 mask: ParameterMask, model: str = "plumb_bob",
                 ) -> tuple[list[ViewData], FloatArray, str]:
    """Homography per view, closed-form K (unless given), per-view poses.

    An ``equidistant`` (fisheye) model is seeded by
    :func:`calib_ros.calibration.fisheye.initial_fisheye` instead (its images are not
    homographies of the board).
    """
    if not target.is_planar:
        raise InputError(f"target {target.name!r} is not planar; use the trihedral or DLT method")
    image_size = _image_size(detections)
    if model == EQUIDISTANT and K is None:
        return _build_fisheye_views(detections, target, image_size)
    obj = []
    for d in detections:
        if len(d) < MIN_POINTS_PER_VIEW:
            raise NotEnoughViewsError(
                f"a view has {len(d)} corners; at least {MIN_POINTS_PER_VIEW} are needed")
        obj.append(target.points_for_ids(d.point_ids))
    # The normalized DLT alone (METHODS.md 2 without its refinement): these homographies
    # only seed Zhang's closed form, which the bundle adjustment then refines by maximum
    # likelihood: refining each H first (an LM run per view) moves the seed a little and
    # the bundle's optimum not at all.
    hs = list(dlt_homographies([o[:, :2] for o in obj], [d.image_points for d in detections]))
    method = "given"
    if K is None:
        grids = chessboard_grids(detections, target) if target.name == "chessboard" else []
        K, method = _initial_intrinsics(hs, image_size, mask, grids=grids)
    Rs, ts = extrinsics_from_homographies(K, np.array(hs))
    rvecs = matrix_to_rotvec(Rs)
    views = [ViewData(o, d.image_points, rv, t)
             for d, o, rv, t in zip(detections, obj, rvecs, ts, strict=True)]
    return views, K, method


def _build_fisheye_views(detections: Sequence[Detection], target: Target,
                         image_size: tuple[int, int]) -> tuple[list[ViewData], FloatArray, str]:
    """Views of a fisheye camera seeded by the focal search on unprojected corners."""
    from calib_ros.calibration.fisheye import initial_fisheye

    obj = []
    for d in detections:
        if len(d) < MIN_POINTS_PER_VIEW:
            raise NotEnoughViewsError(
                f"a view has {len(d)} corners; at least {MIN_POINTS_PER_VIEW} are needed")
        obj.append(target.points_for_ids(d.point_ids))
    K, poses = initial_fisheye(image_size, [(o[:, :2], d.image_points)
                                            for o, d in zip(obj, detections, strict=True)])
    views = [ViewData(o, d.image_points, matrix_to_rotvec(R), t)
             for o, d, (R, t) in zip(obj, detections, poses, strict=True)]
    return views, K, "fisheye_focal_search"


def _fit_mono(detections: Sequence[Detection], target: Target,
              options: CalibrationOptions, *, final: bool = True) -> _MonoFit:
    """Closed form, refinement and outlier rejection of one camera.

    ``final=False`` (the mono stage of a stereo calibration) skips the covariance.
    """
    n_dist = distortion_size(options.model)
    views, K0, init = _build_views(detections, target, None, options.mask, options.model)
    if options.gate.enabled:
        # Refuse fronto-parallel sequences before the refinement: their focal length is
        # unobservable, and a bundle adjustment of a rank-deficient problem only wanders.
        tilt = max_tilt_deg(np.array([v.rvec0 for v in views]))
        if tilt < options.gate.min_tilt_deg:
            raise DegenerateGeometryError(
                f"all {len(views)} views are within {tilt:.1f} deg of fronto-parallel (need "
                f"{options.gate.min_tilt_deg:.0f}): the focal length is unobservable; tilt the "
                "board 20-45 deg left/right and up/down")
    cam0 = CameraModel(_image_size(detections), K0, np.zeros(n_dist), options.model)
    mask = options.mask
    # The covariance now, for when this fit stands (no outliers): cheaper than solving again.
    fit = refine([cam0], views, mask=mask, covariance=final)
    lengths = [len(v.image_points) for v in views]
    ids = np.concatenate([d.point_ids for d in detections]).astype(np.int64)
    inliers = [np.ones(n, bool) for n in lengths]
    n_out = 0
    if options.robust and _has_outliers(fit, lengths, ids, options):
        sigma = max(_robust_sigma(fit.residuals[0]), 1e-3)
        views = _with_poses(views, fit.rvecs, fit.tvecs)
        fit = refine(fit.cameras, views, mask=mask, loss="soft_l1", f_scale_px=2.0 * sigma,
                     covariance=False)
        inliers = _outlier_masks(fit, 0, lengths, ids, options)
        n_out = int(sum((~m).sum() for m in inliers))
        if n_out:
            _log.debug("dropping %d outlier corners of %d", n_out, sum(lengths))
        views = [ViewData(v.object_points[m], v.image_points[m], rv, tv)
                 for v, m, rv, tv in zip(views, inliers, fit.rvecs, fit.tvecs, strict=True)]
        if final:  # (a stereo calibration refines the inliers jointly next)
            fit = refine(fit.cameras, views, mask=mask)
    elif options.robust:  # no residual beyond the outlier threshold: the LS fit stands
        views = _with_poses(views, fit.rvecs, fit.tvecs)
    return _MonoFit(fit, tuple(views), tuple(inliers), init, n_out)


def _with_poses(views: Sequence[ViewData], rvecs: FloatArray, tvecs: FloatArray) -> list[ViewData]:
    """The views with their starting poses replaced by (V, 3) ``rvecs``, ``tvecs``."""
    return [ViewData(v.object_points, v.image_points, rv, tv)
            for v, rv, tv in zip(views, rvecs, tvecs, strict=True)]


def _per_view_rms(residuals: FloatArray, lengths: Sequence[int]) -> FloatArray:
    """(V,) RMS of each view's rows of the (M, 2) residuals, px (NaN for an empty view)."""
    return np.array([np.sqrt(np.mean(np.sum(r**2, axis=1))) if len(r) else np.nan
                     for r in _split(residuals, lengths)])


def _mono_result(fit: BundleResult, camera: int, views: Sequence[ViewData], rvecs: FloatArray,
                 tvecs: FloatArray, stamps: Sequence[int], init: str,
                 n_out: int) -> MonoCalibration:
    """The mono record of camera ``camera`` of a refinement (a non-finite covariance is None)."""
    lengths = [len(v.image_points) for v in views]
    res = fit.residuals[camera]
    names, cov = (fit.intrinsics_covariance[camera] if fit.intrinsics_covariance
                  else ((), None))
    return MonoCalibration(
        camera=fit.cameras[camera],
        rms_px=float(np.sqrt(np.mean(np.sum(res**2, axis=1)))),
        sigma=dict(fit.sigma[camera]),
        per_view_rms_px=_per_view_rms(res, lengths),
        rvecs=np.asarray(rvecs), tvecs=np.asarray(tvecs), outliers=n_out,
        n_points=int(sum(lengths)), view_stamps_ns=tuple(int(s) for s in stamps),
        init_method=init,
        sigma_model=dict(fit.sigma_model[camera]) if fit.sigma_model else {},
        covariance_names=tuple(names),
        covariance=None if cov is None or not np.isfinite(cov).all() else cov)


class _RigSigmas(TypedDict, total=False):
    """The rig sigma fields of :class:`StereoCalibration` (the ``_model`` ones optional)."""

    sigma_baseline_m: float
    sigma_rotation_rad: FloatArray
    sigma_T_m: FloatArray
    sigma_baseline_model_m: float
    sigma_rotation_model_rad: FloatArray


def _rig_sigmas(joint: BundleResult, T: FloatArray) -> _RigSigmas:
    """Compute the baseline and rotation sigmas of a stereo fit (view-clustered, white-noise).

    Args:
        joint: the joint stereo refinement (with its rig covariance).
        T: (3,) rig translation, right from left, m.

    Returns:
        The sigma fields of :class:`StereoCalibration`; the ``_model`` ones only when
        ``joint`` has a white-noise rig covariance.

    Raises:
        CalibError: ``joint`` has no rig covariance (not a stereo refinement).
    """
    if joint.cov_rig is None:
        raise CalibError("the stereo refinement returned no rig covariance")
    u = T / np.linalg.norm(T)
    cov = np.asarray(joint.cov_rig, dtype=float)
    out: _RigSigmas = {
        "sigma_baseline_m": float(np.sqrt(max(u @ cov[3:, 3:] @ u, 0.0))),
        "sigma_rotation_rad": np.sqrt(np.clip(np.diag(cov)[:3], 0.0, None)),
    }
    if joint.cov_rig_model is not None:
        cov_m = np.asarray(joint.cov_rig_model, dtype=float)
        out["sigma_baseline_model_m"] = float(np.sqrt(max(u @ cov_m[3:, 3:] @ u, 0.0)))
        out["sigma_rotation_model_rad"] = np.sqrt(np.clip(np.diag(cov_m)[:3], 0.0, None))
    out["sigma_T_m"] = np.sqrt(np.clip(np.diag(cov)[3:], 0.0, None))
    return out


def _stereo_result(cal_l: MonoCalibration, cal_r: MonoCalibration, R: FloatArray,
                   T: FloatArray, rect: Rectification, epi: EpipolarError,
                   joint: BundleResult) -> StereoCalibration:
    """The stereo record of a joint refinement, its rectification and epipolar error."""
    all_res = np.concatenate(joint.residuals)
    return StereoCalibration(
        left=cal_l, right=cal_r, R=R, T=T,
        rms_px=float(np.sqrt(np.mean(np.sum(all_res**2, axis=1)))),
        R1=rect.R1, R2=rect.R2, P1=rect.P1,
        P2=rect.P2, epipolar_px=epi.mean_px, epipolar_rms_px=epi.rms_px,
        per_view_epipolar_px=epi.per_view_px, **_rig_sigmas(joint, T))


def calibrate_mono(detections: Sequence[Detection], target: Target, *,
                   options: CalibrationOptions | None = None) -> MonoCalibration:
    """Calibrate one camera from detections of a planar target.

    Args:
        detections: one per view, all from images of the same size.
        target: the planar target detected.
        options: model, fixed parameters, robustness, quality gate.

    Returns:
        The estimate with its poses, per-view errors, outliers and covariance.

    Raises:
        InputError: a non-planar target, or images of different sizes.
        NotEnoughViewsError: fewer than 3 views, or a view with too few corners.
        DegenerateGeometryError: every view is nearly fronto-parallel (gate enabled).
        SolverError: the refinement failed.
        QualityGateError: the result fails the enabled quality gate.
    """
    options = options or CalibrationOptions()
    if len(detections) < 3:
        raise NotEnoughViewsError(f"{len(detections)} views cannot calibrate a camera; "
                                  "collect at least 3 (10 or more is good practice)")
    fit = _fit_mono(detections, target, options)
    b = fit.bundle
    cal = _mono_result(b, 0, fit.views, b.rvecs, b.tvecs, [d.stamp_ns for d in detections],
                       fit.init_method, fit.n_outliers)
    if options.gate.enabled:  # (its measures are not kept: a disabled gate only costs)
        _gate(options.gate, cameras=[("camera", cal)], detections=[detections], target=target,
              epipolar_px=None, result=cal)
    return cal


def calibrate_stereo(pairs: Sequence[tuple[Detection, Detection]], target: Target, *,
                     options: CalibrationOptions | None = None) -> StereoCalibration:
    """Calibrate both cameras and the rig jointly from synchronized detections.

    Args:
        pairs: (left, right) detections of the same target pose.
        target: the planar target.
        options: model, fixed parameters, robustness, quality gate.

    Returns:
        The joint estimate; ``R, T`` map left to right (x_right = R x_left + T).

    Raises:
        InputError: a non-planar target, or images of different sizes.
        NotEnoughViewsError: fewer than 3 pairs, or a view with too few corners.
        DegenerateGeometryError: every view is nearly fronto-parallel (gate enabled).
        SolverError: the refinement failed or returned no rig.
        QualityGateError: the result fails the enabled quality gate.
    """
    options = options or CalibrationOptions()
    if len(pairs) < 3:
        raise NotEnoughViewsError(f"{len(pairs)} stereo views cannot calibrate a rig; "
                                  "collect at least 3 (10 or more is good practice)")
    left = [p[0] for p in pairs]
    right = [p[1] for p in pairs]
    fl = _fit_mono(left, target, options, final=False)
    fr = _fit_mono(right, target, options, final=False)
    R0, T0 = rig_from_poses(fl.bundle.rvecs, fl.bundle.tvecs, fr.bundle.rvecs, fr.bundle.tvecs)
    right_obs = [(v, vr.object_points, vr.image_points) for v, vr in enumerate(fr.views)]
    views = list(fl.views)
    joint = refine([fl.bundle.cameras[0], fr.bundle.cameras[0]], views,
                   right_observations=right_obs, rig_rvec0=matrix_to_rotvec(R0), rig_T0=T0,
                   mask=options.mask)
    inl_l = list(fl.inliers)
    inl_r = list(fr.inliers)
    n_out_l, n_out_r = fl.n_outliers, fr.n_outliers
    if options.robust:  # one more pass: the joint fit may reveal points bad in one camera only
        ids_l = np.concatenate([d.point_ids[m] for d, m in zip(left, inl_l, strict=True)])
        ids_r = np.concatenate([d.point_ids[m] for d, m in zip(right, inl_r, strict=True)])
        ml = _outlier_masks(joint, 0, [len(v.image_points) for v in views],
                            ids_l.astype(np.int64), options)
        mr = _outlier_masks(joint, 1, [len(o[2]) for o in right_obs], ids_r.astype(np.int64),
                            options)
        if not all(m.all() for m in ml + mr):  # else the joint fit stands
            n_out_l += int(sum((~m).sum() for m in ml))
            n_out_r += int(sum((~m).sum() for m in mr))
            views = [ViewData(v.object_points[m], v.image_points[m], rv, tv)
                     for v, m, rv, tv in zip(views, ml, joint.rvecs, joint.tvecs, strict=True)]
            right_obs = [(v, o[m], i[m]) for (v, o, i), m in zip(right_obs, mr, strict=True)]
            inl_l = [_merge_mask(a, b) for a, b in zip(inl_l, ml, strict=True)]
            inl_r = [_merge_mask(a, b) for a, b in zip(inl_r, mr, strict=True)]
            joint = refine(joint.cameras, views, right_observations=right_obs,
                           rig_rvec0=joint.rig_rvec, rig_T0=joint.rig_T, mask=options.mask)
    if joint.rig_rvec is None or joint.rig_T is None or joint.cov_rig is None:
        raise SolverError("stereo refinement returned no rig transform")
    R = rotvec_to_matrix(joint.rig_rvec)
    T = joint.rig_T
    Rl = rotvec_to_matrix(joint.rvecs)
    rv_r = matrix_to_rotvec(np.einsum("ij,njk->nik", R, Rl))
    tv_r = joint.tvecs @ R.T + T
    stamps_l = [d.stamp_ns for d in left]
    cal_l = _mono_result(joint, 0, views, joint.rvecs, joint.tvecs, stamps_l, fl.init_method,
                         n_out_l)
    right_views = [ViewData(o, i, np.zeros(3), np.zeros(3)) for _, o, i in right_obs]
    cal_r = _mono_result(joint, 1, right_views, rv_r, tv_r, [d.stamp_ns for d in right],
                         fr.init_method, n_out_r)
    cam_l, cam_r = joint.cameras
    rect = rectify(cam_l, cam_r, R, T, rect_half_fov_deg=options.rect_half_fov_deg)
    common = []
    for dl, dr, ml_, mr_ in zip(left, right, inl_l, inl_r, strict=True):
        ids_l = dl.point_ids[ml_]
        ids_r = dr.point_ids[mr_]
        _both, il, ir = np.intersect1d(ids_l, ids_r, return_indices=True)
        common.append((dl.image_points[ml_][il], dr.image_points[mr_][ir]))
    epi = epipolar_error(cam_l, cam_r, rect, common)
    result = _stereo_result(cal_l, cal_r, R, T, rect, epi, joint)
    if options.gate.enabled:  # (its measures are not kept: a disabled gate only costs)
        _gate(options.gate, cameras=[("left", cal_l), ("right", cal_r)],
              detections=[left, right], target=target, epipolar_px=epi.mean_px, result=result)
    return result


__all__ = [
    "CalibrationOptions",
    "DegenerateGeometryError",
    "QualityGate",
    "calibrate_mono",
    "calibrate_stereo",
    "chessboard_grids",
    "corner_scales",
    "gate_advice",
    "gate_measures",
    "inlier_masks",
    "max_tilt_deg",
    "projection_sigma",
]


