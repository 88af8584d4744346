"""Projection uncertainty: how far a pixel may move under the calibration's uncertainty.

A calibration is judged where the image is used, not by its parameters one at a time
(METHODS.md section 11, eq. 11.1; mrcal calls this *projection uncertainty*): a pixel q
of the image is unprojected with the estimated intrinsics p to the 3-D point
X = d * [x, y, 1] at a reference depth d (camera frame, metres), and X is projected again
with the intrinsics perturbed within their covariance Sigma_p. To first order the
projected pixel has the (2, 2) covariance

    Sigma_q = J_p Sigma_p J_p^T,   J_p = d q(X; p) / d p,                  (11.1)

and its sigma is the standard deviation along its worst direction, sqrt(lambda_max(Sigma_q))
(px; mrcal's ``worstdirection-stdev``). Evaluated over a grid that covers the whole image,
corners and edges included, the median and the worst of these sigmas say how well the
calibration is known where the image is used, also where no board was ever seen.

With the point fixed in the camera frame, only the intrinsics move it, so sigma does not
depend on d; the intrinsics covariance is the marginal one of the bundle adjustment (the
view poses already integrated out), which makes sigma an upper bound of mrcal's, whose
point is fixed in the board frames instead.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from calib_ros.calibration.bundle import _distortion_derivatives, _intrinsic_vector
from calib_ros.core.camera import (
    DISTORTION_NAMES,
    INTRINSIC_NAMES,
    CameraModel,
    _fisheye_jacobians,
    distort,
    distortion_names,
)
from calib_ros.core.errors import InputError

if TYPE_CHECKING:
    from scipy.sparse import csr_matrix

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Parameter names in the order of the intrinsic vector [fx, fy, cx, cy, skew, D...].
PARAMETER_NAMES = INTRINSIC_NAMES + DISTORTION_NAMES


@dataclass(frozen=True, slots=True, eq=False)
class ProjectionSigma:
    """Sigma of the projected pixel over an image grid (eq. 11.1).

    Attributes:
        u: (nu,) pixel columns of the grid, from 0 to width - 1 (px).
        v: (nv,) pixel rows of the grid, from 0 to height - 1 (px).
        sigma_px: (nv, nu) worst-direction standard deviation of the projection of each
            grid pixel (px); NaN where the lens model cannot be inverted.
        median_px: median of ``sigma_px`` over the grid (px).
        worst_px: largest of ``sigma_px`` over the grid (px), usually at a corner.
        depth_m: reference depth of the unprojected points (m).
    """

    u: FloatArray
    v: FloatArray
    sigma_px: FloatArray
    median_px: float
    worst_px: float
    depth_m: float


def intrinsics_vector(camera: CameraModel) -> FloatArray:
    """Return a camera's intrinsics in the bundle adjustment's order.

    Args:
        camera: the camera.

    Returns:
        (5 + n,) [fx, fy, cx, cy, skew, D...] (px; D unitless).
    """
    return _intrinsic_vector(camera)


def projection_jacobian(camera: CameraModel, points: FloatArray) -> FloatArray:
    """Derivatives of the pixel of camera-frame points by the intrinsics (J_p of eq. 11.1).

    Hand-written chain rule (the same as the bundle adjustment's intrinsics block):
    u = fx x_d + s y_d + cx, v = fy y_d + cy with (x_d, y_d) the distorted normalized
    coordinates of the model (eq. 1 for the pinhole models, eq. 1f for ``equidistant``).

    Args:
        camera: the camera whose intrinsics are differentiated.
        points: (N, 2) undistorted normalized coordinates X/Z, Y/Z, or (N, 3) camera-frame
            points / rays (needed for fisheye rays at or beyond 90 degrees).

    Returns:
        (N, 2, 5 + n) d(u, v) / d[fx, fy, cx, cy, skew, D...] (px per unit of each).
    """
    P = np.asarray(points, float)
    P = P.reshape(-1, P.shape[-1])
    D = np.asarray(camera.D, float)
    if camera.is_fisheye:
        rays = P if P.shape[1] == 3 else np.column_stack([P, np.ones(len(P))])
        xd, _, dxd_dD = _fisheye_jacobians(rays, D)
    else:
        xy = P if P.shape[1] == 2 else P[:, :2] / P[:, 2:3]
        xd = distort(xy, D)
        dxd_dD = _distortion_derivatives(xy, D)
    Kc = np.array([[camera.fx, camera.skew], [0.0, camera.fy]])
    J = np.zeros((len(P), 2, 5 + len(D)))
    J[:, 0, 0] = xd[:, 0]
    J[:, 1, 1] = xd[:, 1]
    J[:, 0, 2] = 1.0
    J[:, 1, 3] = 1.0
    J[:, 0, 4] = xd[:, 1]
    J[:, :, 5:] = np.einsum("ab,nbk->nak", Kc, dxd_dD)
    return J


def _parameter_index(names: Sequence[str], camera: CameraModel) -> list[int]:
    """Positions of ``names`` in the camera's intrinsics vector.

    Raises:
        InputError: a name is not an intrinsic of the camera's model, or repeats.
    """
    known = list(INTRINSIC_NAMES + distortion_names(camera.distortion_model))
    bad = [n for n in names if n not in known]
    if bad:
        raise InputError(f"covariance parameter(s) {bad} are not intrinsics of this camera; "
                         f"use names from {tuple(known)}")
    if len(set(names)) != len(names):
        raise InputError(f"covariance parameter names {tuple(names)} repeat a name")
    return [known.index(n) for n in names]


def projection_sigma_grid(camera: CameraModel, covariance: FloatArray,
                          names: Sequence[str], *, grid: tuple[int, int] = (16, 12),
                          depth_m: float = 1.0) -> ProjectionSigma:
    """Sigma (px) of the projected pixel over a grid covering the whole image (eq. 11.1).

    Args:
        camera: the calibrated camera (intrinsics p).
        covariance: (n, n) covariance of the intrinsics named by ``names`` (units of
            each parameter: px for fx, fy, cx, cy, skew; unitless for D). Parameters
            absent from ``names`` are treated as exactly known (held fixed).
        names: the n parameter names of ``covariance``, from
            ``fx, fy, cx, cy, skew, k1, k2, p1, p2, k3, k4, k5, k6``.
        grid: (nu, nv) grid points along the width and the height, both >= 2; the
            first and last points are the image's edge pixels, so the four corners
            are included.
        depth_m: reference depth of the unprojected 3-D points (m, > 0).

    Returns:
        The sigma map with its median and worst value.

    Raises:
        InputError: a covariance of the wrong shape or not finite, unknown names, a
            grid smaller than 2 x 2 or a non-positive depth.
    """
    C = np.asarray(covariance, float)
    idx = _parameter_index(list(names), camera)
    if C.shape != (len(idx), len(idx)) or not np.isfinite(C).all():
        raise InputError(f"covariance of shape {C.shape} does not match the {len(idx)} "
                         "parameter names, or is not finite; pass the calibration's "
                         "intrinsics covariance")
    nu, nv = (int(g) for g in grid)
    if nu < 2 or nv < 2:
        raise InputError(f"projection grid {grid} must have at least 2 x 2 points")
    if not depth_m > 0:
        raise InputError(f"reference depth {depth_m} m must be positive")
    w, h = camera.image_size
    u = np.linspace(0.0, w - 1.0, nu)
    v = np.linspace(0.0, h - 1.0, nv)
    uu, vv = np.meshgrid(u, v)
    q = np.column_stack([uu.ravel(), vv.ravel()])
    X = depth_m * camera.unproject(q)  # NaN where the lens model is not invertible
    ok = np.isfinite(X).all(axis=1)
    sigma = np.full(len(q), np.nan)
    if ok.any():
        J = projection_jacobian(camera, X[ok])[:, :, idx]  # (N, 2, n)
        S = np.einsum("nai,ij,nbj->nab", J, C, J)  # (N, 2, 2): eq. 11.1
        lam = np.linalg.eigvalsh(0.5 * (S + np.transpose(S, (0, 2, 1))))[:, -1]
        sigma[ok] = np.sqrt(np.clip(lam, 0.0, None))
    sigma_map = sigma.reshape(nv, nu)
    finite = sigma[np.isfinite(sigma)]
    return ProjectionSigma(
        u=u, v=v, sigma_px=sigma_map,
        median_px=float(np.median(finite)) if len(finite) else float("nan"),
        worst_px=float(finite.max()) if len(finite) else float("nan"),
        depth_m=float(depth_m))


#: Pseudo-views of the white-noise model in the shrinkage of eq. 11.2.
PSEUDO_VIEWS = 3.0


def view_clustered_covariance(jacobian: csr_matrix, residuals: FloatArray,
                              clusters: IntArray, n_clusters: int,
                              covariance_model: FloatArray, *,
                              pseudo_views: float = PSEUDO_VIEWS) -> FloatArray:
    """Parameter covariance robust to errors shared within a view (METHODS.md eq. 11.2).

    White pixel noise is not what real captures have: a board that is not flat, a lens
    that the model does not fit exactly and corner biases give residuals that are
    correlated within each view. The cluster-robust (sandwich) estimator with the views
    as clusters (Liang & Zeger 1986, with the usual small-sample factors),

        C_s = V / (V - 1) * M / (M - n) * H^-1 (sum_v g_v g_v^T) H^-1,
        H = J^T J,  g_v = J_v^T r_v,

    measures the scatter of the estimate from the scatter of the per-view scores
    (V views, M residuals, n parameters). Its rank is at most V, so it is shrunk
    towards the model covariance C_m = sigma^2 H^-1 as if k more views had scattered
    exactly as white noise predicts:

        C = (V C_s + k C_m) / (V + k),   k = ``pseudo_views``                   (11.2)

    which is positive definite, about C_m on white noise and about C_s when the views
    scatter more than white noise allows (``bench/bench_uncertainty.py`` measures it).

    Args:
        jacobian: (M, n) Jacobian of the residuals at the solution (px per unit).
        residuals: (M,) residuals at the solution (px).
        clusters: (M,) view index of each residual row, in 0 .. n_clusters - 1.
        n_clusters: number of views V.
        covariance_model: (n, n) model covariance sigma^2 (J^T J)^-1 with
            sigma^2 = |r|^2 / (M - n) (H^-1 is taken from it).
        pseudo_views: k of eq. 11.2 (>= 0).

    Returns:
        (n, n) covariance C of eq. 11.2; ``covariance_model`` itself when there are
        fewer than 2 views or no more residuals than parameters.
    """
    from scipy.sparse import csr_matrix

    M, n = jacobian.shape
    if n_clusters < 2 or M <= n:
        return np.asarray(covariance_model, float).copy()
    J = csr_matrix(jacobian)
    r = np.asarray(residuals, float).ravel()
    S = csr_matrix((np.ones(M), (np.arange(M), np.asarray(clusters, np.int64))),
                   shape=(M, n_clusters))
    G = np.asarray((J.multiply(r[:, None]).T @ S).todense())  # (n, V) scores g_v
    return clustered_covariance(G, float(r @ r), M, covariance_model,
                                pseudo_views=pseudo_views)


def clustered_covariance(scores: FloatArray, sum_sq: float, n_residuals: int,
                         covariance_model: NDArray[np.floating], *,
                         pseudo_views: float = PSEUDO_VIEWS) -> FloatArray:
    """Eq. 11.2 from the per-view scores (:func:`view_clustered_covariance`'s core).

    Args:
        scores: (n, V) per-view scores g_v = J_v^T r_v.
        sum_sq: |r|^2 over all residuals (px^2).
        n_residuals: M, the number of residuals.
        covariance_model: (n, n) model covariance sigma^2 (J^T J)^-1, sigma^2 = |r|^2 / (M - n).
        pseudo_views: k of eq. 11.2 (>= 0).

    Returns:
        (n, n) covariance of eq. 11.2; ``covariance_model`` itself when there are fewer
        than 2 views or no more residuals than parameters.
    """
    n, V = scores.shape
    M = n_residuals
    Cm = np.asarray(covariance_model, float)
    if V < 2 or M <= n:
        return Cm.copy()
    s2 = sum_sq / (M - n)
    if not s2 > 0:
        return Cm.copy()
    Hi = Cm / s2  # H^-1, as C_m = sigma^2 H^-1 with sigma^2 = |r|^2 / (M - n)
    B = Hi @ scores
    Cs = (B @ B.T) * (V / (V - 1) * M / (M - n))
    C = (V * Cs + pseudo_views * Cm) / (V + pseudo_views)
    return 0.5 * (C + C.T)


__all__ = [
    "PARAMETER_NAMES",
    "PSEUDO_VIEWS",
    "ProjectionSigma",
    "clustered_covariance",
    "intrinsics_vector",
    "projection_jacobian",
    "projection_sigma_grid",
    "view_clustered_covariance",
]
