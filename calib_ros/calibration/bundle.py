"""Maximum-likelihood refinement of cameras and target poses (METHODS.md sections 3, 8).

One problem class serves the mono and the stereo case: camera 0 sees the target at
pose (rvec_v, tvec_v) per view; camera 1 (stereo) sees it through the rig
transform x_1 = R_rig x_0 + T_rig. All intrinsics, distortion, view poses and the
rig are refined jointly on a flat parameter vector with a residual vectorized over all
observations. The Jacobian is analytic and sparse by blocks (each view's pose touches
only that view's residuals; the intrinsics of a camera only its residuals), so the
solver is a Levenberg-Marquardt of our own whose steps eliminate the view poses by the
Schur complement (METHODS.md eq. 8.1; why not ``scipy.optimize.least_squares``: see
:func:`_solve`); a fit from the closed-form start takes 4-7 evaluations.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np
from numpy.typing import NDArray

from calib_ros.core.camera import (
    EQUIDISTANT,
    INTRINSIC_NAMES,
    CameraModel,
    ParameterMask,
    _distort_jacobian,
    _fisheye_jacobians,
    distort,
    distortion_names,
)
from calib_ros.core.errors import InputError, NotEnoughViewsError, SolverError
from calib_ros.core.rotation import rotvec_to_matrix

if TYPE_CHECKING:
    from scipy.sparse import csr_matrix

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

@dataclass(frozen=True, slots=True, eq=False)
class ViewData:
    """Observations of the target in one view by camera 0.

    Attributes:
        object_points: (N, 3) target points (m, target frame).
        image_points: (N, 2) their images (px).
        rvec0, tvec0: initial pose of the target in camera 0 (x_cam = R x_target + t).
    """

    object_points: FloatArray
    image_points: FloatArray
    rvec0: FloatArray
    tvec0: FloatArray


@dataclass(frozen=True, slots=True, eq=False)
class BundleResult:
    """Outcome of a refinement.

    Attributes:
        cameras: refined camera(s) (one for mono, two for stereo).
        rvecs, tvecs: (V, 3) refined target poses in camera 0.
        rig_rvec, rig_T: camera 1 from camera 0 (stereo only, else None).
        residuals: per camera, (M, 2) residuals (px) of its observations, in input order.
        view_index: per camera, (M,) view of each residual row.
        covariance: (n, n) covariance of the free parameters, robust to errors shared
            within a view (METHODS.md eq. 11.2).
        sigma: per camera, standard deviation by parameter name (fixed ones absent).
        sigma_rig: (6,) standard deviations of (rig_rvec, rig_T), stereo only.
        cov_rig: (6, 6) covariance of (rig_rvec, rig_T), stereo only.
        rms_px: RMS residual over all observations.
        nfev: function evaluations used.
        covariance_model: (n, n) white-noise covariance sigma^2 (J^T J)^-1 (METHODS 8);
            ``covariance`` is the view-clustered one of eq. 11.2.
        sigma_model: per camera, standard deviations from ``covariance_model``.
        cov_rig_model: (6, 6) rig block of ``covariance_model``, stereo only.
        intrinsics_covariance: per camera, (names, (k, k) block of ``covariance``) of its
            free intrinsics (fy repeats fx when they are estimated as one).
    """

    cameras: tuple[CameraModel, ...]
    rvecs: FloatArray
    tvecs: FloatArray
    rig_rvec: FloatArray | None
    rig_T: FloatArray | None
    residuals: tuple[FloatArray, ...]
    view_index: tuple[IntArray, ...]
    covariance: FloatArray
    sigma: tuple[dict[str, float], ...]
    sigma_rig: FloatArray | None
    cov_rig: FloatArray | None
    rms_px: float
    nfev: int
    covariance_model: FloatArray | None = None
    sigma_model: tuple[dict[str, float], ...] = ()
    cov_rig_model: FloatArray | None = None
    intrinsics_covariance: tuple[tuple[tuple[str, ...], FloatArray], ...] = ()


def _intrinsic_vector(camera: CameraModel) -> FloatArray:
    """Return a camera's intrinsic vector [fx fy cx cy s D...] (pixels, then coefficients).

    Args:
        camera: the camera.
    """
    K = camera.K
    return np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]], camera.D])


def _rotations_and_derivatives(rvecs: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Return rotations and their derivatives by the rotation vectors (OpenCV's Rodrigues).

    Args:
        rvecs: (V, 3) rotation vectors, rad.

    Returns:
        (V, 3, 3) rotations and (V, 3, 3, 3) derivatives, ``dR[v, i] = dR_v / d rvec_i``.
    """
    V = len(rvecs)
    R = np.empty((V, 3, 3))
    dR = np.empty((V, 3, 3, 3))
    for v in range(V):
        Rv, J = cv2.Rodrigues(np.ascontiguousarray(rvecs[v], dtype=float))
        R[v] = Rv
        dR[v] = J.reshape(3, 3, 3)  # J[i, 3 r + c] = dR[r, c] / d rvec_i
    return R, dR


def _distortion_derivatives(xy: FloatArray, D: FloatArray) -> FloatArray:
    """Return the derivatives of the distorted normalized points by each coefficient of D.

    Args:
        xy: (N, 2) undistorted normalized points.
        D: the n pinhole distortion coefficients (k1 k2 p1 p2 [k3 [k4 k5 k6]]).

    Returns:
        (N, 2, n) derivatives.
    """
    n = len(D)
    k = np.zeros(8)
    k[:n] = D
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    r4 = r2 * r2
    r6 = r4 * r2
    num = 1.0 + k[0] * r2 + k[1] * r4 + k[4] * r6
    den = 1.0 + k[5] * r2 + k[6] * r4 + k[7] * r6
    out = np.zeros((len(x), 2, 8))
    for j, rp in ((0, r2), (1, r4), (4, r6)):  # k1, k2, k3
        out[:, 0, j] = x * rp / den
        out[:, 1, j] = y * rp / den
    for j, rp in ((5, r2), (6, r4), (7, r6)):  # k4, k5, k6
        g = -num * rp / (den * den)
        out[:, 0, j] = x * g
        out[:, 1, j] = y * g
    out[:, 0, 2] = 2 * x * y  # p1
    out[:, 1, 2] = r2 + 2 * y * y
    out[:, 0, 3] = r2 + 2 * x * x  # p2
    out[:, 1, 3] = 2 * x * y
    return out[:, :, :n]


def _times_k(fx: float, fy: float, s: float, A: FloatArray) -> FloatArray:
    """Return [[fx, s], [0, fy]] @ A_n for each (2, k) A_n of (N, 2, k) A.

    Written out: numpy's batched matmul of tiny matrices costs more than these products.
    """
    out = np.empty_like(A)
    out[:, 0] = fx * A[:, 0] + s * A[:, 1]
    out[:, 1] = fy * A[:, 1]
    return out


def _bmm(A: FloatArray, B: FloatArray) -> FloatArray:
    """Return A_n @ B_n for (N, 2, 3) A and (N, 3, k) B, written out (see :func:`_times_k`)."""
    return (A[:, :, 0, None] * B[:, None, 0] + A[:, :, 1, None] * B[:, None, 1]
            + A[:, :, 2, None] * B[:, None, 2])


def _project(intr: FloatArray, Xc: FloatArray, fisheye: bool = False) -> FloatArray:
    """Project camera-frame points to pixels (METHODS.md eq. 1, or eq. 1f when ``fisheye``).

    Args:
        intr: intrinsic vector [fx fy cx cy s D...] (pixels; distortion coefficients).
        Xc: points in the camera frame, N x 3 (target units).
        fisheye: use the equidistant fisheye model for ``D`` instead of the pinhole one.

    Returns:
        Pixels, N x 2 (NaN or inf for points on the camera plane).
    """
    if fisheye:
        d = _fisheye_jacobians(Xc, intr[5:], jacobians=False)[0]
    else:
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = Xc[:, :2] / Xc[:, 2:3]
        d = distort(xy, intr[5:])
    u = intr[0] * d[:, 0] + intr[4] * d[:, 1] + intr[2]
    v = intr[1] * d[:, 1] + intr[3]
    return np.column_stack([u, v])


@dataclass(frozen=True, slots=True, eq=False)
class CameraBlocks:
    """The nonzero blocks of one camera's Jacobian rows (2 rows per observation).

    Attributes:
        intr: (N, 2, k) derivatives by the camera's free intrinsics.
        pose: (N, 2, 6) derivatives by the observation's view pose (rvec, tvec).
        rig: (N, 2, 6) derivatives by the rig (rvec, T): camera 1 only, else None.
    """

    intr: FloatArray
    pose: FloatArray
    rig: FloatArray | None


class _Problem:
    """Flat parameter vector [intr0_free, intr1_free, rig(6), poses(6V)] and residuals."""

    def __init__(self, cameras: Sequence[CameraModel], observations: Sequence[Sequence[
            tuple[int, FloatArray, FloatArray]]], n_views: int, mask: ParameterMask) -> None:
        self.cameras = tuple(cameras)
        self.n_cam = len(cameras)
        self.n_views = n_views
        self.full0 = [_intrinsic_vector(c) for c in cameras]
        self.names = [distortion_names(c.distortion_model) for c in cameras]
        self.fisheye = [c.distortion_model == EQUIDISTANT for c in cameras]
        self.free = [mask.free_indices(len(c.D), n) for c, n in zip(cameras, self.names,
                                                                     strict=True)]
        self.equal_focal = mask.equal_focal
        self.view_idx: list[IntArray] = []
        self.obj: list[FloatArray] = []
        self.img: list[FloatArray] = []
        for obs in observations:
            if obs:
                self.view_idx.append(np.concatenate(
                    [np.full(len(o), v, dtype=np.int64) for v, o, _ in obs]))
                self.obj.append(np.concatenate([o for _, o, _ in obs]))
                self.img.append(np.concatenate([i for _, _, i in obs]))
            else:
                self.view_idx.append(np.zeros(0, np.int64))
                self.obj.append(np.zeros((0, 3)))
                self.img.append(np.zeros((0, 2)))
        sizes = [len(f) for f in self.free]
        self.intr_slices = []
        start = 0
        for s in sizes:
            self.intr_slices.append(slice(start, start + s))
            start += s
        self.rig_slice = slice(start, start + 6) if self.n_cam == 2 else slice(start, start)
        start = self.rig_slice.stop
        self.pose_start = start
        self.n_params = start + 6 * n_views
        self.n_res = [2 * len(v) for v in self.view_idx]
        self._csr: tuple[IntArray, IntArray, IntArray] | None = None
        # Per camera, the slot of each observation in a (V, L) layout of the views padded
        # to the longest one L (:func:`_normal_equations` sums by view in one batched
        # product there): (L, slot v * L + rank within the view).
        self.padding: list[tuple[int, IntArray]] = []
        for v in self.view_idx:
            counts = np.bincount(v, minlength=n_views)
            order = np.argsort(v, kind="stable")
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
            rank = np.empty(len(v), np.int64)
            rank[order] = np.arange(len(v)) - starts[v[order]]
            L = int(counts.max()) if len(v) else 0
            self.padding.append((L, v * L + rank))

    def pack(self, rig: FloatArray | None, rvecs: FloatArray, tvecs: FloatArray) -> FloatArray:
        """Return the flat parameter vector of the initial cameras and the given poses.

        Args:
            rig: stereo only: (6,) camera 1 from camera 0, rotation vector then
                translation (metres); None for mono.
            rvecs: (V, 3) board rotation vectors in camera 0, rad.
            tvecs: (V, 3) board translations in camera 0, metres.
        """
        x = np.zeros(self.n_params)
        for c in range(self.n_cam):
            x[self.intr_slices[c]] = self.full0[c][self.free[c]]
        if self.n_cam == 2 and rig is not None:
            x[self.rig_slice] = rig
        x[self.pose_start:] = np.column_stack([rvecs, tvecs]).ravel()
        return x

    def intrinsics(self, x: FloatArray, c: int) -> FloatArray:
        """Return camera ``c``'s full intrinsic vector [fx fy cx cy s D...] at ``x``.

        Args:
            x: the flat parameter vector.
            c: camera index (0, or 1 for the right camera).
        """
        full = self.full0[c].copy()
        full[self.free[c]] = x[self.intr_slices[c]]
        if self.equal_focal:
            full[1] = full[0]
        return full

    def poses(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Return the views' (V, 3) rotation vectors and (V, 3) translations (views into x).

        Args:
            x: the flat parameter vector.
        """
        p = x[self.pose_start:].reshape(self.n_views, 6)
        return p[:, :3], p[:, 3:]

    def camera_residuals(self, x: FloatArray, c: int) -> FloatArray:
        """Return camera ``c``'s reprojection residuals, projected minus observed.

        Args:
            x: the flat parameter vector.
            c: camera index.

        Returns:
            (N_c, 2) residuals, pixels.
        """
        rv, tv = self.poses(x)
        R = rotvec_to_matrix(rv)
        t = tv
        if c == 1:
            Rr = rotvec_to_matrix(x[self.rig_slice][:3])
            R = Rr @ R
            t = tv @ Rr.T + x[self.rig_slice][3:]
        vi = self.view_idx[c]
        Xc = np.einsum("nij,nj->ni", R[vi], self.obj[c]) + t[vi]
        return _project(self.intrinsics(x, c), Xc, self.fisheye[c]) - self.img[c]

    def residuals(self, x: FloatArray) -> FloatArray:
        """Return all cameras' residuals, flattened (camera 0's first), pixels.

        Args:
            x: the flat parameter vector.
        """
        return np.concatenate([self.camera_residuals(x, c).ravel() for c in range(self.n_cam)])

    def camera_blocks(self, x: FloatArray) -> list[CameraBlocks]:
        """Analytic Jacobian of :meth:`residuals`, as dense blocks per camera.

        Hand-written (chain rule through the projection, the lens model and the pose
        compositions; dR/d(rvec) from OpenCV's Rodrigues) because scipy offers only finite
        differences; a test checks it against them. The Jacobian is sparse by blocks: an
        observation's two rows depend only on its camera's intrinsics, its view's pose and
        (camera 1) the rig; :meth:`jacobian` scatters these blocks into a sparse matrix,
        :func:`_normal_equations` sums them into the normal matrix's blocks directly.

        Args:
            x: the flat parameter vector.

        Returns:
            One :class:`CameraBlocks` per camera.
        """
        rv, tv = self.poses(x)
        R, dR = _rotations_and_derivatives(rv)
        if self.n_cam == 2:
            rig = x[self.rig_slice]
            Rr_all, dRr_all = _rotations_and_derivatives(rig[None, :3])
            Rr, dRr, Tr = Rr_all[0], dRr_all[0], rig[3:]
        out = []
        for c in range(self.n_cam):
            vi = self.view_idx[c]
            X = self.obj[c]
            Y = np.einsum("nij,nj->ni", R[vi], X) + tv[vi]
            # d X_c / d w_i = M_i X with M_i = dR_i (camera 0) or R_rig dR_i (camera 1),
            # one (3, 3, 3) per view, gathered per observation: (N, 3 (i), 3 (r))
            M = dR if c == 0 else np.einsum("rs,visc->virc", Rr, dR)
            dX_dw = np.swapaxes((M.reshape(-1, 9, 3)[vi] @ X[:, :, None]).reshape(-1, 3, 3),
                                1, 2)
            Xc = Y if c == 0 else Y @ Rr.T + Tr
            intr = self.intrinsics(x, c)
            fx, fy, s = intr[0], intr[1], intr[4]
            if self.fisheye[c]:  # eq. 1f: x_d and its derivatives straight from X
                xd, dxd_dX, dxd_dD = _fisheye_jacobians(Xc, intr[5:])
                duv_dX = _times_k(fx, fy, s, dxd_dX)
            else:
                Z = Xc[:, 2]
                xy = Xc[:, :2] / Z[:, None]
                xd = distort(xy, intr[5:])
                duv_dxy = _times_k(fx, fy, s, _distort_jacobian(xy, intr[5:]))
                # d xy / d X = [[1/Z, 0, -x/Z], [0, 1/Z, -y/Z]]
                iz = (1.0 / Z)[:, None]
                duv_dX = np.empty((len(vi), 2, 3))
                duv_dX[:, :, 0] = duv_dxy[:, :, 0] * iz
                duv_dX[:, :, 1] = duv_dxy[:, :, 1] * iz
                duv_dX[:, :, 2] = -(duv_dxy[:, :, 0] * xy[:, :1] + duv_dxy[:, :, 1] * xy[:, 1:]
                                    ) * iz
                dxd_dD = _distortion_derivatives(xy, intr[5:])
            # intrinsics [fx, fy, cx, cy, s, D...]
            n_d = len(intr) - 5
            dI = np.zeros((len(vi), 2, 5 + n_d))
            dI[:, 0, 0] = xd[:, 0]
            dI[:, 1, 1] = xd[:, 1]
            dI[:, 0, 2] = 1.0
            dI[:, 1, 3] = 1.0
            dI[:, 0, 4] = xd[:, 1]
            dI[:, :, 5:] = _times_k(fx, fy, s, dxd_dD)
            if self.equal_focal:
                dI[:, :, 0] += dI[:, :, 1]
            pose = np.empty((len(vi), 2, 6))
            pose[:, :, :3] = _bmm(duv_dX, dX_dw)
            pose[:, :, 3:] = duv_dX if c == 0 else duv_dX @ Rr  # d X_c / d t = I or R_rig
            rig_block = None
            if c == 1:
                dX_dwr = (Y @ dRr.reshape(9, 3).T).reshape(-1, 3, 3).transpose(0, 2, 1)
                rig_block = np.concatenate([_bmm(duv_dX, dX_dwr), duv_dX], axis=2)
            out.append(CameraBlocks(intr=dI[:, :, self.free[c]], pose=pose, rig=rig_block))
        return out

    def global_columns(self, c: int) -> IntArray:
        """Columns of camera ``c``'s non-pose parameters: its free intrinsics, then the rig.

        Args:
            c: camera index (camera 1 also depends on the rig).
        """
        cols = np.arange(self.intr_slices[c].start, self.intr_slices[c].stop)
        if c == 1:
            cols = np.r_[cols, np.arange(self.rig_slice.start, self.rig_slice.stop)]
        return cols

    def jacobian(self, x: FloatArray) -> csr_matrix:
        """Analytic sparse Jacobian of :meth:`residuals` (2 rows per observation).

        The solver does not use it (:func:`_normal_equations` sums the blocks): tests
        and benches do, so scipy.sparse is imported here only.

        Args:
            x: the flat parameter vector.
        """
        from scipy.sparse import coo_matrix, csr_matrix

        vals = []
        for b in self.camera_blocks(x):
            dense = [b.intr, b.pose] if b.rig is None else [b.intr, b.rig, b.pose]
            vals.append(np.concatenate(dense, axis=2).ravel())
        shape = (sum(self.n_res), self.n_params)
        if self._csr is None:
            # The sparsity is fixed: its CSR index arrays and the order that puts the
            # blocks' values into them are built on the first call.
            rows, cols = [], []
            row0 = 0
            for c in range(self.n_cam):
                vi = self.view_idx[c]
                N = len(vi)
                g = self.global_columns(c)
                col = np.concatenate([np.broadcast_to(g, (N, len(g))),
                                      self.pose_start + 6 * vi[:, None] + np.arange(6)], axis=1)
                m = col.shape[1]
                rows.append(np.broadcast_to(row0 + 2 * np.arange(N)[:, None, None]
                                            + np.arange(2)[None, :, None], (N, 2, m)).ravel())
                cols.append(np.broadcast_to(col[:, None, :], (N, 2, m)).ravel())
                row0 += self.n_res[c]
            r_all, c_all = np.concatenate(rows), np.concatenate(cols)
            order = coo_matrix((np.arange(len(r_all), dtype=float), (r_all, c_all)),
                               shape=shape).tocsr()
            order.sort_indices()
            if order.nnz != len(r_all):  # (no entry is written twice; checked, not assumed)
                raise SolverError("internal error: the Jacobian writes an entry twice")
            self._csr = (order.data.astype(np.int64), order.indices, order.indptr)
        perm, indices, indptr = self._csr
        return csr_matrix((np.concatenate(vals)[perm], indices, indptr), shape=shape)

    def param_names(self, c: int) -> list[str]:
        """Return the names of camera ``c``'s free intrinsics, in parameter order.

        Args:
            c: camera index.
        """
        names = INTRINSIC_NAMES + self.names[c]
        return [names[i] for i in self.free[c]]


def _loss(name: str, r: FloatArray, f_scale: float) -> tuple[float, FloatArray]:
    """Return the robust cost of residuals and the weights of its Gauss-Newton model.

    The losses of ``scipy.optimize.least_squares`` (same names, same cost
    0.5 f^2 sum rho(z), z = (r / f)^2, per residual coordinate); the weights are
    rho'(z), so that J^T W r is the cost's exact gradient (iteratively reweighted
    least squares).

    Args:
        name: ``linear``, ``huber``, ``soft_l1`` or ``cauchy``.
        r: residuals (any shape), px.
        f_scale: inlier scale f (px).

    Returns:
        (cost, weights of the shape of ``r``).

    Raises:
        InputError: an unknown loss name.
    """
    if name == "linear":
        return 0.5 * float(np.sum(r * r)), np.ones_like(r)
    z = (r / f_scale) ** 2
    if name == "soft_l1":
        t = np.sqrt(1.0 + z)
        rho, w = 2.0 * (t - 1.0), 1.0 / t
    elif name == "huber":
        big = z > 1.0
        sz = np.sqrt(np.where(big, z, 1.0))
        rho, w = np.where(big, 2.0 * sz - 1.0, z), np.where(big, 1.0 / sz, 1.0)
    elif name == "cauchy":
        rho, w = np.log1p(z), 1.0 / (1.0 + z)
    else:
        raise InputError(f"unknown loss {name!r}; use linear, huber, soft_l1 or cauchy")
    return 0.5 * f_scale**2 * float(np.sum(rho)), w


@dataclass(frozen=True, slots=True, eq=False)
class _NormalEquations:
    """The normal equations H dx = -g of a Gauss-Newton step, by blocks.

    ``g`` (global) are the parameters shared by views: intrinsics and rig, the first
    ``problem.pose_start`` entries of x; ``p`` the views' poses (6 each). H's pose-pose
    part is block diagonal: one 6 x 6 block per view.

    Attributes:
        Hgg: (n_g, n_g) global-global block.
        Hgp: (V, n_g, 6) global-pose blocks, one per view.
        Hpp: (V, 6, 6) pose-pose blocks, one per view.
        gg: (n_g,) gradient by the global parameters.
        gp: (V, 6) gradient by each view's pose.
        gg_view: (V, n_g) each view's share of ``gg``.
    """

    Hgg: FloatArray
    Hgp: FloatArray
    Hpp: FloatArray
    gg: FloatArray
    gp: FloatArray
    gg_view: FloatArray

    def dense(self) -> FloatArray:
        """Return H as a dense (n, n) matrix, parameter order."""
        ng, V = len(self.gg), len(self.gp)
        H = np.zeros((ng + 6 * V, ng + 6 * V))
        H[:ng, :ng] = self.Hgg
        H[:ng, ng:] = self.Hgp.transpose(1, 0, 2).reshape(ng, 6 * V)
        H[ng:, :ng] = H[:ng, ng:].T
        for v in range(V):
            H[ng + 6 * v:ng + 6 * v + 6, ng + 6 * v:ng + 6 * v + 6] = self.Hpp[v]
        return H

    def scores(self) -> FloatArray:
        """Return the (n, V) per-view gradients J_v^T W r_v (a view moves its own pose only)."""
        ng, V = len(self.gg), len(self.gp)
        G = np.zeros((ng + 6 * V, V))
        G[:ng] = self.gg_view.T
        G[ng + np.arange(6 * V), np.repeat(np.arange(V), 6)] = self.gp.ravel()
        return G

    def diagonal(self) -> FloatArray:
        """Return the diagonal of H in parameter order (global, then the poses)."""
        return np.concatenate([np.diag(self.Hgg), np.diagonal(self.Hpp, axis1=1,
                                                                 axis2=2).ravel()])

    def gradient(self) -> FloatArray:
        """Return the gradient g in parameter order."""
        return np.concatenate([self.gg, self.gp.ravel()])


def _normal_equations(problem: _Problem, blocks: Sequence[CameraBlocks],
                      residuals: Sequence[FloatArray],
                      weights: Sequence[FloatArray]) -> _NormalEquations:
    """Sum J^T W J and J^T W r by blocks from the Jacobian's dense blocks.

    Args:
        problem: the bundle problem.
        blocks: per camera, its Jacobian blocks (:meth:`_Problem.camera_blocks`).
        residuals: per camera, (N_c, 2) residuals, px.
        weights: per camera, (N_c, 2) weights of the residuals (:func:`_loss`).
    """
    ng, V = problem.pose_start, problem.n_views
    Hgg = np.zeros((ng, ng))
    Hgp = np.zeros((V, ng, 6))
    Hpp = np.zeros((V, 6, 6))
    gg_view = np.zeros((V, ng))
    gp = np.zeros((V, 6))
    for c, b in enumerate(blocks):
        L, slot = problem.padding[c]
        if not L:
            continue
        cols = problem.global_columns(c)
        m = len(cols)
        parts = [b.intr, b.pose] if b.rig is None else [b.intr, b.rig, b.pose]
        k = m + 6
        # rows [J_global | J_pose] and residuals, per view, padded with zero rows
        Jv = np.zeros((V * L, 2, k))
        Jv[slot] = np.concatenate(parts, axis=2)
        Jv = Jv.reshape(V, 2 * L, k)
        wr = np.zeros((V * L, 2, 2))
        wr[slot, :, 0] = weights[c]
        wr[slot, :, 1] = weights[c] * residuals[c]
        wr = wr.reshape(V, 2 * L, 2)
        wJt = np.swapaxes(Jv * wr[:, :, :1], 1, 2)  # (V, k, 2 L)
        G = wJt @ Jv  # (V, k, k): each view's J_v^T W J_v
        gv = (np.swapaxes(Jv, 1, 2) @ wr[:, :, 1:])[:, :, 0]  # (V, k): J_v^T W r_v
        Hgg[np.ix_(cols, cols)] += G[:, :m, :m].sum(axis=0)
        Hgp[:, cols, :] += G[:, :m, m:]
        Hpp += G[:, m:, m:]
        gg_view[:, cols] += gv[:, :m]
        gp += gv[:, m:]
    return _NormalEquations(Hgg, Hgp, Hpp, gg_view.sum(axis=0), gp, gg_view)


def _schur_step(ne: _NormalEquations, damping: FloatArray) -> FloatArray | None:
    """Solve (H + diag(damping)) dx = -g by the Schur complement on the view poses.

    The poses are eliminated view by view (6 x 6 inverses), leaving the reduced system
    S dg = b of the global parameters (METHODS.md eq. 8.1: the classic bundle-adjustment
    reduction); the poses follow by back-substitution. Cost linear in the views instead of
    cubic in all parameters.

    Args:
        ne: the normal equations.
        damping: (n,) added to H's diagonal, parameter order.

    Returns:
        dx, parameter order; None when the damped system is not positive definite.
    """
    ng, V = len(ne.gg), len(ne.gp)
    Hpp = ne.Hpp.copy()
    idx = np.arange(6)
    Hpp[:, idx, idx] += damping[ng:].reshape(V, 6)
    try:
        Hpp_inv = np.linalg.inv(Hpp)
    except np.linalg.LinAlgError:
        return None
    Y = ne.Hgp @ Hpp_inv  # (V, n_g, 6): Hgp_v Hpp_v^-1
    S = ne.Hgg - np.tensordot(Y, ne.Hgp, axes=([0, 2], [0, 2]))
    S[np.diag_indices(ng)] += damping[:ng]
    b = np.tensordot(Y, ne.gp, axes=([0, 2], [0, 1])) - ne.gg
    dg = np.zeros(0)
    if ng:
        d = np.sqrt(np.abs(np.diag(S)))
        if not (np.isfinite(S).all() and (d > 0).all()):
            return None
        try:  # Jacobi-scaled: pixels, metres and radians apart, S is badly scaled
            L = np.linalg.cholesky(S / d[:, None] / d[None, :])
        except np.linalg.LinAlgError:
            return None
        dg = np.linalg.solve(L.T, np.linalg.solve(L, b / d)) / d
    rhs = -(ne.gp + np.einsum("vij,i->vj", ne.Hgp, dg))
    dp = np.einsum("vij,vj->vi", Hpp_inv, rhs)
    return np.concatenate([dg, dp.ravel()])


#: Convergence of :func:`_solve` (METHODS.md eq. 8.2): the Gauss-Newton step is shorter
#: than this many standard deviations of the estimate (its Mahalanobis length), or
#: (noise-free data) the step is shorter than XTOL relative to the parameters, in the
#: scaling of H's diagonal.
STEP_TOL_SIGMA = 1e-4
XTOL = 1e-10
#: Initial Marquardt damping, relative to H's diagonal, and the largest decrease of the
#: damping after a successful step (Nielsen's rule otherwise): from the closed-form start
#: 1e-6 and 0.1 take 4-7 evaluations per fit (bench/bench_solve.py prints them), fewer than
#: the textbook 1e-3 and 1/3.
MU0 = 1e-6
MU_DOWN = 0.1


def _solve(problem: _Problem, x0: FloatArray, *, loss: str, f_scale_px: float,
           max_nfev: int, covariance: bool) -> tuple[FloatArray, _NormalEquations | None, int]:
    """Minimize the problem's (robust) cost from ``x0``: Levenberg-Marquardt, Schur steps.

    Hand-written rather than ``scipy.optimize.least_squares`` because the latter sees
    the Jacobian as a generic sparse matrix: its trust-region steps are either dense
    (SVD of the full Jacobian) or iterative (LSMR, which needs a preconditioner that
    scipy does not take: our whitening in stages cost a Cholesky of the dense normal
    matrix per stage and 1.5 times the evaluations; ``bench/bench_solve.py``: 0.47 s for
    the 40-view stereo calibration with it, 0.13 s with this). Here each step sums the
    normal matrix by blocks and solves it by the Schur complement on the view poses
    (:func:`_schur_step`), with Marquardt's damping scaled by the largest diagonal of H
    seen so far (MINPACK's scaling) and Nielsen's update of the damping; robust losses
    by reweighting (:func:`_loss`). ``bench/bench_solve.py`` prints the time, the
    evaluations and the errors against the truth; a test checks the optimum against
    ``least_squares``'.

    Args:
        problem: the bundle problem.
        x0: the initial flat parameter vector.
        loss: scipy loss name.
        f_scale_px: inlier scale of the robust loss (px).
        max_nfev: function evaluation budget.
        covariance: also return the normal equations of least squares at the solution.

    Returns:
        (x, the least-squares normal equations at x (J^T J and the per-view scores; None
        without ``covariance``), nfev).

    Raises:
        SolverError: a non-finite start or divergence.
    """
    res = [problem.camera_residuals(x0, c) for c in range(problem.n_cam)]
    if not all(np.isfinite(r).all() for r in res):
        raise SolverError("initial guess projects points behind the camera or to infinity; "
                          "the closed-form initialization failed for some views")

    def cost_of(r: Sequence[FloatArray]) -> tuple[float, list[FloatArray]]:
        out = [_loss(loss, rc, f_scale_px) for rc in r]
        return sum(c for c, _ in out), [w for _, w in out]

    x = x0
    cost, weights = cost_of(res)
    nfev = 1
    blocks = problem.camera_blocks(x)
    ne = _normal_equations(problem, blocks, res, weights)
    diagonal = ne.diagonal()
    scale = np.where(diagonal > 0, diagonal, 1.0)  # (a parameter without effect: 1)
    mu, nu = MU0, 2.0
    fresh = True  # ``blocks`` were taken at x
    # Converged when the Gauss-Newton step's decrease 0.5 dx^T H dx is at most that of a
    # step of STEP_TOL_SIGMA standard deviations of the estimate (noise variance
    # 2 cost / dof; the noise-free case ends on the step length or the damping).
    dof = max(sum(problem.n_res) - problem.n_params, 1)
    while nfev < max_nfev:
        damping = mu * scale
        dx = _schur_step(ne, damping)
        if dx is None or not np.isfinite(dx).all():
            mu, nu = mu * nu, nu * 2.0
            if mu > 1e20:
                break
            continue
        g = ne.gradient()
        predicted = 0.5 * float(dx @ (damping * dx - g))
        stop = STEP_TOL_SIGMA**2 * cost / dof
        if predicted <= stop:  # converged at x (J is at x) if so (nearly) undamped too:
            gn = _schur_step(ne, 1e-12 * scale)
            if gn is not None and -0.5 * float(gn @ g) <= stop:
                break
        x_new = x + dx
        res_new = [problem.camera_residuals(x_new, c) for c in range(problem.n_cam)]
        nfev += 1
        finite = all(np.isfinite(r).all() for r in res_new)
        cost_new, weights_new = cost_of(res_new) if finite else (np.inf, [])
        xs = np.sqrt(scale)
        small_step = np.linalg.norm(xs * dx) <= XTOL * (XTOL + np.linalg.norm(xs * x))
        if cost_new < cost:
            gain = (cost - cost_new) / predicted if predicted > 0 else 0.0
            converged = small_step
            x, res, weights, cost = x_new, res_new, weights_new, cost_new
            fresh = False
            mu *= max(MU_DOWN, 1.0 - (2.0 * gain - 1.0) ** 3)
            nu = 2.0
            if converged:
                break
            blocks = problem.camera_blocks(x)
            fresh = True
            ne = _normal_equations(problem, blocks, res, weights)
            scale = np.maximum(scale, ne.diagonal())
        else:
            mu, nu = mu * nu, nu * 2.0
            if small_step or mu > 1e20:  # no decrease within rounding: at the minimum
                break
    if not np.isfinite(x).all():
        raise SolverError("bundle adjustment diverged to non-finite parameters")
    if not covariance:
        return x, None, nfev
    if not fresh:
        blocks = problem.camera_blocks(x)
    if not fresh or loss != "linear":  # the covariance's are the plain least-squares ones
        ne = _normal_equations(problem, blocks, res, [np.ones_like(r) for r in res])
    return x, ne, nfev


def refine(cameras: Sequence[CameraModel], views: Sequence[ViewData], *,
           right_observations: Sequence[tuple[int, FloatArray, FloatArray]] | None = None,
           rig_rvec0: FloatArray | None = None, rig_T0: FloatArray | None = None,
           mask: ParameterMask = ParameterMask(), loss: str = "linear",
           f_scale_px: float = 1.0, max_nfev: int = 100,
           covariance: bool = True) -> BundleResult:
    """Jointly refine intrinsics, distortion, view poses (and the stereo rig).

    Minimizes sum ||m_ij - proj(K, D, R_i, t_i, M_j)||^2 (METHODS.md section 3,
    maximum likelihood) by Levenberg-Marquardt with Schur-complement steps on the view
    poses (:func:`_solve`, METHODS.md eq. 8.1) over the analytic Jacobian's blocks.

    Args:
        cameras: initial camera 0 (and camera 1 for stereo).
        views: camera 0 observations and initial poses, one per view.
        right_observations: stereo only: (view index, object points (N,3), image
            points (N,2)) of camera 1 for the views it saw.
        rig_rvec0: stereo only: initial rotation of camera 1 from camera 0 (Rodrigues, 3).
        rig_T0: stereo only: initial translation of camera 1 from camera 0 (3, metres).
        mask: parameters held fixed (same for both cameras).
        loss: scipy loss ("linear", "huber", "soft_l1", "cauchy").
        f_scale_px: inlier scale of the robust loss (px).
        max_nfev: function evaluation budget.
        covariance: compute the parameter covariance (skip it for intermediate fits;
            ``covariance`` and ``sigma`` are then NaN).

    Raises:
        NotEnoughViewsError: fewer equations than parameters.
        SolverError: the solver failed or diverged.
    """
    obs0 = [(v, np.asarray(vd.object_points, float), np.asarray(vd.image_points, float))
            for v, vd in enumerate(views)]
    stereo = right_observations is not None
    if stereo and (len(cameras) != 2 or rig_rvec0 is None or rig_T0 is None):
        raise InputError("stereo refinement needs two cameras and an initial rig transform")
    observations = [obs0] + ([list(right_observations or [])] if stereo else [])
    problem = _Problem(cameras[: 2 if stereo else 1], observations, len(views), mask)
    n_res = sum(problem.n_res)
    if n_res <= problem.n_params:
        raise NotEnoughViewsError(
            f"{n_res // 2} image points cannot determine {problem.n_params} parameters; "
            "collect more views")
    rvecs0 = np.array([vd.rvec0 for vd in views], float).reshape(-1, 3)
    tvecs0 = np.array([vd.tvec0 for vd in views], float).reshape(-1, 3)
    rig0 = np.concatenate([rig_rvec0, rig_T0]) if stereo else None
    x, ne, nfev = _solve(problem, problem.pack(rig0, rvecs0, tvecs0), loss=loss,
                         f_scale_px=f_scale_px, max_nfev=max_nfev, covariance=covariance)

    res = [problem.camera_residuals(x, c) for c in range(problem.n_cam)]
    sq = float(sum(np.sum(r**2) for r in res))
    dof = max(n_res - problem.n_params, 1)
    sigma2 = sq / dof
    if ne is None:
        cov_model = np.full((problem.n_params, problem.n_params), np.nan)
        cov = cov_model
    else:
        from calib_ros.calibration.uncertainty import clustered_covariance

        JtJ = ne.dense()
        try:
            cov_model = np.linalg.inv(JtJ) * sigma2
        except np.linalg.LinAlgError:
            cov_model = np.linalg.pinv(JtJ) * sigma2
        # The reported covariance: robust to errors shared within a view (METHODS.md 11.2).
        cov = clustered_covariance(ne.scores(), sq, n_res, cov_model)
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))  # NaN stays NaN
    std_model = np.sqrt(np.clip(np.diag(cov_model), 0.0, None))

    cams = []
    sig: list[dict[str, float]] = []
    sig_model: list[dict[str, float]] = []
    cov_intr = []
    for c in range(problem.n_cam):
        full = problem.intrinsics(x, c)
        K = np.array([[full[0], full[4], full[2]], [0.0, full[1], full[3]], [0.0, 0.0, 1.0]])
        base = problem.cameras[c]
        try:
            cams.append(CameraModel(base.image_size, K, full[5:], base.distortion_model))
        except InputError as err:
            raise SolverError(f"refinement produced an invalid camera: {err}") from err
        names = problem.param_names(c)
        for out, sd in ((sig, std), (sig_model, std_model)):
            s = dict(zip(names, sd[problem.intr_slices[c]].tolist(), strict=True))
            if problem.equal_focal:
                s["fy"] = s["fx"]
            out.append(s)
        cov_intr.append(_named_covariance(cov, problem.intr_slices[c], names,
                                          problem.equal_focal))
    rv, tv = problem.poses(x)
    rig_rvec = x[problem.rig_slice][:3].copy() if stereo else None
    rig_T = x[problem.rig_slice][3:].copy() if stereo else None
    cov_rig = cov[problem.rig_slice, problem.rig_slice].copy() if stereo else None
    return BundleResult(
        cameras=tuple(cams), rvecs=rv.copy(), tvecs=tv.copy(), rig_rvec=rig_rvec, rig_T=rig_T,
        residuals=tuple(res), view_index=tuple(problem.view_idx), covariance=cov,
        sigma=tuple(sig), sigma_rig=std[problem.rig_slice].copy() if stereo else None,
        cov_rig=cov_rig, rms_px=float(np.sqrt(sq / max(n_res // 2, 1))), nfev=nfev,
        covariance_model=cov_model, sigma_model=tuple(sig_model),
        cov_rig_model=cov_model[problem.rig_slice, problem.rig_slice].copy() if stereo else None,
        intrinsics_covariance=tuple(cov_intr))


def _named_covariance(cov: FloatArray, block: slice, names: Sequence[str],
                      equal_focal: bool) -> tuple[tuple[str, ...], FloatArray]:
    """Return (names, covariance) of one camera's free intrinsics.

    Args:
        cov: the full parameter covariance.
        block: the camera's free intrinsics in ``cov``.
        names: their names, in order.
        equal_focal: fy is tied to fx: a ``fy`` row and column duplicate fx's.

    Returns:
        The names (``fy`` appended when tied) and their covariance matrix.
    """
    C = cov[block, block].copy()
    names = list(names)
    if equal_focal:  # fy = fx exactly: the same row and column
        i = names.index("fx")
        keep = [*range(len(names)), i]
        C = C[np.ix_(keep, keep)]
        names.append("fy")
    return tuple(names), C


def refine_mono(camera0: CameraModel, views: Sequence[ViewData], *,
                mask: ParameterMask = ParameterMask(), loss: str = "linear",
                f_scale_px: float = 1.0, max_nfev: int = 100,
                covariance: bool = True) -> BundleResult:
    """Refine one camera: :func:`refine` with ``camera0`` alone.

    Args:
        camera0: the initial camera.
        views: its observations and initial poses, one per view.
        mask: parameters held fixed.
        loss: scipy loss ("linear", "huber", "soft_l1", "cauchy").
        f_scale_px: inlier scale of the robust loss (px).
        max_nfev: function evaluation budget.
        covariance: compute the parameter covariance.

    Raises:
        NotEnoughViewsError: no views, or fewer equations than parameters.
        SolverError: the solver failed or diverged.
    """
    if not views:
        raise NotEnoughViewsError("no views to refine")
    return refine([camera0], views, mask=mask, loss=loss, f_scale_px=f_scale_px,
                  max_nfev=max_nfev, covariance=covariance)


__all__ = [
    "BundleResult",
    "ViewData",
    "refine",
    "refine_mono",
]
