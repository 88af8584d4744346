"""Rigid-body pose from triangulated points (METHODS.md section 7, tracking).

:func:`fit_rigid` finds the body pose (R_world_body, t_world_body) with
x_world = R_world_body x_body + t_world_body that best maps the body's model points onto
the measured (triangulated) points:

1. weighted Kabsch/Horn: centroids, the weighted cross-covariance H = sum w (x - x0)(y - y0)^T,
   its SVD H = U S V^T and R = V diag(1, 1, det(V U^T)) U^T (the det fix keeps a rotation,
   never a reflection). The same weighted Kabsch as ``Rotation.align_vectors`` (which
   has no translation); the tests check both agree.
2. with per-point covariances (triangulated points are elongated along the viewing ray),
   Gauss-Newton on the Mahalanobis cost sum e_i^T C_i^-1 e_i, e_i = y_i - R x_i - t, over
   a pose perturbation R <- exp(rho^) R, t <- t + tau: the maximum-likelihood pose.
3. covariance of (tau, rho) from the normal equations, (J^T W J)^-1.

:func:`fit_rigid_robust` adds outlier rejection: points whose residual exceeds k sigma
are dropped one at a time (worst first) and reported.

The pose covariance uses the order of ``geometry_msgs/PoseWithCovariance``:
(x, y, z, rot_x, rot_y, rot_z): the translation of the body origin in world and a small
rotation about the body origin, about the fixed world axes (R <- exp(rho^) R), m and rad.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numba import njit
from numpy.typing import NDArray
from scipy.stats import chi2, norm

from calib_ros.core.errors import (
    DegenerateGeometryError,
    InputError,
    NotEnoughPointsError,
    SolverError,
)
from calib_ros.core.rotation import matrix_to_quaternion, skew_rows
from calib_ros.core.rotation_kernels import _exp_times_kernel

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Smallest ratio of the second to the first singular value of the centred model points.
COLLINEAR_RATIO = 1e-6
#: Median of the chi distribution with 3 degrees of freedom (|e| / sigma of a 3-D residual).
_CHI3_MEDIAN = float(np.sqrt(chi2.ppf(0.5, 3)))


@dataclass(frozen=True, slots=True, eq=False)
class RigidFit:
    """A rigid body pose fitted to measured points.

    Attributes:
        R_world_body: (3, 3) rotation body to world.
        t_world_body: (3,) body origin in world (m).
        rms_m: RMS of the inliers' residual distances (m).
        residuals_m: (N, 3) y_i - (R x_i + t) of every input point, dropped ones included (m).
        covariance: (6, 6) covariance of (x, y, z, rot_x, rot_y, rot_z) (m, rad), see the
            module docstring; from the given point covariances, or with the noise level
            estimated from the residuals when none are given.
        inliers: (N,) True for the points used in the fit.
        dropped: indices of the points rejected as outliers (empty for :func:`fit_rigid`).
        normalized_residuals: (N,) residual of each point in units of its sigma (Mahalanobis
            distance with covariances, |e| / sigma otherwise).
    """

    R_world_body: FloatArray
    t_world_body: FloatArray
    rms_m: float
    residuals_m: FloatArray
    covariance: FloatArray
    inliers: BoolArray
    dropped: tuple[int, ...] = ()
    normalized_residuals: FloatArray | None = None

    @property
    def quaternion(self) -> FloatArray:
        """(4,) orientation as unit quaternion (x, y, z, w), w >= 0."""
        return matrix_to_quaternion(self.R_world_body)

    @property
    def n_inliers(self) -> int:
        """Number of points used in the fit."""
        return int(self.inliers.sum())

    def transform(self, points_body: FloatArray) -> FloatArray:
        """Map body-frame points to the world frame.

        Args:
            points_body: (N, 3) points in the body frame (m).

        Returns:
            (N, 3) the same points in the world frame (m).
        """
        return np.asarray(points_body, float) @ self.R_world_body.T + self.t_world_body


def _jacobian_basis() -> tuple[FloatArray, FloatArray]:
    """(3, 18) map and (18,) offset with (Rx @ map + offset).reshape(N, 3, 6) = [-I | Rx^].

    The Jacobian of e = y - R x - t in (tau, rho) in two numpy calls instead of building
    and concatenating blocks (exact: every entry is one +-1 times a coordinate plus zeros).
    """
    S = skew_rows(np.eye(3))  # S[k] = skew(e_k), skew(v) = sum_k v_k S[k]
    basis = np.zeros((3, 3, 6))
    basis[:, :, 3:] = S
    offset = np.zeros((3, 6))
    offset[:, :3] = -np.eye(3)
    return basis.reshape(3, 18), offset.reshape(18)


_J_BASIS, _J_OFFSET = _jacobian_basis()


def _jacobian(Rx: FloatArray) -> FloatArray:
    """(N, 3, 6) Jacobian [-I | (R x)^] of the residuals y - R x - t in (tau, rho)."""
    return (Rx @ _J_BASIS + _J_OFFSET).reshape(len(Rx), 3, 6)


def _check_inputs(model_points: FloatArray, measured: FloatArray,
                  weights: FloatArray | None, covariances: FloatArray | None
                  ) -> tuple[FloatArray, FloatArray, FloatArray | None, FloatArray | None]:
    x = np.asarray(model_points, float)
    y = np.asarray(measured, float)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape != y.shape:
        raise InputError(f"model_points and measured must both be (N, 3), got {x.shape} and "
                         f"{y.shape}")
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise InputError("model_points or measured contain NaN or Inf; drop those points")
    if weights is not None and covariances is not None:
        raise InputError("give weights or covariances, not both")
    w = None
    if weights is not None:
        w = np.asarray(weights, float).reshape(-1)
        if w.shape != (len(x),) or not (np.isfinite(w).all() and (w > 0).all()):
            raise InputError(f"weights must be {len(x)} positive finite numbers")
    C = None
    if covariances is not None:
        C = np.asarray(covariances, float)
        if C.shape != (len(x), 3, 3) or not np.isfinite(C).all():
            raise InputError(f"covariances must be finite and (N, 3, 3) = ({len(x)}, 3, 3), "
                             f"got {C.shape}")
    return x, y, w, C


def _kabsch(x: FloatArray, y: FloatArray, w: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Weighted Kabsch/Horn with the det fix; raises for collinear model points."""
    # Written out rather than Rotation.align_vectors: several times faster for a handful
    # of points.
    ws = w / w.sum()
    x0 = ws @ x
    y0 = ws @ y
    xc = x - x0
    H = (xc * ws[:, None]).T @ (y - y0)
    sx = np.linalg.svd(xc * np.sqrt(ws)[:, None], compute_uv=False)
    if not sx[0] > 0 or sx[1] < COLLINEAR_RATIO * sx[0]:
        raise DegenerateGeometryError(
            f"the {len(x)} model points are collinear or coincident (spread singular values "
            f"{np.round(sx, 9).tolist()} m): rotation about their line is undetermined; "
            "a pose needs at least 3 non-collinear markers"
        )
    U, _, Vt = np.linalg.svd(H)
    V = Vt.T
    # det(V U^T) = det(V) det(U) = +-1: its sign by the rule of Sarrus, and the diag(1, 1, d)
    # as a column sign (both exact; save a 3x3 det and two matrix products).
    if _det3(V) * _det3(U) < 0:
        V = V * _FLIP_LAST
    R = V @ U.T
    return R, y0 - R @ x0


_FLIP_LAST = np.array([1.0, 1.0, -1.0])


def _det3(a: FloatArray) -> float:
    """Determinant of a (3, 3) matrix (rule of Sarrus, on Python floats)."""
    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = a.tolist()
    return a0 * (b1 * c2 - b2 * c1) - a1 * (b0 * c2 - b2 * c0) + a2 * (b0 * c1 - b1 * c0)


def fit_rigid(model_points: FloatArray, measured: FloatArray, *,
              weights: FloatArray | None = None, covariances: FloatArray | None = None,
              max_iterations: int = 20) -> RigidFit:
    """Weighted least-squares rigid fit of body model points to measured points.

    Args:
        model_points: (N, 3) marker positions in the body frame (m).
        measured: (N, 3) the same markers measured in the world frame (m), same order.
        weights: (N,) relative weights (isotropic); the noise level is then estimated from
            the residuals (needs N > 3 for a non-zero estimate).
        covariances: (N, 3, 3) measurement covariances (m^2), e.g.
            ``TriangulatedPoints.covariance``; gives the maximum-likelihood pose and an
            absolute pose covariance.
        max_iterations: Gauss-Newton iterations with covariances.

    Returns:
        RigidFit (all points inliers).

    Raises:
        NotEnoughPointsError: fewer than 3 points.
        DegenerateGeometryError: collinear model points.
        InputError: malformed arrays.
    """
    x, y, w, C = _check_inputs(model_points, measured, weights, covariances)
    return _fit(x, y, w, C, np.ones(len(x), bool), max_iterations)


def _fit(x: FloatArray, y: FloatArray, w: FloatArray | None, C: FloatArray | None,
         inliers: BoolArray, max_iterations: int, dropped: tuple[int, ...] = (),
         *, strict: bool = True, info_all: FloatArray | None = None) -> RigidFit:
    """The fit on the inliers.

    ``info_all`` is inv(C) of all points when already computed (fit_rigid_robust inverts
    once for all its trial fits).
    """
    n = int(inliers.sum())
    if n < 3:
        raise NotEnoughPointsError(
            f"a rigid pose needs at least 3 non-collinear points, got {n} usable of {len(x)}"
            + (f" ({len(dropped)} dropped as outliers: {list(dropped)})" if dropped else ""))
    every = n == len(x)
    xi, yi = (x, y) if every else (x[inliers], y[inliers])  # no copies when all are in
    info = None
    if C is not None:
        if info_all is None:
            info_all = _information(C)
        info = info_all if every else info_all[inliers]
        Ci = C if every else C[inliers]
        wi = 3.0 / (Ci[:, 0, 0] + Ci[:, 1, 1] + Ci[:, 2, 2])
    else:
        wi = np.ones(n) if w is None else w[inliers]
    R, t = _kabsch(xi, yi, wi)
    if info is not None and info_all is not None:  # both set together when C is given
        R, t = np.ascontiguousarray(R), np.ascontiguousarray(t)
        step2, exhausted = _gauss_newton_kernel(np.ascontiguousarray(xi), np.ascontiguousarray(yi),
                                                np.ascontiguousarray(info), R, t, max_iterations)
        Rx = xi @ R.T
        e = yi - Rx - t
        if exhausted:
            if strict and step2 > 1e-2:
                raise SolverError(f"rigid fit did not converge in {max_iterations} iterations "
                                  f"(last step {np.sqrt(step2):.3g} sigma); check the points")
        # Residuals of every point (the inliers' are e already when all are in).
        residuals = e if every else y - x @ R.T - t
        J = _jacobian(Rx)
        cov = np.linalg.inv(np.add.reduce(J.transpose(0, 2, 1) @ info @ J, axis=0))
        normalized = np.sqrt(np.einsum("ni,nij,nj->n", residuals, info_all, residuals))
    else:
        residuals = y - x @ R.T - t
        e = residuals[inliers]
        J = _jacobian(xi @ R.T)
        dof = 3 * n - 6
        s2 = float(np.sum(wi * np.sum(e**2, axis=1)) / dof) if dof > 0 else 0.0
        cov = np.linalg.inv(np.sum(wi[:, None, None] * (J.transpose(0, 2, 1) @ J), axis=0)) * s2
        w_all = np.ones(len(x)) if w is None else w
        sigma = np.maximum(np.sqrt(s2 / w_all), 1e-300)  # per point, m
        normalized = np.linalg.norm(residuals, axis=1) / sigma
    rms = float(np.sqrt(np.mean(np.sum(e**2, axis=1))))
    return RigidFit(R, t, rms, residuals, cov, inliers.copy(), dropped, normalized)


@njit("float64(float64[:, ::1], float64[:, ::1], float64[:, :, ::1], float64[:, ::1], "
      "float64[::1])", cache=True, nogil=True,
      error_model="numpy")
def _mahalanobis_kernel(x: FloatArray, y: FloatArray, info: FloatArray, R: FloatArray,
                        t: FloatArray) -> float:
    """sum_i e_i^T W_i e_i, e_i = y_i - R x_i - t: the cost of :func:`_gauss_newton_kernel`."""
    f = 0.0
    for n in range(x.shape[0]):
        e = np.empty(3)
        for i in range(3):
            e[i] = y[n, i] - (R[i, 0] * x[n, 0] + R[i, 1] * x[n, 1] + R[i, 2] * x[n, 2]) - t[i]
        for i in range(3):
            f += e[i] * (info[n, i, 0] * e[0] + info[n, i, 1] * e[1] + info[n, i, 2] * e[2])
    return f


@njit("Tuple((float64, boolean))(float64[:, ::1], float64[:, ::1], float64[:, :, ::1], "
      "float64[:, ::1], float64[::1], int64)", cache=True, nogil=True,
      error_model="numpy")
def _gauss_newton_kernel(x: FloatArray, y: FloatArray, info: FloatArray, R: FloatArray,
                         t: FloatArray, max_iterations: int) -> tuple[float, bool]:
    """Covariance-weighted rigid fit by Gauss-Newton with step halving, R and t in place.

    METHODS.md section 7: minimizes sum_i e_i^T W_i e_i, e_i = y_i - R x_i - t, W_i the
    inverse point covariances, over the left perturbation (tau, rho) of (t, R) with the
    Jacobian [-I | (R x_i)^]; a step is halved (30 times at most) until the cost does not
    rise, and none that lowers it ends the search (at the minimum); converged when the
    squared step in standard deviations, step^T A step, is below 1e-8. Hand-written loops:
    numpy's per-call cost on a body's few points exceeded the arithmetic many times.

    Args:
        x: (N, 3) model points (m).
        y: (N, 3) measured points (m).
        info: (N, 3, 3) their inverse covariances (1 / m^2).
        R: (3, 3) in/out: the start rotation, then the fit's.
        t: (3,) in/out: the start translation (m), then the fit's.
        max_iterations: Gauss-Newton steps at most.

    Returns:
        ``(step2, exhausted)``: the last step's step^T A step, and whether all
        ``max_iterations`` steps were taken without converging.
    """
    N = x.shape[0]
    f = _mahalanobis_kernel(x, y, info, R, t)
    step2 = np.inf
    R_new = np.empty((3, 3))
    t_new = np.empty(3)
    J = np.empty((3, 6))
    e = np.empty(3)
    for _ in range(max_iterations):
        A = np.zeros((6, 6))
        g = np.zeros(6)
        for n in range(N):
            rx = np.empty(3)
            for i in range(3):
                rx[i] = R[i, 0] * x[n, 0] + R[i, 1] * x[n, 1] + R[i, 2] * x[n, 2]
                e[i] = y[n, i] - rx[i] - t[i]
            J[:, :] = 0.0
            for i in range(3):
                J[i, i] = -1.0
            J[0, 4], J[0, 5] = -rx[2], rx[1]  # (R x)^
            J[1, 3], J[1, 5] = rx[2], -rx[0]
            J[2, 3], J[2, 4] = -rx[1], rx[0]
            for a in range(6):
                wa = np.empty(3)  # (J^T W)[a, :]
                for j in range(3):
                    wa[j] = J[0, a] * info[n, 0, j] + J[1, a] * info[n, 1, j] \
                        + J[2, a] * info[n, 2, j]
                g[a] += wa[0] * e[0] + wa[1] * e[1] + wa[2] * e[2]
                for b in range(6):
                    A[a, b] += wa[0] * J[0, b] + wa[1] * J[1, b] + wa[2] * J[2, b]
        step = -np.linalg.solve(A, g)
        step2 = 0.0
        for a in range(6):
            for b in range(6):
                step2 += step[a] * A[a, b] * step[b]
        decreased = False
        for _ in range(30):
            _exp_times_kernel(step[3], step[4], step[5], R, R_new)
            for i in range(3):
                t_new[i] = t[i] + step[i]
            f_new = _mahalanobis_kernel(x, y, info, R_new, t_new)
            if f_new <= f:
                decreased = True
                break
            step = step / 2.0
        if not decreased:
            return step2, False  # no decrease along the Gauss-Newton direction: at the minimum
        R[:, :] = R_new
        t[:] = t_new
        f = f_new
        if step2 < 1e-8:  # a step of 1e-4 standard deviations: converged
            return step2, False
    return step2, True


def _information(C: FloatArray) -> FloatArray:
    """(N, 3, 3) inverses of the point covariances, with a clear error when singular."""
    try:
        return np.asarray(np.linalg.inv(C), dtype=float)
    except np.linalg.LinAlgError as err:
        raise InputError("a point covariance is singular; give positive definite "
                         "covariances") from err


def fit_rigid_robust(model_points: FloatArray, measured: FloatArray, *,
                     weights: FloatArray | None = None, covariances: FloatArray | None = None,
                     k_sigma: float = 3.0, min_points: int = 3,
                     sigma_floor_m: float = 1e-6) -> RigidFit:
    """:func:`fit_rigid` with outlier rejection: drop points off by more than k sigma.

    Each round fits the current inliers and normalizes every inlier's residual by its
    sigma; if one exceeds the threshold, the point whose removal leaves the smallest fit
    cost is dropped (the largest deletion residual), until no residual exceeds it. The
    threshold is the 3-D equivalent of a k-sigma 1-D deviation: the Mahalanobis radius
    with the same tail probability, sqrt(chi2_3.ppf(1 - 2 (1 - Phi(k)))) (3.76 for
    k = 3), so that a good point is dropped as rarely as a 1-D k-sigma outlier occurs.

    Sigma: with ``covariances`` the residual's Mahalanobis distance; otherwise a robust
    scale from the median absolute residual, sigma = median |e_i| / median(chi_3) *
    sqrt(3n / (3n - 6)) (the last factor undoes the shrinking of residuals by the 6
    fitted parameters), floored at ``sigma_floor_m`` so that noise-free data drop nothing.

    Args:
        model_points: (N, 3) marker positions in the body frame (m).
        measured: (N, 3) the same markers measured in the world frame (m), same order.
        weights: (N,) relative weights (isotropic), as :func:`fit_rigid`.
        covariances: (N, 3, 3) measurement covariances (m^2), as :func:`fit_rigid`.
        k_sigma: rejection threshold in (1-D equivalent) standard deviations.
        min_points: never drop below this many points (at least 3).
        sigma_floor_m: smallest residual scale without covariances (m).

    Returns:
        RigidFit with ``inliers`` and ``dropped`` (input indices, in dropping order).

    Raises:
        NotEnoughPointsError: fewer than 3 points, or the ``min_points`` left are still
            inconsistent (an outlier cannot be identified).
        DegenerateGeometryError: the points are collinear.
    """
    x, y, w, C = _check_inputs(model_points, measured, weights, covariances)
    if not k_sigma > 0:
        raise InputError(f"k_sigma must be positive, got {k_sigma}")
    min_points = max(3, int(min_points))
    threshold = _threshold(float(k_sigma))
    inliers = np.ones(len(x), bool)
    dropped: list[int] = []
    info = None if C is None else _information(C)  # inverted once for every trial fit
    while True:
        fit = _fit(x, y, w, C, inliers, 20, tuple(dropped), info_all=info)
        n = int(inliers.sum())
        if C is not None:
            if fit.normalized_residuals is None:
                raise SolverError("the rigid fit returned no normalized residuals")
            d = fit.normalized_residuals
        else:
            dist = np.linalg.norm(fit.residuals_m, axis=1)
            if w is not None:
                dist = dist * np.sqrt(w / np.mean(w[inliers]))
            sigma = np.median(dist[inliers]) / _CHI3_MEDIAN * np.sqrt(3 * n / (3 * n - 6))
            d = dist / max(float(sigma), sigma_floor_m)
        if np.max(d[inliers]) <= threshold:
            if C is not None:
                return fit  # d is fit.normalized_residuals: the same result, not rebuilt
            return RigidFit(fit.R_world_body, fit.t_world_body, fit.rms_m, fit.residuals_m,
                            fit.covariance, fit.inliers, fit.dropped, d)
        if n <= min_points:
            # Never return a pose from inconsistent points with a small covariance.
            raise NotEnoughPointsError(
                f"the {n} points left (dropped {dropped}) are still inconsistent with the "
                f"body model (largest residual {np.max(d[inliers]):.1f} sigma > "
                f"{threshold:.2f}); check the marker matching and the body definition")
        # Which point to drop: the one whose removal leaves the most consistent fit (the
        # smallest remaining cost; equivalently the largest deletion residual). With few
        # points the largest plain residual is often a good point dragged by the outlier.
        candidates = np.flatnonzero(inliers)
        costs = np.full(len(candidates), np.inf)
        for j, i in enumerate(candidates):
            trial = inliers.copy()
            trial[i] = False
            try:
                trial_fit = _fit(x, y, w, C, trial, 20, strict=False, info_all=info)
                costs[j] = _cost(trial_fit, w, info, trial)
            except DegenerateGeometryError:
                continue  # removing this point leaves a collinear set: keep it
        if not np.isfinite(costs).any():
            raise DegenerateGeometryError(
                f"points {candidates.tolist()} include an outlier (residual "
                f"{np.max(d[inliers]):.1f} sigma) but removing any one leaves collinear "
                "points; check the marker matching")
        worst = int(candidates[np.argmin(costs)])
        inliers[worst] = False
        dropped.append(worst)


def point_shift_terms(model_points: FloatArray, fit: RigidFit, covariances: FloatArray
                      ) -> tuple[float, FloatArray]:
    """What extra independent point shifts do to a covariance-weighted rigid fit (eq. 20h).

    With each inlier shifted by an extra isotropic error of variance tau^2 (m^2 per axis),
    independent between points and left out of the weights W (the inverse point
    covariances the fit weighted with), the pose's covariance becomes the sandwich
    cov + tau^2 cov S cov, S = sum_i J_i^T W_i^2 J_i, and the fit's chi-square rises in
    expectation by tau^2 tr(W M), M = I - J cov J^T W the fit's residual maker:
    tr(W M) = sum_i tr(W_i) - tr(cov S) (the pose absorbs the rest).

    Args:
        model_points: (N, 3) model points of the fit (body frame, m).
        fit: the fit (covariance-weighted) of those points.
        covariances: (N, 3, 3) the point covariances it was given (m^2).

    Returns:
        tr(W M) over the inliers (1 / m^2) and the (6, 6) S.
    """
    x = np.asarray(model_points, float)[fit.inliers]
    W = _information(np.asarray(covariances, float)[fit.inliers])
    WJ = W @ _jacobian(x @ fit.R_world_body.T)
    S = np.add.reduce(WJ.transpose(0, 2, 1) @ WJ, axis=0)
    return float(np.trace(W, axis1=1, axis2=2).sum() - np.sum(fit.covariance * S)), S


def point_variance_terms(model_points: FloatArray, fit: RigidFit, covariances: FloatArray,
                         unit_covariances: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Moments of a covariance-weighted rigid fit's residuals for its points' own variances.

    METHODS.md eq. 20i: point j's error is N(0, sum_c v_jc U_jc), the U_jc given
    (``unit_covariances``: e.g. what each image's pixel noise does to a triangulated point,
    per unit pixel variance) and the v_jc unknown scalars. With the fit's weights W (the
    inverse point covariances it was given), its covariance H^-1 and
    P = W - W J H^-1 J^T W (so that W e = P epsilon for the residuals e = y - R x - t), the
    statistics q_ic = (W_i e_i)^T U_ic (W_i e_i) have the expectations
    sum_jd F_icjd v_jd, F_icjd = tr(P_ij U_jd P_ji U_ic): a linear system in the v (the
    moment estimator known as MINQUE; a point's error spills into the others' residuals
    through P, which the F account for).

    Args:
        model_points: (N, 3) model points of the fit (body frame, m).
        fit: the fit (covariance-weighted) of those points.
        covariances: (N, 3, 3) the point covariances it was given (m^2).
        unit_covariances: (N, m, 3, 3) the U_jc (m^2 per unit v).

    Returns:
        q (n, m) and F (n, m, n, m) over the n inliers, in their order.
    """
    inl = fit.inliers
    x = np.asarray(model_points, float)[inl]
    W = _information(np.asarray(covariances, float)[inl])
    WJ = W @ _jacobian(x @ fit.R_world_body.T)  # (n, 3, 6)
    P = -np.einsum("iak,kl,jbl->iajb", WJ, fit.covariance, WJ)
    n = len(x)
    P[np.arange(n), :, np.arange(n), :] += W
    U = np.asarray(unit_covariances, float)[inl]
    We = np.einsum("iab,ib->ia", W, fit.residuals_m[inl])
    q = np.einsum("ia,icab,ib->ic", We, U, We)
    # F_icjd = tr(X_ijd X_jic) with X_ijd = P_ij U_jd (two plain einsums: a fifth of the
    # CPU of one four-operand einsum with its path optimization)
    X = np.einsum("iajb,jdbe->ijdae", P, U)
    F = np.einsum("ijdae,jicea->icjd", X, X)
    return q, F


def shift_variance(pooled: float, chi2_value: float, dof: int, trace: float,
                   scale: float = 1.0) -> float:
    """tau^2 of METHODS.md eq. 20h: the larger of a body's pooled estimate and a fit's own.

    The fit's own moment estimate is (chi^2 - dof) scale / tr(W M) (``scale``: the pixel
    variance its chi-square was normalized by, where the trace is in px^2 / m^2), counted
    where the excess chi^2 - dof exceeds its own standard deviation sqrt(2 dof) (eq. 20i:
    the larger of two estimates otherwise picks the noise's upper half); none without
    residual degrees of freedom or a positive trace.
    """
    significant = dof > 0 and chi2_value - dof > np.sqrt(2.0 * dof)
    own = (chi2_value - dof) * scale / trace if significant and trace > 0 else 0.0
    return max(pooled, own)


@lru_cache(maxsize=32)
def _threshold(k_sigma: float) -> float:
    """3-D Mahalanobis radius with the tail probability of a 1-D k-sigma deviation."""
    return float(np.sqrt(chi2.ppf(1.0 - 2.0 * norm.sf(k_sigma), 3)))


def _cost(fit: RigidFit, w: FloatArray | None, info: FloatArray | None,
          mask: BoolArray) -> float:
    """Fit cost over the masked points.

    The Mahalanobis chi^2 with ``info`` (= inv(C)), otherwise the weighted RSS.
    """
    e = fit.residuals_m[mask]
    if info is not None:
        return float(np.einsum("ni,nij,nj->", e, info[mask], e))
    wi = np.ones(len(e)) if w is None else w[mask]
    return float(np.sum(wi * np.sum(e**2, axis=1)))


__all__ = [
    "COLLINEAR_RATIO",
    "RigidFit",
    "fit_rigid",
    "fit_rigid_robust",
    "point_shift_terms",
    "point_variance_terms",
    "shift_variance",
]
