"""Out-of-sample figures of a calibration: k-fold cross-validation and a halves check.

The RMS and epipolar error of a fit are measured on the views it used (after outlier
rejection), so they always look better than the calibration is. Here (METHODS.md 9):

- **k-fold cross-validation** (:func:`cross_validate_stereo`, :func:`cross_validate_mono`):
  view ``i`` goes to fold ``i mod k``; each fold is held out in turn, the cameras (and rig)
  are fitted on the other ``k - 1`` folds, and the held-out views are scored:

  * reprojection error: each held-out board pose is fitted with the fold's intrinsics
    fixed (``cv2.solvePnP``, iterative: homography start + Levenberg-Marquardt; a fisheye
    camera's pose by least squares through its own model, as ``cv2.solvePnP`` knows only
    the pinhole models), and the RMS of the corner residuals over all held-out corners
    (both cameras) is reported;
  * epipolar error (stereo): the held-out pairs are rectified with the fold's rig, and the
    mean over pairs of the per-pair RMS of y_left - y_right is reported, ROS
    camera_calibration's definition (:func:`calib_ros.core.stereo.epipolar_error`).

  The held-out views may be scored on corners of another detector (``judge``): a judge
  that is not the detector under test does not reward a detector's own biases.

  A fold fit starts from the full fit's parameters (cameras, rig, view poses) and runs one
  plain least-squares refinement (:func:`calib_ros.calibration.bundle.refine`, no
  covariance) on its training views, without the corners the full fit's outlier rule
  rejects (robust mode only): the full pipeline's soft-L1 pass is not repeated.

- **halves check** (:func:`halves_check`): two disjoint halves of the views (even and odd
  positions) are refined apart (from the full fit's parameters, as a fold), and
  ``z = (a - b) / sqrt(sa^2 + sb^2)`` is formed for fx, fy, cx, cy of each camera (and the
  stereo baseline). With honest sigmas about 95 % of ``|z|`` are at most 2.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeGuard

import cv2
import numpy as np
from numpy.typing import NDArray

from calib_ros.calibration.bundle import BundleResult, ViewData, refine
from calib_ros.calibration.calibrate import CalibrationOptions, inlier_masks
from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import CalibError, InputError
from calib_ros.core.observations import Detection
from calib_ros.core.pose import refine_pose
from calib_ros.core.results import MonoCalibration, StereoCalibration
from calib_ros.core.rotation import matrix_to_rotvec, rotvec_to_matrix
from calib_ros.core.stereo import epipolar_error, rectify
from calib_ros.core.targets import Target

FloatArray = NDArray[np.float64]

#: Views at and above which the command line cross-validates by default.
MIN_VIEWS_DEFAULT = 10
#: Default number of folds.
DEFAULT_FOLDS = 5
#: Fewest views per half for the halves check.
MIN_VIEWS_PER_HALF = 5
#: Function evaluations of a fold's warm-started refinement: from the full fit, Gauss-Newton
#: steps converge fast (test_warm_started_folds_reach_the_cold_fit_of_the_training_views).
FOLD_MAX_NFEV = 3
#: The parameters compared by the halves check (per camera; plus the baseline in stereo).
HALVES_PARAMETERS = ("fx", "fy", "cx", "cy")


@dataclass(frozen=True, slots=True)
class HalvesCheck:
    """Two disjoint halves calibrated and compared (METHODS.md eq. 9.3).

    Attributes:
        views: (views of the first half, views of the second half).
        z: difference over combined sigma by name (``left_fx`` ..., ``baseline``; mono:
            ``fx`` ...); NaN where a sigma is missing.
        values: (value of the first half, value of the second half) by name (px; m for
            the baseline).
    """

    views: tuple[int, int]
    z: dict[str, float]
    values: dict[str, tuple[float, float]]

    @property
    def fraction_within_2(self) -> float:
        """Share of finite |z| at most 2."""
        z = np.array([v for v in self.z.values() if np.isfinite(v)])
        return float(np.mean(np.abs(z) <= 2.0)) if len(z) else float("nan")

    @property
    def max_abs_z(self) -> float:
        """Largest finite |z|; NaN when there is none."""
        z = np.array([abs(v) for v in self.z.values() if np.isfinite(v)])
        return float(z.max()) if len(z) else float("nan")

    def to_json(self) -> dict[str, Any]:
        """Return the check as a JSON-ready dict (views, z, and the two summaries)."""
        return {"views": list(self.views), "z": dict(self.z),
                "fraction_within_2": self.fraction_within_2, "max_abs_z": self.max_abs_z}


@dataclass(frozen=True, slots=True)
class CrossValidation:
    """Out-of-sample figures (METHODS.md 9).

    Attributes:
        folds: number of folds k.
        reprojection_px: RMS of the held-out corner residuals (poses refitted with the
            fold's intrinsics fixed), all folds and cameras pooled, px.
        epipolar_px: mean over held-out pairs of the per-pair RMS of rectified
            y_left - y_right, px (None for mono).
        per_fold_reprojection_px: (k,) the same per fold.
        per_fold_epipolar_px: (k,) the same per fold (empty for mono).
        halves: the halves check, None when not computed.
    """

    folds: int
    reprojection_px: float
    epipolar_px: float | None
    per_fold_reprojection_px: tuple[float, ...]
    per_fold_epipolar_px: tuple[float, ...]
    halves: HalvesCheck | None = None

    def to_json(self) -> dict[str, Any]:
        """Return the figures as a JSON-ready dict (the ``--json`` output).

        Returns:
            ``folds``, ``reprojection_px``, ``epipolar_px``, the per-fold lists and, when
            computed, ``halves``.
        """
        out: dict[str, Any] = {"folds": self.folds, "reprojection_px": self.reprojection_px,
                               "epipolar_px": self.epipolar_px,
                               "per_fold_reprojection_px": list(self.per_fold_reprojection_px),
                               "per_fold_epipolar_px": list(self.per_fold_epipolar_px)}
        if self.halves is not None:
            out["halves"] = self.halves.to_json()
        return out


def default_folds(n_views: int) -> int:
    """Choose the default number of folds for a calibration of ``n_views`` views.

    Args:
        n_views: number of calibration views.

    Returns:
        :data:`DEFAULT_FOLDS` from :data:`MIN_VIEWS_DEFAULT` views on, else 0 (off).
    """
    return DEFAULT_FOLDS if n_views >= MIN_VIEWS_DEFAULT else 0


def max_folds(n_views: int, folds: int) -> int:
    """The most folds, at most ``folds``, that keep 3 training views in every fold.

    0 or 1 means ``n_views`` cannot be cross-validated.
    """
    k = min(folds, n_views)
    while k >= 2 and not _trains_enough(n_views, k):
        k -= 1
    return k


def _trains_enough(n_views: int, folds: int) -> bool:
    """Whether every fold of :func:`fold_indices` keeps at least 3 views to fit."""
    return n_views - -(-n_views // folds) >= 3


def fold_indices(n_views: int, folds: int) -> list[NDArray[np.int64]]:
    """Assign views to folds: view ``i`` is held out in fold ``i mod folds``.

    Args:
        n_views: number of views.
        folds: number of folds k.

    Returns:
        k arrays of the held-out view indices, one per fold.

    Raises:
        InputError: fewer than 2 folds, or fewer than 3 training views in a fold.
    """
    if folds < 2:
        raise InputError(f"cross-validation needs at least 2 folds, got {folds}")
    if not _trains_enough(n_views, folds):
        raise InputError(f"{n_views} views cannot be cross-validated with {folds} folds (each "
                         "fold must keep at least 3 views to fit); use fewer folds or "
                         "--no-cross-validation")
    return [np.arange(f, n_views, folds, dtype=np.int64) for f in range(folds)]


# --------------------------------------------------------------------------- scoring


def _fisheye_pose_residuals(camera: CameraModel, object_points: FloatArray,
                            image_points: FloatArray) -> FloatArray:
    """(N, 2) residuals of one fisheye view after fitting its pose with the camera fixed.

    ``cv2.solvePnP`` knows only OpenCV's pinhole distortion models (it would read k1..k4
    as k1, k2, p1, p2). The start is the fisheye initialization's pose of the calibrated
    camera (:func:`calib_ros.calibration.fisheye._view_pose`: homography of the near-axis
    rays on z = 1, or IPPE), then :func:`calib_ros.core.pose.refine_pose` through the
    camera's own model (eq. 1f) over all corners.
    """
    from calib_ros.calibration.fisheye import _view_pose

    obj = np.asarray(object_points, float).reshape(-1, 3)
    img = np.asarray(image_points, float).reshape(-1, 2)
    try:
        R0, t0 = _view_pose(camera, obj[:, :2], img)
    except CalibError:
        return np.full((len(obj), 2), np.nan)
    fit = refine_pose(camera, obj, img, matrix_to_rotvec(R0), t0)
    if not fit.converged:  # as a failed cv2.solvePnP: the view is not scored
        return np.full((len(obj), 2), np.nan)
    return camera.project_world(rotvec_to_matrix(fit.rvec), fit.tvec, obj) - img


def _pose_residuals(camera: CameraModel, object_points: FloatArray,
                    image_points: FloatArray) -> FloatArray:
    """(N, 2) residuals of one view after fitting its pose with the intrinsics fixed."""
    if camera.is_fisheye:
        return _fisheye_pose_residuals(camera, object_points, image_points)
    obj = np.ascontiguousarray(object_points, np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(image_points, np.float64).reshape(-1, 1, 2)
    try:
        ok, rvec, tvec = cv2.solvePnP(obj, img, camera.K, camera.D, flags=cv2.SOLVEPNP_ITERATIVE)
    except cv2.error as err:
        raise CalibError(f"held-out pose fit failed: {err}") from err
    if not ok:
        return np.full((len(object_points), 2), np.nan)
    uv = camera.project_world(rotvec_to_matrix(np.asarray(rvec, dtype=float).ravel()),
                              np.asarray(tvec, dtype=float).ravel(), object_points)
    return uv - np.asarray(image_points, float)


def held_out_reprojection(camera: CameraModel, detections: Sequence[Detection],
                          target: Target) -> FloatArray:
    """(M, 2) corner residuals of views the camera was not fitted on (METHODS.md eq. 9.1).

    Each view's board pose is fitted by ``cv2.solvePnP`` with the camera fixed (a fisheye
    camera's by :func:`_fisheye_pose_residuals`).

    Args:
        camera: the fitted camera.
        detections: the held-out views (at least 4 corners each; others are skipped).
        target: the planar target.

    Returns:
        (M, 2) projected minus observed corners of all scored views, px (NaN rows for a
        view whose pose fit fails).

    Raises:
        CalibError: OpenCV's pose fit raised.
    """
    out = [_pose_residuals(camera, target.points_for_ids(d.point_ids), d.image_points)
           for d in detections if len(d) >= 4]
    return np.concatenate(out) if out else np.zeros((0, 2))


def held_out_epipolar(left: CameraModel, right: CameraModel, R: FloatArray, T: FloatArray,
                      pairs: Sequence[tuple[Detection, Detection]]) -> FloatArray:
    """(V,) per-pair RMS of rectified y_left - y_right of held-out pairs (METHODS.md eq. 9.2).

    Args:
        left: the fitted left camera.
        right: the fitted right camera.
        R: (3, 3) rotation of the rig, right from left (x_r = R x_l + T).
        T: (3,) translation of the rig, right from left, m.
        pairs: held-out (left, right) detections; their common ids are compared.

    Returns:
        (V,) RMS of y_left - y_right per pair with common ids, px (empty when none).
    """
    rect = rectify(left, right, R, T)
    views = []
    for dl, dr in pairs:
        _, il, ir = np.intersect1d(dl.point_ids, dr.point_ids, return_indices=True)
        if len(il):
            views.append((dl.image_points[il], dr.image_points[ir]))
    if not views:
        return np.zeros(0)
    return np.asarray(epipolar_error(left, right, rect, views).per_view_px, float)


def _rms(residuals: FloatArray) -> float:
    """RMS of the finite rows of (M, 2) residuals, px (NaN when there is none)."""
    r = np.asarray(residuals, float).reshape(-1, 2)
    r = r[np.isfinite(r).all(axis=1)]
    return float(np.sqrt(np.mean(np.sum(r**2, axis=1)))) if len(r) else float("nan")


# --------------------------------------------------------------------------- fold fits


@dataclass(frozen=True, slots=True)
class _Start:
    """One camera's views as the full fit left them: what every fold fit starts from.

    Computed once per cross-validation (the folds and the halves share it).

    Attributes:
        objects: per view, the board points of its detected ids (m).
        images: per view, its detected corners (px).
        ids: per view, its board point ids.
        rvecs: per view, the full fit's board pose (rotation vector; left camera or mono).
        tvecs: per view, the full fit's board translation (m; left camera or mono).
        residuals: per view, the full fit's projection minus the corners (px), for the
            outlier rule of the robust mode; None without it.
    """

    objects: tuple[FloatArray, ...]
    images: tuple[FloatArray, ...]
    ids: tuple[NDArray[np.int64], ...]
    rvecs: tuple[FloatArray, ...]
    tvecs: tuple[FloatArray, ...]
    residuals: tuple[FloatArray, ...] | None


def _start(camera: CameraModel, detections: Sequence[Detection], target: Target,
           R: FloatArray, t: FloatArray, robust: bool) -> _Start:
    """The full fit's views of one camera with board poses ``R`` (V, 3, 3), ``t`` (V, 3)."""
    objects = tuple(target.points_for_ids(d.point_ids) for d in detections)
    residuals = None
    if robust:
        residuals = tuple(camera.project_world(R[i], t[i], o) - d.image_points
                          for i, (o, d) in enumerate(zip(objects, detections, strict=True)))
    return _Start(objects, tuple(d.image_points for d in detections),
                  tuple(d.point_ids for d in detections),
                  tuple(matrix_to_rotvec(R[i]) for i in range(len(detections))),
                  tuple(t[i] for i in range(len(detections))), residuals)


def _mono_start(detections: Sequence[Detection], target: Target, full: MonoCalibration,
                robust: bool) -> _Start:
    """The warm start of a mono calibration's folds."""
    return _start(full.camera, detections, target, rotvec_to_matrix(full.rvecs),
                  np.asarray(full.tvecs), robust)


def _stereo_start(pairs: Sequence[tuple[Detection, Detection]], target: Target,
                  full: StereoCalibration, robust: bool) -> tuple[_Start, _Start]:
    """The warm start of a stereo calibration's folds: (left, right).

    The right camera's board poses are the left ones through the rig (only its residuals
    are used).
    """
    Rl = rotvec_to_matrix(full.left.rvecs)
    tl = np.asarray(full.left.tvecs)
    Rr = np.stack([full.R @ R for R in Rl]) if len(Rl) else Rl
    tr = np.stack([full.R @ t + full.T for t in tl]) if len(tl) else tl
    return (_start(full.left.camera, [p[0] for p in pairs], target, Rl, tl, robust),
            _start(full.right.camera, [p[1] for p in pairs], target, Rr, tr, robust))


def _kept(start: _Start, train: NDArray[np.int64],
          options: CalibrationOptions) -> list[NDArray[np.bool_]]:
    """Per training view, the corners the pipeline's outlier rule keeps.

    :func:`calib_ros.calibration.calibrate.inlier_masks` on the training views; all of
    them without the robust mode.
    """
    if start.residuals is None:
        return [np.ones(len(start.ids[i]), bool) for i in train]
    return inlier_masks([start.residuals[i] for i in train], [start.ids[i] for i in train],
                        options)


def _fit_fold_stereo(starts: tuple[_Start, _Start], train: NDArray[np.int64],
                     full: StereoCalibration, options: CalibrationOptions, *,
                     covariance: bool = False) -> BundleResult:
    """Warm-started joint refinement on the training views (rig in ``rig_rvec, rig_T``)."""
    left, right = starts
    views = [ViewData(left.objects[i][m], left.images[i][m], left.rvecs[i], left.tvecs[i])
             for i, m in zip(train, _kept(left, train, options), strict=True)]
    right_obs = [(v, right.objects[i][m], right.images[i][m])
                 for v, (i, m) in enumerate(zip(train, _kept(right, train, options),
                                                strict=True))]
    fit = refine([full.left.camera, full.right.camera], views, right_observations=right_obs,
                 rig_rvec0=matrix_to_rotvec(full.R), rig_T0=np.asarray(full.T, float),
                 mask=options.mask, max_nfev=FOLD_MAX_NFEV, covariance=covariance)
    if fit.rig_rvec is None or fit.rig_T is None or fit.cov_rig is None:
        raise CalibError("a cross-validation fold returned no rig transform")
    return fit


def _fit_fold_mono(start: _Start, train: NDArray[np.int64], full: MonoCalibration,
                   options: CalibrationOptions, *, covariance: bool = False) -> BundleResult:
    """Warm-started refinement of one camera on the training views ``train``."""
    views = [ViewData(start.objects[i][m], start.images[i][m], start.rvecs[i], start.tvecs[i])
             for i, m in zip(train, _kept(start, train, options), strict=True)]
    return refine([full.camera], views, mask=options.mask, max_nfev=FOLD_MAX_NFEV,
                  covariance=covariance)


def _rig(fit: BundleResult) -> tuple[FloatArray, FloatArray]:
    """Return the rig of a stereo fold fit as (R, T), right from left.

    Args:
        fit: a stereo refinement.

    Returns:
        (3, 3) rotation and (3,) translation (m), x_r = R x_l + T.

    Raises:
        CalibError: ``fit`` has no rig (not a stereo refinement).
    """
    if fit.rig_rvec is None or fit.rig_T is None:
        raise CalibError("the stereo fold refinement returned no rig")
    return rotvec_to_matrix(np.asarray(fit.rig_rvec, dtype=float)), np.asarray(fit.rig_T,
                                                                               dtype=float)


def _check_judge(judge: Sequence[Any] | None, n: int) -> None:
    """Check that a judge, when given, has one entry per calibration view.

    Args:
        judge: the judge views, or None.
        n: number of calibration views.

    Raises:
        InputError: ``judge`` has another length.
    """
    if judge is not None and len(judge) != n:
        raise InputError(f"{len(judge)} judge views for {n} calibration views; give one per "
                         "view, in the same order")


def cross_validate_stereo(pairs: Sequence[tuple[Detection, Detection]], target: Target,
                          full: StereoCalibration, *, options: CalibrationOptions | None = None,
                          folds: int = DEFAULT_FOLDS,
                          judge: Sequence[tuple[Detection, Detection]] | None = None,
                          halves: bool = True) -> CrossValidation:
    """k-fold cross-validated reprojection and epipolar errors of a stereo calibration.

    Args:
        pairs: the (left, right) detections ``full`` was fitted on, in its view order.
        target: the planar target.
        full: the calibration of all ``pairs`` (its parameters start every fold's fit).
        options: the options ``full`` was fitted with (mask, robust rule).
        folds: number of folds (view ``i`` is held out in fold ``i mod folds``).
        judge: optional (left, right) detections of the same views by another detector,
            on which the held-out views are scored (default: ``pairs``).
        halves: also run :func:`halves_check` when there are enough views.

    Returns:
        The held-out reprojection and epipolar figures.

    Raises:
        InputError: too few views for the folds, a calibration of another view count, or
            a judge of another length.
    """
    options = options or CalibrationOptions()
    if len(full.left.rvecs) != len(pairs):
        raise InputError(f"the calibration has {len(full.left.rvecs)} views but {len(pairs)} "
                         "pairs were given; pass the pairs it was fitted on")
    _check_judge(judge, len(pairs))
    scored = judge if judge is not None else pairs
    all_res: list[FloatArray] = []
    all_epi: list[FloatArray] = []
    fold_rep: list[float] = []
    fold_epi: list[float] = []
    n = len(pairs)
    starts = _stereo_start(pairs, target, full, options.robust)
    for test in fold_indices(n, folds):
        train = np.setdiff1d(np.arange(n), test)
        fit = _fit_fold_stereo(starts, train, full, options)
        cl, cr = fit.cameras
        R, T = _rig(fit)
        held = [scored[i] for i in test]
        res = np.concatenate([held_out_reprojection(cl, [p[0] for p in held], target),
                              held_out_reprojection(cr, [p[1] for p in held], target)])
        epi = held_out_epipolar(cl, cr, R, T, held)
        all_res.append(res)
        all_epi.append(epi)
        fold_rep.append(_rms(res))
        fold_epi.append(float(np.mean(epi)) if len(epi) else float("nan"))
    epis = np.concatenate(all_epi)
    check = None
    if halves and n >= 2 * MIN_VIEWS_PER_HALF:
        check = _halves(n, lambda half: _half_values_stereo(starts, half, full, options))
    return CrossValidation(folds, _rms(np.concatenate(all_res)),
                           float(np.mean(epis)) if len(epis) else float("nan"),
                           tuple(fold_rep), tuple(fold_epi), check)


def cross_validate_mono(detections: Sequence[Detection], target: Target,
                        full: MonoCalibration, *, options: CalibrationOptions | None = None,
                        folds: int = DEFAULT_FOLDS, judge: Sequence[Detection] | None = None,
                        halves: bool = True) -> CrossValidation:
    """Cross-validate one camera's calibration by k folds (METHODS.md 9).

    As :func:`cross_validate_stereo` for a single camera; ``epipolar_px`` is None and
    ``per_fold_epipolar_px`` empty.

    Args:
        detections: the views ``full`` was fitted on, in its order.
        target: the planar target.
        full: the calibration on all views (its mask, model and starting point are reused).
        options: calibration options of the fold fits (defaults when None).
        folds: number of folds k.
        judge: views scored in place of ``detections`` (same length and order), or None.
        halves: also run :func:`halves_check` when there are enough views.

    Returns:
        The held-out reprojection figures.

    Raises:
        InputError: too few views for the folds, a calibration of another view count, or
            a judge of another length.
    """
    options = options or CalibrationOptions()
    if len(full.rvecs) != len(detections):
        raise InputError(f"the calibration has {len(full.rvecs)} views but {len(detections)} "
                         "detections were given; pass the detections it was fitted on")
    _check_judge(judge, len(detections))
    scored = judge if judge is not None else detections
    n = len(detections)
    all_res: list[FloatArray] = []
    fold_rep: list[float] = []
    start = _mono_start(detections, target, full, options.robust)
    for test in fold_indices(n, folds):
        train = np.setdiff1d(np.arange(n), test)
        cam = _fit_fold_mono(start, train, full, options).cameras[0]
        res = held_out_reprojection(cam, [scored[i] for i in test], target)
        all_res.append(res)
        fold_rep.append(_rms(res))
    check = None
    if halves and n >= 2 * MIN_VIEWS_PER_HALF:
        check = _halves(n, lambda half: _half_values_mono(start, half, full, options))
    return CrossValidation(folds, _rms(np.concatenate(all_res)), None, tuple(fold_rep), (),
                           check)


# --------------------------------------------------------------------------- halves


def _camera_values(camera: CameraModel, sigma: dict[str, float],
                   prefix: str) -> dict[str, tuple[float, float]]:
    """Return (value, sigma) of each :data:`HALVES_PARAMETERS` name, keyed ``prefix + name``.

    A parameter missing from ``sigma`` (fixed) gets a NaN sigma.
    """
    vals = {"fx": camera.fx, "fy": camera.fy, "cx": camera.cx, "cy": camera.cy}
    return {f"{prefix}{k}": (float(vals[k]), float(sigma.get(k, float("nan"))))
            for k in HALVES_PARAMETERS}


def _are_pairs(views: Sequence[tuple[Detection, Detection]] | Sequence[Detection]
               ) -> TypeGuard[Sequence[tuple[Detection, Detection]]]:
    """Whether ``views`` are (left, right) pairs (no element is a single detection)."""
    return not any(isinstance(v, Detection) for v in views)


def _are_detections(views: Sequence[tuple[Detection, Detection]] | Sequence[Detection]
                    ) -> TypeGuard[Sequence[Detection]]:
    """Whether every element of ``views`` is a single detection."""
    return all(isinstance(v, Detection) for v in views)


def _half_values_stereo(starts: tuple[_Start, _Start], half: NDArray[np.int64],
                        full: StereoCalibration,
                        options: CalibrationOptions) -> dict[str, tuple[float, float]]:
    """(value, sigma) of fx, fy, cx, cy of both cameras and the baseline, fitted on ``half``."""
    fit = _fit_fold_stereo(starts, half, full, options, covariance=True)
    T = _rig(fit)[1]
    if fit.cov_rig is None:
        raise CalibError("the halves' stereo refinement returned no rig covariance")
    u = T / np.linalg.norm(T)
    return {**_camera_values(fit.cameras[0], fit.sigma[0], "left_"),
            **_camera_values(fit.cameras[1], fit.sigma[1], "right_"),
            "baseline": (float(np.linalg.norm(T)),
                         float(np.sqrt(u @ fit.cov_rig[3:, 3:] @ u)))}


def _half_values_mono(start: _Start, half: NDArray[np.int64], full: MonoCalibration,
                      options: CalibrationOptions) -> dict[str, tuple[float, float]]:
    """(value, sigma) of fx, fy, cx, cy of one camera, fitted on the views ``half``."""
    fit = _fit_fold_mono(start, half, full, options, covariance=True)
    return _camera_values(fit.cameras[0], fit.sigma[0], "")


def halves_check(views: Sequence[tuple[Detection, Detection]] | Sequence[Detection],
                 target: Target, full: StereoCalibration | MonoCalibration, *,
                 options: CalibrationOptions | None = None) -> HalvesCheck:
    """Calibrate the even- and the odd-position views apart and compare (METHODS.md eq. 9.3).

    Each half is refined on its own views from the full fit's parameters (as a fold,
    with the covariance): the same optimum as a cold calibration of the half. The sigmas
    are the bundle's (those the full pipeline reports).

    Args:
        views: the (left, right) pairs (stereo) or detections (mono) ``full`` was fitted on.
        target: the planar target.
        full: the calibration of all ``views``.
        options: the options ``full`` was fitted with.

    Returns:
        Per parameter (fx, fy, cx, cy of each camera; stereo baseline) the two values and
        the z of their difference.

    Raises:
        InputError: fewer than :data:`MIN_VIEWS_PER_HALF` views per half, or pairs for a
            mono calibration (single detections for a stereo one).
    """
    options = options or CalibrationOptions()
    n = len(views)
    if n < 2 * MIN_VIEWS_PER_HALF:
        raise InputError(f"{n} views are too few for a halves check (need "
                         f"{2 * MIN_VIEWS_PER_HALF})")
    if isinstance(full, StereoCalibration):
        if not _are_pairs(views):
            raise InputError("a stereo calibration's halves check needs its (left, right) "
                             "pairs")
        starts = _stereo_start(views, target, full, options.robust)
        return _halves(n, lambda half: _half_values_stereo(starts, half, full, options))
    if not _are_detections(views):
        raise InputError("a mono calibration's halves check needs its detections, not "
                         "pairs")
    start = _mono_start(views, target, full, options.robust)
    return _halves(n, lambda half: _half_values_mono(start, half, full, options))


def _halves(n: int, values_of: Callable[[NDArray[np.int64]], dict[str, tuple[float, float]]]
            ) -> HalvesCheck:
    """The halves check of ``n`` views (eq. 9.3): ``values_of(half)`` fits one half."""
    halves = [np.arange(0, n, 2), np.arange(1, n, 2)]
    values = [values_of(half) for half in halves]
    z = {}
    for name, (a, sa) in values[0].items():
        b, sb = values[1][name]
        s = float(np.hypot(sa, sb))
        z[name] = (a - b) / s if np.isfinite(s) and s > 0 else float("nan")
    return HalvesCheck((len(halves[0]), len(halves[1])), z,
                       {k: (values[0][k][0], values[1][k][0]) for k in values[0]})


__all__ = [
    "DEFAULT_FOLDS",
    "MIN_VIEWS_DEFAULT",
    "CrossValidation",
    "HalvesCheck",
    "cross_validate_mono",
    "cross_validate_stereo",
    "default_folds",
    "fold_indices",
    "halves_check",
    "held_out_epipolar",
    "held_out_reprojection",
    "max_folds",
]
