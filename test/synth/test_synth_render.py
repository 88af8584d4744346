"""The synthetic renderer: exact truth corners, detectable images, determinism, sequences."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import InputError
from calib_ros.core.rotation import rotvec_to_matrix
from calib_ros.core.targets import charuco, chessboard
from calib_ros.io.truth import read_truth, truth_from_mapping, truth_to_mapping, write_truth
from calib_ros.synth.render import RenderOptions, render_radiance, render_view, visible_corners
from calib_ros.synth.rig import default_rig, rig_from_config
from calib_ros.synth.scenes import calibration_scene, scene_from_truth, trihedral
from calib_ros.synth.trajectory import make_sequence

RIG = default_rig()
BOARD = chessboard(9, 6, 0.03)
CLEAN = RenderOptions()

# (rotation vector rad, translation m) of the board in the left camera: fronto, tilted about
# x, about y, about both with roll, rolled by 170 degrees.
POSES = [((0.0, 0.0, 0.0), (-0.12, -0.075, 0.5)),
         ((0.6, 0.0, 0.1), (-0.12, -0.08, 0.55)),
         ((0.0, -0.7, 0.2), (-0.1, -0.1, 0.6)),
         ((0.4, 0.5, -0.3), (-0.15, -0.05, 0.7)),
         ((0.0, 0.0, 2.97), (0.13, 0.07, 0.6))]


def _pose(i: int) -> tuple[np.ndarray, np.ndarray]:
    rv, t = POSES[i]
    return rotvec_to_matrix(np.array(rv)), np.array(t)


@pytest.mark.parametrize("model, D", [
    ("plumb_bob", [-0.252, 0.104, 0.00045, -0.00062, 0.0]),
    ("rational_polynomial", [0.3, -0.1, 0.001, -0.0005, 0.02, 0.6, -0.05, 0.04]),
])
def test_truth_corners_agree_with_opencv_projection(model: str, D: list[float]) -> None:
    cam = CameraModel((640, 480), RIG.left.K, D, model)
    for i in range(len(POSES)):
        R, t = _pose(i)
        vc = visible_corners(cam, BOARD, R, t)
        assert len(vc.ids) == 54
        ref, _ = cv2.projectPoints(BOARD.points_for_ids(vc.ids), cv2.Rodrigues(R)[0], t,
                                   cam.K, cam.D)
        assert np.abs(ref.reshape(-1, 2) - vc.uv).max() < 0.01


def test_rendered_board_centroid_is_sub_hundredth_pixel_exact() -> None:
    # Independent of any corner detector: under a distortion-free fronto-parallel view the
    # projection is a similarity, so the darkness centroid of the printed black squares must
    # be the projection of their area centroid (box-filtered anti-aliasing keeps first moments).
    # Measured: supersample 6 < 0.004 px on these poses; the default 3 gives < 0.005 px except
    # at commensurate geometry (36 px squares at slope 1/5, the third pose: 0.033 px) where
    # the fixed sample pattern's coverage errors stop averaging out.
    opts = RenderOptions(supersample=6)
    cam = CameraModel((640, 480), [[600, 0, 320.3], [0, 600, 239.6], [0, 0, 1]])
    s = 0.03
    centres = np.array([((i + 0.5) * s, (j + 0.5) * s, 0.0) for i in range(-1, 9)
                        for j in range(-1, 6) if (i + j) % 2 == 0])
    U, V = np.meshgrid(np.arange(640), np.arange(480))
    for roll, t in [(0.0, (-0.11, -0.07, 0.55)), (0.3, (-0.1013, -0.0717, 0.6)),
                    (-0.2, (-0.1171, -0.0642, 0.5))]:
        R = rotvec_to_matrix(np.array([0.0, 0.0, roll]))
        L = render_radiance(cam, BOARD, R, np.array(t), options=opts)
        dark = (CLEAN.white_level - L) / (CLEAN.white_level - CLEAN.black_level)
        a0, a1, b0, b1 = BOARD.faces[0].pattern.bounds
        m = 0.5 * s  # inside the white margin, away from the background
        poly = cam.project_world(R, np.array(t), np.array(
            [[a0 + m, b0 + m, 0], [a1 - m, b0 + m, 0], [a1 - m, b1 - m, 0], [a0 + m, b1 - m, 0]]))
        mask = np.zeros((480, 640), np.uint8)
        cv2.fillConvexPoly(mask, np.round(poly * 16).astype(np.int32), 1, shift=4)
        w = dark * mask
        centroid = np.array([(w * U).sum(), (w * V).sum()]) / w.sum()
        expected = cam.project_world(R, np.array(t), centres).mean(axis=0)
        assert np.abs(centroid - expected).max() < 0.01


def test_clean_chessboard_is_found_by_opencv_within_a_fraction_of_a_pixel() -> None:
    # Measured with cornerSubPix (5, 5) on these poses: median 0.05-0.09 px, max 0.18 px; the
    # residual is the detector's own bias on sharp edges (the centroid test above shows the
    # render is exact to < 0.01 px).
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
    for i in range(len(POSES)):
        R, t = _pose(i)
        for cam, (Rc, tc) in ((RIG.left, (R, t)), (RIG.right, RIG.right_pose(R, t))):
            img = render_view(cam, BOARD, Rc, tc, options=CLEAN)
            vc = visible_corners(cam, BOARD, Rc, tc)
            found, corners = cv2.findChessboardCorners(img, (9, 6))
            assert found, f"pose {i}: board not found"
            corners = cv2.cornerSubPix(img, corners.reshape(-1, 1, 2).astype(np.float32),
                                       (5, 5), (-1, -1), crit).reshape(-1, 2)
            # OpenCV may start at either end of the board: compare with the nearest truth.
            d = np.linalg.norm(corners[:, None] - vc.uv[None], axis=2).min(axis=1)
            assert len(vc.ids) == 54
            assert np.median(d) < 0.1, f"pose {i}: median {np.median(d):.3f} px"
            assert d.max() < 0.25, f"pose {i}: max {d.max():.3f} px"


def test_charuco_render_is_detected_with_the_truth_ids() -> None:
    board = charuco(8, 5, 0.04)
    pattern = board.faces[0].pattern
    detector = cv2.aruco.CharucoDetector(pattern.cv_board)
    R = rotvec_to_matrix(np.array([0.35, -0.3, 0.1]))
    t = np.array([-0.17, -0.1, 0.75])
    img = render_view(RIG.left, board, R, t, options=RenderOptions.camera_like(),
                      rng=np.random.default_rng(3))
    corners, ids, _, _ = detector.detectBoard(img)
    vc = visible_corners(RIG.left, board, R, t)
    assert ids is not None and len(ids) == len(vc.ids) == 40
    ids = ids.ravel()
    np.testing.assert_array_equal(np.sort(ids), vc.ids)
    truth = dict(zip(vc.ids.tolist(), vc.uv, strict=True))
    err = np.linalg.norm(corners.reshape(-1, 2) - np.array([truth[i] for i in ids]), axis=1)
    assert np.median(err) < 0.2


def test_same_seed_same_pixels_other_seed_other_noise() -> None:
    opts = RenderOptions.camera_like()
    R, t = _pose(1)
    a = render_view(RIG.left, BOARD, R, t, options=opts, rng=np.random.default_rng(7))
    b = render_view(RIG.left, BOARD, R, t, options=opts, rng=np.random.default_rng(7))
    c = render_view(RIG.left, BOARD, R, t, options=opts, rng=np.random.default_rng(8))
    np.testing.assert_array_equal(a, b)
    assert np.mean(a != c) > 0.3
    # bgr8 is (H, W, 3) with independent noise per channel
    bgr = render_view(RIG.left, BOARD, R, t, options=RenderOptions.camera_like(encoding="bgr8"),
                      rng=np.random.default_rng(7))
    assert bgr.shape == (480, 640, 3) and bgr.dtype == np.uint8
    assert np.mean(bgr[..., 0] != bgr[..., 1]) > 0.3


def test_noise_without_rng_is_refused() -> None:
    with pytest.raises(InputError, match="rng"):
        render_view(RIG.left, BOARD, *_pose(0), options=RenderOptions(noise_sigma=1.0))
    with pytest.raises(InputError, match="encoding"):
        RenderOptions(encoding="rgb16")


def test_scene_frames_are_deterministic_and_seeds_differ() -> None:
    opts = RenderOptions.camera_like()
    s1 = calibration_scene(RIG, BOARD, n_frames=3, seed=5, options=opts)
    s2 = calibration_scene(RIG, BOARD, n_frames=3, seed=5, options=opts)
    s3 = calibration_scene(RIG, BOARD, n_frames=3, seed=6, options=opts)
    for i in range(3):
        np.testing.assert_array_equal(s1.render_frame(i)[1], s2.render_frame(i)[1])
    assert np.mean(s1.render_frame(2)[0] != s3.render_frame(2)[0]) > 0.3
    # re-rendering from the truth round trip gives the same pixels
    again = scene_from_truth(truth_from_mapping(truth_to_mapping(s1.truth())))
    np.testing.assert_array_equal(again.render_frame(1)[0], s1.render_frame(1)[0])


def test_fronto_sequence_has_no_tilt() -> None:
    traj = make_sequence("fronto", RIG, BOARD, 20)
    for i in range(len(traj)):
        R, t = traj.pose(i)
        normal = R[:, 2]
        assert np.degrees(np.arccos(min(1.0, normal[2]))) < 2.0
        Rr, _ = RIG.right_pose(R, t)
        assert np.degrees(np.arccos(min(1.0, Rr[2, 2]))) < 3.0


def test_corner_sequence_stays_in_the_top_left_quadrant() -> None:
    scene = calibration_scene(RIG, BOARD, sequence="corner", n_frames=20, seed=1)
    for f in scene.truth().frames:
        for side in (f.left, f.right):
            assert len(side.ids) == 54
            assert side.uv[:, 0].max() < 320 and side.uv[:, 1].max() < 240


@pytest.mark.parametrize("n_frames", [7, 40, 300])
def test_good_sequence_sweeps_the_view_with_whole_boards(n_frames: int) -> None:
    scene = calibration_scene(RIG, BOARD, n_frames=n_frames, seed=0)
    frames = scene.truth().frames
    whole = [len(f.left.ids) == 54 and len(f.right.ids) == 54 for f in frames]
    assert np.mean(whole) >= 0.9
    uv = np.concatenate([f.left.uv for f in frames])
    if n_frames >= 40:  # corners reach all four image borders' neighbourhood
        assert uv[:, 0].min() < 80 and uv[:, 0].max() > 560
        assert uv[:, 1].min() < 60 and uv[:, 1].max() > 420
    tilts = [np.degrees(np.arccos(scene.poses(i)[0][0][2, 2])) for i in range(n_frames)]
    if n_frames >= 40:
        assert max(tilts) > 35 and min(tilts) < 5
    depths = scene.trajectory.tvecs[:, 2]
    assert depths.max() / depths.min() > 1.8 if n_frames >= 40 else True


def test_trihedral_shows_three_faces_with_disjoint_ids() -> None:
    target = trihedral(4, 3, 0.04)
    ids = target.point_ids
    assert len(np.unique(ids)) == len(ids) == 36
    # camera on the diagonal of the inside octant, looking at the vertex
    eye = np.array([0.7, 0.6, 0.65])
    z = -eye / np.linalg.norm(eye)
    x = np.cross(np.array([0.0, 0.0, -1.0]), z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])  # rows: camera axes in the target frame
    t = -R @ eye
    vc = visible_corners(RIG.left, target, R, t)
    faces = set(target.face_of_point[np.searchsorted(ids, vc.ids)].tolist())
    assert faces == {0, 1, 2} and len(vc.ids) == 36
    img = render_view(RIG.left, target, R, t)
    _, mids, _ = cv2.aruco.ArucoDetector(
        target.faces[0].pattern.cv_board.getDictionary()).detectMarkers(img)
    assert mids is not None and len(set(mids.ravel().tolist())) >= 15


def test_truth_file_round_trip_is_exact_and_errors_are_clear(tmp_path: Path) -> None:
    scene = calibration_scene(RIG, BOARD, n_frames=2, seed=3, jitter_ms=4.0)
    text = write_truth(scene.truth())
    path = tmp_path / "truth.yaml"
    path.write_text(text)
    back = read_truth(path)
    assert back.frames[1].right_stamp_ns != back.frames[1].stamp_ns
    assert abs(back.frames[1].right_stamp_ns - back.frames[1].stamp_ns) <= 4_000_000
    np.testing.assert_array_equal(back.frames[1].left.uv, scene.truth().frames[1].left.uv)
    np.testing.assert_array_equal(back.left.K, RIG.left.K)
    np.testing.assert_array_equal(back.R, RIG.R)
    assert back.baseline == pytest.approx(0.12)
    # a truth file seeds a rig config
    rig = rig_from_config({"left": {"K": [600, 0, 320, 0, 600, 240, 0, 0, 1]}})
    assert rig.left.fx == 600 and rig.right.fx == RIG.right.fx
    path.write_text(text.replace("rate_hz:", "rate_hz_gone:"))
    with pytest.raises(InputError, match="rate_hz"):
        read_truth(path)
    path.write_text("left: [1, 2\n")
    with pytest.raises(InputError, match="invalid YAML"):
        read_truth(path)
    with pytest.raises(InputError, match="K must have 9"):
        rig_from_config({"left": {"K": [1, 2, 3]}})


def test_tracking_scene_placement_scales_positions_not_angles() -> None:
    from calib_ros.synth.tracking import tracking_scene

    base = tracking_scene(n_frames=3, n_bodies=2)
    near = tracking_scene(n_frames=3, n_bodies=2, distance_m=0.5)
    wide = tracking_scene(n_frames=3, n_bodies=2, distance_m=0.5, spread=2.0)
    for k in range(2):
        a, b, c = (s.state(2, k) for s in (base, near, wide))
        np.testing.assert_allclose(b.position, 0.5 * a.position, atol=1e-12)
        np.testing.assert_allclose(b.velocity, 0.5 * a.velocity, atol=1e-12)
        np.testing.assert_allclose(b.angular_velocity, a.angular_velocity, atol=1e-12)
        np.testing.assert_allclose(b.R, a.R, atol=1e-12)
        assert abs(c.position[0]) > 1.5 * abs(b.position[0])  # further off the axis
    for bad in ({"distance_m": 0.0}, {"spread": -1.0}):
        with pytest.raises(InputError, match="distance_m and spread"):
            tracking_scene(n_frames=3, **bad)


def test_jittered_sampling_keeps_one_sample_per_stratum_row_and_column() -> None:
    """RenderOptions.jitter_seed: multi-jittered samples, drawn per pixel, reproducible."""
    from calib_ros.synth.render import _sample_offsets

    S = 3
    fixed = _sample_offsets(S, 2, 3, None)
    for seed in (0, 5):
        dx, dy = _sample_offsets(S, 2, 3, seed)
        assert dx.shape == (2, S, 3, S)
        for v in range(2):
            for u in range(3):
                x, y = dx[v, :, u, :] + 0.5, dy[v, :, u, :] + 0.5  # [i, j] in the unit square
                i, j = np.meshgrid(np.arange(S), np.arange(S), indexing="ij")
                assert np.array_equal(np.floor(x * S), j) and np.array_equal(np.floor(y * S), i)
                assert sorted(np.floor(x * S * S).astype(int).ravel()) == list(range(S * S))
                assert sorted(np.floor(y * S * S).astype(int).ravel()) == list(range(S * S))
        assert not np.allclose(dx[0, :, 0, :], dx[0, :, 1, :])  # per pixel, not one pattern
        assert not np.allclose(dx, fixed[0])
    np.testing.assert_array_equal(_sample_offsets(S, 2, 3, 5)[0], _sample_offsets(S, 2, 3, 5)[0])
    cam = CameraModel((64, 48), [[80.0, 0, 31.5], [0, 80.0, 23.5], [0, 0, 1]])
    R, t = np.eye(3), np.array([-0.1, -0.07, 0.5])
    a = render_radiance(cam, BOARD, R, t, options=RenderOptions(jitter_seed=1))
    b = render_radiance(cam, BOARD, R, t, options=RenderOptions(jitter_seed=1))
    c = render_radiance(cam, BOARD, R, t, options=RenderOptions())
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert abs(float(a.mean()) - float(c.mean())) < 0.01
    with pytest.raises(InputError):
        RenderOptions(jitter_seed=-1)
