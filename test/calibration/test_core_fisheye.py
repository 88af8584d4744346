"""The equidistant (fisheye) model end to end: projection against cv2.fisheye, rays beyond
90 degrees, the bundle's analytic Jacobian, calibration and stereo against truth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.optimize._numdiff import approx_derivative

from calib_ros.calibration import bundle as B
from calib_ros.calibration.calibrate import (
    CalibrationOptions,
    QualityGate,
    calibrate_mono,
    calibrate_stereo,
)
from calib_ros.core.camera import CameraModel, ParameterMask, fisheye_max_theta
from calib_ros.core.errors import CalibrationFileError, InputError
from calib_ros.core.observations import Detection
from calib_ros.core.rotation import rotvec_to_matrix
from calib_ros.core.stereo import rectify, rectify_points
from calib_ros.core.targets import chessboard
from calib_ros.core.triangulate import triangulate_stereo
from calib_ros.io.camera_yaml import camera_info_from_yaml, camera_info_to_yaml
from calib_ros.synth.rig import fisheye_camera, fisheye_rig

BOARD = chessboard(9, 6, 0.03)
FREE = ParameterMask(fix_distortion=())
PARAMS = ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")


def _params(cam: CameraModel) -> dict[str, float]:
    return dict(zip(PARAMS, (cam.fx, cam.fy, cam.cx, cam.cy, *cam.D), strict=True))


def _board_pose(rng: np.random.Generator, max_theta_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """A board facing the camera from up to ``max_theta_deg`` off axis, tilted, 0.25-0.6 m."""
    th = np.arccos(rng.uniform(np.cos(np.radians(max_theta_deg)), 1.0))
    ph = rng.uniform(0, 2 * np.pi)
    ray = np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
    x = np.cross([0.0, 1.0, 0.0], ray)
    x /= np.linalg.norm(x)
    R = np.column_stack([x, np.cross(ray, x), ray]) @ rotvec_to_matrix(rng.normal(0, 0.4, 3))
    return R, rng.uniform(0.25, 0.6) * ray - R @ BOARD.object_points.mean(axis=0)


def _visible(cam: CameraModel, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    w, h = cam.image_size
    uv = cam.project(P)
    ok = np.isfinite(uv).all(axis=1) & (uv[:, 0] > 3) & (uv[:, 0] < w - 4)
    return uv, ok & (uv[:, 1] > 3) & (uv[:, 1] < h - 4)


def fisheye_views(cam: CameraModel, seed: int, n: int = 25, *, noise_px: float = 0.1,
                  max_theta_deg: float = 80.0) -> list[Detection]:
    """Detections of the board by one fisheye camera (exact projections + noise)."""
    rng = np.random.default_rng(seed)
    out: list[Detection] = []
    while len(out) < n:
        R, t = _board_pose(rng, max_theta_deg)
        uv, ok = _visible(cam, BOARD.object_points @ R.T + t)
        if ok.sum() >= 20:
            uv = uv + rng.normal(0, noise_px, uv.shape)
            out.append(Detection(uv[ok], BOARD.point_ids[ok], cam.image_size))
    return out


def test_projection_matches_cv2_fisheye_and_rays_beyond_90_degrees_round_trip() -> None:
    cam = fisheye_camera(190.0)
    rng = np.random.default_rng(0)
    P = rng.normal(size=(500, 3))
    front = P[:, 2] > 0.05
    uv_cv, _ = cv2.fisheye.projectPoints(P[front].reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                                         cam.K, cam.D)
    assert np.abs(cam.project(P[front]) - uv_cv[:, 0]).max() < 1e-9
    xy_cv = cv2.fisheye.undistortPoints(uv_cv, cam.K, cam.D)[:, 0]
    assert np.abs(cam.undistort_points(uv_cv[:, 0]) - xy_cv).max() < 1e-8
    # every direction up to theta_max (z <= 0 too) projects and comes back
    theta = np.degrees(np.arctan2(np.hypot(P[:, 0], P[:, 1]), P[:, 2]))
    some = theta < np.degrees(cam.max_theta_rad) - 1e-6
    assert np.degrees(cam.max_theta_rad) > 110 and (theta[some] > 90).sum() > 50
    rays = cam.unproject(cam.project(P[some]))
    unit = P[some] / np.linalg.norm(P[some], axis=1, keepdims=True)
    assert np.abs(rays - unit).max() < 1e-9


def test_theta_beyond_the_model_range_is_nan_and_a_clear_error_for_the_renderer() -> None:
    D = np.array([0.1, -0.2, 0.05, -0.01])  # theta_d stops increasing at ~69 deg
    t_max = fisheye_max_theta(D)
    assert 1.1 < t_max < 1.3
    cam = CameraModel((640, 480), [[200, 0, 320], [0, 200, 240], [0, 0, 1]], D, "equidistant")
    P = np.array([[np.sin(t), 0.0, np.cos(t)] for t in (0.5 * t_max, 1.05 * t_max)])
    uv = cam.project(P)
    assert np.isfinite(uv[0]).all() and np.isnan(uv[1]).all()
    with pytest.raises(InputError, match="beyond the model's range"):
        fisheye_camera(170.0, D=tuple(D))


@pytest.mark.parametrize("stereo", [False, True], ids=["mono", "stereo"])
def test_bundle_jacobian_matches_central_differences_beyond_90_degrees(stereo: bool) -> None:
    cam = fisheye_camera(200.0)
    rng = np.random.default_rng(3)
    obs = []
    poses = []
    while len(obs) < 4:  # boards straddling 90 degrees (the image bounds do not matter here)
        R, t = _board_pose(rng, 100.0)
        P = BOARD.object_points @ R.T + t
        uv = cam.project(P)
        ok = np.isfinite(uv).all(axis=1)
        if ok.sum() >= 10 and (len(obs) or (P[ok, 2] <= 0).any()):
            obs.append((len(obs), BOARD.object_points[ok], uv[ok]))
            poses.append((cv2.Rodrigues(R)[0].ravel(), t))
    Xc = np.concatenate([o @ rotvec_to_matrix(rv).T + t for (_, o, _), (rv, t) in
                         zip(obs, poses, strict=True)])
    assert (Xc[:, 2] <= 0).any()  # some corners beyond 90 degrees
    cams = [cam, cam] if stereo else [cam]
    problem = B._Problem(cams, [obs, obs] if stereo else [obs], 4,
                         ParameterMask(fix_skew=False, fix_distortion=()))
    x = problem.pack(np.r_[0.01, -0.02, 0.005, -0.02, 0.001, 0.002] if stereo else None,
                     np.array([p[0] for p in poses]), np.array([p[1] for p in poses]))
    Ja = problem.jacobian(x).toarray()
    Jn = approx_derivative(problem.residuals, x, method="3-point")
    assert np.isfinite(Ja).all()
    assert np.abs(Ja - Jn).max() < 1e-6 * np.abs(Jn).max()


@pytest.mark.parametrize("fov", [150.0, 190.0])
def test_mono_fisheye_calibration_without_a_guess_is_within_3_sigma(fov: float) -> None:
    cam = fisheye_camera(fov)
    z = []
    for seed in (1, 2):
        cal = calibrate_mono(fisheye_views(cam, seed), BOARD, options=CalibrationOptions(
            model="equidistant", mask=FREE, gate=QualityGate(enabled=False)))
        assert cal.init_method == "fisheye_focal_search"
        est, true = _params(cal.camera), _params(cam)
        z += [(est[k] - true[k]) / cal.sigma[k] for k in PARAMS]
        assert 0.1 < cal.rms_px < 0.2  # noise 0.1 px per coordinate
    z = np.abs(np.array(z))
    assert z.max() < 3.0
    # 16 strongly correlated values (k1..k4 move together): the >= 90 % over >= 10 seeds of
    # the issue is bench/bench_fisheye.py's; two seeds can only be held to 75 %
    assert (z <= 2.0).mean() >= 0.75


def _stereo_pairs(rig, seed: int, n: int = 20, noise_px: float = 0.1,
                  ) -> list[tuple[Detection, Detection]]:
    rng = np.random.default_rng(seed)
    pairs: list[tuple[Detection, Detection]] = []
    while len(pairs) < n:
        R, t = _board_pose(rng, 70.0)
        dets = []
        for cam, (RR, tt) in ((rig.left, (R, t)), (rig.right, rig.right_pose(R, t))):
            uv, ok = _visible(cam, BOARD.object_points @ RR.T + tt)
            uv = uv + rng.normal(0, noise_px, uv.shape)
            dets.append(Detection(uv[ok], BOARD.point_ids[ok], cam.image_size))
        if min(len(d) for d in dets) >= 20:
            pairs.append((dets[0], dets[1]))
    return pairs


def test_stereo_fisheye_baseline_and_rectified_epipolar_error() -> None:
    rig = fisheye_rig(170.0)
    # corner noise 0.04 px (the renderer's detected corners: 0.05-0.07 px RMS): the
    # epipolar error of noisy corners is at least their noise
    cal = calibrate_stereo(_stereo_pairs(rig, 5, noise_px=0.04), BOARD, options=CalibrationOptions(
        model="equidistant", mask=FREE, gate=QualityGate(enabled=False)))
    assert abs(np.linalg.norm(cal.T) - rig.baseline) / rig.baseline < 0.002
    assert cal.epipolar_px < 0.1
    # REP 104: P1 = P2 but for Tx, the rectified focal maps 65 deg to the image edge
    f = cal.P1[0, 0]
    assert f == pytest.approx(320 / np.tan(np.radians(65.0)))
    assert cal.P2[0, 3] == pytest.approx(-f * rig.baseline, rel=0.002)
    # exact truth: corresponding points land on the same rectified row
    rect = rectify(rig.left, rig.right, rig.R, rig.T, rect_half_fov_deg=50.0)
    assert rect.P1[0, 0] == pytest.approx(320 / np.tan(np.radians(50.0)))
    P = np.random.default_rng(1).uniform([-1, -1, 0.5], [1, 1, 2], (200, 3))
    yl = rectify_points(rig.left, rect.R1, rect.P1, rig.left.project(P))[:, 1]
    yr = rectify_points(rig.right, rect.R2, rect.P2, rig.right.project(P @ rig.R.T + rig.T))[:, 1]
    assert np.abs(yl - yr).max() < 1e-8
    with pytest.raises(InputError, match="half field"):
        rectify(rig.left, rig.right, rig.R, rig.T, rect_half_fov_deg=95.0)


def test_triangulation_of_fisheye_observations_recovers_the_points() -> None:
    rig = fisheye_rig(190.0)
    rng = np.random.default_rng(2)
    P = rng.uniform([-1.5, -1.0, 0.3], [1.5, 1.0, 1.5], (100, 3))  # up to ~80 deg off axis
    uv_l = rig.left.project(P)
    uv_r = rig.right.project(P @ rig.R.T + rig.T)
    tri = triangulate_stereo(rig.left, rig.right, rig.R, rig.T, uv_l, uv_r)
    assert np.abs(tri.points - P).max() < 1e-8
    assert tri.reprojection_rms_px.max() < 1e-8


def test_camera_yaml_keeps_4_coefficients_and_refuses_another_count() -> None:
    from calib_ros.core.results import CameraInfoData

    cam = fisheye_camera(180.0)
    info = CameraInfoData.from_camera(cam, camera_name="fish")
    text = camera_info_to_yaml(info)
    assert "distortion_model: equidistant" in text
    back = camera_info_from_yaml(text)
    assert back.distortion_model == "equidistant" and len(back.D) == 4
    assert np.allclose(back.camera.D, cam.D)
    import yaml

    doc = yaml.safe_load(text)
    for n in (3, 5):
        doc["distortion_coefficients"] = {"rows": 1, "cols": n, "data": [0.01] * n}
        with pytest.raises(CalibrationFileError, match=r"equidistant needs exactly 4|5 distortion"):
            camera_info_from_yaml(yaml.safe_dump(doc))


def test_rectification_map_matches_cv2_fisheye_and_rectifies_corresponding_points() -> None:
    from calib_ros.core.stereo import rectify_map

    rig = fisheye_rig(170.0)
    rect = rectify(rig.left, rig.right, rig.R, rig.T)
    mx, my = rectify_map(rig.left, rect.R1, rect.P1)
    cx, cy = cv2.fisheye.initUndistortRectifyMap(rig.left.K, rig.left.D, rect.R1, rect.P1,
                                                 rig.left.image_size, cv2.CV_32FC1)
    assert np.abs(mx - cx).max() < 1e-3 and np.abs(my - cy).max() < 1e-3
    # a raw pixel sent through rectify_points lands where the map reads it from
    uv = np.array([[230.0, 170.0], [320.0, 240.0], [420.0, 300.0]])  # inside the rectified view
    p = rectify_points(rig.left, rect.R1, rect.P1, uv)
    back = np.column_stack([cv2.remap(m, p[:, :1].astype(np.float32),
                                      p[:, 1:].astype(np.float32), cv2.INTER_LINEAR).ravel()
                            for m in (mx, my)])
    assert np.abs(back - uv).max() < 0.05


def test_node_configuration_accepts_equidistant_and_frees_all_four_coefficients() -> None:
    from calib_ros.calibration.collector import ViewCollector
    from calib_ros.ros.calibrator_config import CalibratorConfig

    assert CalibratorConfig(model="equidistant").model == "equidistant"
    with pytest.raises(InputError):
        CalibratorConfig(model="fisheye")
    opts = ViewCollector.options_from(model="equidistant", robust=True, gate=QualityGate())
    assert opts.model == "equidistant" and opts.mask.fix_distortion == ()
    assert ViewCollector.options_from(model="plumb_bob", robust=True,
                                      gate=QualityGate()).mask.fix_distortion == ("k3",)


def test_project_jacobian_matches_central_differences_for_every_model() -> None:
    from calib_ros.synth.rig import default_rig, fisheye_rig

    rng = np.random.default_rng(11)
    for cam, z_min in ((fisheye_rig(190).left, -0.05), (default_rig().left, 0.3)):
        P = rng.uniform(-1, 1, (30, 3))
        P[:, 2] = np.abs(P[:, 2]) + z_min  # fisheye: some points behind the camera plane
        uv, J = cam.project_jacobian(P)
        np.testing.assert_allclose(uv, cam.project(P))
        e = 1e-6
        Jn = np.stack([(cam.project(P + e * d) - cam.project(P - e * d)) / (2 * e)
                       for d in np.eye(3)], axis=-1)
        ok = np.isfinite(Jn).all(axis=(1, 2))
        assert ok.sum() >= 25
        np.testing.assert_allclose(J[ok], Jn[ok], rtol=1e-5, atol=1e-4)
