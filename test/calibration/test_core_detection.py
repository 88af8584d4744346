"""Detection on supersampled synthetic renders with exact ground truth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from calib_ros.calibration import detection as det
from calib_ros.core.errors import InputError
from calib_ros.core.targets import CharucoPattern, Face, Target, charuco, chessboard

K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
SIZE = (640, 480)


def render(pattern, R, t, *, base=None, blur=0.8, noise=2.0, seed=0, ss=4):
    """Homography warp of ``pattern.sample`` with ss x ss supersampling; returns (img, truth)."""
    w, h = SIZE
    H = K @ np.column_stack([R[:, 0], R[:, 1], t])
    Hinv = np.linalg.inv(H)
    a0, a1, b0, b1 = pattern.bounds
    box = np.array([[a0, b0, 1], [a1, b0, 1], [a1, b1, 1], [a0, b1, 1]]) @ H.T
    box = box[:, :2] / box[:, 2:]
    x0, y0 = np.clip(np.floor(box.min(axis=0)).astype(int) - 1, 0, [w, h])
    x1, y1 = np.clip(np.ceil(box.max(axis=0)).astype(int) + 2, 0, [w, h])
    refl = np.full((h, w), 0.55) if base is None else base.copy()
    off = (np.arange(ss) + 0.5) / ss - 0.5
    us = (np.arange(x0, x1)[:, None] + off).ravel()
    vs = (np.arange(y0, y1)[:, None] + off).ravel()
    U, V = np.meshgrid(us, vs)
    q = Hinv @ np.stack([U.ravel(), V.ravel(), np.ones(U.size)])
    a, b = q[0] / q[2], q[1] / q[2]
    inside = (a >= a0) & (a <= a1) & (b >= b0) & (b <= b1)
    val = np.where(inside, pattern.sample(a, b), np.nan).reshape(len(vs), len(us))
    blk = val.reshape(y1 - y0, ss, x1 - x0, ss)
    cover = np.isfinite(blk).mean(axis=(1, 3))
    mean = np.nan_to_num(blk).sum(axis=(1, 3)) / ss**2
    refl[y0:y1, x0:x1] = mean + (1 - cover) * refl[y0:y1, x0:x1]
    p = pattern.points_2d
    uv = np.column_stack([p, np.ones(len(p))]) @ H.T
    return refl, uv[:, :2] / uv[:, 2:]


def to_image(refl, *, blur=0.8, noise=2.0, seed=0) -> NDArray[np.uint8]:
    img = 30.0 + 190.0 * refl
    if blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur)
    img = img + np.random.default_rng(seed).normal(0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def pose(pattern, distance, *, tilt_deg=0.0, axis=(0.0, 1.0, 0.0), roll_deg=0.0,
         offset=(0.0, 0.0)):
    """Board centre at (offset, distance) in the camera, tilted about ``axis``, rolled in-plane."""
    R = (Rotation.from_rotvec(np.deg2rad(tilt_deg) * np.asarray(axis))
         * Rotation.from_euler("z", roll_deg, degrees=True)).as_matrix()
    centre = np.array([(pattern.cols - 1) / 2, (pattern.rows - 1) / 2, 0]) * pattern.square
    if isinstance(pattern, CharucoPattern):
        centre = centre + np.array([pattern.square, pattern.square, 0])
    t = np.array([offset[0], offset[1], distance]) - R @ centre
    return R, t


def shot(pattern, distance, *, blur=0.8, noise=2.0, seed=0, **kw):
    R, t = pose(pattern, distance, **kw)
    refl, truth = render(pattern, R, t)
    return to_image(refl, blur=blur, noise=noise, seed=seed), truth


def rms(a, b) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


BOARD = chessboard(9, 6, 0.03)
PAT = BOARD.faces[0].pattern


@pytest.mark.parametrize("method", ["classic", "sb", "auto"])
def test_chessboard_corners_are_subpixel_accurate(method):
    img, truth = shot(PAT, 0.6, tilt_deg=30, roll_deg=10, seed=1)
    d = det.detect(img, BOARD, options=det.DetectorOptions(method=method), stamp_ns=7)
    assert d is not None
    assert d.point_ids.tolist() == list(range(54))
    assert d.image_size == SIZE and d.stamp_ns == 7
    assert rms(d.image_points, truth) < 0.08
    assert np.max(np.linalg.norm(d.image_points - truth, axis=1)) < 0.25


@pytest.mark.parametrize("method", ["classic", "sb"])
@pytest.mark.parametrize("roll", [0.0, 180.0, 170.0, -15.0])
def test_canonical_order_maps_ids_to_physical_corners_when_upside_down(method, roll):
    img, truth = shot(PAT, 0.7, tilt_deg=20, axis=(1, 0, 0), roll_deg=roll, seed=2)
    d = det.detect(img, BOARD, options=det.DetectorOptions(method=method))
    assert d is not None
    # truth[i] is the projection of physical corner i: every id must land on it
    assert np.max(np.linalg.norm(d.image_points - truth[d.point_ids], axis=1)) < 0.3


def test_left_and_right_images_agree_on_corner_ids():
    R, t = pose(PAT, 0.8, tilt_deg=25, roll_deg=178)
    baseline = np.array([-0.12, 0.0, 0.0])  # right camera 12 cm to the right of the left
    refl_l, truth_l = render(PAT, R, t)
    refl_r, truth_r = render(PAT, R, t + baseline)
    dl = det.detect(to_image(refl_l, seed=3), BOARD)
    dr = det.detect(to_image(refl_r, seed=4), BOARD)
    assert dl is not None and dr is not None
    assert np.array_equal(dl.point_ids, dr.point_ids)
    assert rms(dl.image_points, truth_l) < 0.1
    assert rms(dr.image_points, truth_r) < 0.1


def test_even_board_uses_the_geometric_rule_consistently():
    board = chessboard(8, 6, 0.03)
    p = board.faces[0].pattern
    for roll in (0.0, 180.0):
        img, truth = shot(p, 0.7, roll_deg=roll, seed=5)
        d = det.detect(img, board)
        assert d is not None
        first = d.image_points[0]
        assert first.sum() < d.image_points[-1].sum()  # corner 0 nearest the top-left
        expected = truth if roll == 0.0 else truth[::-1]
        assert rms(d.image_points, expected) < 0.1


def test_charuco_partial_view_has_correct_ids():
    target = charuco(7, 5, 0.04, marker=0.03, dictionary="DICT_5X5_100")
    pattern = target.faces[0].pattern
    # board shifted so its right part leaves the image
    img, truth = shot(pattern, 0.55, tilt_deg=15, offset=(0.16, 0.0), seed=6)
    d = det.detect(img, target)
    assert d is not None
    visible = (truth[:, 0] > 3) & (truth[:, 0] < SIZE[0] - 4)
    assert 6 <= len(d) < len(truth)
    assert set(d.point_ids.tolist()) <= set(np.flatnonzero(visible).tolist())
    assert len(d) >= 0.7 * visible.sum()
    assert np.max(np.linalg.norm(d.image_points - truth[d.point_ids], axis=1)) < 0.3


def test_multi_face_charuco_target_concatenates_faces_with_id_offsets():
    p1 = CharucoPattern(4, 3, 0.04, 0.03, "DICT_5X5_100", first_marker_id=0)
    p2 = CharucoPattern(4, 3, 0.04, 0.03, "DICT_5X5_100", first_marker_id=p1.n_markers)
    n1 = len(p1.points_2d)
    target = Target("pair", (Face(p1), Face(p2, t_target_face=np.array([0.28, 0.0, 0.0]),
                                           name="right", id_offset=n1)))
    R, t = pose(p1, 0.6, tilt_deg=10, offset=(-0.14, 0.0))
    refl, truth1 = render(p1, R, t)
    refl, truth2 = render(p2, R, t + R @ np.array([0.28, 0.0, 0.0]), base=refl)
    d = det.detect(to_image(refl, seed=7), target)
    assert d is not None
    truth = np.concatenate([truth1, truth2])
    assert (d.point_ids < n1).sum() >= 6 and (d.point_ids >= n1).sum() >= 6
    assert np.max(np.linalg.norm(d.image_points - truth[d.point_ids], axis=1)) < 0.3


def test_no_board_returns_none():
    rng = np.random.default_rng(8)
    img = cv2.GaussianBlur(rng.integers(0, 256, (480, 640)).astype(np.uint8), (0, 0), 2)
    assert det.detect(img, BOARD) is None
    assert det.detect(img, charuco(7, 5, 0.04)) is None


def test_bgr_input_is_accepted():
    img, truth = shot(PAT, 0.6, seed=9)
    d = det.detect(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), BOARD)
    assert d is not None and rms(d.image_points, truth) < 0.1


@pytest.mark.parametrize(("image", "match"), [
    (np.zeros((48, 64), np.float32), "dtype must be uint8"),
    (np.zeros((4, 48, 64), np.uint8), "is not \\(H, W\\)"),
    (np.zeros((0, 64), np.uint8), "too small"),
    ([[0, 1], [2, 3]], "numpy array"),
])
def test_bad_arrays_raise_input_error(image, match):
    with pytest.raises(InputError, match=match):
        det.detect(image, BOARD)


def test_square_chessboard_is_rejected():
    with pytest.raises(InputError, match="ambiguous by 90 degrees"):
        det.detect(np.zeros((480, 640), np.uint8), chessboard(7, 7, 0.03))


def test_bad_options_raise():
    with pytest.raises(InputError, match="unknown detector method"):
        det.DetectorOptions(method="fast")
    with pytest.raises(InputError, match="subpix_window"):
        det.DetectorOptions(subpix_window=0)
    with pytest.raises(InputError, match="coarse_scale"):
        det.DetectorOptions(coarse_scale=2.0)


def test_coarse_search_refines_at_full_resolution():
    img, truth = shot(PAT, 0.5, tilt_deg=35, seed=10)
    d = det.detect(img, BOARD, options=det.DetectorOptions(coarse_scale=0.5))
    assert d is not None
    assert rms(d.image_points, truth) < 0.1


def test_sharpness_is_lower_for_blurred_renders():
    R, t = pose(PAT, 0.6, tilt_deg=20)
    refl, truth = render(PAT, R, t)
    sharp = det.sharpness(to_image(refl, blur=0.7, seed=11), truth)
    soft = det.sharpness(to_image(refl, blur=2.0, seed=11), truth)
    blurred = det.sharpness(to_image(refl, blur=4.0, seed=11), truth)
    assert sharp > 0.3
    assert 0.12 < soft < 0.25  # about 1 / (sqrt(2 pi) sigma) = 0.20
    assert blurred < 0.6 * soft


def test_sharpness_percentiles_from_the_histogram_are_numpys_bit_for_bit():
    """The histogram percentiles equal np.percentile of the float32 region (and its Sobel)."""
    rng = np.random.default_rng(3)
    for k in range(300):
        h, w = (int(v) for v in rng.integers(3, 300, 2))
        values = [rng.integers(0, 256, (h, w)), rng.integers(100, 103, (h, w)),
                  rng.random((h, w)) ** 3 * 255][k % 3]
        frame = np.zeros((h + 4, w + 6), np.uint8)
        frame[2:2 + h, 3:3 + w] = values
        roi = frame[2:2 + h, 3:3 + w]  # a strided view, as in sharpness
        ref = np.percentile(roi.astype(np.float32), [5, 95])
        assert det._percentiles_u8(roi, (5, 95)).tobytes() == ref.tobytes()
        for dx, dy in ((1, 0), (0, 1)):
            assert (cv2.Sobel(roi, cv2.CV_32F, dx, dy, ksize=3, scale=0.125).tobytes()
                    == cv2.Sobel(roi.astype(np.float32), cv2.CV_32F, dx, dy, ksize=3,
                                 scale=0.125).tobytes())


def test_cross_ratio_error_matches_the_four_point_formula():
    """grid_cross_ratio_error is (AC BD) / (BC AD) - 4/3 over every run, bit for bit."""
    rng = np.random.default_rng(4)
    for _ in range(200):
        rows, cols = (int(v) for v in rng.integers(1, 10, 2))
        u, v = np.meshgrid(np.arange(cols), np.arange(rows))
        grid = np.stack([u, v], -1) * rng.uniform(3, 60) + rng.normal(0, 0.3, (rows, cols, 2))
        worst = 0.0
        for g in (grid, grid.swapaxes(0, 1)):
            for r in range(g.shape[0]):
                for c in range(g.shape[1] - 3):
                    a, b, cc, d = g[r, c:c + 4]
                    n = np.linalg.norm
                    cr = n(a - cc) * n(b - d) / (n(b - cc) * n(a - d))
                    worst = max(worst, float(abs(cr - 4.0 / 3.0)))
        assert det.grid_cross_ratio_error(grid) == worst


def bench_pose(distance, tilt_deg, rng):
    """bench/bench_subpix_window.py's board_pose: random tilt axis and roll."""
    ax = rng.normal(size=2)
    ax = np.array([ax[0], ax[1], 0.0]) / np.linalg.norm(ax)
    R = Rotation.from_rotvec(np.deg2rad(tilt_deg) * ax).as_matrix()
    R = R @ Rotation.from_euler("z", rng.uniform(-20, 20), degrees=True).as_matrix()
    centre = np.array([(PAT.cols - 1) * PAT.square / 2, (PAT.rows - 1) * PAT.square / 2, 0.0])
    shift = rng.normal(0, 0.02 * distance, 3) * np.array([1, 1, 0])
    return R, np.array([0.0, 0.0, distance]) + shift - R @ centre


def test_adaptive_window_beats_ros_half_spacing_rule():
    """The bench's soft condition (PSF 1.5 px) at its two nearest distances (27, 45 px squares).

    Same initial corners, only the window differs; the bench's table for these bins:
    ROS 0.290 / 0.439 px RMS, adaptive 0.038 / 0.041 px.
    """
    err_ad, err_ros = [], []
    rng = np.random.default_rng(0)
    for dist in (0.55, 0.33):
        for tilt in (0.0, 20.0, 40.0, 50.0, 60.0):
            R, t = bench_pose(dist, tilt, rng)
            refl, truth = render(PAT, R, t)
            img = to_image(refl, blur=1.5, noise=2.0, seed=int(rng.integers(1 << 30)))
            flags = det._cv_flags(det.DetectorOptions()).classic
            found, c0 = cv2.findChessboardCorners(img, (9, 6), flags=flags)
            if not found:
                continue
            c0 = c0.reshape(-1, 2).astype(float)
            if np.linalg.norm(c0[0] - truth[0]) > np.linalg.norm(c0[0] - truth[-1]):
                c0 = c0[::-1]
            grid = c0.reshape(6, 9, 2)
            spacing = det._grid_spacing(grid).ravel()
            ad = det.refine_corners(img, c0, det.adaptive_half_window(spacing))
            ros = det.refine_corners(img, c0, det.ros_half_window(grid))
            err_ad.append(np.sum((ad - truth) ** 2, axis=1))
            err_ros.append(np.sum((ros - truth) ** 2, axis=1))
    assert len(err_ad) >= 8
    rms_ad = np.sqrt(np.mean(np.concatenate(err_ad)))
    rms_ros = np.sqrt(np.mean(np.concatenate(err_ros)))
    assert rms_ad < 0.06
    assert rms_ad < 0.5 * rms_ros


def test_thorough_search_finds_dark_low_contrast_jpeg_boards_fast_check_rejects() -> None:
    """A render imitating the real failure of FAST_CHECK (test_real_stereo_usb.py's
    leftPic17): dark (exposure 0.5), low contrast (paper white 0.5), vignetting, blur,
    noise and JPEG quality 60. The classic detector with FAST_CHECK rejects most such
    boards, without it finds them; the thorough search does so, at the true corners."""
    from calib_ros.core.camera import CameraModel
    from calib_ros.synth.render import RenderOptions, render_view, visible_corners

    cam = CameraModel((640, 480), np.array([[390.0, 0, 320], [0, 390.0, 240], [0, 0, 1]]),
                      np.zeros(5))
    board = chessboard(8, 11, 0.012)
    opts = RenderOptions(exposure=0.5, white_level=0.5, noise_sigma=2.0, blur_sigma_px=1.0,
                         vignetting=0.3, supersample=2)
    rng = np.random.default_rng(0)
    fast = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    rejected = found_fast = found = 0
    for _ in range(6):
        R = Rotation.from_euler("xyz", [*rng.uniform(-40, 40, 2), rng.uniform(-30, 30)],
                                degrees=True).as_matrix()
        t = (np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03),
                       rng.uniform(0.22, 0.35)]) - R @ board.object_points.mean(axis=0))
        _, buf = cv2.imencode(".jpg", render_view(cam, board, R, t, options=opts, rng=rng),
                              [cv2.IMWRITE_JPEG_QUALITY, 60])
        img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
        rejected += not cv2.findChessboardCorners(img, (8, 11), flags=fast)[0]
        found_fast += det.detect(img, board, options=det.DetectorOptions(method="classic")) \
            is not None
        d = det.detect(img, board, options=det.DetectorOptions(method="classic", thorough=True))
        if d is not None:
            found += 1
            truth = visible_corners(cam, board, R, t)
            ref = dict(zip(truth.ids.tolist(), truth.uv, strict=True))
            err = d.image_points - np.array([ref[int(i)] for i in d.point_ids])
            assert np.sqrt(np.mean(np.sum(err**2, axis=1))) < 0.3
    assert rejected >= 4 and found_fast == 6 - rejected
    assert found == 6
