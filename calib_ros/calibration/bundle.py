"""Maximum-likelihood refinement of cameras and target poses (METHODS.md sections 3, 8).

One problem class serves the mono and the stereo case: camera 0 sees the target at
pose (rvec_v, tvec_v) per view; camera 1 (stereo) sees it through the rig
transform x_1 = R_rig x_0 + T_rig. All intrinsics, distortion, view poses and the
rig are refined jointly with ``scipy.optimize.least_squares`` (trust-region
reflective, adaptive damping — not the fixed-mu LM of the thesis), on a flat
parameter vector with a residual vectorized over all observations. The Jacobian is
analytic and sparse (each view's pose touches only that view's residuals; the
intrinsics of a camera only its residuals); the trust-region steps are solved by LSMR
on the block-Jacobi preconditioned Jacobian, so a fit takes 4-8 evaluations.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix, csc_matrix, csr_matrix, lil_matrix
from scipy.sparse.linalg import LinearOperator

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
        # The Jacobian's sparsity is fixed: its CSR index arrays and the order that puts
        # the values of :meth:`jacobian` into them are built on the first call.
        self._csr: tuple[IntArray, IntArray, IntArray] | None = None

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

    def jacobian(self, x: FloatArray) -> csr_matrix:
        """Analytic sparse Jacobian of :meth:`residuals` (2 rows per observation).

        Hand-written (chain rule through the projection, the lens model and the pose
        compositions; dR/d(rvec) from OpenCV's Rodrigues) because scipy offers only finite
        differences; a test checks it against them.

        Args:
            x: the flat parameter vector.
        """
        rv, tv = self.poses(x)
        R, dR = _rotations_and_derivatives(rv)
        if self.n_cam == 2:
            rig = x[self.rig_slice]
            Rr_all, dRr_all = _rotations_and_derivatives(rig[None, :3])
            Rr, dRr, Tr = Rr_all[0], dRr_all[0], rig[3:]
        rows: list[IntArray] = []
        cols: list[IntArray] = []
        vals: list[FloatArray] = []
        row0 = 0

        def put(block: FloatArray, col: IntArray) -> None:
            # block: (N, 2, m) derivatives; col: (N, m) or (m,) column indices
            N, _, m = block.shape
            r = row0 + 2 * np.arange(N)[:, None, None] + np.arange(2)[None, :, None]
            c = np.broadcast_to(col if col.ndim == 2 else col[None, :], (N, m))[:, None, :]
            vals.append(block.ravel())
            if self._csr is None:
                rows.append(np.broadcast_to(r, block.shape).ravel())
                cols.append(np.broadcast_to(c, block.shape).ravel())

        for c in range(self.n_cam):
            vi = self.view_idx[c]
            X = self.obj[c]
            Y = np.einsum("nij,nj->ni", R[vi], X) + tv[vi]
            dY_dw = np.einsum("nirc,nc->nri", dR[vi], X)  # (N, 3, 3): d Y_r / d w_i
            if c == 1:
                Xc = Y @ Rr.T + Tr
                dX_dw = Rr @ dY_dw  # (N, 3, 3)
                dX_dt = np.broadcast_to(Rr, (len(vi), 3, 3))
                dX_dwr = (Y @ dRr.reshape(9, 3).T).reshape(-1, 3, 3).transpose(0, 2, 1)
            else:
                Xc = Y
                dX_dw = dY_dw
                dX_dt = np.broadcast_to(np.eye(3), (len(vi), 3, 3))
            intr = self.intrinsics(x, c)
            fx, fy, s = intr[0], intr[1], intr[4]
            Kc = np.array([[fx, s], [0.0, fy]])
            if self.fisheye[c]:  # eq. 1f: x_d and its derivatives straight from X
                xd, dxd_dX, dxd_dD = _fisheye_jacobians(Xc, intr[5:])
                duv_dX = Kc @ dxd_dX
            else:
                Z = Xc[:, 2]
                xy = Xc[:, :2] / Z[:, None]
                dxy_dX = np.zeros((len(vi), 2, 3))
                dxy_dX[:, 0, 0] = 1.0 / Z
                dxy_dX[:, 1, 1] = 1.0 / Z
                dxy_dX[:, :, 2] = -xy / Z[:, None]
                xd = distort(xy, intr[5:])
                duv_dxy = Kc @ _distort_jacobian(xy, intr[5:])
                duv_dX = duv_dxy @ dxy_dX
                dxd_dD = _distortion_derivatives(xy, intr[5:])
            # intrinsics [fx, fy, cx, cy, s, D...]
            n_d = len(intr) - 5
            dI = np.zeros((len(vi), 2, 5 + n_d))
            dI[:, 0, 0] = xd[:, 0]
            dI[:, 1, 1] = xd[:, 1]
            dI[:, 0, 2] = 1.0
            dI[:, 1, 3] = 1.0
            dI[:, 0, 4] = xd[:, 1]
            dI[:, :, 5:] = Kc @ dxd_dD
            if self.equal_focal:
                dI[:, :, 0] += dI[:, :, 1]
            free = self.free[c]
            if free:
                put(dI[:, :, free], np.arange(self.intr_slices[c].start,
                                              self.intr_slices[c].stop))
            pose_cols = self.pose_start + 6 * vi[:, None] + np.arange(6)[None, :]
            put(np.concatenate([duv_dX @ dX_dw, duv_dX @ dX_dt], axis=2), pose_cols)
            if c == 1:
                rig_cols = np.arange(self.rig_slice.start, self.rig_slice.stop)
                put(np.concatenate([duv_dX @ dX_dwr, duv_dX], axis=2), rig_cols)
            row0 += self.n_res[c]
        shape = (row0, self.n_params)
        if self._csr is None:
            r_all, c_all = np.concatenate(rows), np.concatenate(cols)
            order = coo_matrix((np.arange(len(r_all), dtype=float), (r_all, c_all)),
                               shape=shape).tocsr()
            order.sort_indices()
            if order.nnz != len(r_all):  # (no entry is written twice; checked, not assumed)
                raise SolverError("internal error: the Jacobian writes an entry twice")
            self._csr = (order.data.astype(np.int64), order.indices, order.indptr)
        perm, indices, indptr = self._csr
        return csr_matrix((np.concatenate(vals)[perm], indices, indptr), shape=shape)

    def blocks(self) -> list[slice]:
        """Parameter blocks: intrinsics per camera, the rig, one pose per view."""
        out = [*self.intr_slices, self.rig_slice]
        out += [slice(self.pose_start + 6 * v, self.pose_start + 6 * v + 6)
                for v in range(self.n_views)]
        return out

    def param_names(self, c: int) -> list[str]:
        """Return the names of camera ``c``'s free intrinsics, in parameter order.

        Args:
            c: camera index.
        """
        names = INTRINSIC_NAMES + self.names[c]
        return [names[i] for i in self.free[c]]


def _block_preconditioner(J: csc_matrix, blocks: Sequence[slice]) -> csc_matrix:
    """Return the block-diagonal P with P_b^T (J_b^T J_b) P_b = I for each parameter block.

    Args:
        J: the (residuals x parameters) Jacobian.
        blocks: the parameter blocks (empty ones are skipped); a block whose normal
            matrix is singular is left unscaled.
    """
    JtJ = (J.T @ J).tocsc()
    P = lil_matrix((J.shape[1], J.shape[1]))
    for b in blocks:
        if b.stop <= b.start:
            continue
        H = JtJ[b, b].toarray()
        H += np.eye(len(H)) * (1e-12 * max(np.trace(H), 1e-300) + 1e-300)
        try:
            L = np.linalg.cholesky(H)
            P[b, b] = np.linalg.inv(L).T
        except np.linalg.LinAlgError:  # a parameter without effect: leave it unscaled
            P[b, b] = np.eye(len(H))
    return P.tocsc()


#: Largest parameter count for which the trust-region steps are whitened by the full
#: Cholesky factor of J^T J (a dense n x n matrix); larger problems keep block Jacobi.
MAX_DENSE_PRECONDITIONER = 2000


def _full_preconditioner(J: csr_matrix) -> FloatArray | None:
    """Return the dense P with P^T (J^T J) P = I (Jacobi-scaled Cholesky).

    The normal matrix is first scaled to unit diagonal (its condition number then reflects
    the problem's correlations only, not the units of pixels, metres and radians), then
    factored L L^T; P = D L^-T. ``J P`` has orthonormal columns at the point J was taken,
    so LSMR solves each trust-region step there in a few iterations (block Jacobi leaves
    the coupling of the intrinsics with every view's pose to LSMR: about 100 iterations).

    Args:
        J: the (residuals x parameters) Jacobian.

    Returns:
        P, n x n; None when J^T J is singular or not finite.
    """
    JtJ = (J.T @ J).toarray()
    d = np.sqrt(np.diag(JtJ))
    if not (np.isfinite(JtJ).all() and (d > 0).all()):
        return None
    inv_d = 1.0 / d
    H = JtJ * inv_d[:, None] * inv_d[None, :]
    H[np.diag_indices_from(H)] += 1e-10
    try:
        L = np.linalg.cholesky(H)
    except np.linalg.LinAlgError:
        return None
    Linv = np.linalg.inv(L)
    if not np.isfinite(Linv).all():
        return None
    return inv_d[:, None] * Linv.T


def _solve(problem: _Problem, x0: FloatArray, *, loss: str, f_scale_px: float,
           max_nfev: int, covariance: bool) -> tuple[FloatArray, csr_matrix | None, int]:
    """Minimize the problem's residuals from ``x0`` in preconditioned stages.

    Args:
        problem: the bundle problem.
        x0: the initial flat parameter vector.
        loss: scipy loss name.
        f_scale_px: inlier scale of the robust loss (px).
        max_nfev: function evaluation budget over all stages.
        covariance: also return the Jacobian at the solution.

    Returns:
        (x, the sparse analytic Jacobian at x or None without ``covariance``, nfev).

    Raises:
        SolverError: a non-finite start, a solver failure or divergence.
    """
    r0 = problem.residuals(x0)
    if not np.isfinite(r0).all():
        raise SolverError("initial guess projects points behind the camera or to infinity; "
                          "the closed-form initialization failed for some views")
    # Preconditioning (our own; scipy's LSMR takes no preconditioner): solve for z with
    # x = x_s + P z, P a fixed invertible change of variables (the minimizer is the same)
    # with P^T (J^T J) P = I at x_s: the full Cholesky factor for problems of up to
    # MAX_DENSE_PRECONDITIONER parameters (J P is applied as a sparse product and a small
    # dense one, never formed), else block Jacobi (intrinsics of each camera, the rig,
    # each view's pose). The whitened Jacobian is far better conditioned, so each
    # trust-region step needs few LSMR iterations. The closed-form start is rough (zero
    # distortion, Zhang's intrinsics): as J drifts from J(x_s) the whitening fades and
    # LSMR needs 50-130 iterations a step, so the first stages are short and restart from
    # where they stopped with P refreshed there (FIRST_STAGES_NFEV); the last stage runs
    # to convergence. ``bench/bench_solve.py`` prints the time and the solves' nfev.
    # Scaled so that a unit step in z is ~1000 noise sigmas: the trust region starts at
    # radius 1 in z and would otherwise creep up from a noise-sized first step.
    x = x0
    nfev = 0
    stages = list(FIRST_STAGES_NFEV)
    while True:
        budget = max_nfev - nfev
        stage = min(stages.pop(0), budget) if stages else budget
        x, n_used, converged = _whitened_run(problem, x, loss=loss, f_scale_px=f_scale_px,
                                             max_nfev=stage)
        nfev += n_used
        if converged or nfev >= max_nfev:
            break
    if not np.isfinite(x).all():
        raise SolverError("bundle adjustment diverged to non-finite parameters")
    if not covariance:
        return x, None, nfev
    return x, problem.jacobian(x), nfev


#: Evaluation budgets of the first least_squares stages of :func:`_solve`, each of which
#: refreshes the preconditioner where the previous one stopped; the last runs to the end.
FIRST_STAGES_NFEV = (3, 3, 3, 3)


def _whitened_run(problem: _Problem, xs: FloatArray, *, loss: str, f_scale_px: float,
                  max_nfev: int) -> tuple[FloatArray, int, bool]:
    """Run least_squares once in variables whitened at ``xs``.

    Args:
        problem: the bundle problem.
        xs: the flat parameter vector the preconditioner is computed at (the start).
        loss: scipy loss name.
        f_scale_px: inlier scale of the robust loss (px).
        max_nfev: function evaluation budget of this run.

    Returns:
        (x, nfev, whether least_squares converged).

    Raises:
        SolverError: least_squares failed.
    """
    Js = problem.jacobian(xs)
    dense = (_full_preconditioner(Js) if problem.n_params <= MAX_DENSE_PRECONDITIONER
             else None)
    n = problem.n_params
    if dense is not None:
        Pd = dense * 1e3
        PdT = np.ascontiguousarray(Pd.T)

        def step(z: FloatArray) -> FloatArray:
            return Pd @ z

        def jac(z: FloatArray) -> LinearOperator:
            Jz = Js if not z.any() else problem.jacobian(xs + Pd @ z)
            JzT = Jz.T  # (CSC: its products need no conversion)
            return LinearOperator(
                Jz.shape, dtype=float,
                matvec=lambda v: Jz @ (Pd @ np.ravel(v)),
                rmatvec=lambda u: PdT @ (JzT @ np.ravel(u)),
                matmat=lambda V: Jz @ (Pd @ V),
                rmatmat=lambda U: PdT @ (JzT @ U))
    else:
        Ps = _block_preconditioner(Js, problem.blocks()) * 1e3

        def step(z: FloatArray) -> FloatArray:
            return Ps @ z

        def jac(z: FloatArray) -> csr_matrix:
            return problem.jacobian(xs + Ps @ z) @ Ps

    def fun(z: FloatArray) -> FloatArray:
        return problem.residuals(xs + step(z))

    try:
        sol = least_squares(fun, np.zeros(n), jac=jac, method="trf", tr_solver="lsmr",
                            tr_options={"regularize": False, "atol": 1e-12, "btol": 1e-12,
                                        "maxiter": 2 * n},
                            x_scale=1.0, loss=loss, f_scale=f_scale_px, max_nfev=max_nfev,
                            xtol=1e-10, ftol=1e-10, gtol=1e-10)
    except (ValueError, np.linalg.LinAlgError) as err:
        raise SolverError(f"bundle adjustment failed: {err}") from err
    return xs + step(sol.x), int(sol.nfev), bool(sol.status > 0)


def refine(cameras: Sequence[CameraModel], views: Sequence[ViewData], *,
           right_observations: Sequence[tuple[int, FloatArray, FloatArray]] | None = None,
           rig_rvec0: FloatArray | None = None, rig_T0: FloatArray | None = None,
           mask: ParameterMask = ParameterMask(), loss: str = "linear",
           f_scale_px: float = 1.0, max_nfev: int = 100,
           covariance: bool = True) -> BundleResult:
    """Jointly refine intrinsics, distortion, view poses (and the stereo rig).

    Minimizes sum ||m_ij - proj(K, D, R_i, t_i, M_j)||^2 (METHODS.md section 3,
    maximum likelihood) with an adaptive-damping trust-region solver and the analytic
    sparse Jacobian (:meth:`_Problem.jacobian`).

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
    x, J, nfev = _solve(problem, problem.pack(rig0, rvecs0, tvecs0), loss=loss,
                        f_scale_px=f_scale_px, max_nfev=max_nfev, covariance=covariance)

    res = [problem.camera_residuals(x, c) for c in range(problem.n_cam)]
    sq = float(sum(np.sum(r**2) for r in res))
    dof = max(n_res - problem.n_params, 1)
    sigma2 = sq / dof
    if J is None:
        cov_model = np.full((problem.n_params, problem.n_params), np.nan)
        cov = cov_model
    else:
        from calib_ros.calibration.uncertainty import view_clustered_covariance

        JtJ = (J.T @ J).toarray()
        try:
            cov_model = np.linalg.inv(JtJ) * sigma2
        except np.linalg.LinAlgError:
            cov_model = np.linalg.pinv(JtJ) * sigma2
        # The reported covariance: robust to errors shared within a view (METHODS.md 11.2).
        rows_view = np.concatenate([np.repeat(v, 2) for v in problem.view_idx])
        cov = view_clustered_covariance(J, np.concatenate([r.ravel() for r in res]),
                                        rows_view, problem.n_views, cov_model)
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
