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


def test_the_schur_step_solves_the_damped_normal_equations() -> None:
    problem, x = _zhang_started_problem()
    res = [problem.camera_residuals(x, 0)]
    _, w = B._loss("soft_l1", res[0], 0.5)
    ne = B._normal_equations(problem, problem.camera_blocks(x), res, [w])
    J = problem.jacobian(x).toarray()
    W = w.ravel()
    H = J.T @ (W[:, None] * J)
    g = J.T @ (W * res[0].ravel())
    assert np.allclose(ne.gradient(), g, rtol=1e-12, atol=1e-12 * np.abs(g).max())
    assert np.allclose(ne.diagonal(), np.diag(H), rtol=1e-12)
    damping = 1e-3 * np.diag(H)
    dx = B._schur_step(ne, damping)
    assert dx is not None
    expected = np.linalg.solve(H + np.diag(damping), -g)
    assert np.abs(dx - expected).max() < 1e-9 * np.abs(expected).max()


@pytest.mark.parametrize("loss", ["linear", "soft_l1"])
def test_the_schur_lm_reaches_the_optimum_of_least_squares(loss: str) -> None:
    from scipy.optimize import least_squares

    problem, x0 = _zhang_started_problem()
    ours, _, nfev = B._solve(problem, x0, loss=loss, f_scale_px=0.5, max_nfev=100,
                             covariance=False)
    # the reference: scipy's dense solvers (MINPACK's LM, or the exact trust region for
    # a robust loss) on the dense Jacobian, run to the end
    ref = least_squares(problem.residuals, x0, jac=lambda x: problem.jacobian(x).toarray(),
                        method="lm" if loss == "linear" else "trf", x_scale="jac", loss=loss,
                        f_scale=0.5, xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=2000)
    cost = [B._loss(loss, problem.residuals(v), 0.5)[0] for v in (ours, ref.x)]
    assert cost[0] == pytest.approx(cost[1], rel=1e-9)
    intr = problem.intr_slices[0]
    assert np.allclose(ours[intr], ref.x[intr], rtol=1e-6, atol=1e-6)  # (sigmas ~1e-3)
    assert nfev <= 20


def test_the_losses_are_scipys() -> None:
    from scipy.optimize._lsq.least_squares import construct_loss_function

    r = np.linspace(-5.0, 5.0, 41)
    for name in ("huber", "soft_l1", "cauchy"):
        loss = construct_loss_function(len(r), name, 0.7)
        cost, w = B._loss(name, r, 0.7)
        assert cost == pytest.approx(loss(r, cost_only=True), rel=1e-12)
        assert np.allclose(w, loss(r)[1], rtol=1e-12)  # rho'(z): the reweighting
