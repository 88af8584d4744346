"""Single-camera mode: PnP poses with honest covariances, points on a known plane, and the
MonocularTracker on the sample tracking bag against its analytic truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import DegenerateGeometryError, InputError, NotEnoughPointsError
from calib_ros.core.rotation import matrix_to_rotvec, rotvec_to_matrix
from calib_ros.io.bags import read_stereo
from calib_ros.io.truth import tracking_truth_from_mapping
from calib_ros.io.yaml_util import load_yaml_file
from calib_ros.tracking.monocular import MonocularTracker, points_on_plane, pose_from_points
from calib_ros.tracking.tracker import (
    TrackerOptions,
    load_bodies,
    load_stereo_calibration,
)

ROOT = Path(__file__).resolve().parents[2]
CAM = CameraModel((640, 480), [[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]],
                  [-0.2, 0.05, 0.0, 0.0, 0.0])
MODEL = np.array([[-0.03, -0.03, 0], [0.03, -0.03, 0.01], [0.03, 0.03, 0], [-0.03, 0.03, 0.01],
                  [0.0, 0.0, 0.02], [0.05, 0.0, 0.0]])


def test_pnp_recovers_exact_pose_and_its_covariance_is_honest() -> None:
    R = rotvec_to_matrix([0.3, -0.2, 0.1])
    t = np.array([0.05, -0.02, 0.6])
    uv = CAM.project_world(R, t, MODEL)
    pose = pose_from_points(CAM, MODEL, uv)
    assert np.allclose(pose.R_cam_body, R, atol=1e-8) and np.allclose(pose.t_cam_body, t,
                                                                       atol=1e-8)
    rng = np.random.default_rng(0)
    d2 = []
    for _ in range(200):
        p = pose_from_points(CAM, MODEL, uv + rng.normal(0, 0.5, uv.shape), sigma_px=0.5)
        e = np.concatenate([p.t_cam_body - t, matrix_to_rotvec(p.R_cam_body @ R.T)])
        d2.append(e @ np.linalg.solve(p.covariance, e))
    assert 4.5 < np.mean(d2) < 7.5  # chi-square with 6 degrees of freedom: mean 6
    sig = np.sqrt(np.diag(pose.covariance))
    assert sig[2] > 3 * sig[0]  # one camera: depth is the least certain direction


def test_pnp_refuses_too_few_or_collinear_points() -> None:
    with pytest.raises(NotEnoughPointsError, match="at least 4"):
        pose_from_points(CAM, MODEL[:3], np.zeros((3, 2)))
    line = np.column_stack([np.linspace(0, 0.1, 5), np.zeros(5), np.zeros(5)])
    with pytest.raises(DegenerateGeometryError, match="collinear"):
        pose_from_points(CAM, line, np.zeros((5, 2)))


def test_points_on_a_known_plane_from_one_camera() -> None:
    R = rotvec_to_matrix([0.4, 0.1, 0.0])
    t = np.array([0.0, 0.0, 0.8])
    rng = np.random.default_rng(1)
    X = np.column_stack([rng.uniform(-0.2, 0.2, (20, 2)), np.zeros(20)])  # plane Z = 0
    uv = CAM.project_world(R, t, X)
    assert np.allclose(points_on_plane(CAM, R, t, uv, [0, 0, 1, 0]), X, atol=1e-9)


def test_monocular_tracker_follows_the_sample_bag_within_its_covariance() -> None:
    bag = ROOT / "bags" / "tracking_aruco"
    left, _, _, _ = load_stereo_calibration(bag)
    tracker = MonocularTracker(left, load_bodies(bag / "bodies.yaml"),
                               options=TrackerOptions(sigma_px=0.3))
    truth = tracking_truth_from_mapping(load_yaml_file(bag / "truth.yaml"))
    z = []
    tracked = 0
    for k, frame in enumerate(read_stereo(bag)):
        res = tracker.process(frame.left.stamp_ns, frame.left.array)
        for b in res.bodies:
            assert b.single_camera
            if not b.tracked:
                continue
            tracked += 1
            err = b.t_world_body - truth.states[b.name]["position"][k]
            z.append(err / b.position_sigma_m)
    assert tracked >= 0.9 * 2 * 30
    z = np.array(z)
    assert np.all(np.sqrt(np.mean(z**2, axis=0)) < 2.0), np.sqrt(np.mean(z**2, axis=0))


def test_monocular_tracker_refuses_dot_bodies() -> None:
    from calib_ros.tracking.bodies import make_dot_body

    body = make_dot_body("d", np.array([[0, 0, 0], [0.05, 0, 0], [0, 0.07, 0],
                                        [0.02, 0.03, 0.04]]))
    with pytest.raises(InputError, match="two cameras"):
        MonocularTracker(CAM, [body])
