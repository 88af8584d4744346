"""The bundle adjustment's analytic Jacobian against finite differences, and its fits."""

from __future__ import annotations

import numpy as np
import pytest
from _scenes import BOARD, LEFT, RIGHT, stereo_views
from scipy.optimize._numdiff import approx_derivative

from calib_ros.calibration import bundle as B
from calib_ros.core.camera import CameraModel


@pytest.mark.parametrize("model", ["plumb_bob", "rational_polynomial"])
@pytest.mark.parametrize("mask", [B.ParameterMask(), B.ParameterMask(
    fix_skew=False, equal_focal=True, fix_distortion=())], ids=["default", "all-free-tied-f"])
def test_analytic_jacobian_matches_central_differences(model: str, mask: B.ParameterMask) -> None:
    pairs = stereo_views(seed=1, n=4)
    obs0 = [(v, BOARD.object_points, a.image_points) for v, (a, _) in enumerate(pairs)]
    obs1 = [(v, BOARD.object_points, b.image_points) for v, (_, b) in enumerate(pairs)]
    D = LEFT.D if model == "plumb_bob" else np.r_[LEFT.D, 0.01, -0.02, 0.003]
    cams = [CameraModel((640, 480), LEFT.K, D, model), CameraModel((640, 480), RIGHT.K, D, model)]
    problem = B._Problem(cams, [obs0, obs1], 4, mask)
    rng = np.random.default_rng(0)
    x = problem.pack(np.r_[0.01, -0.02, 0.005, -0.12, 0.001, 0.002],
                     rng.normal(0, 0.3, (4, 3)), np.tile([0.0, 0.0, 0.6], (4, 1)))
    Ja = problem.jacobian(x).toarray()
    Jn = approx_derivative(problem.residuals, x, method="3-point")
    assert np.abs(Ja - Jn).max() < 1e-6 * np.abs(Jn).max()


def test_refine_converges_in_few_evaluations_to_the_truth_on_exact_data() -> None:
    pairs = stereo_views(seed=2, n=10, noise_px=0.0)
    views = [B.ViewData(BOARD.object_points, a.image_points, np.zeros(3) + 0.01,
                        np.array([0.0, 0.0, 0.6])) for a, _ in pairs]
    start = CameraModel((640, 480), [[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    # Closed-form-like start: poses from the true camera are not known; use refine_mono from
    # a rough start and check it reaches the exact intrinsics.
    from calib_ros.calibration.calibrate import CalibrationOptions, QualityGate, calibrate_mono

    cal = calibrate_mono([a for a, _ in pairs], BOARD, options=CalibrationOptions(
        robust=False, gate=QualityGate(enabled=False)))
    assert np.allclose(cal.camera.K, LEFT.K, atol=1e-6)
    assert np.allclose(cal.camera.D[:4], LEFT.D[:4], atol=1e-8)
    assert cal.rms_px < 1e-6
    fit = B.refine_mono(start, [B.ViewData(v.object_points, v.image_points, rv, tv)
                                for v, rv, tv in zip(views, cal.rvecs, cal.tvecs, strict=True)])
    assert fit.nfev <= 30 and fit.rms_px < 1e-6


def _zhang_started_problem(n: int = 12) -> tuple[B._Problem, np.ndarray]:
    """A mono problem started as calibrate starts it (Zhang's closed form, zero distortion)."""
    from calib_ros.calibration.calibrate import _build_views

    left = [a for a, _ in stereo_views(seed=3, n=n, noise_px=0.3)]
    views, K0, _ = _build_views(left, BOARD, None, B.ParameterMask())
    cam = CameraModel((640, 480), K0, np.zeros(5))
    problem = B._Problem([cam], [[(v, vd.object_points, vd.image_points)
                                  for v, vd in enumerate(views)]], n, B.ParameterMask())
    x = problem.pack(None, np.array([v.rvec0 for v in views]), np.array([v.tvec0 for v in views]))
    return problem, x


def test_the_full_preconditioner_whitens_the_normal_matrix() -> None:
    problem, x = _zhang_started_problem()
    J = problem.jacobian(x)
    P = B._full_preconditioner(J)
    assert P is not None
    Pd = np.asarray(P)
    assert np.allclose(np.tril(Pd, -1), 0.0)  # upper triangular
    JP = J @ Pd
    assert np.linalg.cond(J.toarray()) > 1e4  # pixels, metres and radians: badly scaled
    assert np.linalg.cond(JP) < 1.001  # orthonormal columns up to the tiny ridge
    # A parameter without effect (a zero column): no factor, block Jacobi takes over.
    J0 = J.tolil()
    J0[:, 0] = 0.0
    assert B._full_preconditioner(J0.tocsr()) is None


def test_staged_restarts_reach_the_optimum_of_one_long_run(
        monkeypatch: pytest.MonkeyPatch) -> None:
    problem, x0 = _zhang_started_problem()
    staged, _, n_staged = B._solve(problem, x0, loss="linear", f_scale_px=1.0, max_nfev=100,
                                   covariance=False)
    monkeypatch.setattr(B, "FIRST_STAGES_NFEV", ())  # one least_squares run, one whitening
    single, _, n_single = B._solve(problem, x0, loss="linear", f_scale_px=1.0, max_nfev=100,
                                   covariance=False)
    cost = [float(np.sum(problem.residuals(v) ** 2)) for v in (staged, single)]
    assert cost[0] == pytest.approx(cost[1], rel=1e-9)
    intr = problem.intr_slices[0]
    assert np.allclose(staged[intr], single[intr], rtol=1e-6, atol=1e-6)  # (sigmas ~1e-3)
    # ... and that of the block-Jacobi preconditioner (the path of large problems)
    monkeypatch.setattr(B, "MAX_DENSE_PRECONDITIONER", 0)
    block, _, _ = B._solve(problem, x0, loss="linear", f_scale_px=1.0, max_nfev=100,
                           covariance=False)
    assert np.allclose(staged[intr], block[intr], rtol=1e-6, atol=1e-6)
    assert n_staged <= 100 and n_single <= 100
