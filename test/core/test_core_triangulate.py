"""Triangulation (METHODS.md eq. 3), DLT equivalence, ML refinement and its covariance."""

from __future__ import annotations

import numpy as np
import pytest

from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import DegenerateGeometryError, InputError
from calib_ros.core.rotation import rotvec_to_matrix
from calib_ros.core.triangulate import (
    Triangulator,
    _residuals_and_jacobian,
    _stack_cameras,
    _undistort_init,
    intersect_plane,
    parallax_angles,
    projection_matrix,
    refine_points,
    stereo_triangulator,
    triangulate_dlt,
    triangulate_linear,
    triangulate_points,
    triangulate_stereo,
)

K = np.array([[600.0, 0.4, 320.0], [0.0, 610.0, 240.0], [0.0, 0.0, 1.0]])
LEFT = CameraModel((640, 480), K, [-0.21, 0.06, 0.001, -0.0007, 0.012])
RIGHT = CameraModel((640, 480), K + np.array([[5.0, 0, 3], [0, 4, -2], [0, 0, 0]]),
                    [-0.18, 0.04, -0.0005, 0.0009, 0.0])
R_LR = rotvec_to_matrix([0.01, -0.08, 0.005])  # x_right = R x_left + T
T_LR = np.array([-0.12, 0.002, 0.004])
POSES = [(np.eye(3), np.zeros(3)), (R_LR, T_LR)]


def _points(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform([-0.3, -0.2, 0.8], [0.3, 0.2, 1.6], (n, 3))


def _project(cams, poses, X):
    return [c.project_world(R, t, X) for c, (R, t) in zip(cams, poses, strict=True)]


def _three_cameras():
    cams = [LEFT, RIGHT, CameraModel((640, 480), K)]
    poses = [*POSES, (rotvec_to_matrix([0.3, 0.02, 0.0]), np.array([0.05, -0.3, 0.05]))]
    return cams, poses


def test_linear_eq3_is_exact_on_noise_free_projections_with_three_cameras() -> None:
    rng = np.random.default_rng(1)
    X = _points(rng, 50)
    cams, poses = _three_cameras()
    P = [projection_matrix(c.K, R, t) for c, (R, t) in zip(cams, poses, strict=True)]
    # Undistorted pixels: the pinhole projection P [X; 1] itself.
    uv = [(Xh := np.c_[X, np.ones(len(X))] @ p.T)[:, :2] / Xh[:, 2:] for p in P]
    for n_cams in (2, 3):
        got = triangulate_linear(P[:n_cams], uv[:n_cams])
        assert np.max(np.linalg.norm(got - X, axis=1) / np.linalg.norm(X, axis=1)) < 1e-9
        dlt = triangulate_dlt(P[:n_cams], uv[:n_cams])
        assert np.max(np.abs(dlt - got)) < 1e-9 * np.max(np.abs(X))


def test_linear_and_dlt_both_within_the_noise_predicted_error() -> None:
    rng = np.random.default_rng(2)
    X = _points(rng, 400)
    P = [projection_matrix(K, R, t) for R, t in POSES]
    sigma = 0.5
    uv = [(Xh := np.c_[X, np.ones(len(X))] @ p.T)[:, :2] / Xh[:, 2:] for p in P]
    noisy = [u + rng.normal(0, sigma, u.shape) for u in uv]
    lin = triangulate_linear(P, noisy)
    dlt = triangulate_dlt(P, noisy)
    Kinv = np.linalg.inv(K)
    lin_norm = triangulate_linear([projection_matrix(np.eye(3), R, t) for R, t in POSES],
                                  [(np.c_[u, np.ones(len(u))] @ Kinv.T)[:, :2] for u in noisy])
    # Predicted covariance from the ML refinement of the same (distortion-free) data.
    pin = CameraModel((640, 480), K)
    ml = refine_points([pin, pin], POSES, noisy, lin, sigma_px=sigma)
    info = np.linalg.inv(ml.covariance)

    def mahalanobis2(est: np.ndarray) -> float:
        e = est - X
        return float(np.einsum("ni,nij,nj->n", e, info, e).mean())

    # chi^2(3) has mean 3: the DLT and eq. (3) in normalized coordinates are near-efficient;
    # eq. (3) in raw pixels is ~1.25x the ML error (documented in triangulate.py).
    assert 2.6 < mahalanobis2(dlt) < 3.4
    assert 2.6 < mahalanobis2(lin_norm) < 3.4
    assert 3.6 < mahalanobis2(lin) < 6.0
    assert 2.6 < mahalanobis2(ml.points) < 3.4
    # Not the same estimator under noise, but the difference is well below the noise.
    diff = np.linalg.norm(lin_norm - dlt, axis=1)
    assert diff.max() > 0
    assert np.median(diff / np.sqrt(np.trace(ml.covariance, axis1=1, axis2=2))) < 0.1


def test_refinement_reduces_reprojection_error_and_covariance_is_honest() -> None:
    rng = np.random.default_rng(3)
    X = _points(rng, 400)
    sigma = 0.7
    uv = [u + rng.normal(0, sigma, u.shape) for u in _project([LEFT, RIGHT], POSES, X)]
    P = [projection_matrix(c.K, R, t) for c, (R, t) in zip([LEFT, RIGHT], POSES, strict=True)]
    und = [c.normalized_to_pixels(c.undistort_points(u)) for c, u in zip([LEFT, RIGHT], uv,
                                                                           strict=True)]
    lin = triangulate_linear(P, und)
    res = refine_points([LEFT, RIGHT], POSES, uv, lin, sigma_px=sigma)
    rms_lin = np.sqrt(np.mean([np.sum((p - u) ** 2, axis=1) for p, u in
                               zip(_project([LEFT, RIGHT], POSES, lin), uv, strict=True)], axis=0))
    assert np.all(res.reprojection_rms_px <= rms_lin + 1e-9)
    assert res.reprojection_rms_px.mean() < 0.95 * rms_lin.mean()
    # With 2 cameras, 4 residuals and 3 unknowns: E[rms^2] = sigma^2 * (4 - 3) / 2.
    assert np.mean(res.reprojection_rms_px**2) == pytest.approx(sigma**2 / 2, rel=0.15)
    e = res.points - X
    d2 = np.einsum("ni,nij,nj->n", e, np.linalg.inv(res.covariance), e)
    assert 2.6 < d2.mean() < 3.4
    assert np.all(np.linalg.eigvalsh(res.covariance) > 0)


def test_stereo_pipeline_recovers_points_in_left_frame_and_is_exact_without_noise() -> None:
    rng = np.random.default_rng(4)
    X = _points(rng, 16)
    uv_l, uv_r = _project([LEFT, RIGHT], POSES, X)
    res = triangulate_stereo(LEFT, RIGHT, R_LR, T_LR, uv_l, uv_r, sigma_px=0.5)
    assert np.max(np.abs(res.points - X)) < 1e-9
    assert np.max(res.reprojection_rms_px) < 1e-6
    assert res.indices.tolist() == list(range(16))
    # Depth std of a rectified-like pair: z^2 sigma_disparity / (f b), sigma_d = sqrt(2) sigma.
    z = X[:, 2]
    expected = z**2 * np.sqrt(2) * 0.5 / (600 * 0.12)
    assert np.allclose(res.std_m[:, 2], expected, rtol=0.35)


def test_three_camera_pipeline_beats_two_cameras() -> None:
    rng = np.random.default_rng(5)
    X = _points(rng, 300)
    cams, poses = _three_cameras()
    uv = [u + rng.normal(0, 0.5, u.shape) for u in _project(cams, poses, X)]
    two = triangulate_points(cams[:2], poses[:2], uv[:2])
    three = triangulate_points(cams, poses, uv)
    err2 = np.sqrt(np.mean(np.sum((two.points - X) ** 2, axis=1)))
    err3 = np.sqrt(np.mean(np.sum((three.points - X) ** 2, axis=1)))
    assert err3 < 0.7 * err2
    assert np.trace(three.covariance, axis1=1, axis2=2).mean() < np.trace(
        two.covariance, axis1=1, axis2=2).mean()


def test_fused_projection_matches_camera_model_and_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(6)
    X = _points(rng, 10)
    rat = CameraModel((640, 480), K, [-0.2, 0.05, 0.001, 0.002, 0.01, 0.1, 0.01, 0.002],
                      "rational_polynomial")
    cams, poses = [LEFT, rat], POSES
    uv_s = np.stack(_project(cams, poses, X))
    skew_rig = _stack_cameras(cams, poses)
    assert not skew_rig.cv_cameras  # skew: the hand-written projection
    K0 = K.copy()
    K0[0, 1] = 0.0
    cams0 = [CameraModel((640, 480), K0, c.D, c.distortion_model) for c in cams]
    uv0 = np.stack(_project(cams0, poses, X))
    cv_rig = _stack_cameras(cams0, poses)
    assert cv_rig.cv_cameras  # zero skew: the cv2.projectPoints path
    # the hand-written fused projection, and the cv2.projectPoints path of zero-skew rigs
    for rig, uv in ((skew_rig, uv_s), (cv_rig._replace(cv_cameras=()), uv0), (cv_rig, uv0)):
        r, J = _residuals_and_jacobian(rig, np.zeros_like(uv), X)
        assert np.max(np.abs(r - uv)) < 1e-10
        h = 1e-6
        for i in range(3):
            dX = np.zeros(3)
            dX[i] = h
            rp, _ = _residuals_and_jacobian(rig, uv, X + dX)
            rm, _ = _residuals_and_jacobian(rig, uv, X - dX)
            assert np.allclose((rp - rm) / (2 * h), J[..., i], rtol=1e-6, atol=1e-4)
    behind = X.copy()
    behind[0, 2] = -1.0
    uv = uv0
    for rig in (cv_rig._replace(cv_cameras=()), cv_rig):
        r, J = _residuals_and_jacobian(rig, uv, behind)
        assert np.isnan(r[0, 0]).all() and np.isfinite(r[:, 1:]).all()


def test_reused_triangulator_equals_the_step_by_step_pipeline() -> None:
    """The tracker's per-rig Triangulator (constants computed once, called every frame)
    gives what the public steps give: undistort, triangulate_linear (eq. 3 built from
    scratch), refine_points (its own lens stack); a second call is unaffected by the first."""
    rng = np.random.default_rng(12)
    cams, poses = _three_cameras()
    tri = Triangulator(cams, poses)
    P_norm = [projection_matrix(np.eye(3), R, t) for R, t in poses]
    for n, sigma in ((9, 1.0), (23, 0.5), (9, 1.0)):
        X = _points(rng, n)
        uv = [u + rng.normal(0, 0.3, u.shape) for u in _project(cams, poses, X)]
        got = tri(uv, sigma_px=sigma)
        undist = [_undistort_init(c, u) for c, u in zip(cams, uv, strict=True)]
        X0 = triangulate_linear(P_norm, undist)
        ref = refine_points(cams, poses, uv, X0, sigma_px=sigma)
        assert np.allclose(got.points, ref.points, rtol=0, atol=1e-12)
        assert np.allclose(got.covariance, ref.covariance, rtol=1e-10, atol=0)
        assert np.allclose(got.reprojection_rms_px, ref.reprojection_rms_px, rtol=0, atol=1e-9)
        assert got.iterations == ref.iterations and got.dropped == ()
        again = triangulate_points(cams, poses, uv, sigma_px=sigma)
        assert np.array_equal(got.points, again.points)
        assert np.array_equal(got.covariance, again.covariance)
    # Stereo: the kept triangulator drops exactly what triangulate_stereo drops.
    X = _points(rng, 5)
    uv_l, uv_r = _project([LEFT, RIGHT], POSES, X)
    uv_r[3] += np.array([150.0, 0.0])  # behind the cameras
    kept = stereo_triangulator(LEFT, RIGHT, R_LR, T_LR)([uv_l, uv_r], drop_degenerate=True)
    once = triangulate_stereo(LEFT, RIGHT, R_LR, T_LR, uv_l, uv_r, drop_degenerate=True)
    assert kept.dropped == once.dropped == (3,)
    assert np.array_equal(kept.points, once.points)
    assert np.allclose(kept.points, X[[0, 1, 2, 4]], atol=1e-9)


def test_parallax_matches_the_angle_between_rays() -> None:
    """Hand-written cross products and precomputed ray matrices vs arccos of unit rays."""
    rng = np.random.default_rng(13)
    cams, poses = _three_cameras()
    P = [projection_matrix(c.K, R, t) for c, (R, t) in zip(cams, poses, strict=True)]
    X = _points(rng, 50)
    uv = [(Pk @ np.c_[X, np.ones(50)].T).T for Pk in P]
    uv = [u[:, :2] / u[:, 2:] for u in uv]
    centres = [-R.T @ t for R, t in poses]
    rays = [(X - c) / np.linalg.norm(X - c, axis=1, keepdims=True) for c in centres]
    best = np.zeros(50)
    for i in range(3):
        for j in range(i + 1, 3):
            cos = np.abs(np.sum(rays[i] * rays[j], axis=1))
            best = np.maximum(best, np.arccos(np.clip(cos, 0.0, 1.0)))
    assert np.allclose(parallax_angles(P, uv), best, rtol=1e-7, atol=1e-9)


def test_point_near_baseline_is_finite_with_large_covariance_and_on_baseline_is_refused() -> None:
    # Second camera 1 m behind the first on its optical axis: the baseline is the z axis.
    pin = CameraModel((640, 480), K)
    poses = [(np.eye(3), np.zeros(3)), (np.eye(3), np.array([0.0, 0.0, 1.0]))]
    near = np.array([[0.01, 0.0, 2.0], [0.3, 0.1, 2.0]])
    uv = _project([pin, pin], poses, near)
    res = triangulate_points([pin, pin], poses, uv, sigma_px=0.5)
    assert np.isfinite(res.points).all() and np.isfinite(res.covariance).all()
    assert np.max(np.abs(res.points - near)) < 1e-6
    assert res.std_m[0, 2] > 10 * res.std_m[1, 2]  # depth nearly unobservable on the axis
    on_axis = np.array([[0.0, 0.0, 2.0], [0.3, 0.1, 2.0]])
    uv = _project([pin, pin], poses, on_axis)
    assert parallax_angles([projection_matrix(K, R, t) for R, t in poses], uv)[0] < 1e-12
    with pytest.raises(DegenerateGeometryError, match=r"points \[0\].*baseline"):
        triangulate_points([pin, pin], poses, uv)
    kept = triangulate_points([pin, pin], poses, uv, drop_degenerate=True)
    assert kept.dropped == (0,) and kept.indices.tolist() == [1]
    assert np.allclose(kept.points, on_axis[1:], atol=1e-9)


def test_wrong_correspondence_behind_camera_is_refused_or_dropped() -> None:
    rng = np.random.default_rng(7)
    X = _points(rng, 4)
    uv_l, uv_r = _project([LEFT, RIGHT], POSES, X)
    uv_r[2] = uv_r[2] + np.array([150.0, 0.0])  # disparity of the wrong sign: point behind
    with pytest.raises(DegenerateGeometryError, match=r"points \[2\].*behind"):
        triangulate_stereo(LEFT, RIGHT, R_LR, T_LR, uv_l, uv_r)
    res = triangulate_stereo(LEFT, RIGHT, R_LR, T_LR, uv_l, uv_r, drop_degenerate=True)
    assert res.dropped == (2,)
    assert np.allclose(res.points, X[[0, 1, 3]], atol=1e-9)


def test_bad_inputs_give_clear_errors() -> None:
    P = [projection_matrix(K, R, t) for R, t in POSES]
    with pytest.raises(InputError, match="at least 2 cameras"):
        triangulate_linear(P[:1], [np.zeros((3, 2))])
    with pytest.raises(InputError, match="same points"):
        triangulate_linear(P, [np.zeros((3, 2)), np.zeros((4, 2))])
    with pytest.raises(InputError, match="not finite"):
        triangulate_linear(P, [np.full((1, 2), np.nan), np.zeros((1, 2))])
    with pytest.raises(InputError, match="sigma_px"):
        refine_points([LEFT, RIGHT], POSES, [np.zeros((1, 2))] * 2, np.array([[0, 0, 1.0]]),
                      sigma_px=0.0)


def test_plane_intersection_is_exact_and_refuses_parallel_rays() -> None:
    rng = np.random.default_rng(8)
    R = rotvec_to_matrix([0.4, -0.2, 0.1])
    t = np.array([0.1, -0.05, 1.2])
    P = projection_matrix(K, R, t)
    X = np.c_[rng.uniform(-0.3, 0.3, (20, 2)), np.zeros(20)]  # on Z = 0
    Xh = np.c_[X, np.ones(20)] @ P.T
    uv = Xh[:, :2] / Xh[:, 2:]
    got = intersect_plane(P, uv, np.array([0.0, 0.0, 2.0, 0.0]))
    assert np.max(np.abs(got - X)) < 1e-12
    # A tilted plane: n . x + d = 0 through known points.
    n = np.array([0.2, -0.5, 1.0])
    Y = X.copy()
    Y[:, 2] = -(n[0] * X[:, 0] + n[1] * X[:, 1] + 0.05) / n[2]
    Yh = np.c_[Y, np.ones(20)] @ P.T
    got = intersect_plane(P, Yh[:, :2] / Yh[:, 2:], np.r_[n, 0.05])
    assert np.max(np.abs(got - Y)) < 1e-12
    # Camera at the origin looking along z; the plane x = 1 contains no ray through the centre.
    P0 = projection_matrix(K, np.eye(3), np.zeros(3))
    with pytest.raises(DegenerateGeometryError, match="parallel"):
        intersect_plane(P0, np.array([[320.0, 240.0]]), np.array([1.0, 0, 0, -1.0]))
    with pytest.raises(DegenerateGeometryError, match="behind"):
        intersect_plane(P0, np.array([[320.0, 240.0]]), np.array([0, 0, 1.0, 1.0]))
    with pytest.raises(InputError, match="no normal"):
        intersect_plane(P0, np.array([[320.0, 240.0]]), np.zeros(4))


def test_kept_triangulator_with_no_point_left() -> None:
    """No input point, or every one dropped (behind the cameras): empty results, no error."""
    tri = stereo_triangulator(LEFT, RIGHT, R_LR, T_LR)
    empty = tri([np.zeros((0, 2)), np.zeros((0, 2))], drop_degenerate=True)
    assert len(empty) == 0 and empty.points.shape == (0, 3) and empty.dropped == ()
    X = _points(np.random.default_rng(3), 2)
    uv_l, uv_r = _project([LEFT, RIGHT], POSES, X)
    uv_r += np.array([150.0, 0.0])  # both behind the cameras
    gone = tri([uv_l, uv_r], drop_degenerate=True)
    assert len(gone) == 0 and gone.dropped == (0, 1)


def test_the_compiled_kernels_divide_as_numpy_does() -> None:
    """Every kernel is compiled with error_model="numpy": a zero pivot of the triangulator's
    least squares gives inf/NaN (refused downstream as the numpy path's), not a
    ZeroDivisionError out of a tracker's frame; the exp-times kernel likewise."""
    from calib_ros.core.rotation_kernels import _exp_times_kernel
    from calib_ros.core.triangulate_kernels import _least_squares_kernel

    x = np.empty(2)
    _least_squares_kernel(np.zeros((3, 2)), np.zeros(3), x, np.empty(3))
    assert np.isnan(x).all()
    out = np.empty((3, 3))
    _exp_times_kernel(np.nan, 0.0, 0.0, np.eye(3), out)
    assert np.isnan(out).any()
