"""Calibration from one image of a trihedral target (METHODS.md section 4).

The target is three planar boards on the faces of a rectangular corner; the vertex
is the world origin and the boards lie on the planes X-Y (Z = 0), X-Z (Y = 0) and
Y-Z (X = 0). One image gives three homographies that share one camera, so one
image determines K (Zhang's closed form with 6 equations on b, METHODS.md eq. 2)
and the pose. Steps, as in the tracking paper:

1. H_XY from (X, Y), H_XZ from (X, Z), H_YZ from (Y, Z) (:func:`fit_plane_homographies`).
2. K from the 6 rows of eq. (2) (:func:`calib_ros.calibration.zhang.intrinsics_from_homographies`).
3. One pose per plane with its axis-assignment rule (:func:`pose_from_plane`; the
   printed YZ case defines k twice, i = j x k is meant).
4. The three poses merged (:func:`merge_poses`): Gibbs parameters averaged as the
   paper does, or quaternion averaging (Markley, robust; the default).
5. All parameters refined by minimizing the reprojection error
   (:func:`refine_single_image`, i.e. :func:`calib_ros.calibration.bundle.refine_mono` with
   one view): the paper's 11 parameters alpha, beta, gamma, u0, v0, rotation,
   translation; optionally gamma = 0 and free distortion coefficients.

Nomenclature: ``R, t`` map world to camera (x_cam = R x_world + t, M_ext = [R | t]);
the camera's position and orientation in the world are r_cam = -R^T t and
A_cam = R^T (M_ext = [A_cam^T | -A_cam^T r_cam], METHODS.md section 1).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calib_ros.calibration.bundle import ViewData, refine_mono
from calib_ros.calibration.homography import Homography, fit_homography
from calib_ros.calibration.zhang import intrinsics_from_homographies
from calib_ros.core.camera import DISTORTION_NAMES, CameraModel, ParameterMask
from calib_ros.core.errors import (
    DegenerateGeometryError,
    InputError,
    NotEnoughPointsError,
)
from calib_ros.core.rotation import (
    average_rotations,
    average_rotations_gibbs,
    matrix_to_rotvec,
    orthonormalize,
    rotvec_to_matrix,
)

FloatArray = NDArray[np.float64]

_LOG = logging.getLogger(__name__)

#: Plane labels of the trihedral target.
PLANES = ("XY", "XZ", "YZ")
#: plane -> (world axis of the first plane coordinate, of the second, of the zero one).
PLANE_AXES: dict[str, tuple[int, int, int]] = {"XY": (0, 1, 2), "XZ": (0, 2, 1),
                                               "YZ": (1, 2, 0)}
MERGE_METHODS = ("quaternion", "gibbs")
#: Points needed before distortion coefficients may be freed.
MIN_POINTS_FOR_DISTORTION = 30
_MIN_POINTS_PER_PLANE = 4


@dataclass(frozen=True, slots=True, eq=False)
class PlaneHomography:
    """Homography of one face of the trihedral.

    Attributes:
        plane: ``XY``, ``XZ`` or ``YZ``.
        homography: plane coordinates (m) -> pixels; for XZ the plane coordinates
            are (X, Z), for YZ (Y, Z).
        n_points: number of correspondences on the plane.
    """

    plane: str
    homography: Homography
    n_points: int


@dataclass(frozen=True, slots=True, eq=False, kw_only=True)
class PointCalibration:
    """A camera calibrated from one image of known 3-D points.

    Attributes:
        method: ``trihedral`` or ``dlt``.
        camera: refined intrinsics (K, D, image size).
        R: (3, 3) world to camera rotation (x_cam = R x_world + t).
        t: (3,) world to camera translation (world units).
        rms_px: RMS reprojection error over all points (px).
        max_px: largest reprojection error (px).
        per_plane_rms_px: RMS per plane label (``all`` when the points carry none).
        sigma: one standard deviation per estimated parameter: ``fx, fy, cx, cy``
            (``skew`` when free), freed distortion names, ``rvec_x.. rvec_z`` (rad),
            ``tvec_x.. tvec_z`` and ``r_cam_x.. r_cam_z`` (world units).
        residuals_px: (N, 2) reprojection residuals, projected minus measured (px).
        K_initial: (3, 3) the closed-form K before refinement.
        R_initial, t_initial: the merged closed-form pose before refinement.
        n_points: number of correspondences.
        nfev: function evaluations of the refinement.
    """

    method: str
    camera: CameraModel
    R: FloatArray
    t: FloatArray
    rms_px: float
    max_px: float
    per_plane_rms_px: dict[str, float]
    sigma: dict[str, float]
    residuals_px: FloatArray
    K_initial: FloatArray
    R_initial: FloatArray
    t_initial: FloatArray
    n_points: int
    nfev: int = 0

    @property
    def K(self) -> FloatArray:
        """(3, 3) camera matrix of the fitted camera."""
        return self.camera.K

    @property
    def r_cam(self) -> FloatArray:
        """(3,) camera position in the world frame: -R^T t."""
        return -self.R.T @ self.t

    @property
    def A_cam(self) -> FloatArray:
        """(3, 3) camera orientation in the world (columns = camera axes): R^T."""
        return self.R.T

    @property
    def M_ext(self) -> FloatArray:
        """(3, 4) extrinsic matrix [A_cam^T | -A_cam^T r_cam] = [R | t]."""
        return np.column_stack([self.R, self.t])

    @property
    def P(self) -> FloatArray:
        """(3, 4) projection matrix K [R | t] (eq. 1, without distortion)."""
        return self.camera.K @ self.M_ext


def plane_coordinates(object_points: FloatArray, plane: str) -> FloatArray:
    """(N, 2) in-plane coordinates of (N, 3) world points.

    XY -> (X, Y), XZ -> (X, Z), YZ -> (Y, Z): the order in which H_XY, H_XZ, H_YZ are fitted.
    """
    a, b, _ = PLANE_AXES[plane]
    P = np.asarray(object_points, float)
    return P[:, [a, b]]


def check_correspondences(object_points: FloatArray, image_points: FloatArray
                          ) -> tuple[FloatArray, FloatArray]:
    """Validate (N, 3) world and (N, 2) image points; return them as float arrays."""
    obj = np.asarray(object_points, float)
    img = np.asarray(image_points, float)
    if obj.ndim != 2 or obj.shape[1] != 3:
        raise InputError(f"object points must be shaped (N, 3), got {obj.shape}")
    if img.ndim != 2 or img.shape[1] != 2 or len(img) != len(obj):
        raise InputError(f"image points must be shaped ({len(obj)}, 2) like the object "
                         f"points, got {img.shape}")
    if not (np.isfinite(obj).all() and np.isfinite(img).all()):
        raise InputError("points contain NaN or Inf; remove those rows")
    return obj, img


def _check_spread(xy: FloatArray, what: str) -> None:
    """Refuse points that lie on one line (the homography is undetermined)."""
    centered = xy - xy.mean(axis=0)
    sv = np.linalg.svd(centered, compute_uv=False)
    if not sv[0] > 0 or sv[1] < 1e-9 * sv[0]:
        raise DegenerateGeometryError(
            f"the {len(xy)} points of {what} are collinear (their world coordinates lie on "
            "one line); a homography needs points spread over the plane")


def fit_plane_homographies(object_points: FloatArray, image_points: FloatArray,
                           planes: Sequence[str]) -> tuple[PlaneHomography, ...]:
    """Homographies of the trihedral's faces (METHODS.md sections 2 and 4).

    Args:
        object_points: (N, 3) world points (world units); a point labelled ``XZ`` has
            Y = 0, etc.
        image_points: (N, 2) pixels (origin top-left, v down).
        planes: (N,) labels ``XY``, ``XZ`` or ``YZ``.

    Returns:
        One :class:`PlaneHomography` per plane that has points, in :data:`PLANES` order.

    Raises:
        InputError: unknown label, or a point off its labelled plane.
        NotEnoughPointsError: a plane has fewer than 4 points.
        DegenerateGeometryError: a plane's points are collinear.
    """
    obj, img = check_correspondences(object_points, image_points)
    labels = np.array([str(p).strip().upper() for p in planes])
    if len(labels) != len(obj):
        raise InputError(f"{len(labels)} plane labels for {len(obj)} points")
    unknown = sorted(set(labels.tolist()) - set(PLANES))
    if unknown:
        first = int(np.flatnonzero(labels == unknown[0])[0])
        raise InputError(f"unknown plane label {unknown[0]!r} (point {first}); the trihedral "
                         "method needs XY, XZ or YZ (use the dlt method for other targets)")
    scale = max(float(np.abs(obj).max()), 1e-12)
    out = []
    for plane in PLANES:
        idx = np.flatnonzero(labels == plane)
        if len(idx) == 0:
            continue
        zero_axis = PLANE_AXES[plane][2]
        off = np.flatnonzero(np.abs(obj[idx, zero_axis]) > 1e-9 * scale)
        if len(off):
            k = int(idx[off[0]])
            raise InputError(f"point {k} is labelled {plane} but has {'XYZ'[zero_axis]} = "
                             f"{obj[k, zero_axis]:g}; points on plane {plane} have "
                             f"{'XYZ'[zero_axis]} = 0 (vertex = world origin)")
        if len(idx) < _MIN_POINTS_PER_PLANE:
            raise NotEnoughPointsError(
                f"plane {plane} has {len(idx)} points; a homography needs at least "
                f"{_MIN_POINTS_PER_PLANE} (the paper uses 10 and more)")
        xy = plane_coordinates(obj[idx], plane)
        _check_spread(xy, f"plane {plane}")
        out.append(PlaneHomography(plane, fit_homography(xy, img[idx]), len(idx)))
    return tuple(out)


def pose_from_plane(K: FloatArray, H: FloatArray, plane: str) -> tuple[FloatArray, FloatArray]:
    """World-to-camera pose from one face's homography (METHODS.md section 4).

    With k_i = K^-1 h_i and e = mean(1/|k_1|, 1/|k_2|):
    XY: i = k1/|k1|, j = k2/|k2|, k = i x j; XZ: i = k1/|k1|, k = k2/|k2|, j = k x i;
    YZ: j = k1/|k1|, k = k2/|k2|, i = j x k. t = e k_3; [i j k] orthonormalized by SVD.
    H is known up to sign: the sign is chosen so the vertex is in front (t_z > 0).

    Returns:
        (R (3, 3), t (3,)) with x_cam = R x_world + t; the columns of R are the world
        unit vectors i, j, k seen from the camera.
    """
    k1, k2, k3 = (np.linalg.inv(K) @ np.asarray(H, float)).T
    e = 0.5 * (1.0 / np.linalg.norm(k1) + 1.0 / np.linalg.norm(k2))
    if k3[2] < 0:
        k1, k2, k3 = -k1, -k2, -k3
    a = k1 / np.linalg.norm(k1)
    b = k2 / np.linalg.norm(k2)
    if plane == "XY":
        i, j = a, b
        k = np.cross(i, j)
    elif plane == "XZ":
        i, k = a, b
        j = np.cross(k, i)
    elif plane == "YZ":
        j, k = a, b
        i = np.cross(j, k)  # the printed source defines k twice here
    else:
        raise InputError(f"unknown plane {plane!r}; use one of {PLANES}")
    return orthonormalize(np.column_stack([i, j, k])), e * k3


def merge_poses(rotations: Sequence[FloatArray], translations: Sequence[FloatArray], *,
                method: str = "quaternion") -> tuple[FloatArray, FloatArray]:
    """Mean pose: rotations averaged by quaternions (Markley) or Gibbs parameters.

    Args:
        rotations: (3, 3) rotation estimates.
        translations: (3,) translation estimates (arithmetic mean).
        method: ``quaternion`` (robust) or ``gibbs`` (the paper; nearby rotations only).
    """
    Rs = np.asarray(rotations, float)
    if method == "quaternion":
        R = average_rotations(Rs)
    elif method == "gibbs":
        R = average_rotations_gibbs(Rs)
    else:
        raise InputError(f"unknown pose merge method {method!r}; use one of {MERGE_METHODS}")
    return R, np.mean(np.asarray(translations, float), axis=0)


def image_size_from_points(image_points: FloatArray,
                           K: FloatArray | None = None) -> tuple[int, int]:
    """Image size guessed when it is not given.

    It holds all points and, given K, has its centre at the principal point
    (width = 2 u0 + 1, height = 2 v0 + 1).
    """
    w = int(np.ceil(max(image_points[:, 0].max(), 1.0))) + 1
    h = int(np.ceil(max(image_points[:, 1].max(), 1.0))) + 1
    if K is not None and np.isfinite(K).all():
        w = max(w, round(2 * K[0, 2] + 1))
        h = max(h, round(2 * K[1, 2] + 1))
    return w, h


def _mask(*, fix_skew: bool, free_distortion: Sequence[str], n_points: int) -> ParameterMask:
    free = tuple(free_distortion)
    unknown = sorted(set(free) - set(DISTORTION_NAMES[:5]))
    if unknown:
        raise InputError(f"unknown distortion coefficient(s) {unknown}; use names from "
                         f"{DISTORTION_NAMES[:5]}")
    if free and n_points < MIN_POINTS_FOR_DISTORTION:
        raise NotEnoughPointsError(
            f"{n_points} points are too few to free distortion {list(free)}; need at least "
            f"{MIN_POINTS_FOR_DISTORTION} (or keep distortion fixed at zero)")
    return ParameterMask(fix_skew=fix_skew, equal_focal=False, fix_principal_point=False,
                         fix_distortion=tuple(n for n in DISTORTION_NAMES if n not in free))


def _camera_position_sigma(R: FloatArray, t: FloatArray, cov_pose: FloatArray) -> FloatArray:
    """(3,) sigma of r_cam = -R(rvec)^T t by first-order propagation (central differences)."""
    x0 = np.concatenate([matrix_to_rotvec(R), t])

    def r_cam(x: FloatArray) -> FloatArray:
        return -rotvec_to_matrix(x[:3]).T @ x[3:]

    J = np.zeros((3, 6))
    for k in range(6):
        h = 1e-6 * max(1.0, abs(x0[k]))
        dx = np.zeros(6)
        dx[k] = h
        J[:, k] = (r_cam(x0 + dx) - r_cam(x0 - dx)) / (2 * h)
    return np.sqrt(np.clip(np.diag(J @ cov_pose @ J.T), 0.0, None))


def refine_single_image(camera0: CameraModel, object_points: FloatArray,
                        image_points: FloatArray, R0: FloatArray, t0: FloatArray, *,
                        method: str, labels: Sequence[str] | None = None,
                        fix_skew: bool = False, free_distortion: Sequence[str] = (),
                        K_initial: FloatArray | None = None) -> PointCalibration:
    """Refine intrinsics and the pose of one image by minimizing the reprojection error.

    :func:`calib_ros.calibration.bundle.refine_mono` with a single view (METHODS.md sections 3
    and 8): alpha, beta, gamma (unless ``fix_skew``), u0, v0, rotation, translation,
    and the named distortion coefficients.

    Args:
        camera0: initial camera (its K and D).
        object_points: (N, 3) world points.
        image_points: (N, 2) pixels.
        R0: (3, 3) initial world-to-camera rotation.
        t0: (3,) initial world-to-camera translation.
        method: name recorded in the result.
        labels: (N,) plane labels for per-plane RMS (None: one group ``all``).
        fix_skew: hold gamma at its initial value (set it to 0 in ``camera0``).
        free_distortion: distortion names to estimate (e.g. ``("k1", "k2")``).
        K_initial: closed-form K recorded in the result (default camera0.K).
    """
    obj, img = check_correspondences(object_points, image_points)
    mask = _mask(fix_skew=fix_skew, free_distortion=free_distortion, n_points=len(obj))
    view = ViewData(obj, img, matrix_to_rotvec(R0), np.asarray(t0, float))
    res = refine_mono(camera0, [view], mask=mask, max_nfev=500)
    camera = res.cameras[0]
    R = rotvec_to_matrix(res.rvecs[0])
    t = res.tvecs[0].copy()
    resid = res.residuals[0]
    err = np.linalg.norm(resid, axis=1)
    sigma = dict(res.sigma[0])
    cov_pose = res.covariance[-6:, -6:]
    pose_sigma = np.sqrt(np.clip(np.diag(cov_pose), 0.0, None))
    for k, axis in enumerate("xyz"):
        sigma[f"rvec_{axis}"] = float(pose_sigma[k])
        sigma[f"tvec_{axis}"] = float(pose_sigma[3 + k])
    for axis, s in zip("xyz", _camera_position_sigma(R, t, cov_pose), strict=True):
        sigma[f"r_cam_{axis}"] = float(s)
    groups = (np.array([str(x).strip().upper() for x in labels]) if labels is not None
              else np.full(len(obj), "all"))
    per_plane = {str(g): float(np.sqrt(np.mean(err[groups == g] ** 2)))
                 for g in dict.fromkeys(groups.tolist())}
    _LOG.debug("%s refinement: rms %.4f px after %d evaluations", method, res.rms_px, res.nfev)
    return PointCalibration(
        method=method, camera=camera, R=R, t=t, rms_px=float(res.rms_px),
        max_px=float(err.max()), per_plane_rms_px=per_plane, sigma=sigma, residuals_px=resid,
        K_initial=np.array(camera0.K if K_initial is None else K_initial),
        R_initial=np.asarray(R0, float), t_initial=np.asarray(t0, float),
        n_points=len(obj), nfev=res.nfev)


def clean_camera_matrix(K: FloatArray, *, fix_skew: bool) -> FloatArray:
    """Upper-triangular K with K[2, 2] = 1 (and skew 0 when ``fix_skew``)."""
    K = np.triu(np.asarray(K, float) / K[2, 2])
    K[2, 2] = 1.0
    if fix_skew:
        K[0, 1] = 0.0
    return K


def calibrate_trihedral(object_points: FloatArray, image_points: FloatArray,
                        planes: Sequence[str], *, image_size: tuple[int, int] | None = None,
                        fix_skew: bool = False, free_distortion: Sequence[str] = (),
                        merge: str = "quaternion", refine: bool = True) -> PointCalibration:
    """Calibrate one camera from one image of a trihedral target (METHODS.md section 4).

    Args:
        object_points: (N, 3) world points (vertex = origin; world units as given, the
            translation comes out in the same units).
        image_points: (N, 2) pixels (origin top-left, u right, v down).
        planes: (N,) plane label of each point: ``XY`` (Z = 0), ``XZ`` (Y = 0), ``YZ`` (X = 0).
        image_size: (width, height); default: the smallest image holding all points.
        fix_skew: gamma = 0 (also lets two planes suffice).
        free_distortion: distortion coefficients to estimate (needs >= 30 points).
        merge: ``quaternion`` (default, robust) or ``gibbs`` (the paper's average).
        refine: run the nonlinear refinement; False returns the closed form.

    Returns:
        The calibration with pose, errors and sigmas.

    Raises:
        InputError: bad shapes, labels or a point off its plane.
        NotEnoughPointsError: a plane has fewer than 4 points.
        DegenerateGeometryError: all points on one plane, collinear points on a plane,
            or a geometry that does not determine K.
    """
    obj, img = check_correspondences(object_points, image_points)
    fits = fit_plane_homographies(obj, img, planes)
    present = [f.plane for f in fits]
    if len(fits) == 1:
        raise DegenerateGeometryError(
            f"all {len(obj)} points are on plane {present[0]}: the trihedral method needs "
            "points on the three planes XY, XZ and YZ; for a planar target calibrate from "
            "several views with Zhang's method (calib-ros calibrate)")
    if len(fits) == 2 and not fix_skew:
        missing = next(p for p in PLANES if p not in present)
        raise DegenerateGeometryError(
            f"points only on planes {present[0]} and {present[1]}: two planes determine K "
            f"only with zero skew; pass `fix_skew` or add points on {missing}")
    size = image_size if image_size is not None else image_size_from_points(img)
    Hs = [f.homography.H for f in fits]
    try:
        K0 = intrinsics_from_homographies(Hs, image_size=size, zero_skew=fix_skew)
    except DegenerateGeometryError as err:
        raise DegenerateGeometryError(
            f"the trihedral image does not determine the intrinsics ({err}); view the "
            "corner obliquely so that all three faces are foreshortened") from err
    K0 = clean_camera_matrix(K0, fix_skew=fix_skew)
    if image_size is None:
        size = image_size_from_points(img, K0)
    poses = [pose_from_plane(K0, f.homography.H, f.plane) for f in fits]
    R0, t0 = merge_poses([p[0] for p in poses], [p[1] for p in poses], method=merge)
    try:
        camera0 = CameraModel(size, K0)
    except InputError as err:
        raise DegenerateGeometryError(f"the closed form gave an invalid camera: {err}") from err
    if not refine:
        return _unrefined(camera0, obj, img, R0, t0, planes)
    return refine_single_image(camera0, obj, img, R0, t0, method="trihedral", labels=planes,
                               fix_skew=fix_skew, free_distortion=free_distortion,
                               K_initial=K0)


def _unrefined(camera: CameraModel, obj: FloatArray, img: FloatArray, R: FloatArray,
               t: FloatArray, planes: Sequence[str]) -> PointCalibration:
    resid = camera.project_world(R, t, obj) - img
    err = np.linalg.norm(resid, axis=1)
    labels = np.array([str(p).strip().upper() for p in planes])
    per_plane = {p: float(np.sqrt(np.mean(err[labels == p] ** 2)))
                 for p in PLANES if np.any(labels == p)}
    return PointCalibration(
        method="trihedral",
        camera=camera,
        R=R,
        t=t,
        rms_px=float(np.sqrt(np.mean(err**2))),
        max_px=float(err.max()),
        per_plane_rms_px=per_plane,
        sigma={},
        residuals_px=resid,
        K_initial=camera.K.copy(),
        R_initial=R,
        t_initial=t,
        n_points=len(obj),
    )


__all__ = [
    "MERGE_METHODS",
    "MIN_POINTS_FOR_DISTORTION",
    "PLANES",
    "PLANE_AXES",
    "PlaneHomography",
    "PointCalibration",
    "calibrate_trihedral",
    "check_correspondences",
    "clean_camera_matrix",
    "fit_plane_homographies",
    "image_size_from_points",
    "merge_poses",
    "plane_coordinates",
    "pose_from_plane",
    "refine_single_image",
]
