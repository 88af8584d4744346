"""The ML pose on every image point of either camera: accuracy, honest covariance, markers
seen by one camera, outlier rejection, and the tracker tracking through occlusions."""

from __future__ import annotations

import numpy as np
import pytest

from calib_ros.core.errors import NotEnoughPointsError
from calib_ros.core.rotation import rotation_angle, rotvec_to_matrix
from calib_ros.synth.rig import default_rig
from calib_ros.synth.tracking import tracking_scene
from calib_ros.tracking.reprojection import StereoObservations, StereoReprojection
from calib_ros.tracking.tracker import Tracker, TrackerOptions

RIG = default_rig()
MODEL = np.array([[-0.03, -0.03, 0.0], [0.03, -0.03, -0.01], [0.03, 0.03, 0.0],
                  [-0.03, 0.03, -0.01]])
R_TRUE = rotvec_to_matrix(np.array([0.2, -0.3, 0.1]))
T_TRUE = np.array([0.05, -0.02, 1.0])


def _project(cam: int, X: np.ndarray) -> np.ndarray:
    x = X @ R_TRUE.T + T_TRUE
    if cam == 1:
        x = x @ RIG.R.T + RIG.T
        return RIG.right.project(x)
    return RIG.left.project(x)


def _fit(obs: StereoObservations, *, near: float = 1.0, **kw: float):
    f = StereoReprojection(RIG.left, RIG.right, RIG.R, RIG.T)
    R0 = rotvec_to_matrix(near * np.array([0.02, 0.01, -0.02])) @ R_TRUE
    return f.fit(obs, R0, T_TRUE + near * np.array([0.004, -0.003, 0.01]), **kw)


def test_ml_pose_is_accurate_and_its_covariance_honest() -> None:
    rng = np.random.default_rng(4)
    sigma = 0.3
    nees = []
    for _ in range(200):
        uvl = _project(0, MODEL) + rng.normal(0, sigma, (4, 2))
        uvr = _project(1, MODEL) + rng.normal(0, sigma, (4, 2))
        fit = _fit(StereoObservations(MODEL, uvl, MODEL, uvr), sigma_px=sigma)
        dR = fit.R @ R_TRUE.T
        rv = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / 2
        e = np.concatenate([fit.t - T_TRUE, rv])
        nees.append(e @ np.linalg.solve(fit.covariance, e))
        assert fit.dof == 2 * fit.n_inliers - 6 and fit.n_inliers >= 7
    # 6 degrees of freedom: mean NEES 6 (+- 3 standard errors of 200 samples)
    assert 6 - 3 * np.sqrt(12 / 200) < np.mean(nees) < 6 + 3 * np.sqrt(12 / 200)


def test_markers_seen_by_one_camera_count_and_a_bias_floor_widens_the_covariance() -> None:
    rng = np.random.default_rng(5)
    uvl = _project(0, MODEL[:3]) + rng.normal(0, 0.1, (3, 2))
    uvr = _project(1, MODEL[3:]) + rng.normal(0, 0.1, (1, 2))
    obs = StereoObservations(MODEL[:3], uvl, MODEL[3:], uvr)  # no marker in both cameras
    fit = _fit(obs, sigma_px=0.1)
    assert np.linalg.norm(fit.t - T_TRUE) < 0.005
    assert np.degrees(rotation_angle(fit.R @ R_TRUE.T)) < 1.0
    wider = _fit(obs, sigma_px=0.1, bias_px=0.2)
    np.testing.assert_allclose(wider.covariance, fit.covariance * (0.1**2 + 0.2**2) / 0.1**2,
                               rtol=1e-6)
    with pytest.raises(NotEnoughPointsError, match="at least 4"):
        _fit(StereoObservations(MODEL[:2], uvl[:2], MODEL[3:], uvr), sigma_px=0.1)


def test_a_marker_shift_shared_by_both_images_is_covered_by_the_marker_term() -> None:
    """METHODS.md eq. 20h: each marker's centre shifted in 3-D (N(0, tau^2 I), the same
    shift in both images) on top of the pixel noise. The pixel model's covariance does not
    cover it; the marker term (known tau^2) does: 6-dof NEES about 6."""
    rng = np.random.default_rng(8)
    model = np.vstack([MODEL, [[0.0, 0.045, 0.005], [0.045, 0.0, -0.005]]])
    ids = np.arange(len(model))
    sigma, tau = 0.05, 5e-4
    nees: dict[str, list[float]] = {"pixels": [], "marker term": []}
    f = StereoReprojection(RIG.left, RIG.right, RIG.R, RIG.T)
    for _ in range(300):
        x = model @ R_TRUE.T + T_TRUE + rng.normal(0, tau, model.shape)
        uvl = RIG.left.project(x) + rng.normal(0, sigma, (len(x), 2))
        uvr = RIG.right.project(x @ RIG.R.T + RIG.T) + rng.normal(0, sigma, (len(x), 2))
        obs = StereoObservations(model, uvl, model, uvr)
        for name, kw in (("pixels", {}),
                         ("marker term", {"marker_var_m2": tau**2, "markers": (ids, ids)})):
            fit = f.fit(obs, R_TRUE, T_TRUE, sigma_px=sigma, k_sigma=10.0, **kw)
            dR = fit.R @ R_TRUE.T
            rv = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / 2
            e = np.concatenate([fit.t - T_TRUE, rv])
            nees[name].append(float(e @ np.linalg.solve(fit.covariance, e)))
    assert np.mean(nees["pixels"]) > 100.0
    # honest: 6 (standard error 0.2 for 300 samples; the fit's own estimate of tau^2,
    # used where larger, lowers it a little)
    assert 5.0 < np.mean(nees["marker term"]) < 7.0


def test_each_observation_s_own_variance_weighs_it_and_covers_its_error() -> None:
    """METHODS.md eq. 20i: one marker's right image off by 0.5 px RMS in x (a marginal
    detection), the rest 0.05 px. With one variance for all the pose follows that image and
    its covariance does not cover the error; with each observation's own variances per
    image axis the fit weighs it down: NEES about 6 and a smaller error."""
    rng = np.random.default_rng(9)
    model = np.vstack([MODEL, [[0.0, 0.045, 0.005], [0.045, 0.0, -0.005]]])
    n = len(model)
    var_r = np.full((n, 2), 0.05**2)
    var_r[2, 0] = 0.5**2
    var_l = np.full((n, 2), 0.05**2)
    f = StereoReprojection(RIG.left, RIG.right, RIG.R, RIG.T)
    nees: dict[str, list[float]] = {"one": [], "own": []}
    err: dict[str, list[float]] = {"one": [], "own": []}
    for _ in range(300):
        x = model @ R_TRUE.T + T_TRUE
        uvl = RIG.left.project(x) + rng.normal(size=(n, 2)) * np.sqrt(var_l)
        uvr = RIG.right.project(x @ RIG.R.T + RIG.T) + rng.normal(size=(n, 2)) * np.sqrt(var_r)
        obs = StereoObservations(model, uvl, model, uvr)
        for name, kw in (("one", {}), ("own", {"variances": (var_l, var_r)})):
            fit = f.fit(obs, R_TRUE, T_TRUE, sigma_px=0.05, k_sigma=10.0, **kw)
            dR = fit.R @ R_TRUE.T
            rv = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / 2
            e = np.concatenate([fit.t - T_TRUE, rv])
            nees[name].append(float(e @ np.linalg.solve(fit.covariance, e)))
            err[name].append(float(np.linalg.norm(fit.t - T_TRUE)))
    assert np.mean(nees["one"]) > 12.0
    assert abs(np.mean(nees["own"]) - 6.0) < 3 * np.sqrt(12 / 300)
    assert np.sqrt(np.mean(np.square(err["own"]))) < 0.8 * np.sqrt(np.mean(np.square(err["one"])))
    # the chi-square is the whitened one (each residual over its own variance), the rms
    # the residuals' own in pixels (not whitened)
    fit = f.fit(obs, R_TRUE, T_TRUE, sigma_px=0.05, variances=(var_l, var_r))
    x = model @ fit.R.T + fit.t
    res = [RIG.left.project(x) - uvl, RIG.right.project(x @ RIG.R.T + RIG.T) - uvr]
    kept = [(r[k], v[k]) for r, v, k in zip(res, (var_l, var_r),
                                             (fit.inliers_left, fit.inliers_right), strict=True)]
    assert fit.chi2 == pytest.approx(sum(float(np.sum(r**2 / v)) for r, v in kept), rel=1e-6)
    rr = np.concatenate([r for r, _ in kept])
    assert fit.rms_px == pytest.approx(float(np.sqrt(np.mean(np.sum(rr**2, axis=1)))), rel=1e-6)


def test_one_marker_s_shared_shift_is_the_translation_s_alone() -> None:
    """METHODS.md eq. 20h with one marker (its four corners in both images): the pose
    absorbs the whole shift (tr(M G G^T) = 0, rounding aside), so the residuals cannot
    estimate tau^2 and the term adds the given tau^2 to the translation's variances."""
    tau = 5e-4
    one = np.zeros(4, np.int64)
    f = StereoReprojection(RIG.left, RIG.right, RIG.R, RIG.T)
    for seed in range(8):
        rng = np.random.default_rng(seed)
        obs = StereoObservations(MODEL, _project(0, MODEL) + rng.normal(0, 0.05, (4, 2)),
                                 MODEL, _project(1, MODEL) + rng.normal(0, 0.05, (4, 2)))
        base = f.fit(obs, R_TRUE, T_TRUE, sigma_px=0.05)
        fit = f.fit(obs, R_TRUE, T_TRUE, sigma_px=0.05, marker_var_m2=tau**2,
                    markers=(one, one))
        np.testing.assert_allclose(np.diag(fit.covariance)[:3],
                                   np.diag(base.covariance)[:3] + tau**2, rtol=1e-6)


def test_a_mislabelled_marker_is_rejected() -> None:
    rng = np.random.default_rng(6)
    uvl = _project(0, MODEL) + rng.normal(0, 0.2, (4, 2))
    uvr = _project(1, MODEL) + rng.normal(0, 0.2, (4, 2))
    uvr[2] += [15.0, -9.0]  # a reflection or a wrong id in the right image
    obs = StereoObservations(MODEL, uvl, MODEL, uvr)
    # from a start near the truth (the triangulated rigid fit, robust in 3-D) the outlier
    # is screened out before it can pull the few-point pose onto itself
    fit = _fit(obs, near=0.1, sigma_px=0.2, screen_px=2.0)
    assert not fit.inliers_right[2] and fit.n_inliers == 7
    assert np.linalg.norm(fit.t - T_TRUE) < 0.003
    assert fit.chi2 < 25.0  # the gate sees a consistent fit of the inliers


def test_tracker_tracks_bodies_through_occlusions_of_single_cameras() -> None:
    scene = tracking_scene(n_frames=8, seed=31, n_bodies=2, hidden_fraction=0.35)
    frames = [scene.render_frame(i) for i in range(len(scene))]
    rig = scene.rig
    counts = {}
    for fit in ("triangulation", "reprojection"):
        tracker = Tracker(rig.left, rig.right, rig.R, rig.T, scene.bodies,
                          options=TrackerOptions(pose_fit=fit))
        n, err = 0, []
        for i, (left, right) in enumerate(frames):
            r = tracker.process(int(scene.left_stamps_ns[i]), left, right)
            for k, b in enumerate(r.bodies):
                if b.tracked:
                    n += 1
                    err.append(np.linalg.norm(b.t_world_body - scene.state(i, k).position))
        counts[fit] = n
        assert max(err) < 0.005, (fit, max(err))
    assert counts["reprojection"] >= counts["triangulation"] + 2, counts
    assert counts["reprojection"] >= 0.85 * 2 * len(frames), counts
