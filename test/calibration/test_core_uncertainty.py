"""Projection uncertainty (calibration/uncertainty.py, METHODS.md eq. 11.1)."""

from __future__ import annotations

import numpy as np
import pytest
from _scenes import BOARD, LEFT, RIGHT, T_RIG, stereo_views

from calib_ros.calibration.calibrate import calibrate_stereo
from calib_ros.calibration.detection import detect
from calib_ros.calibration.uncertainty import (
    PARAMETER_NAMES,
    intrinsics_vector,
    projection_jacobian,
    projection_sigma_grid,
    view_clustered_covariance,
)
from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import InputError
from calib_ros.core.results import StereoCalibration
from calib_ros.core.targets import chessboard
from calib_ros.synth.rig import default_rig
from calib_ros.synth.scenes import calibration_scene


def _camera() -> CameraModel:
    K = np.array([[520.0, 0.0, 322.0], [0.0, 518.0, 241.0], [0.0, 0.0, 1.0]])
    return CameraModel((640, 480), K, np.array([-0.28, 0.11, 0.001, -0.0007, 0.0]))


def _covariance(rng: np.random.Generator, n: int) -> np.ndarray:
    scale = np.array([1.5, 1.5, 1.0, 1.0, 0.01, 2e-3, 5e-3, 2e-4, 2e-4, 1e-3])[:n]
    A = rng.normal(size=(n, n))
    corr = A @ A.T + n * np.eye(n)
    d = np.sqrt(np.diag(corr))
    return corr / np.outer(d, d) * np.outer(scale, scale)


def test_jacobian_matches_finite_differences() -> None:
    cam = _camera()
    xy = np.array([[-0.55, -0.42], [0.1, 0.05], [0.6, 0.45]])
    J = projection_jacobian(cam, xy)
    p0 = intrinsics_vector(cam)
    for k in range(len(p0)):
        h = 1e-6 * max(1.0, abs(p0[k]))
        out = []
        for s in (h, -h):
            p = p0.copy()
            p[k] += s
            K = np.array([[p[0], p[4], p[2]], [0.0, p[1], p[3]], [0.0, 0.0, 1.0]])
            out.append(cam.with_params(K=K, D=p[5:]).project(np.column_stack([xy, np.ones(3)])))
        np.testing.assert_allclose(J[:, :, k], (out[0] - out[1]) / (2 * h), rtol=1e-6,
                                   atol=1e-6)


def test_grid_sigma_matches_monte_carlo() -> None:
    """Resample the intrinsics from their covariance; reproject the grid's 3-D points."""
    rng = np.random.default_rng(3)
    cam = _camera()
    names = [n for n in PARAMETER_NAMES[:10] if n not in ("skew", "k3")]
    C = _covariance(rng, 10)
    keep = [PARAMETER_NAMES.index(n) for n in names]
    C = C[np.ix_(keep, keep)]
    ps = projection_sigma_grid(cam, C, names, grid=(5, 4), depth_m=2.5)
    assert ps.sigma_px.shape == (4, 5)
    assert ps.u[0] == 0 and ps.u[-1] == 639 and ps.v[0] == 0 and ps.v[-1] == 479
    uu, vv = np.meshgrid(ps.u, ps.v)
    q = np.column_stack([uu.ravel(), vv.ravel()])
    X = 2.5 * np.column_stack([cam.undistort_points(q), np.ones(len(q))])
    p0 = intrinsics_vector(cam)
    draws = rng.multivariate_normal(np.zeros(len(names)), C, size=4000)
    proj = np.empty((len(draws), len(q), 2))
    for i, dp in enumerate(draws):
        p = p0.copy()
        p[keep] += dp
        K = np.array([[p[0], p[4], p[2]], [0.0, p[1], p[3]], [0.0, 0.0, 1.0]])
        proj[i] = cam.with_params(K=K, D=p[5:]).project(X)
    mc = np.empty(len(q))
    for j in range(len(q)):
        mc[j] = np.sqrt(np.linalg.eigvalsh(np.cov(proj[:, j].T))[-1])
    # 4000 draws: the sampled sigma is within ~3 % of the true one
    np.testing.assert_allclose(ps.sigma_px.ravel(), mc, rtol=0.06)
    assert ps.worst_px == pytest.approx(mc.max(), rel=0.06)
    assert ps.median_px == pytest.approx(np.median(mc), rel=0.06)
    # the corners, far from the centre, are the least certain
    assert np.argmax(ps.sigma_px.ravel()) in (0, 4, 15, 19)


def test_depth_does_not_matter_for_intrinsics_only() -> None:
    rng = np.random.default_rng(4)
    cam = _camera()
    names = list(PARAMETER_NAMES[:4])
    C = _covariance(rng, 4)
    a = projection_sigma_grid(cam, C, names, depth_m=0.5)
    b = projection_sigma_grid(cam, C, names, depth_m=8.0)
    np.testing.assert_allclose(a.sigma_px, b.sigma_px, rtol=1e-9)


def test_bad_inputs_name_the_problem() -> None:
    cam = _camera()
    with pytest.raises(InputError, match="not intrinsics"):
        projection_sigma_grid(cam, np.eye(1), ["k7"])
    with pytest.raises(InputError, match="does not match"):
        projection_sigma_grid(cam, np.eye(2), ["fx"])
    with pytest.raises(InputError, match="2 x 2"):
        projection_sigma_grid(cam, np.eye(1), ["fx"], grid=(1, 5))
    with pytest.raises(InputError, match="positive"):
        projection_sigma_grid(cam, np.eye(1), ["fx"], depth_m=0.0)


def test_fisheye_jacobian_matches_finite_differences_beyond_90_degrees() -> None:
    """Equidistant model (eq. 1f): rays up to 100 degrees off axis, Z < 0 included."""
    K = np.array([[300.0, 0.0, 640.0], [0.0, 301.0, 480.0], [0.0, 0.0, 1.0]])
    cam = CameraModel((1280, 960), K, np.array([0.02, -0.01, 0.003, -0.0005]),
                      distortion_model="equidistant")
    theta = np.radians([5.0, 60.0, 100.0])
    rays = np.column_stack([np.sin(theta) * 0.6, np.sin(theta) * 0.8, np.cos(theta)])
    J = projection_jacobian(cam, rays)
    p0 = intrinsics_vector(cam)
    for k in range(len(p0)):
        h = 1e-6 * max(1.0, abs(p0[k]))
        out = []
        for s in (h, -h):
            p = p0.copy()
            p[k] += s
            Kp = np.array([[p[0], p[4], p[2]], [0.0, p[1], p[3]], [0.0, 0.0, 1.0]])
            out.append(cam.with_params(K=Kp, D=p[5:]).project(rays))
        np.testing.assert_allclose(J[:, :, k], (out[0] - out[1]) / (2 * h), rtol=1e-5,
                                   atol=1e-5)
    names = ["fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"]
    C = np.diag([1.0, 1.0, 0.5, 0.5, 1e-6, 1e-6, 1e-7, 1e-8])
    ps = projection_sigma_grid(cam, C, names)
    uu, vv = np.meshgrid(ps.u, ps.v)
    inside = np.isfinite(cam.unproject(np.stack([uu, vv], axis=-1))).all(axis=-1)
    assert inside.mean() > 0.5  # the corners lie outside the image circle
    np.testing.assert_array_equal(np.isfinite(ps.sigma_px), inside)
    assert ps.worst_px >= ps.median_px > 0


def _clustered_regression(rng: np.random.Generator, *, n_views: int, per_view: int,
                          shared_px: float, noise_px: float) -> tuple:
    """A linear least-squares problem whose errors share a random part within each view."""
    from scipy.sparse import csr_matrix

    X = rng.normal(size=(n_views * per_view, 3))
    X[:, 0] = 1.0
    views = np.repeat(np.arange(n_views), per_view)
    beta = np.array([1.0, -2.0, 0.5])
    slope = rng.normal(0.0, shared_px, (n_views, 3))  # each view's own systematic error
    y = X @ beta + np.einsum("ij,ij->i", X, slope[views]) + rng.normal(0, noise_px, len(X))
    b, *_ = np.linalg.lstsq(X, y, rcond=None)
    r = X @ b - y
    M, n = X.shape
    Cm = np.linalg.inv(X.T @ X) * (r @ r / (M - n))
    return b, csr_matrix(X), r, views, Cm


def test_view_clustered_covariance_matches_the_scatter_of_repeated_estimates() -> None:
    """Monte Carlo: the eq. 11.2 sigma follows the true scatter; the white-noise one does not."""
    rng = np.random.default_rng(5)
    for shared in (0.0, 0.3):
        est, var_model, var_robust = [], [], []
        for _ in range(300):
            b, J, r, views, Cm = _clustered_regression(rng, n_views=25, per_view=40,
                                                       shared_px=shared, noise_px=0.2)
            C = view_clustered_covariance(J, r, views, 25, Cm)
            est.append(b)
            var_model.append(np.diag(Cm))
            var_robust.append(np.diag(C))
        true_var = np.var(np.array(est), axis=0)
        robust = np.mean(var_robust, axis=0) / true_var
        model = np.mean(var_model, axis=0) / true_var
        np.testing.assert_allclose(robust, 1.0, atol=0.25)  # honest in both cases
        if shared:
            assert model.max() < 0.2  # white noise alone: far too confident
        else:
            np.testing.assert_allclose(model, 1.0, atol=0.2)


def test_view_clustered_covariance_falls_back_to_the_model_one() -> None:
    rng = np.random.default_rng(6)
    _b, J, r, views, Cm = _clustered_regression(rng, n_views=1, per_view=40, shared_px=0.1,
                                                noise_px=0.2)
    np.testing.assert_array_equal(view_clustered_covariance(J, r, views, 1, Cm), Cm)


def _z_against_truth(st: StereoCalibration, left: CameraModel, right: CameraModel,
                     baseline_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(z, sigma / white-noise sigma) of fx, fy, cx, cy of both cameras and the baseline."""
    z, ratio = [], []
    for cal, cam in ((st.left, left), (st.right, right)):
        est = {"fx": cal.camera.fx, "fy": cal.camera.fy, "cx": cal.camera.cx,
               "cy": cal.camera.cy}
        true = {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy}
        for p in ("fx", "fy", "cx", "cy"):
            z.append((est[p] - true[p]) / cal.sigma[p])
            ratio.append(cal.sigma[p] / cal.sigma_model[p])
    z.append((st.baseline_m - baseline_m) / st.sigma_baseline_m)
    ratio.append(st.sigma_baseline_m / st.sigma_baseline_model_m)
    return np.array(z), np.array(ratio)


def test_sigmas_stay_honest_on_white_noise() -> None:
    """Exact projections plus Gaussian noise over 12 seeds: |z| <= 2 about 95 % of the time."""
    zs, ratios = [], []
    for seed in range(12):
        st = calibrate_stereo(stereo_views(seed=100 + seed, n=20), BOARD)
        z, r = _z_against_truth(st, LEFT, RIGHT, float(np.linalg.norm(T_RIG)))
        zs.append(z)
        ratios.append(r)
    z = np.abs(np.concatenate(zs))
    r = np.concatenate(ratios)
    assert 0.88 <= np.mean(z <= 2) <= 0.99 and z.max() < 4.0, np.round(z, 2)
    assert 0.6 < np.median(r) < 1.2 and r.max() < 1.5, np.round(r, 2)


@pytest.mark.slow
def test_sigmas_stay_honest_on_renders() -> None:
    """Rendered images, detected: a good render passes the gate, its sigmas cover the truth."""
    board = chessboard(9, 6, 0.03)
    rig = default_rig()
    zs, ratios = [], []
    for seed in (0, 1, 2):
        scene = calibration_scene(rig, board, n_frames=30, rate_hz=1.0, seed=seed)
        pairs = []
        for i in range(len(scene)):
            left, right = scene.render_frame(i)
            dl, dr = detect(left, board), detect(right, board)
            if dl is not None and dr is not None:
                pairs.append((dl, dr))
        st = calibrate_stereo(pairs, board)  # the default gate: a good render passes
        z, r = _z_against_truth(st, rig.left, rig.right, float(np.linalg.norm(rig.T)))
        zs.append(z)
        ratios.append(r)
    z = np.abs(np.concatenate(zs))
    r = np.concatenate(ratios)
    assert np.mean(z <= 2) >= 0.85 and z.max() < 3.5, np.round(z, 2)
    assert r.max() < 1.5, np.round(r, 2)
