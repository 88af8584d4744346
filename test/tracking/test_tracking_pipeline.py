"""The tracking pipeline (calib_ros.tracking.tracker.Tracker) against analytic truth, and bad input.

Error bounds come from the pixel noise: the position error of each tracked pose, divided by
the standard deviation its published covariance predicts, must have an RMS below 1.5 per
axis; velocities and accelerations must lie within the noise propagated through the
local-polynomial fit plus its truncation bias (from the truth's higher derivatives).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from calib_ros.core.errors import InputError
from calib_ros.core.rotation import rotation_angle
from calib_ros.io.bags import read_stereo
from calib_ros.io.truth import tracking_truth_from_mapping
from calib_ros.io.yaml_util import load_yaml_file
from calib_ros.synth.render import RenderOptions
from calib_ros.synth.tracking import (
    HelixMotion,
    PendulumMotion,
    tracking_scene,
)
from calib_ros.tracking.bodies import make_fiducial_body
from calib_ros.tracking.fiducial_batch import PixelNoise, _median_kernel
from calib_ros.tracking.kinematics import estimate_trajectory
from calib_ros.tracking.tracker import (
    FrameResult,
    Tracker,
    TrackerOptions,
    WorldFrame,
    load_bodies,
    load_stereo_calibration,
)

WINDOW_S = 0.25


@pytest.fixture(scope="module")
def sample(bags_dir: Path) -> tuple:
    """The committed sample bag through the tracker (causal), with its truth."""
    bag = bags_dir / "tracking_aruco"
    left, right, R, T = load_stereo_calibration(bag)
    bodies = load_bodies(bag / "bodies.yaml")
    tracker = Tracker(left, right, R, T, bodies, options=TrackerOptions(window_s=WINDOW_S))
    results = [tracker.process(f.stamp_ns, f.left.array, f.right.array) for f in read_stereo(bag)]
    truth = tracking_truth_from_mapping(load_yaml_file(bag / "truth.yaml"))
    return bodies, results, truth


@pytest.fixture(scope="module")
def dots_scene() -> tuple:
    # 4 x 4 samples per pixel: with the renderer's default 3 x 3 the dot centres' error on
    # this scene is mostly the sampling's, shared by a point's two images in y and at times
    # by a body's dots, which no detector removes and a camera's pixels do not make; 4 x 4
    # halves it (0.0146 -> 0.0069 px for 7-px dots, 8 x 8 0.0050; over 128 frames the dot
    # NEES is 2.5-2.9 at 4 x 4 and at 8 x 8, 3.2-3.8 at 3 x 3). 64 frames: the mean NEES
    # and the share inside of 16 frames are mostly chance (1.4-5.0 and 75-100 % over the
    # 16-frame stretches of a 128-frame scene whose figures are 2.5-2.9 and 94-98 %), so
    # a test of 16 could not tell an honest covariance from a wrong one (METHODS.md
    # section 7a; `bench/bench_dot_render.py --test-scene 4 8 --frames 128`)
    scene = tracking_scene(markers="dots", n_frames=64, n_bodies=2, seed=3,
                           options=RenderOptions(noise_sigma=1.5, blur_sigma_px=0.6,
                                                 vignetting=0.12, supersample=4))
    frames = [scene.render_frame(i) for i in range(len(scene))]
    return scene, frames


def _z_rms(results: list[FrameResult], k: int, true_pos: np.ndarray) -> np.ndarray:
    z = [(r.bodies[k].t_world_body - true_pos[i]) / r.bodies[k].position_sigma_m
         for i, r in enumerate(results) if r.bodies[k].tracked]
    return np.sqrt(np.mean(np.square(z), axis=0))


def test_analytic_motions_have_consistent_derivatives() -> None:
    h = 1e-5
    motions = [PendulumMotion(np.array([0.0, -0.4, 1.0]), np.array([0.0, 0.6, 0.8]),
                              np.array([0.0, 0.0, 1.0]), np.eye(3), 0.4, 0.7, 0.3),
               HelixMotion(np.array([0.2, 0.0, 1.0]), 0.07, 2.8, 0.05, np.eye(3),
                           np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]),
                           0.35, 0.25, 0.6, 0.9)]
    for m in motions:
        for t in (0.1, 0.77):
            a, s, b = m.state(t - h), m.state(t), m.state(t + h)
            np.testing.assert_allclose((b.position - a.position) / (2 * h), s.velocity, atol=1e-8)
            np.testing.assert_allclose((b.velocity - a.velocity) / (2 * h), s.acceleration,
                                       atol=1e-7)
            W = (b.R - a.R) / (2 * h) @ s.R.T  # R_dot R^T = omega^
            np.testing.assert_allclose([W[2, 1], W[0, 2], W[1, 0]], s.angular_velocity,
                                       atol=1e-8)
            np.testing.assert_allclose((b.angular_velocity - a.angular_velocity) / (2 * h),
                                       s.angular_acceleration, atol=1e-7)


def test_sample_bag_poses_within_published_covariance(sample) -> None:
    bodies, results, truth = sample
    assert len(results) == 30
    for k, b in enumerate(bodies):
        st = truth.states[b.name]
        assert all(r.bodies[k].tracked for r in results), [r.bodies[k].reason for r in results]
        z = _z_rms(results, k, st["position"])
        assert np.all(z < 1.5), (b.name, z)  # measured 0.6 to 0.9
        rot = [np.degrees(rotation_angle(r.bodies[k].R_world_body @ st["R"][i].T))
               for i, r in enumerate(results)]
        assert np.sqrt(np.mean(np.square(rot))) < 1.0  # measured 0.36 deg
        assert all(r.frame_id == "left_camera_optical_frame" for r in results)


def test_sample_bag_kinematics_within_noise_and_bias_bounds(sample) -> None:
    bodies, results, truth = sample
    stamps = np.array([r.stamp_ns for r in results])
    dt = np.diff(truth.stamps_ns).mean() * 1e-9
    h = WINDOW_S / 2
    n = int(WINDOW_S / dt) + 1
    for k, b in enumerate(bodies):
        st = truth.states[b.name]
        tr = estimate_trajectory(stamps, np.array([r.bodies[k].R_world_body for r in results]),
                                 np.array([r.bodies[k].t_world_body for r in results]),
                                 window_s=WINDOW_S, mode="centered")
        idx = np.searchsorted(truth.stamps_ns, tr.stamps_ns)
        var_p = np.mean([np.trace(r.bodies[k].covariance[:3, :3]) for r in results])
        # Centered quadratic on n uniform samples over [-h, h]: var(slope) = 12 var / (n W^2),
        # var(2 c2) = 45 var / (n h^4); truncation bias h^2 jerk / 10 (velocity).
        jerk = np.abs(np.diff(st["acceleration"], axis=0) / dt).max()
        snap = np.abs(np.diff(st["acceleration"], 2, axis=0) / dt**2).max()
        v_bound = np.sqrt(12 * var_p / (n * WINDOW_S**2) + (h**2 * jerk / 10) ** 2)
        a_bound = np.sqrt(45 * var_p / (n * h**4) + (h**2 * snap / 6) ** 2)
        v_rmse = np.sqrt(np.mean(np.sum((tr.velocities - st["velocity"][idx]) ** 2, axis=1)))
        a_rmse = np.sqrt(np.mean(np.sum((tr.accelerations - st["acceleration"][idx]) ** 2,
                                        axis=1)))
        assert v_rmse < 1.5 * v_bound, (b.name, v_rmse, v_bound)
        assert a_rmse < 1.5 * a_bound, (b.name, a_rmse, a_bound)
        w_rmse = np.sqrt(np.mean(np.sum((tr.angular_velocities - st["angular_velocity"][idx])
                                        ** 2, axis=1)))
        w_true = np.sqrt(np.mean(np.sum(st["angular_velocity"] ** 2, axis=1)))
        assert w_rmse < 0.25 * w_true, (b.name, w_rmse, w_true)  # measured 0.03 to 0.05 rad/s


def test_causal_kinematics_come_with_every_tracked_frame_after_warmup(sample) -> None:
    bodies, results, truth = sample
    later = results[10:]
    for k in range(len(bodies)):
        assert all(r.bodies[k].kinematics is not None for r in later)
        st = truth.states[bodies[k].name]
        e = [r.bodies[k].kinematics.velocity - st["velocity"][10 + i] for i, r in enumerate(later)]
        assert np.sqrt(np.mean(np.sum(np.square(e), axis=1))) < 0.1  # causal: lag bias
    r = results[-1]
    t = r.timings
    assert t.total_ms > 0 and t.triangulation_ms > 0 and t.fitting_ms > 0
    assert r.counters.fiducials_left == r.counters.fiducials_right == 8


def test_dots_are_matched_labelled_and_posed(dots_scene) -> None:
    scene, frames = dots_scene
    tracker = Tracker(scene.rig.left, scene.rig.right, scene.rig.R, scene.rig.T, scene.bodies)
    results = [tracker.process(int(scene.left_stamps_ns[i]), *f) for i, f in enumerate(frames)]
    for k in range(len(scene.bodies)):
        assert all(r.bodies[k].tracked for r in results)
        true = np.array([scene.state(i, k).position for i in range(len(scene))])
        assert np.all(_z_rms(results, k, true) < 1.5)
    # 2 bodies x 4 dots; a candidate pair is labelled, refused by the epipolar screen (the
    # ghost pairs joining two dots; k = 3 also refuses 0.3 % of true pairs: one of the 512
    # here, frame 63) or left unlabelled
    labelled = np.array([np.count_nonzero(r.point_body >= 0) for r in results])
    assert labelled.max() == 8 and np.count_nonzero(labelled < 8) <= 2, labelled
    for r, n in zip(results, labelled, strict=True):
        c = r.counters
        assert n + c.points_rejected + c.dots_unlabelled == c.dot_candidates
        assert c.dots_unlabelled == np.count_nonzero(r.point_body < 0)


def test_world_frame_moves_poses_and_is_named(dots_scene) -> None:
    scene, frames = dots_scene
    R_lw = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    t_lw = np.array([0.1, -0.2, 0.9])
    world = WorldFrame("lab", R_lw, t_lw)
    tracker = Tracker(scene.rig.left, scene.rig.right, scene.rig.R, scene.rig.T, scene.bodies,
                      options=TrackerOptions(world=world))
    r = tracker.process(int(scene.left_stamps_ns[0]), *frames[0])
    assert r.frame_id == "lab"
    s = scene.state(0, 0)
    np.testing.assert_allclose(r.bodies[0].t_world_body, R_lw.T @ (s.position - t_lw), atol=3e-3)
    np.testing.assert_allclose(r.bodies[0].R_world_body, R_lw.T @ s.R, atol=0.02)


def test_per_frame_fast_paths_publish_what_the_plain_calls_give(dots_scene) -> None:
    """The tracker's kept triangulator and its skipped identity world transform change no
    bit: an identity WorldFrame gives the same points and poses as none; each published
    pose is fit_rigid_robust on the frame's own points (their covariances with the bias
    floor), bit for bit."""
    from calib_ros.tracking.rigid import fit_rigid_robust

    scene, frames = dots_scene
    plain = _tracker(scene)
    identity = _tracker(scene, world=WorldFrame("same", np.eye(3), np.zeros(3)))
    for i in range(4):
        stamp = int(scene.left_stamps_ns[i])
        a, b = plain.process(stamp, *frames[i]), identity.process(stamp, *frames[i])
        assert np.array_equal(a.points, b.points)
        assert np.array_equal(a.point_covariances, b.point_covariances)
        for k, (ra, rb) in enumerate(zip(a.bodies, b.bodies, strict=True)):
            assert ra.tracked and rb.tracked
            assert np.array_equal(ra.t_world_body, rb.t_world_body)
            assert np.array_equal(ra.covariance, rb.covariance)
            sel = np.flatnonzero(a.point_body == k)
            body = scene.bodies[k]
            rows = [list(body.point_ids).index(p) for p in a.point_ids[sel]]
            # (the noise model s^2 = sigma^2 + b^2 of the body's points, METHODS.md 7a)
            fit = fit_rigid_robust(body.points[rows], a.points[sel],
                                   covariances=a.point_covariances[sel]
                                   * plain._bias_factor(body))
            assert np.array_equal(fit.R_world_body, ra.R_world_body)
            assert np.array_equal(fit.t_world_body, ra.t_world_body)
            assert np.array_equal(fit.covariance, ra.covariance)
            truth = scene.state(i, k).position
            assert np.linalg.norm(ra.t_world_body - truth) < 5 * np.max(ra.position_sigma_m)


# ----------------------------------------------------------------------------- bad input


@pytest.fixture(scope="module")
def aruco_frames() -> tuple:
    scene = tracking_scene(markers="aruco", n_frames=3, n_bodies=2)
    return scene, [scene.render_frame(i) for i in range(3)]


def _tracker(scene, bodies=None, **kw) -> Tracker:
    return Tracker(scene.rig.left, scene.rig.right, scene.rig.R, scene.rig.T,
                   bodies or scene.bodies, options=TrackerOptions(**kw))


def test_markers_seen_in_one_camera_only_are_reported_lost(aruco_frames) -> None:
    scene, frames = aruco_frames
    left, right = frames[0]
    blank = np.full_like(right, 110)
    r = _tracker(scene, pose_fit="triangulation").process(int(scene.left_stamps_ns[0]), left,
                                                          blank)
    assert r.counters.fiducials_left_only == 8 and r.counters.fiducials_right == 0
    for b in r.bodies:
        assert not b.tracked and b.R_world_body is None and b.covariance is None
        assert "markers seen in one camera only" in b.reason and "(left)" in b.reason
        assert b.kinematics is None
    # The reprojection fit (default) uses them: a pose from the left image alone, its
    # covariance telling how much less certain depth is than with both cameras.
    one = _tracker(scene).process(int(scene.left_stamps_ns[0]), left, blank)
    both = _tracker(scene).process(int(scene.left_stamps_ns[0]), left, right)
    for k, (b, s) in enumerate(zip(one.bodies, both.bodies, strict=True)):
        assert b.tracked and s.tracked
        assert np.max(b.position_sigma_m) > 1.5 * np.max(s.position_sigma_m)
        e = b.t_world_body - scene.state(0, k).position
        assert e @ np.linalg.solve(b.covariance[:3, :3], e) < 16.0  # within 4 sigma


def test_body_with_one_visible_marker_is_lost_with_reason(aruco_frames) -> None:
    scene, frames = aruco_frames
    from calib_ros.tracking.bodies import FiducialMarker

    # Ids 40 and 41 are not in the scene: only marker 0 of this body is visible.
    body = make_fiducial_body("sparse", [FiducialMarker(0, np.zeros(3)),
                                         FiducialMarker(40, np.array([0.06, 0.0, 0.0])),
                                         FiducialMarker(41, np.array([0.0, 0.06, 0.0]))],
                              dictionary="DICT_4X4_50", marker_size_m=0.045)
    r = _tracker(scene, [body, scene.bodies[1]], pose_fit="triangulation").process(
        int(scene.left_stamps_ns[0]), *frames[0])
    assert r.bodies[0].status == "lost"
    assert "1 of 3 points seen in both cameras (3 needed)" in r.bodies[0].reason
    assert r.bodies[1].tracked  # the other body is unaffected
    # The reprojection fit poses it from the 4 corners of its one marker in both images:
    # the pose of marker 0 (this body's origin).
    r = _tracker(scene, [body, scene.bodies[1]]).process(int(scene.left_stamps_ns[0]),
                                                         *frames[0])
    pend, m0 = scene.bodies[0], scene.bodies[0].markers[0]
    st = scene.state(0, 0)
    truth = st.R @ (m0.position - pend.origin_offset_m) + st.position
    b = r.bodies[0]
    assert b.tracked and r.bodies[1].tracked
    e = b.t_world_body - truth
    assert e @ np.linalg.solve(b.covariance[:3, :3], e) < 16.0  # within 4 sigma


def test_wrong_body_model_is_lost_not_a_confident_wrong_pose(aruco_frames) -> None:
    scene, frames = aruco_frames
    from calib_ros.tracking.bodies import FiducialMarker

    good = scene.bodies[0]
    scaled = make_fiducial_body(  # the model 25 % too large: no rigid motion fits it
        good.name, [FiducialMarker(m.marker_id, 1.25 * m.position, m.R_body_marker)
                    for m in good.markers], dictionary=good.dictionary,
        marker_size_m=good.marker_size_m)
    tracker = _tracker(scene, [scaled, scene.bodies[1]], sigma_px=0.1)
    for i, f in enumerate(frames):
        r = tracker.process(int(scene.left_stamps_ns[i]), *f)
        b = r.bodies[0]
        assert b.status == "lost" and "inconsistent" in b.reason, b.reason
        assert r.bodies[1].tracked


def test_storm_of_empty_images_loses_everything_then_reacquires(aruco_frames) -> None:
    scene, frames = aruco_frames
    tracker = _tracker(scene)
    rng = np.random.default_rng(1)
    t0 = int(scene.left_stamps_ns[0])
    period = int(1e9 / 30)
    storm = [np.zeros((480, 640), np.uint8), np.full((480, 640), 255, np.uint8),
             rng.integers(0, 256, (480, 640)).astype(np.uint8)] * 4
    for i, img in enumerate(storm):
        r = tracker.process(t0 + i * period, img, img)
        assert r.n_tracked == 0 and len(r.points) == 0
        assert all(b.reason and b.kinematics is None for b in r.bodies)
    r = tracker.process(t0 + 20 * period, *frames[0])  # automatic reacquisition
    assert r.n_tracked == 2
    assert all(b.kinematics is None for b in r.bodies)  # one pose: no derivatives yet


def test_dot_tracker_survives_noise_storm(dots_scene) -> None:
    scene, _ = dots_scene
    tracker = _tracker(scene)
    rng = np.random.default_rng(2)
    for i in range(4):
        img = rng.integers(0, 256, (480, 640)).astype(np.uint8)
        r = tracker.process(int(scene.left_stamps_ns[i]), img, img)
        assert r.n_tracked == 0


def test_image_size_not_matching_calibration_is_an_input_error(aruco_frames) -> None:
    scene, _ = aruco_frames
    img = np.zeros((720, 1280), np.uint8)
    with pytest.raises(InputError, match=r"left image is 1280x720 but the calibration is for "
                                         r"640x480"):
        _tracker(scene).process(0, img, img)


def test_ambiguous_dot_body_is_refused(dots_scene) -> None:
    scene, _ = dots_scene
    from calib_ros.tracking.bodies import make_dot_body

    square = make_dot_body("square", np.array([[0, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0],
                                               [0, 0.1, 0.0]]))
    with pytest.raises(InputError, match="cannot be told apart"):
        _tracker(scene, [square])


def test_dot_covariance_is_honest(dots_scene) -> None:
    """Dot bodies' position NEES near 3 from the first frame on (METHODS.md section 7a):
    the pooled, trimmed noise estimate with the dot floor and the centroids moved to the
    disc centres' images (eq. 3f; the running mean from a 0.3 px start gave NEES 0.4-0.5
    on this scene). Over 64 frames: with independent frames an exactly right covariance
    has under 90 % inside in 4 % of scenes, against 19 % over 16 frames."""
    scene, frames = dots_scene
    tracker = _tracker(scene)
    results = [tracker.process(int(scene.left_stamps_ns[i]), *f) for i, f in enumerate(frames)]
    for k in range(len(scene.bodies)):
        nees = []
        for i, r in enumerate(results):
            b = r.bodies[k]
            assert b.tracked
            e = b.t_world_body - scene.state(i, k).position
            nees.append(float(e @ np.linalg.solve(b.covariance[:3, :3], e)))
        assert 2.0 < np.mean(nees) < 4.5, (k, nees)
        assert np.mean(np.array(nees) <= 7.8147) >= 0.9, (k, nees)  # chi2(3) 95 %


def test_point_screen_uses_each_bodys_own_floor(dots_scene) -> None:
    """The point screen (2 rms^2 <= k^2 (sigma^2 + b^2), METHODS.md eq. 3d) takes b of the
    point's own body: a dot moved 0.5 px across the epipolar line in one image is refused
    with or without an ArUco body observed by its corners (b = 0.2 px) in the tracker (with
    the largest floor over the bodies it passed: 9 (sigma^2 + 0.2^2) > 0.5^2 / 2)."""
    import cv2

    from calib_ros.tracking.markers import detect_dots

    scene, frames = dots_scene
    plate = tracking_scene(markers="aruco", n_frames=1, n_bodies=1).bodies[0]
    plate = make_fiducial_body("plate", plate.markers, dictionary=plate.dictionary,
                               marker_size_m=plate.marker_size_m, point_mode="corners")
    left, right = frames[4]
    # one right-image dot moved 0.5 px down (sub-pixel, by resampling a patch around it)
    x, y = np.rint(detect_dots(right).centers[0]).astype(int)
    moved = right.copy()
    patch = np.ascontiguousarray(right[y - 12:y + 13, x - 12:x + 13])
    shift = np.float32([[1, 0, 0], [0, 1, 0.5]])
    moved[y - 8:y + 9, x - 8:x + 9] = cv2.warpAffine(
        patch, shift, patch.shape[::-1], flags=cv2.INTER_CUBIC,
        borderMode=cv2.BORDER_REFLECT)[4:21, 4:21]
    for bodies in (scene.bodies, (*scene.bodies, plate)):
        tracker = _tracker(scene, bodies)
        for i in range(4):
            tracker.process(int(scene.left_stamps_ns[i]), *frames[i])
        clean = tracker.process(int(scene.left_stamps_ns[4]), left, right)
        assert np.count_nonzero(clean.point_body >= 0) == 8
        # the moved dot screened out before the cloud (not only a rigid-fit outlier)
        r = tracker.process(int(scene.left_stamps_ns[4]) + 1, left, moved)
        assert np.count_nonzero(r.point_body >= 0) == 7, len(bodies)
        assert all(b.tracked for b in r.bodies[:2])


def test_point_screen_follows_a_bodys_raised_floor() -> None:
    """The point screen (METHODS.md eq. 3d) takes the floor a body's per-body fits raised
    (eq. 20e, as its fits do): a pair of the body's whose error passes k^2 (sigma^2 + b_k^2)
    but not the starting floor's is refused before the raise and kept after it (the screen
    took the floor once, at start-up)."""
    scene = tracking_scene(markers="aruco", n_frames=1, n_bodies=1)
    tracker = _tracker(scene, sigma_px=0.03)
    rig, body = scene.rig, tracker.bodies[0]
    X = scene.state(0, 0).position[None]
    uv_l, uv_r = rig.left.project(X), rig.right.project(X @ rig.R.T + rig.T)
    s2, b_raised = tracker._sigma2, 0.3
    sse = np.array([0.5 * tracker._k2 * (s2 + b_raised**2)])  # above the 0.05 px floor's
    assert tracker._floor_px(body, 0) == pytest.approx(0.05)
    assert tracker._triangulate(uv_l, uv_r, np.zeros(1, np.int64), sse, s2)[3] == 1
    tracker._pool_reprojection(0, 20 * (s2 + b_raised**2), 20)  # the body's fits' residuals
    assert tracker._floor_px(body, 0) == pytest.approx(b_raised)
    assert tracker._triangulate(uv_l, uv_r, np.zeros(1, np.int64), sse, s2)[3] == 0


def test_pixel_noise_ignores_ghost_pairs_and_forgets_its_start() -> None:
    """PixelNoise (eq. 3c): 20 % of pairs joining two different dots (errors up to 2 px)
    do not raise the estimate, and the 0.3 px start does not linger beside the data."""
    rng = np.random.default_rng(5)
    sigma = 0.03
    noise = PixelNoise(0.3**2, 9.0)
    for _ in range(5):
        sse = np.concatenate([sigma**2 * rng.chisquare(1, 40), rng.uniform(0, 4.0, 10)])
        s2 = noise.update(sse)
    assert abs(np.sqrt(s2) / sigma - 1) < 0.1
    first = PixelNoise(0.3**2, 9.0).update(sigma**2 * rng.chisquare(1, 40))
    assert abs(np.sqrt(first) / sigma - 1) < 0.25  # one frame: the start is gone
    few = PixelNoise(0.3**2, 9.0).update(np.array([sigma**2]))  # 1 point: the start holds
    assert few == 0.3**2


def test_pixel_noise_pool_is_unbiased_for_any_frame_size() -> None:
    """The pool keeps the last 400 errors whatever their size: frames of 150 or 600
    points (a partly overwritten frame, a frame larger than the pool) give the variance
    within 5 % (a frame pooled in sorted order kept its largest errors: +28 % / +103 %)."""
    rng = np.random.default_rng(11)
    for n in (150, 600):
        est = []
        for _ in range(40):
            noise = PixelNoise(1.0, 9.0)
            for _ in range(6):
                s2 = noise.update(rng.chisquare(1, n))
            est.append(s2)
        assert abs(np.median(est) - 1.0) < 0.05, (n, np.median(est))


def test_noise_median_is_numpys() -> None:
    """The pixel-noise estimate's median (a sort) is np.median's value, NaN included."""
    rng = np.random.default_rng(31)
    for n in range(1, 30):
        v = rng.gamma(1.0, 0.1, n)
        assert _median_kernel(v) == float(np.median(v))
    assert np.isnan(_median_kernel(np.array([0.1, np.nan, 0.2])))
