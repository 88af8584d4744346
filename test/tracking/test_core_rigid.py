"""Rigid-body fit (weighted Kabsch + ML with covariances), its covariance, outlier rejection."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib_ros.core.errors import DegenerateGeometryError, InputError, NotEnoughPointsError
from calib_ros.core.rotation import matrix_to_rotvec, rotvec_to_matrix, skew_rows
from calib_ros.tracking.rigid import (
    _jacobian,
    fit_rigid,
    fit_rigid_robust,
    point_shift_terms,
    point_variance_terms,
)

BODY = np.array([[0.0, 0.0, 0.0], [0.12, 0.0, 0.01], [0.0, 0.09, -0.02], [0.05, 0.04, 0.08],
                 [-0.07, 0.03, 0.02], [0.03, -0.08, 0.05], [0.1, 0.1, 0.0], [-0.05, -0.05, -0.05]])
R_TRUE = rotvec_to_matrix([0.4, -1.1, 2.3])
T_TRUE = np.array([0.2, -0.1, 1.3])


def _ray_covariances(rng: np.random.Generator, n: int, sigma_m: float = 1e-3) -> np.ndarray:
    """Triangulation-like covariances: elongated 5:1 along a random direction near z."""
    C = np.empty((n, 3, 3))
    for i in range(n):
        d = np.array([0.0, 0.0, 1.0]) + rng.normal(0, 0.2, 3)
        d /= np.linalg.norm(d)
        C[i] = sigma_m**2 * (np.eye(3) + 24.0 * np.outer(d, d))
    return C


def _noisy(rng: np.random.Generator, Y: np.ndarray, C: np.ndarray) -> np.ndarray:
    return Y + np.einsum("nij,nj->ni", np.linalg.cholesky(C), rng.normal(size=Y.shape))


def _pose_error(fit) -> np.ndarray:
    """(x, y, z, rot_x, rot_y, rot_z) error in the covariance's parametrization."""
    rho = matrix_to_rotvec(fit.R_world_body @ R_TRUE.T)  # R = exp(rho^) R_true
    return np.r_[fit.t_world_body - T_TRUE, rho]


def test_exact_recovery_on_noise_free_points() -> None:
    Y = BODY @ R_TRUE.T + T_TRUE
    rng = np.random.default_rng(0)
    for kwargs in ({}, {"weights": rng.uniform(0.5, 2, 8)},
                   {"covariances": _ray_covariances(rng, 8)}):
        fit = fit_rigid(BODY, Y, **kwargs)
        assert np.max(np.abs(fit.R_world_body - R_TRUE)) < 1e-10
        assert np.max(np.abs(fit.t_world_body - T_TRUE)) < 1e-10
        assert fit.rms_m < 1e-10
    fit = fit_rigid(BODY[:3], Y[:3])  # the minimum: 3 points
    assert np.max(np.abs(fit.R_world_body - R_TRUE)) < 1e-10


def test_weighted_kabsch_agrees_with_scipy_align_vectors() -> None:
    rng = np.random.default_rng(1)
    Y = BODY @ R_TRUE.T + T_TRUE + rng.normal(0, 2e-3, BODY.shape)
    w = rng.uniform(0.2, 3.0, len(BODY))
    fit = fit_rigid(BODY, Y, weights=w)
    wn = w / w.sum()
    ref, _ = Rotation.align_vectors(Y - wn @ Y, BODY - wn @ BODY, weights=w)
    assert np.max(np.abs(fit.R_world_body - ref.as_matrix())) < 1e-12
    assert np.linalg.det(fit.R_world_body) == pytest.approx(1.0, abs=1e-12)


def test_fast_jacobian_and_single_inversion_change_nothing() -> None:
    """The per-frame shortcuts: the Jacobian built by one product is [-I | (R x)^] exactly,
    and fit_rigid_robust (one inversion of the covariances for all its trial fits, the
    fit returned as is) gives fit_rigid's pose bit for bit on clean data."""
    rng = np.random.default_rng(8)
    Rx = rng.normal(size=(5, 3))
    J = _jacobian(Rx)
    assert np.array_equal(J[:, :, :3], np.broadcast_to(-np.eye(3), (5, 3, 3)))
    assert np.array_equal(J[:, :, 3:], skew_rows(Rx))
    assert np.allclose(J[:, :, 3:] @ np.array([1.0, 2.0, 3.0]),
                       np.cross(Rx, [1.0, 2.0, 3.0]), rtol=0, atol=1e-15)
    C = _ray_covariances(rng, 8)
    Y = _noisy(rng, BODY @ R_TRUE.T + T_TRUE, C)
    plain, robust = fit_rigid(BODY, Y, covariances=C), fit_rigid_robust(BODY, Y, covariances=C)
    assert robust.dropped == () and robust.inliers.all()
    assert np.array_equal(plain.R_world_body, robust.R_world_body)
    assert np.array_equal(plain.t_world_body, robust.t_world_body)
    assert np.array_equal(plain.covariance, robust.covariance)
    assert np.array_equal(plain.normalized_residuals, robust.normalized_residuals)


def test_planar_noisy_points_never_give_a_reflection() -> None:
    rng = np.random.default_rng(2)
    flat = np.c_[rng.uniform(-0.1, 0.1, (4, 2)), np.zeros(4)]
    for _ in range(50):
        Y = flat @ R_TRUE.T + T_TRUE + rng.normal(0, 0.02, (4, 3))
        assert np.linalg.det(fit_rigid(flat, Y).R_world_body) == pytest.approx(1.0, abs=1e-9)


def test_pose_error_is_consistent_with_the_covariance() -> None:
    rng = np.random.default_rng(3)
    Y = BODY @ R_TRUE.T + T_TRUE
    d2_ml, d2_est, err_ml, err_iso = [], [], [], []
    for _ in range(300):
        C = _ray_covariances(rng, 8)
        Yn = _noisy(rng, Y, C)
        fit = fit_rigid(BODY, Yn, covariances=C)
        e = _pose_error(fit)
        d2_ml.append(e @ np.linalg.solve(fit.covariance, e))
        err_ml.append(np.linalg.norm(e[:3]))
        iso = fit_rigid(BODY, Yn)  # noise level estimated from residuals
        e = _pose_error(iso)
        d2_est.append(e @ np.linalg.solve(iso.covariance, e))
        err_iso.append(np.linalg.norm(e[:3]))
    assert 5.3 < np.mean(d2_ml) < 6.7  # chi^2(6) mean 6
    # With sigma estimated from 3 * 8 - 6 = 18 dof, heavier tails (~6 * 18 / 16 = 6.75).
    assert 5.5 < np.mean(d2_est) < 8.5
    # Using the anisotropic covariances beats the isotropic fit.
    assert np.sqrt(np.mean(np.square(err_ml))) < 0.85 * np.sqrt(np.mean(np.square(err_iso)))


@pytest.mark.parametrize("n_points", [4, 8])
def test_outlier_off_by_20_sigma_is_dropped_and_reported_with_covariances(n_points: int) -> None:
    rng = np.random.default_rng(4)
    x = BODY[:n_points]
    Y = x @ R_TRUE.T + T_TRUE
    hits = 0
    for trial in range(20):
        C = _ray_covariances(rng, n_points)
        Yn = _noisy(rng, Y, C)
        bad = trial % n_points
        direction = rng.normal(size=3)
        direction /= np.sqrt(direction @ np.linalg.solve(C[bad], direction))  # 1 sigma
        Yn[bad] += 20.0 * direction
        fit = fit_rigid_robust(x, Yn, covariances=C)
        hits += fit.dropped == (bad,)
        if fit.dropped == (bad,):
            assert not fit.inliers[bad] and fit.n_inliers == n_points - 1
            assert np.linalg.norm(fit.t_world_body - T_TRUE) < 0.02
    assert hits >= (18 if n_points == 4 else 20)


def test_outlier_dropped_with_mad_scale_and_clean_data_keeps_all_points() -> None:
    rng = np.random.default_rng(5)
    Y = BODY @ R_TRUE.T + T_TRUE
    Yn = Y + rng.normal(0, 1e-3, Y.shape)
    Yn[5] += np.array([0.012, -0.012, 0.012])  # ~20 sigma in 3-D
    fit = fit_rigid_robust(BODY, Yn)
    assert fit.dropped == (5,)
    assert fit.rms_m < 2.5e-3
    false_drops = 0
    for _ in range(200):
        C = _ray_covariances(rng, 8)
        false_drops += len(fit_rigid_robust(BODY, _noisy(rng, Y, C), covariances=C).dropped)
    assert false_drops <= 12  # ~8 * 0.0027 * 200 = 4.3 expected, plus fit shrinkage
    # Noise-free data: the sigma floor keeps rounding errors from looking like outliers.
    assert fit_rigid_robust(BODY, Y).dropped == ()


def test_degenerate_and_too_few_points_are_refused() -> None:
    line = np.c_[np.linspace(0, 0.3, 5), np.zeros(5), np.zeros(5)]
    with pytest.raises(DegenerateGeometryError, match="collinear"):
        fit_rigid(line, line @ R_TRUE.T + T_TRUE)
    with pytest.raises(NotEnoughPointsError, match="at least 3 non-collinear points, got 2"):
        fit_rigid(BODY[:2], BODY[:2])
    # Robust: an outlier whose removal leaves 3 collinear points cannot be resolved.
    pts = np.array([[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.05, 0.1, 0.0]])
    Y = pts @ R_TRUE.T + T_TRUE + np.random.default_rng(6).normal(0, 1e-4, (4, 3))
    Y[3] += 0.05
    with pytest.raises(NotEnoughPointsError, match=r"3 points left.*still inconsistent"):
        fit_rigid_robust(pts, Y, covariances=np.tile(1e-8 * np.eye(3), (4, 1, 1)))
    with pytest.raises(DegenerateGeometryError, match="collinear"):
        fit_rigid_robust(line, line @ R_TRUE.T + T_TRUE)
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        fit_rigid(BODY, BODY[:5])
    with pytest.raises(InputError, match="weights or covariances"):
        fit_rigid(BODY, BODY, weights=np.ones(8), covariances=np.tile(np.eye(3), (8, 1, 1)))


def test_independent_point_shifts_are_covered_by_the_sandwich_and_seen_by_the_moments() -> None:
    """METHODS.md eq. 20h: each point shifted by an extra N(0, tau^2 I) left out of the
    weights. The fit's covariance alone is far too small; cov + tau^2 cov S cov covers the
    error (6-dof NEES 6), and the chi-square's mean excess over dof is tau^2 tr(W M)."""
    rng = np.random.default_rng(12)
    tau = 2e-3
    Y = BODY @ R_TRUE.T + T_TRUE
    with_term, without, excess, trace = [], [], [], []
    for _ in range(400):
        C = _ray_covariances(rng, len(BODY))
        y = _noisy(rng, Y, C) + rng.normal(0, tau, Y.shape)
        fit = fit_rigid(BODY, y, covariances=C)
        tr, S = point_shift_terms(BODY, fit, C)
        cov = fit.covariance + tau**2 * (fit.covariance @ S @ fit.covariance)
        e = np.concatenate([fit.t_world_body - T_TRUE,
                            matrix_to_rotvec(fit.R_world_body @ R_TRUE.T)])
        with_term.append(e @ np.linalg.solve(cov, e))
        without.append(e @ np.linalg.solve(fit.covariance, e))
        assert fit.normalized_residuals is not None
        excess.append(np.sum(fit.normalized_residuals**2) - (3 * len(BODY) - 6))
        trace.append(tr)
    # mean NEES 6 within 3 standard errors of 400 samples
    assert abs(np.mean(with_term) - 6.0) < 3 * np.sqrt(12 / 400)
    assert np.mean(without) > 12.0
    assert np.mean(excess) / np.mean(trace) == pytest.approx(tau**2, rel=0.15)


def test_each_point_s_own_variance_per_image_axis_is_recovered_by_the_moments() -> None:
    """METHODS.md eq. 20i: triangulated points whose error is sum_c v_c U_c over 4 image
    axes (left x, y, right x, y; U_c the rank-one effect of one axis), one axis of one
    point 9 times as noisy as the rest (a marginal detection in one image). A single
    variance for every point cannot tell which; the pooled moments q = F v do (MINQUE),
    with the fits weighted by a wrong (uniform) model, as the tracker's first frames are."""
    rng = np.random.default_rng(21)
    n = len(BODY)
    v_true = np.ones((n, 4))
    v_true[3, 2] = 9.0
    Y = BODY @ R_TRUE.T + T_TRUE
    q_sum, F_sum = np.zeros(4 * n), np.zeros((4 * n, 4 * n))
    for _ in range(600):
        # each image axis moves the point along its own direction (1 mm per unit), the
        # four directions about the viewing ray as a stereo pair's are
        d = np.array([[1.0, 0, 0.3], [0, 1.0, 0], [1.0, 0, -0.3], [0, 1.0, 0.05]])
        d = d + rng.normal(0, 0.05, (n, 4, 3))
        U = 1e-6 * d[..., :, None] * d[..., None, :]  # (n, 4, 3, 3)
        C = np.einsum("nc,ncij->nij", v_true, U)
        y = _noisy(rng, Y, C)
        Cw = U.sum(axis=1)  # the weights: every axis at variance 1
        fit = fit_rigid(BODY, y, covariances=Cw)
        q, F = point_variance_terms(BODY, fit, Cw, U)
        q_sum += q.reshape(-1)
        F_sum += F.reshape(4 * n, 4 * n)
        # the statistics at the weights' own variances add up to the degrees of freedom
        assert np.sum(F.reshape(4 * n, 4 * n)) == pytest.approx(3 * n - 6, rel=1e-9)
    v = np.linalg.solve(F_sum, q_sum).reshape(n, 4)
    assert v[3, 2] == pytest.approx(9.0, rel=0.2)
    others = np.delete(v.reshape(-1), 4 * 3 + 2)
    assert np.max(others) < 3.0  # (the axes along nearly the same direction: less sure)
    assert np.mean(others) == pytest.approx(1.0, abs=0.1)
