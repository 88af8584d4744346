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
