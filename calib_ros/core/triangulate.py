"""Triangulation of points seen by N >= 2 calibrated cameras (METHODS.md section 7, eq. 3).

Three steps, each usable on its own:

1. :func:`triangulate_linear`: the tracking paper's linear system (eq. 3). For camera k
   with projection matrix P_k = K_k [R_k | t_k] and undistorted pixel n_k, the unknowns
   are the point r (3) and one scale c_k per camera (the depth along the camera's z):

       c_k [n_k; 1] - P_k [r; 1] = 0          (3 rows per camera)

   3N equations in 3 + N unknowns, solved in the least-squares sense. Numpy's ``lstsq``
   is not batched, so the solve is a batched Householder QR (``np.linalg.qr`` on a stack
   of matrices) after column equilibration: the same least-squares solution as a
   pseudo-inverse, without forming one, for all points at once.
   :func:`triangulate_dlt` is the textbook homogeneous DLT (rows u P^3 - P^1, v P^3 - P^2,
   smallest right singular vector). With noise-free data both give the exact point; with
   noise they differ slightly, because each minimizes a different *algebraic* error
   (eq. 3 the distance of P [r; 1] from the ray c [n; 1] in depth-scaled homogeneous
   units, the DLT the cross product n x P [r; 1]). Neither is the maximum-likelihood point.
   Measured (test_core_triangulate): in raw pixel coordinates eq. (3) is not
   translation-invariant (the homogeneous 1 sits beside pixel values of hundreds) and its
   error is about 1.25x the ML error (Mahalanobis mean ~4.7 instead of 3); in normalized
   coordinates (P = [R | t], n = K^-1 [u; v; 1]) it is as good as the DLT and near the ML
   error. The pipeline therefore solves eq. (3) in normalized coordinates.
2. :func:`refine_points`: the maximum-likelihood point, minimizing the reprojection error
   (distorted pixels) in all images; a per-point 3-parameter Levenberg-Marquardt
   (METHODS.md section 8) vectorized over all points, with the analytic Jacobian of the
   projection including lens distortion, and the covariance (J^T J)^-1 sigma^2 at the
   optimum (first order, from the cameras' pixel noise).
3. :func:`triangulate_points` / :func:`triangulate_stereo`: undistort, check the ray
   geometry, linear estimate, refinement. On pinhole cameras without skew
   (:class:`Triangulator`, the tracker's every frame) the three steps run as one compiled
   kernel (numba, :mod:`calib_ros.core.triangulate_kernels`: the same steps, damping and
   stopping rule, some hundred numpy calls a call fewer; imported by the first such
   Triangulator, so that calibration, which uses this module's linear triangulation, never
   imports numba); fisheye or skewed cameras take the numpy path.

Single camera on a known plane: :func:`intersect_plane` (the plane row appended to eq. 3).

Conventions: camera poses are ``(R_cam_world, t_cam_world)`` with
x_cam = R_cam_world x_world + t_cam_world; pixels in OpenCV convention; metres.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import DegenerateGeometryError, InputError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
Pose = tuple[FloatArray, FloatArray]

#: Default smallest angle (rad) between two cameras' rays for a point to be triangulated.
MIN_PARALLAX_RAD = 1e-5


@dataclass(frozen=True, slots=True, eq=False)
class TriangulatedPoints:
    """Maximum-likelihood triangulated points.

    Attributes:
        points: (K, 3) points in the world frame of the camera poses (m).
        covariance: (K, 3, 3) first-order covariance of each point (m^2) from the pixel
            noise: (J^T Sigma^-1 J)^-1 at the optimum.
        reprojection_rms_px: (K,) per point sqrt(sum_k ||uv_k - proj_k(X)||^2 / n_cameras)
            (px, distorted image coordinates).
        indices: (K,) index into the input points of each row (all of them unless
            degenerate points were dropped).
        dropped: indices of input points dropped as degenerate (empty unless requested).
        iterations: Levenberg-Marquardt iterations done.
    """

    points: FloatArray
    covariance: FloatArray
    reprojection_rms_px: FloatArray
    indices: IntArray
    dropped: tuple[int, ...] = ()
    iterations: int = 0

    @property
    def std_m(self) -> FloatArray:
        """(K, 3) standard deviations of x, y, z (m)."""
        return np.sqrt(np.einsum("nii->ni", self.covariance))

    def __len__(self) -> int:
        return len(self.points)


def projection_matrix(K: FloatArray, R: FloatArray, t: FloatArray) -> FloatArray:
    """P = K [R | t] (METHODS.md eq. 1).

    Args:
        K: (3, 3) camera matrix (px).
        R: (3, 3) rotation world to camera.
        t: (3,) translation world to camera (m).

    Returns:
        (3, 4) projection matrix mapping world points to homogeneous undistorted pixels.
    """
    Rt = np.hstack([np.asarray(R, float).reshape(3, 3), np.asarray(t, float).reshape(3, 1)])
    return np.asarray(K, float).reshape(3, 3) @ Rt


def _check_views(P_list: Sequence[FloatArray], uv_list: Sequence[FloatArray]
                 ) -> tuple[FloatArray, FloatArray]:
    """Stack (M, 3, 4) projection matrices and (M, N, 2) pixels, with clear errors."""
    _check_counts(len(P_list), len(uv_list))
    P = np.stack([np.asarray(p, float).reshape(3, 4) for p in P_list])
    return P, _stack_pixels(uv_list)


def _check_counts(n_views: int, n_arrays: int) -> None:
    if n_views != n_arrays:
        raise InputError(f"{n_views} projection matrices but {n_arrays} point arrays; "
                         "give one (N, 2) array per camera")
    if n_views < 2:
        raise InputError(f"triangulation needs at least 2 cameras, got {n_views}; "
                         "for one camera use intersect_plane with a known plane")


def _stack_pixels(uv_list: Sequence[FloatArray]) -> FloatArray:
    """(M, N, 2) pixels of M cameras, checked: same point count, finite."""
    uv = [np.asarray(u, float).reshape(-1, 2) for u in uv_list]
    n = {len(u) for u in uv}
    if len(n) != 1:
        raise InputError(f"each camera must give the same points in the same order; got "
                         f"{[len(u) for u in uv]} points per camera")
    uv_arr = np.array(uv)  # (np.stack's checks cost more; the shapes are checked above)
    if not np.isfinite(uv_arr).all():
        bad = np.flatnonzero(~np.isfinite(uv_arr).all(axis=(0, 2)))
        raise InputError(f"pixel coordinates of points {bad[:10].tolist()} are not finite "
                         "(points outside the lens model's valid field?); drop them first")
    return uv_arr


def parallax_angles(P_list: Sequence[FloatArray], uv_list: Sequence[FloatArray]) -> FloatArray:
    """Largest angle between the rays of any two cameras, per point.

    Near 0 the rays are parallel (point at infinity) or coincide (point on the line
    through the camera centres, the baseline): its depth is then undetermined.

    Args:
        P_list: M (3, 4) projection matrices.
        uv_list: M (N, 2) undistorted pixel coordinates, same points in the same order.

    Returns:
        (N,) angle in radians, in [0, pi/2] (anti-parallel rays count as parallel).
    """
    P, uv = _check_views(P_list, uv_list)
    return _parallax(P, uv)


def _parallax(P: FloatArray, uv: FloatArray, P_inv: FloatArray | None = None) -> FloatArray:
    """Largest pairwise ray angle per point; ``P_inv``: inv(P[:, :, :3]) if precomputed.

    Rays d = M^-1 [u; v; 1] by a precomputed inverse and cross products written out: the
    values feed only the degeneracy threshold, and np.linalg.solve / np.cross on a handful
    of points cost more than the arithmetic.
    """
    M_inv = np.linalg.inv(P[:, :, :3]) if P_inv is None else P_inv
    d = uv @ M_inv[:, :, :2].transpose(0, 2, 1) + M_inv[:, None, :, 2]  # (M, N, 3) world
    d /= np.sqrt(np.einsum("mni,mni->mn", d, d))[..., None]
    best = np.zeros(uv.shape[1])
    for i in range(len(P)):
        for j in range(i + 1, len(P)):
            a, b = d[i], d[j]
            cross = a[:, _CYC1] * b[:, _CYC2] - a[:, _CYC2] * b[:, _CYC1]
            cross_norm = np.sqrt(np.einsum("ni,ni->n", cross, cross))
            dot = np.abs(np.einsum("ni,ni->n", a, b))
            best = np.maximum(best, np.arctan2(cross_norm, dot))
    return best


#: Cyclic index shifts for a x b = a[1, 2, 0] * b[2, 0, 1] - a[2, 0, 1] * b[1, 2, 0].
_CYC1, _CYC2 = np.array([1, 2, 0]), np.array([2, 0, 1])


def _refuse_degenerate(parallax: FloatArray, min_parallax_rad: float) -> None:
    bad = np.flatnonzero(parallax < min_parallax_rad)
    if len(bad):
        raise DegenerateGeometryError(
            f"points {bad[:10].tolist()} have rays within {min_parallax_rad:g} rad of "
            f"parallel (smallest {parallax[bad].min():.3g} rad): they lie at infinity or on "
            "the baseline and their depth is undetermined; drop them (parallax_angles) or "
            "pass drop_degenerate=True"
        )


def triangulate_linear(P_list: Sequence[FloatArray], uv_list: Sequence[FloatArray], *,
                       min_parallax_rad: float = MIN_PARALLAX_RAD) -> FloatArray:
    """Linear triangulation by METHODS.md eq. (3), vectorized over points, N >= 2 cameras.

    Args:
        P_list: M >= 2 (3, 4) projection matrices P_k = K_k [R_k | t_k].
        uv_list: M (N, 2) *undistorted* pixel coordinates, same points in the same order.
        min_parallax_rad: refuse points whose rays are closer to parallel than this.

    Returns:
        (N, 3) points in the world frame of the projection matrices.

    Raises:
        InputError: mismatched or non-finite inputs, fewer than 2 cameras.
        DegenerateGeometryError: a point with (nearly) parallel rays.
    """
    P, uv = _check_views(P_list, uv_list)
    _refuse_degenerate(_parallax(P, uv), min_parallax_rad)
    return _linear(P, uv)


def _linear_blocks(P: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The point-independent parts of eq. (3): A's -P_k[:, :3] blocks (zeros elsewhere) and b."""
    M = len(P)
    A0 = np.zeros((3 * M, 3 + M))
    b0 = np.empty(3 * M)
    for k in range(M):
        A0[3 * k:3 * k + 3, :3] = -P[k, :, :3]
        b0[3 * k:3 * k + 3] = P[k, :, 3]
    return A0, b0


def _linear(P: FloatArray, uv: FloatArray,
            blocks: tuple[FloatArray, FloatArray] | None = None) -> FloatArray:
    """Eq. (3) on stacked (M, 3, 4) projection matrices and (M, N, 2) pixels.

    ``blocks``: :func:`_linear_blocks` of P, when precomputed (Triangulator).
    """
    M, N = uv.shape[:2]
    A0, b0 = _linear_blocks(P) if blocks is None else blocks
    # Per point: A x = b, x = [r (3); c_1..c_M], rows c_k n_k - P_k[:, :3] r = P_k[:, 3];
    # the constant blocks are copied in, only the n_k = [u, v, 1] columns are per point.
    A = np.empty((N, 3 * M, 3 + M))
    A[:] = A0
    for k in range(M):
        A[:, 3 * k:3 * k + 2, 3 + k] = uv[k]
        A[:, 3 * k + 2, 3 + k] = 1.0
    b = np.empty((N, 3 * M))
    b[:] = b0
    # Column equilibration (exact: the solution is unscaled afterwards), then batched QR.
    scale = _norms(A, 1, keepdims=True)
    Q, Rq = np.linalg.qr(A / scale)
    x = np.linalg.solve(Rq, np.einsum("nji,nj->ni", Q, b)[..., None])[..., 0]
    return x[:, :3] / scale[:, 0, :3]


def triangulate_dlt(P_list: Sequence[FloatArray], uv_list: Sequence[FloatArray], *,
                    min_parallax_rad: float = MIN_PARALLAX_RAD) -> FloatArray:
    """Homogeneous DLT triangulation (cross-product form), for comparison with eq. (3).

    Rows per camera: u P^3 - P^1 and v P^3 - P^2 (P^i the rows of P); the homogeneous
    point is the right singular vector of the smallest singular value (batched SVD).

    Args and Returns: as :func:`triangulate_linear`.
    """
    P, uv = _check_views(P_list, uv_list)
    _refuse_degenerate(_parallax(P, uv), min_parallax_rad)
    u = uv[..., 0, None]  # (M, N, 1)
    v = uv[..., 1, None]
    rows_u = u * P[:, None, 2, :] - P[:, None, 0, :]  # (M, N, 4)
    rows_v = v * P[:, None, 2, :] - P[:, None, 1, :]
    A = np.concatenate([rows_u, rows_v], axis=0).transpose(1, 0, 2)  # (N, 2M, 4)
    _, _, Vt = np.linalg.svd(A)
    X = Vt[:, -1, :]
    return X[:, :3] / X[:, 3:4]


def _check_poses(cameras: Sequence[CameraModel], poses: Sequence[Pose]
                 ) -> list[tuple[FloatArray, FloatArray]]:
    if len(cameras) != len(poses):
        raise InputError(f"{len(cameras)} cameras but {len(poses)} poses; give one "
                         "(R_cam_world, t_cam_world) per camera")
    return [(np.asarray(R, float).reshape(3, 3), np.asarray(t, float).reshape(3))
            for R, t in poses]


def _sigmas(sigma_px: float | Sequence[float], n_cameras: int) -> FloatArray:
    s = np.broadcast_to(np.asarray(sigma_px, float), (n_cameras,)).copy()
    if not (np.isfinite(s).all() and (s > 0).all()):
        raise InputError(f"sigma_px must be positive and finite, got {sigma_px!r}")
    return s


class _Rig(NamedTuple):
    """Cameras and poses stacked for the fused projection; scalars as (M, 1) columns."""

    fx: FloatArray
    s: FloatArray
    cx: FloatArray
    fy: FloatArray
    cy: FloatArray
    k: tuple[FloatArray, ...]  # k1, k2, p1, p2, k3, k4, k5, k6, each (M, 1)
    rational: bool
    R: FloatArray  # (M, 3, 3)
    Rt: FloatArray  # (M, 3, 3) transposes
    t: FloatArray  # (M, 1, 3)
    # Products of coefficients that _residuals_and_jacobian forms first (2.0 * p1 * xy is
    # (2.0 * p1) * xy): the same values, computed once per rig instead of per evaluation.
    two_k2: FloatArray
    two_p1: FloatArray
    two_p2: FloatArray
    six_p1: FloatArray
    six_p2: FloatArray
    #: the cameras when any is a fisheye (``equidistant``): then the projection goes
    #: through :func:`calib_ros.core.camera.fisheye_distort`'s model camera by camera
    fisheye_cameras: tuple[CameraModel, ...] = ()
    #: per camera (K, D) for cv2.projectPoints when every camera is a pinhole without skew
    #: (see _residuals_and_jacobian_cv); empty otherwise
    cv_cameras: tuple[tuple[FloatArray, FloatArray], ...] = ()
    #: per camera, whether its pose is exactly (I, 0) (the stereo rig's left camera): its
    #: camera-frame point is X itself and the chain rule through R_k the identity
    identity_pose: tuple[bool, ...] = ()


def _stack_cameras(cameras: Sequence[CameraModel], poses: Sequence[Pose]) -> _Rig:
    D = np.zeros((len(cameras), 8))
    for j, cam in enumerate(cameras):
        D[j, : len(cam.D)] = cam.D[:8]
    K = np.stack([c.K for c in cameras])
    R = np.stack([R for R, _ in poses])
    k = tuple(D[:, i, None] for i in range(8))
    return _Rig(K[:, 0, 0, None], K[:, 0, 1, None], K[:, 0, 2, None], K[:, 1, 1, None],
                K[:, 1, 2, None], k, bool(D[:, 5:].any()),
                R, R.transpose(0, 2, 1), np.stack([t for _, t in poses])[:, None, :],
                2.0 * k[1], 2.0 * k[2], 2.0 * k[3], 6.0 * k[2], 6.0 * k[3],
                tuple(cameras) if any(c.is_fisheye for c in cameras) else (),
                tuple((np.asarray(c.K, float), np.asarray(c.D, float)) for c in cameras)
                if not any(c.is_fisheye or c.K[0, 1] != 0.0 or len(c.D) > 8 for c in cameras)
                else (),
                tuple(bool(np.array_equal(R, np.eye(3)) and not np.any(t)) for R, t in poses))


_ZERO3 = np.zeros(3)
_EYE3 = np.eye(3)


def _norms(a: FloatArray, axis: int, *, keepdims: bool = False) -> FloatArray:
    """np.linalg.norm(a, axis=axis) of a real array: its arithmetic without its dispatch."""
    # (the dispatch costs more than the arithmetic on a frame's few points)
    sq = a * a  # (np.add.reduce's keepdims=True is a separate overload for the type checker)
    s = np.add.reduce(sq, axis=axis, keepdims=True) if keepdims else np.add.reduce(sq, axis=axis)
    out: FloatArray = np.sqrt(s)
    return out


def _residuals_and_jacobian_cv(rig: _Rig, uv: FloatArray, X: FloatArray
                               ) -> tuple[FloatArray, FloatArray]:
    """:func:`_residuals_and_jacobian` by cv2.projectPoints, camera by camera.

    The same lens model (OpenCV's, up to 8 coefficients, zero skew), and its Jacobian in
    the camera-frame point (the tvec columns at rvec = 0), chained with R_k: one library
    call per camera instead of some sixty small array operations, which on the tracker's
    handful of points cost ten times more than the arithmetic. NaN where a point is at or
    behind a camera, as in the hand-written version.
    """
    M, N = uv.shape[:2]
    # point-major buffers, returned as camera-major views: _refine's per-point (N, 2 M)
    # rows are then reshapes of the same memory instead of transposed copies
    r = np.empty((N, M, 2)).transpose(1, 0, 2)
    J = np.empty((N, M, 2, 3)).transpose(1, 0, 2, 3)
    for k, (K, D) in enumerate(rig.cv_cameras):
        # (X @ I + 0 and J @ I would give the same bits: skipped for an identity pose)
        ident = rig.identity_pose[k]
        Xc = X if ident else X @ rig.Rt[k] + rig.t[k]
        proj, jac = cv2.projectPoints(Xc, _ZERO3, _ZERO3, K, D)
        r[k] = proj.reshape(N, 2) - uv[k]
        # one (2N, 3) @ (3, 3) product (a third of the broadcast one's cost, the same bits)
        J[k] = (jac[:, 3:6] if ident else jac[:, 3:6] @ rig.R[k]).reshape(N, 2, 3)
        if N and not Xc[:, 2].min() > 0:  # (NaN: not behind, as the comparison below says)
            behind = Xc[:, 2] <= 0
            r[k, behind] = np.nan
            J[k, behind] = np.nan
    return r, J


def _per_camera_residuals_and_jacobian(rig: _Rig, uv: FloatArray, X: FloatArray
                                       ) -> tuple[FloatArray, FloatArray]:
    """:func:`_residuals_and_jacobian` camera by camera, for rigs with a fisheye camera.

    Eq. 1f and its Jacobian from :mod:`calib_ros.core.camera`; pinhole cameras of the rig
    through eq. 1. NaN where a point is not imaged (beyond theta_max, or behind a pinhole).
    """
    from calib_ros.core.camera import _distort_jacobian, _fisheye_jacobians, distort

    Xc = X @ rig.Rt + rig.t  # (M, N, 3)
    r = np.empty((*Xc.shape[:2], 2))
    J = np.empty((*Xc.shape[:2], 2, 3))
    for k, cam in enumerate(rig.fisheye_cameras):
        P = Xc[k]
        if cam.is_fisheye:
            xd, dxd, _ = _fisheye_jacobians(P, cam.D)
        else:
            z = np.where(P[:, 2] > 0, P[:, 2], np.nan)
            xy = P[:, :2] / z[:, None]
            xd = distort(xy, cam.D)
            dxy = np.zeros((len(P), 2, 3))
            dxy[:, 0, 0] = dxy[:, 1, 1] = 1.0 / z
            dxy[:, :, 2] = -xy / z[:, None]
            dxd = _distort_jacobian(xy, cam.D) @ dxy
        r[k] = cam.normalized_to_pixels(xd) - uv[k]
        J[k] = np.asarray(cam.K[:2, :2]) @ dxd @ rig.R[k]
    return r, J


def _residuals_and_jacobian(rig: _Rig, uv: FloatArray, X: FloatArray
                            ) -> tuple[FloatArray, FloatArray]:
    """Reprojection residuals proj_k(X) - uv_k (M, N, 2) and their Jacobian (M, N, 2, 3).

    Hand-written and fused over all cameras (speed: one pass for all M x N projections
    instead of 2 M calls of camera.distort and its Jacobian): the same lens model as
    :func:`calib_ros.core.camera.distort` (a test checks both agree, and the Jacobian
    against finite differences). Chain rule: pixel <- K (2x2 part) <- distortion <-
    (x, y) = (X_c / Z_c, Y_c / Z_c) <- X_c = R X + t. NaN where a point is at or behind
    a camera.
    """
    if rig.fisheye_cameras:
        return _per_camera_residuals_and_jacobian(rig, uv, X)
    if rig.cv_cameras:
        return _residuals_and_jacobian_cv(rig, uv, X)
    Xc = X @ rig.Rt + rig.t  # (M, N, 3)
    z = Xc[..., 2]
    # 1 / NaN raises no floating-point flag, so no np.errstate context is needed here.
    inv_z = 1.0 / np.where(z > 0, z, np.nan)
    x = Xc[..., 0] * inv_z
    y = Xc[..., 1] * inv_z
    k1, k2, p1, p2, k3, k4, k5, k6 = rig.k
    xx, yy, xy = x * x, y * y, x * y
    xx2, yy2 = 2.0 * xx, 2.0 * yy  # each used twice below
    r2 = xx + yy
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    dradial = k1 + r2 * (rig.two_k2 + 3.0 * r2 * k3)  # d radial / d r2
    if rig.rational:
        den = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
        dden = k4 + r2 * (2.0 * k5 + 3.0 * r2 * k6)
        dradial = (dradial * den - radial * dden) / (den * den)
        radial = radial / den
    xd = x * radial + rig.two_p1 * xy + p2 * (r2 + xx2)
    yd = y * radial + p1 * (r2 + yy2) + rig.two_p2 * xy
    r = np.empty((*x.shape, 2))
    r[..., 0] = rig.fx * xd + rig.s * yd + rig.cx - uv[..., 0]
    r[..., 1] = rig.fy * yd + rig.cy - uv[..., 1]
    # d(xd, yd)/d(x, y) = [[a, b], [b, d]]
    a = radial + xx2 * dradial + rig.two_p1 * y + rig.six_p2 * x
    b = 2.0 * xy * dradial + rig.two_p1 * x + rig.two_p2 * y
    d = radial + yy2 * dradial + rig.six_p1 * y + rig.two_p2 * x
    # d(u, v)/d(x, y) = [[fx, s], [0, fy]] @ [[a, b], [b, d]];  d(x, y)/dX = (R[:2] -
    # [x; y] R[2]) / z, so d(u, v)/dX = Juv @ that, written out row by row.
    R0, R1, R2 = rig.R[:, None, 0, :], rig.R[:, None, 1, :], rig.R[:, None, 2, :]
    iz = inv_z[..., None]
    G0 = (R0 - x[..., None] * R2) * iz  # (M, N, 3)
    G1 = (R1 - y[..., None] * R2) * iz
    J = np.empty((*x.shape, 2, 3))
    u0 = rig.fx * a + rig.s * b
    u1 = rig.fx * b + rig.s * d
    J[..., 0, :] = u0[..., None] * G0 + u1[..., None] * G1
    J[..., 1, :] = (rig.fy * b)[..., None] * G0 + (rig.fy * d)[..., None] * G1
    return r, J


def refine_points(cameras: Sequence[CameraModel], poses: Sequence[Pose],
                  uv_list: Sequence[FloatArray], X0: FloatArray, *,
                  sigma_px: float | Sequence[float] = 0.5, max_iterations: int = 20,
                  step_tol: float = 1e-3, xtol: float = 1e-12) -> TriangulatedPoints:
    """Maximum-likelihood refinement of points on the reprojection error in all images.

    Minimizes sum_k ||proj_k(X) - uv_k||^2 / sigma_k^2 per point by Levenberg-Marquardt
    (METHODS.md section 8: (J^T J + mu I) h = -J^T f, mu0 = tau max diag(J^T J), mu
    decreased after a successful step and increased after a failed one), all points at
    once with batched 3x3 solves. The covariance is (J^T Sigma^-1 J)^-1 at the optimum.

    Args:
        cameras: M camera models (intrinsics, distortion).
        poses: M ``(R_cam_world (3, 3), t_cam_world (3,))``.
        uv_list: M (N, 2) *distorted* (raw) pixel coordinates.
        X0: (N, 3) initial points in the world frame (m), e.g. from triangulate_linear.
        sigma_px: pixel noise standard deviation, one value or one per camera (px).
        max_iterations: iteration limit.
        step_tol: stop when every point's last step is below step_tol of its standard
            deviation (Mahalanobis length under the current covariance).
        xtol: or below xtol * (||X|| + xtol) (m).

    Returns:
        TriangulatedPoints with all N points (indices = 0..N-1).

    Raises:
        DegenerateGeometryError: an initial point at or behind a camera.
    """
    poses_ = _check_poses(cameras, poses)
    M = len(cameras)
    uv = np.stack([np.asarray(u, float).reshape(-1, 2) for u in uv_list])
    X = np.array(X0, dtype=float).reshape(-1, 3)
    if uv.shape[0] != M or uv.shape[1] != len(X):
        raise InputError(f"uv_list must hold {M} arrays of {len(X)} points, got shape "
                         f"{uv.shape[:2]}")
    w = 1.0 / _sigmas(sigma_px, M)  # whitening per camera
    return _refine(_stack_cameras(cameras, poses_), uv, X, w, max_iterations, step_tol, xtol)


def _refine(rig: _Rig, uv: FloatArray, X: FloatArray, w: FloatArray, max_iterations: int,
            step_tol: float, xtol: float) -> TriangulatedPoints:
    """:func:`refine_points` on a stacked rig.

    Takes (M, N, 2) pixels, (N, 3) X0 (not modified) and the (M,) whitening weights
    1 / sigma.
    """
    M, N = uv.shape[:2]
    # Unit weights (the tracker's sigma_px = 1) leave r and J as they are: skip the products.
    unit = w.tolist() == [1.0] * M

    def evaluate(X: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        r, J = _residuals_and_jacobian(rig, uv, X)
        rw, Jw = (r, J) if unit else (r * w[:, None, None], J * w[:, None, None, None])
        f = rw.transpose(1, 0, 2).reshape(N, 2 * M)
        Jw = Jw.transpose(1, 0, 2, 3).reshape(N, 2 * M, 3)
        return r, f, Jw

    r, f, Jw = evaluate(X)
    if not np.isfinite(f).all():
        behind = np.flatnonzero(~np.isfinite(f).all(axis=1))
        raise DegenerateGeometryError(
            f"initial points {behind[:10].tolist()} are at or behind a camera (wrong "
            "correspondence?); drop them before refining"
        )
    cost = np.einsum("ni,ni->n", f, f)
    JT = Jw.transpose(0, 2, 1)
    H = JT @ Jw
    g = (JT @ f[..., None])[..., 0]
    mu = 1e-6 * H.diagonal(0, 1, 2).max(axis=1)
    eye = _EYE3
    iterations = 0
    for iterations in range(1, max_iterations + 1):  # noqa: B007 (reported below)
        h = -np.linalg.solve(H + mu[:, None, None] * eye, g[..., None])[..., 0]
        X_try = X + h
        r_try, f_try, Jw_try = evaluate(X_try)
        cost_try = np.einsum("ni,ni->n", f_try, f_try)
        ok = np.isfinite(cost_try) & (cost_try <= cost)
        if ok.all():
            X, r, f, Jw, cost = X_try, r_try, f_try, Jw_try, cost_try
        else:  # the accepted steps' rows (np.where: the same values as masked copies)
            X = np.where(ok[:, None], X_try, X)
            f = np.where(ok[:, None], f_try, f)
            Jw = np.where(ok[:, None, None], Jw_try, Jw)
            cost = np.where(ok, cost_try, cost)
            r = r.copy()  # (C order, as the rms below sums it)
            r[:, ok] = r_try[:, ok]
        JT = Jw.transpose(0, 2, 1)
        H = JT @ Jw
        g = (JT @ f[..., None])[..., 0]
        mu = np.where(ok, mu / 3.0, mu * 4.0)
        # Converged: every accepted step moved its point by less than step_tol standard
        # deviations (h^T H h is the step's squared Mahalanobis length), or below xtol.
        step2 = np.einsum("ni,nij,nj->n", h, H, h)
        small = step2 <= step_tol**2
        if small.all():  # the common exit: the xtol test below cannot change it
            break
        small |= _norms(h, 1) <= xtol * (_norms(X, 1) + xtol)
        if small.all():
            break
    covariance = np.linalg.inv(H)
    rms = np.sqrt(np.einsum("kni,kni->n", r, r) / M)
    return TriangulatedPoints(X, covariance, rms, np.arange(len(X)), (), iterations)


#: Undistortion of the initial value only (the refinement uses the exact lens model).
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-10)


def _undistort_init(camera: CameraModel, uv: FloatArray) -> FloatArray:
    """Undistorted normalized coordinates for the initial value, by cv2.undistortPoints.

    Ten times faster than ``CameraModel.undistort_points`` and as exact where it matters:
    it only seeds :func:`refine_points`, which fits the raw distorted pixels. K (with its
    skew) is applied here, OpenCV sees only the distortion.
    """
    if camera.is_fisheye:  # eq. 1f inverted (rays beyond 90 degrees come out NaN)
        return camera.undistort_points(uv)
    K = np.asarray(camera.K, float)
    if K[0, 1] == 0.0:  # no skew: OpenCV applies K^-1 itself (one call per camera)
        xy = cv2.undistortPoints(np.asarray(uv, float).reshape(-1, 1, 2), K,
                                 np.asarray(camera.D), criteria=_UNDISTORT_CRITERIA)
        return np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    xy_d = camera.pixels_to_normalized(uv)
    xy = cv2.undistortPoints(xy_d.reshape(-1, 1, 2), np.eye(3), np.asarray(camera.D),
                             criteria=_UNDISTORT_CRITERIA)
    return np.asarray(xy, dtype=np.float64).reshape(-1, 2)


class Triangulator:
    """:func:`triangulate_points` for fixed cameras and poses, the per-rig work done once.

    The projection matrices, the ray matrices of the degeneracy test, the constant blocks
    of eq. (3) and the stacked lens models are computed here instead of on every call
    (the tracker keeps one per rig and calls it every frame). triangulate_points and
    triangulate_stereo build one per call: both paths give the same bits.

    Args:
        cameras: M >= 2 camera models.
        poses: M ``(R_cam_world, t_cam_world)``.
    """

    def __init__(self, cameras: Sequence[CameraModel], poses: Sequence[Pose]) -> None:
        self.cameras = tuple(cameras)
        self.poses = _check_poses(self.cameras, poses)
        # Eq. (3) in normalized coordinates: P = [R | t], n = undistorted K^-1 [u; v; 1].
        self.P = np.array([projection_matrix(np.eye(3), R, t) for R, t in self.poses]
                          ).reshape(-1, 3, 4)
        if len(self.P) < 2:
            return  # refused with the usual message when called
        self._P_inv = np.linalg.inv(self.P[:, :, :3])
        self._blocks = _linear_blocks(self.P)
        self._rig = _stack_cameras(self.cameras, self.poses)
        self._weights: dict[float, FloatArray] = {}  # 1 / sigma per camera, by scalar sigma
        # pinhole cameras without skew (OpenCV's lens model): the compiled path
        # (triangulate_kernels, imported here: calibration never builds a Triangulator and
        # so never imports numba), its arrays once
        self._compiled: tuple[FloatArray, ...] | None = None
        if self._rig.cv_cameras:
            from calib_ros.core.pinhole_kernels import lens_arrays
            from calib_ros.core.triangulate_kernels import _triangulate_kernel

            self._kernel = _triangulate_kernel
            self._compiled = (*lens_arrays(self.cameras), np.ascontiguousarray(self.P[:, :, :3]),
                              np.ascontiguousarray(self.P[:, :, 3]),
                              np.ascontiguousarray(self._P_inv))

    def __call__(self, uv_list: Sequence[FloatArray], *,
                 sigma_px: float | Sequence[float] = 0.5,
                 min_parallax_rad: float = MIN_PARALLAX_RAD,
                 drop_degenerate: bool = False) -> TriangulatedPoints:
        """Triangulate: as :func:`triangulate_points` with this rig's cameras and poses."""
        _check_counts(len(self.P), len(uv_list))
        uv = _stack_pixels(uv_list)
        if self._compiled is not None:
            return self._triangulated(uv, self._whitening(sigma_px), min_parallax_rad,
                                      drop_degenerate)
        undist = np.array([_undistort_init(c, u) for c, u in zip(self.cameras, uv, strict=True)])
        N = uv.shape[1]
        par = _parallax(self.P, undist, self._P_inv)
        if not drop_degenerate:
            _refuse_degenerate(par, min_parallax_rad)
        idx = np.flatnonzero(par >= min_parallax_rad)
        every = len(idx) == N  # no copies of the pixel arrays when nothing is dropped
        X0 = _linear(self.P, undist if every else undist[:, idx], self._blocks)
        in_front = np.ones(len(idx), bool)
        for R, t in self.poses:
            in_front &= (X0 @ R[2] + t[2]) > 0
        if not in_front.all():
            if not drop_degenerate:
                raise DegenerateGeometryError(
                    f"points {idx[~in_front][:10].tolist()} triangulate at or behind a camera "
                    "(wrong correspondence?); drop them or pass drop_degenerate=True")
            idx, X0 = idx[in_front], X0[in_front]
            every = False
        w = self._whitening(sigma_px)
        refined = _refine(self._rig, uv if every else uv[:, idx], X0, w, 20, 1e-3, 1e-12)
        dropped = () if every else tuple(int(i) for i in np.setdiff1d(np.arange(N), idx))
        return TriangulatedPoints(refined.points, refined.covariance,
                                  refined.reprojection_rms_px, idx, dropped,
                                  refined.iterations)

    def _triangulated(self, uv: FloatArray, w: FloatArray, min_parallax_rad: float,
                      drop_degenerate: bool) -> TriangulatedPoints:
        """:meth:`__call__` by the compiled kernel (``triangulate_kernels._triangulate_kernel``).

        The same steps and refusals as the numpy path (fisheye or skewed cameras).

        Args:
            uv: (M, N, 2) checked raw pixels.
            w: (M,) whitening weights 1 / sigma.
            min_parallax_rad: as :func:`triangulate_points`.
            drop_degenerate: as :func:`triangulate_points`.
        """
        assert self._compiled is not None
        N = uv.shape[1]
        X, C, rms = np.empty((N, 3)), np.empty((N, 3, 3)), np.empty(N)
        status, par = np.empty(N, np.int64), np.empty(N)
        lens, k, R, t, P_inv = self._compiled
        iterations = self._kernel(np.ascontiguousarray(uv), lens, k, R, t, P_inv, w,
                                  float(min_parallax_rad), 20, 1e-3, 1e-12, X, C, rms, status,
                                  par)
        if not drop_degenerate:
            _refuse_degenerate(par, min_parallax_rad)
            behind = np.flatnonzero(status == 2)
            if len(behind):
                raise DegenerateGeometryError(
                    f"points {behind[:10].tolist()} triangulate at or behind a camera "
                    "(wrong correspondence?); drop them or pass drop_degenerate=True")
        if iterations < 0:
            behind = np.flatnonzero(status == 3)
            raise DegenerateGeometryError(
                f"initial points {behind[:10].tolist()} are at or behind a camera (wrong "
                "correspondence?); drop them before refining")
        idx = np.flatnonzero(status == 0)
        if len(idx) == N:  # (nothing dropped: the arrays as they are)
            return TriangulatedPoints(X, C, rms, idx, (), iterations)
        return TriangulatedPoints(X[idx], C[idx], rms[idx], idx,
                                  tuple(np.flatnonzero(status != 0).tolist()), iterations)

    def _whitening(self, sigma_px: float | Sequence[float]) -> FloatArray:
        """(M,) whitening weights 1 / sigma per camera (checked), kept per scalar sigma."""
        if not isinstance(sigma_px, float | int):
            return 1.0 / _sigmas(sigma_px, len(self.P))
        w = self._weights.get(sigma_px)
        if w is None:
            w = 1.0 / _sigmas(sigma_px, len(self.P))  # (never modified; writeable: the
            self._weights[sigma_px] = w               # kernel takes it so)
        return w


def triangulate_points(cameras: Sequence[CameraModel], poses: Sequence[Pose],
                       uv_list: Sequence[FloatArray], *, sigma_px: float | Sequence[float] = 0.5,
                       min_parallax_rad: float = MIN_PARALLAX_RAD,
                       drop_degenerate: bool = False) -> TriangulatedPoints:
    """Full triangulation from raw pixels in M >= 2 cameras: undistort, eq. (3), ML refine.

    Args:
        cameras: M camera models.
        poses: M ``(R_cam_world, t_cam_world)``.
        uv_list: M (N, 2) distorted pixel coordinates of the same points, same order.
        sigma_px: pixel noise (px), one value or one per camera.
        min_parallax_rad: points with rays closer to parallel are degenerate.
        drop_degenerate: drop degenerate points (parallel rays, behind a camera) and list
            them in ``dropped`` instead of raising.

    Returns:
        TriangulatedPoints in the world frame of the poses.

    Raises:
        DegenerateGeometryError: a degenerate point and ``drop_degenerate`` is False.
    """
    return Triangulator(cameras, poses)(uv_list, sigma_px=sigma_px,
                                        min_parallax_rad=min_parallax_rad,
                                        drop_degenerate=drop_degenerate)


def stereo_triangulator(left: CameraModel, right: CameraModel, R: FloatArray,
                        T: FloatArray) -> Triangulator:
    """The :class:`Triangulator` of a stereo pair, in the left camera's optical frame.

    Args:
        left: left camera model.
        right: right camera model.
        R: (3, 3) stereo rotation, x_right = R x_left + T.
        T: (3,) stereo translation (m).

    Returns:
        The triangulator of the two cameras.
    """
    poses = [(np.eye(3), np.zeros(3)), (np.asarray(R, float), np.asarray(T, float))]
    return Triangulator([left, right], poses)


def triangulate_stereo(left: CameraModel, right: CameraModel, R: FloatArray, T: FloatArray,
                       uv_left: FloatArray, uv_right: FloatArray, *, sigma_px: float = 0.5,
                       min_parallax_rad: float = MIN_PARALLAX_RAD,
                       drop_degenerate: bool = False) -> TriangulatedPoints:
    """Stereo triangulation in the left camera's optical frame.

    Args:
        left: left camera model.
        right: right camera model.
        R: (3, 3) stereo rotation, x_right = R x_left + T.
        T: (3,) stereo translation (m).
        uv_left: (N, 2) distorted left pixels.
        uv_right: (N, 2) distorted right pixels of the same points, same order.
        sigma_px: pixel noise of both cameras (px).
        min_parallax_rad: as :func:`triangulate_points`.
        drop_degenerate: as :func:`triangulate_points`.

    Returns:
        TriangulatedPoints in the left optical frame (m).
    """
    return stereo_triangulator(left, right, R, T)([uv_left, uv_right], sigma_px=sigma_px,
                                                  min_parallax_rad=min_parallax_rad,
                                                  drop_degenerate=drop_degenerate)


def intersect_plane(P: FloatArray, uv: FloatArray, plane: FloatArray) -> FloatArray:
    """Single-camera points on a known plane A x + B y + C z + D = 0 (METHODS.md 7).

    The plane row appended to c [n; 1] - P [r; 1] = 0 gives 4 equations in the 4 unknowns
    (r, c), solved per point (batched 4x4 solve). On Z = 0 it is the inverse homography.

    Args:
        P: (3, 4) projection matrix of the camera.
        uv: (N, 2) undistorted pixel coordinates.
        plane: (4,) plane coefficients (A, B, C, D) in the world frame of P (D in m).

    Returns:
        (N, 3) points on the plane, world frame (m).

    Raises:
        InputError: a plane with zero normal.
        DegenerateGeometryError: a ray (nearly) parallel to the plane, or meeting it
            behind the camera.
    """
    P = np.asarray(P, float).reshape(3, 4)
    uv = np.asarray(uv, float).reshape(-1, 2)
    plane = np.asarray(plane, float).reshape(4)
    normal = np.linalg.norm(plane[:3])
    if not normal > 0:
        raise InputError(f"plane {plane.tolist()} has no normal; give (A, B, C, D) with "
                         "(A, B, C) != 0")
    plane = plane / normal
    N = len(uv)
    A = np.zeros((N, 4, 4))
    A[:, :3, :3] = -P[:, :3]
    A[:, :3, 3] = np.concatenate([uv, np.ones((N, 1))], axis=1)
    A[:, 3, :3] = plane[:3]
    b = np.concatenate([np.broadcast_to(P[:, 3], (N, 3)), np.full((N, 1), -plane[3])], axis=1)
    # Ray direction vs plane normal: the system is singular when they are orthogonal.
    rays = np.linalg.solve(P[:, :3], A[:, :3, 3].T).T
    cos = np.abs(rays @ plane[:3]) / np.linalg.norm(rays, axis=1)
    bad = np.flatnonzero(cos < 1e-9)
    if len(bad):
        raise DegenerateGeometryError(f"rays of points {bad[:10].tolist()} are parallel to "
                                      f"the plane {plane.tolist()}; no intersection")
    x = np.linalg.solve(A, b[..., None])[..., 0]
    behind = np.flatnonzero(x[:, 3] * np.sign(np.linalg.det(P[:, :3])) <= 0)
    if len(behind):
        raise DegenerateGeometryError(f"rays of points {behind[:10].tolist()} meet the plane "
                                      "behind the camera; check the plane's sign and frame")
    return x[:, :3]


__all__ = [
    "MIN_PARALLAX_RAD",
    "TriangulatedPoints",
    "Triangulator",
    "intersect_plane",
    "parallax_angles",
    "projection_matrix",
    "refine_points",
    "stereo_triangulator",
    "triangulate_dlt",
    "triangulate_linear",
    "triangulate_points",
    "triangulate_stereo",
]
