"""Offline fast paths: motion gate, detector hints, windowed bag reads, and the gate end to end.

Images are rendered with :mod:`calib_ros.synth` (supersampled, exact corner truth); the
30 Hz bag of the end-to-end tests is a board held still at three poses with fast moves
in between, so that for every frame the true corner motion is known.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation, Slerp

import calib_ros.offline as offline
from calib_ros.core import detection as det
from calib_ros.core.calibrate import calibrate_stereo
from calib_ros.core.detection import (
    MIN_COARSE_SPACING_PX,
    SB_FIRST_MAX_SPACING_PX,
    DetectionHint,
    DetectorOptions,
    corner_spacing_px,
    detect,
    detect_next,
)
from calib_ros.core.errors import BagError, InputError
from calib_ros.core.selection import apparent_motion_px, motion_thumbnail
from calib_ros.core.targets import chessboard
from calib_ros.io.bags import BagWindows, ImageRecord, RawMessage, iter_raw, write_image_bag
from calib_ros.io.truth import read_truth
from calib_ros.offline import MOTION_GATE_MAX_GAP_NS, OfflineOptions, collect_views
from calib_ros.synth.render import RenderOptions, render_view, visible_corners
from calib_ros.synth.rig import default_left_camera, default_rig
from calib_ros.synth.scenes import CalibrationScene, frame_stamps
from calib_ros.synth.trajectory import Trajectory

ROOT = Path(__file__).resolve().parent.parent
BOARD = chessboard(9, 6, 0.03)
#: The board's centre in its own frame (9 x 6 inner corners, 3 cm apart).
BOARD_CENTRE = np.array([4 * 0.03, 2.5 * 0.03, 0.0])
CAMERA = default_left_camera()  # 640 x 480


def board_pose(euler_deg: tuple[float, float, float],
               centre_cam: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) putting the board's centre at ``centre_cam`` (m), tilted by xyz Euler angles."""
    R = Rotation.from_euler("xyz", euler_deg, degrees=True).as_matrix()
    return R, np.asarray(centre_cam, float) - R @ BOARD_CENTRE


@dataclass(frozen=True)
class Rendered:
    """A rendered image of the board and the exact projections of its corners."""

    image: NDArray[np.uint8]
    ids: NDArray[np.int64]
    uv: NDArray[np.float64]


def render_board(euler_deg: tuple[float, float, float], centre_cam: tuple[float, float, float],
                 *, noise: float = 0.0, seed: int = 0) -> Rendered:
    """Left-camera render (3 x 3 supersampling, slight defocus) with its corner truth."""
    R, t = board_pose(euler_deg, centre_cam)
    image = render_view(CAMERA, BOARD, R, t,
                        options=RenderOptions(blur_sigma_px=0.6, noise_sigma=noise),
                        rng=np.random.default_rng(seed))
    vis = visible_corners(CAMERA, BOARD, R, t)
    return Rendered(image, vis.ids, vis.uv)


@pytest.fixture(scope="module")
def near_board() -> Rendered:
    """A tilted board filling much of the image: squares of about 32 px."""
    return render_board((15.0, -20.0, 5.0), (0.0, 0.0, 0.55))


@pytest.fixture(scope="module")
def far_board() -> Rendered:
    """A board far away: squares of about 13 px, too small for a half-resolution search."""
    return render_board((10.0, 10.0, -5.0), (0.0, 0.0, 1.4))


# --------------------------------------------------------------------------- apparent motion


def _crop(image: np.ndarray, dx: int = 0, dy: int = 0) -> np.ndarray:
    """A 600 x 440 window of a 640 x 480 image moved by (dx, dy) px: a pure translation."""
    return image[10 + dy:450 + dy, 10 + dx:610 + dx]


def _motion(image: np.ndarray, before: np.ndarray) -> float:
    return apparent_motion_px(motion_thumbnail(image), motion_thumbnail(before), image.shape[1])


def test_identical_frames_read_no_motion(near_board: Rendered) -> None:
    base = _crop(near_board.image)
    assert _motion(base, base.copy()) < 0.05
    # Two frames of a still scene with independent sensor noise (sigma 2 grey levels): the
    # docstring's "noise / edge slope", about 0.05 px.
    rng = np.random.default_rng(3)
    noisy = [np.clip(base + rng.normal(0.0, 2.0, base.shape), 0, 255).astype(np.uint8)
             for _ in range(2)]
    assert _motion(noisy[0], noisy[1]) < 0.15


@pytest.mark.parametrize("direction", [(1, 0), (0, 1), (1, 1)], ids=["x", "y", "diagonal"])
def test_a_translation_reads_a_fraction_of_its_length(near_board: Rendered,
                                                      direction: tuple[int, int]) -> None:
    base = _crop(near_board.image)
    estimates = []
    for d in (1, 2, 3):
        dx, dy = d * direction[0], d * direction[1]
        length = float(np.hypot(dx, dy))
        m = _motion(_crop(near_board.image, dx, dy), base)
        assert 0.4 * length <= m <= 1.1 * length, (d, m)
        estimates.append(m)
    assert estimates[0] < estimates[1] < estimates[2]


def test_a_change_of_brightness_is_not_motion(near_board: Rendered) -> None:
    base = _crop(near_board.image)
    brighter = np.clip(base.astype(np.int16) + 1, 0, 255).astype(np.uint8)
    assert _motion(brighter, base) < 0.3


def test_thumbnails_of_different_shapes_are_refused() -> None:
    with pytest.raises(InputError, match="shapes"):
        apparent_motion_px(np.zeros((120, 160), np.float32), np.zeros((90, 160), np.float32),
                           640)


def test_a_frame_without_edges_reads_zero(near_board: Rendered) -> None:
    flat = np.full((480, 640), 128, np.uint8)
    darker = np.full((480, 640), 90, np.uint8)
    assert _motion(flat, flat) == 0.0
    assert _motion(flat, darker) == 0.0
    # The edges are those of the current frame: a board that left the view reads 0.
    assert _motion(flat, near_board.image) == 0.0


# --------------------------------------------------------------------------- motion thumbnail


@pytest.mark.parametrize(("size", "shape"), [((640, 480), (120, 160)), ((1280, 720), (90, 160))])
def test_motion_thumbnail_sizes(size: tuple[int, int], shape: tuple[int, int]) -> None:
    w, h = size
    img = np.random.default_rng(0).integers(0, 256, (h, w), dtype=np.uint8)
    thumb = motion_thumbnail(img)
    assert thumb.shape == shape and thumb.dtype == np.float32
    # Area average over whole blocks of f x f image pixels (rounded to grey levels: OpenCV
    # resizes the uint8 image).
    f = w // shape[1]
    blocks = img.reshape(h // f, f, w // f, f).astype(np.float64).mean(axis=(1, 3))
    np.testing.assert_allclose(thumb, blocks, atol=0.5 + 1e-6)
    # BGR input is converted to grey first.
    bgr = np.repeat(img[:, :, None], 3, axis=2)
    np.testing.assert_array_equal(motion_thumbnail(bgr), thumb)


def test_motion_thumbnail_blocks_are_whole() -> None:
    """A width that is no multiple of 160 still gets an integer block size on both axes."""
    img = np.zeros((480, 752), np.uint8)
    h, w = motion_thumbnail(img).shape
    f = 752 // w
    assert w == 752 // f and h == 480 // f


# --------------------------------------------------------------------------- corner spacing


@pytest.mark.parametrize("n", [2, 54, 700, 1500])
def test_nearest_neighbours_match_a_kd_tree(n: int) -> None:
    pts = np.random.default_rng(n).uniform([0, 0], [640, 480], (n, 2))
    dist, idx = det._nearest_neighbours(pts)
    ref_d, ref_i = cKDTree(pts).query(pts, k=2)
    np.testing.assert_allclose(dist, ref_d[:, 1], rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(idx, ref_i[:, 1])
    assert corner_spacing_px(pts) == pytest.approx(float(np.median(ref_d[:, 1])), rel=1e-9)


@pytest.mark.parametrize("pitch", [7.5, 23.0])
def test_spacing_of_a_regular_grid_is_its_pitch(pitch: float) -> None:
    i, j = np.meshgrid(np.arange(9), np.arange(6))
    grid = np.column_stack([i.ravel(), j.ravel()]) * pitch
    c, s = np.cos(0.5), np.sin(0.5)
    rotated = grid @ np.array([[c, -s], [s, c]]).T + [100.0, 80.0]
    assert corner_spacing_px(rotated) == pytest.approx(pitch, rel=1e-9)
    assert np.isnan(corner_spacing_px(rotated[:1]))


# --------------------------------------------------------------------------- detect_next


class SearchLog:
    """Records the OpenCV searches :mod:`calib_ros.core.detection` runs: (scale, methods)."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.calls: list[tuple[float, tuple[str, ...], bool]] = []
        original = det._find_chessboard

        def find(gray: NDArray[np.uint8], pattern: det.ChessboardPattern,
                 options: DetectorOptions, *, scale: float = 1.0,
                 methods: tuple[str, ...]) -> tuple[NDArray[np.float64], str] | None:
            out = original(gray, pattern, options, scale=scale, methods=methods)
            self.calls.append((float(scale), tuple(methods), out is not None))
            return out

        monkeypatch.setattr(det, "_find_chessboard", find)

    def clear(self) -> None:
        self.calls.clear()

    @property
    def coarse_tried(self) -> bool:
        return any(scale < 1.0 for scale, _, _ in self.calls)

    @property
    def full_methods(self) -> list[tuple[str, ...]]:
        return [methods for scale, methods, _ in self.calls if scale == 1.0]


HINTS = [DetectionHint(), DetectionHint(spacing_px=2.0), DetectionHint(spacing_px=500.0),
         DetectionHint(method="sb"), DetectionHint(method="classic"),
         DetectionHint(spacing_px=2.0, method="sb"), DetectionHint(spacing_px=500.0, method="sb")]


@pytest.mark.parametrize("coarse", [1.0, 0.5])
@pytest.mark.parametrize("board", ["near_board", "far_board"])
def test_any_hint_finds_the_same_corners(board: str, coarse: float,
                                         request: pytest.FixtureRequest,
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    truth: Rendered = request.getfixturevalue(board)
    options = DetectorOptions(coarse_scale=coarse)
    reference = detect(truth.image, BOARD, options=options)
    assert reference is not None
    np.testing.assert_array_equal(reference.point_ids, truth.ids)
    err = np.linalg.norm(reference.image_points - truth.uv, axis=1)
    assert np.sqrt(np.mean(err**2)) < 0.05 and err.max() < 0.15
    true_spacing = corner_spacing_px(truth.uv)
    log = SearchLog(monkeypatch)
    for hint in HINTS:
        log.clear()
        found, after = detect_next(truth.image, BOARD, hint, options=options, stamp_ns=7)
        assert found is not None, hint
        assert found.stamp_ns == 7
        np.testing.assert_array_equal(found.point_ids, truth.ids)
        assert np.abs(found.image_points - reference.image_points).max() < 0.05, hint
        err = np.linalg.norm(found.image_points - truth.uv, axis=1)
        assert np.sqrt(np.mean(err**2)) < 0.05, hint
        assert after.spacing_px == pytest.approx(true_spacing, rel=0.01)
        scale, methods, _ = next(c for c in log.calls if c[2])  # the search that found it
        if scale < 1.0:  # found by the coarse search: the detector hint is kept as it was
            assert after.method == hint.method
        else:
            assert after.method in ("classic", "sb") and after.method in methods


def test_spacing_hint_decides_the_coarse_search(near_board: Rendered,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    options = DetectorOptions(coarse_scale=0.5)
    limit = MIN_COARSE_SPACING_PX / 0.5
    log = SearchLog(monkeypatch)
    for spacing, coarse in [(None, True), (500.0, True), (limit, True),
                            (limit - 0.1, False), (2.0, False)]:
        log.clear()
        found, _ = detect_next(near_board.image, BOARD, DetectionHint(spacing_px=spacing),
                               options=options)
        assert found is not None
        assert log.coarse_tried == coarse, spacing
        if coarse:  # the near board is found at half resolution: no full-size search
            assert log.calls == [(0.5, ("classic",), True)]
    # Full resolution requested: there is no coarse search whatever the hint.
    log.clear()
    detect_next(near_board.image, BOARD, DetectionHint(spacing_px=500.0))
    assert not log.coarse_tried


def test_method_hint_orders_the_full_size_detectors(near_board: Rendered,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    log = SearchLog(monkeypatch)
    cases = [(DetectorOptions(), DetectionHint(), ("classic", "sb"), "classic"),
             (DetectorOptions(), DetectionHint(method="classic"), ("classic", "sb"), "classic"),
             # sb first only after an sb success on a small board ...
             (DetectorOptions(), DetectionHint(spacing_px=SB_FIRST_MAX_SPACING_PX - 0.5,
                                               method="sb"), ("sb", "classic"), "sb"),
             # ... and classic first again once the board is large, or its size unknown
             (DetectorOptions(), DetectionHint(spacing_px=SB_FIRST_MAX_SPACING_PX,
                                               method="sb"), ("classic", "sb"), "classic"),
             (DetectorOptions(), DetectionHint(method="sb"), ("classic", "sb"), "classic"),
             (DetectorOptions(method="classic"), DetectionHint(method="sb"), ("classic",),
              "classic"),
             (DetectorOptions(method="sb"), DetectionHint(method="classic"), ("sb",), "sb")]
    for options, hint, order, used in cases:
        log.clear()
        found, after = detect_next(near_board.image, BOARD, hint, options=options)
        assert found is not None
        assert log.full_methods == [order], (options.method, hint)
        assert after.method == used


def test_a_small_board_skips_the_coarse_search_from_the_second_frame(
        far_board: Rendered, monkeypatch: pytest.MonkeyPatch) -> None:
    options = DetectorOptions(coarse_scale=0.5)
    log = SearchLog(monkeypatch)
    first, hint = detect_next(far_board.image, BOARD, DetectionHint(), options=options)
    assert first is not None and log.coarse_tried  # tried, failed, then full size
    assert hint.spacing_px is not None and hint.spacing_px * 0.5 < MIN_COARSE_SPACING_PX
    log.clear()
    second, hint2 = detect_next(far_board.image, BOARD, hint, options=options)
    assert second is not None and not log.coarse_tried
    assert log.full_methods == [("classic", "sb")]
    np.testing.assert_array_equal(second.image_points, first.image_points)
    assert hint2 == hint


@pytest.mark.parametrize("hint", [DetectionHint(), DetectionHint(20.0, "sb"),
                                  DetectionHint(3.0, "classic")])
def test_the_hint_is_unchanged_when_the_board_is_absent(hint: DetectionHint) -> None:
    R, t = board_pose((0.0, 0.0, 0.0), (3.0, 0.0, 1.0))  # far outside the view
    empty = render_view(CAMERA, BOARD, R, t, options=RenderOptions(noise_sigma=1.0),
                        rng=np.random.default_rng(1))
    for coarse in (1.0, 0.5):
        found, after = detect_next(empty, BOARD, hint,
                                   options=DetectorOptions(coarse_scale=coarse))
        assert found is None
        assert after == hint


# --------------------------------------------------------------------------- BagWindows

LEFT, RIGHT = "/stereo/left/image_raw", "/stereo/right/image_raw"
T0 = 1_700_000_000_000_000_000
PERIOD = 33_333_333
N_SMALL = 60


def _small_records() -> Iterator[ImageRecord]:
    """Incompressible 160 x 120 frames (several MCAP chunks); right 1 ms after left."""
    rng = np.random.default_rng(5)
    for k in range(N_SMALL):
        t = T0 + k * PERIOD
        yield ImageRecord(LEFT, t, "left", rng.integers(0, 256, (120, 160), dtype=np.uint8),
                          "mono8")
        yield ImageRecord(RIGHT, t + 1_000_000, "right",
                          rng.integers(0, 256, (120, 160), dtype=np.uint8), "mono8")


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_image_bag(tmp_path_factory.mktemp("windows") / "small", _small_records())


def _key(messages: Iterator[RawMessage] | list[RawMessage]) -> list[tuple[str, str, int, bytes]]:
    return [(m.topic, m.msgtype, m.log_time_ns, m.data) for m in messages]


def test_consecutive_windows_of_one_open_bag_give_the_whole_range(small_bag: Path) -> None:
    everything = _key(iter_raw(small_bag))
    assert len(everything) == 2 * N_SMALL
    times = [m[2] for m in everything]
    assert times == sorted(times)
    a = T0 + 5 * PERIOD  # a left message's time: inclusive start
    c = T0 + 50 * PERIOD + 500_000  # between a left and its right
    whole = _key(iter_raw(small_bag, start_ns=a, stop_ns=c))
    assert whole == [m for m in everything if a <= m[2] < c]
    assert len(whole) == 2 * 45 + 1
    with BagWindows(small_bag, [LEFT, RIGHT]) as bag:
        # Splits on a right message's time (it belongs to the second window), between
        # messages, and on the window's edges.
        for b in (T0 + 20 * PERIOD + 1_000_000, T0 + 31 * PERIOD + 17, a, c):
            first = _key(bag.messages(a, b))
            second = _key(bag.messages(b, c))
            assert first + second == whole, b
            assert all(m[2] < b for m in first) and all(m[2] >= b for m in second)
        # Any order, any number of times, on the same open bag.
        later = _key(bag.messages(T0 + 40 * PERIOD, None))
        earlier = _key(bag.messages(None, T0 + 40 * PERIOD))
        assert earlier + later == everything
        assert _key(bag.messages(a, c)) == whole
        assert _key(bag.messages(a, a)) == []


def test_a_window_of_one_topic(small_bag: Path) -> None:
    with BagWindows(small_bag, [RIGHT]) as bag:
        got = _key(bag.messages(T0, T0 + 10 * PERIOD))
    expected = [m for m in _key(iter_raw(small_bag, [RIGHT])) if m[2] < T0 + 10 * PERIOD]
    assert got == expected and len(got) == 10 and {m[0] for m in got} == {RIGHT}


def test_close_is_idempotent(small_bag: Path) -> None:
    bag = BagWindows(small_bag)
    assert len(list(bag.messages(T0, T0 + PERIOD))) == 2
    bag.close()
    bag.close()
    with bag:  # the context manager closes once more
        pass


def test_a_missing_topic_is_a_bag_error_naming_it(small_bag: Path) -> None:
    with pytest.raises(BagError, match="/no/such/topic"):
        BagWindows(small_bag, [LEFT, "/no/such/topic"])
    with pytest.raises(BagError, match="/no/such/topic"):
        list(iter_raw(small_bag, ["/no/such/topic"], start_ns=T0, stop_ns=T0 + PERIOD))


# --------------------------------------------------------------------------- gate end to end

RATE_HZ = 30.0
#: (Euler xyz deg, board centre in the left camera m) of the three holds. The moves between
#: them last 6 frames (10-13 px per frame of mean corner motion at 640 x 480).
HOLDS = [((10.0, -15.0, 0.0), (0.02, 0.0, 0.6)),
         ((-12.0, 15.0, 5.0), (0.10, 0.01, 0.62)),
         ((18.0, 10.0, -5.0), (0.03, -0.01, 0.58))]
HOLD_FRAMES, MOVE_FRAMES = 14, 6


@dataclass(frozen=True)
class MovingBag:
    """The rendered 30 Hz bag and its per-frame truth."""

    path: Path
    n_frames: int
    hold: list[int | None]  # index of the hold each frame belongs to, None while moving
    motion_px: NDArray[np.float64]  # mean true left-corner motion from the previous frame
    uv_left: list[NDArray[np.float64]]
    stamps: NDArray[np.int64]

    def frame(self, stamp_ns: int) -> int:
        return int(np.searchsorted(self.stamps, stamp_ns))


@pytest.fixture(scope="module")
def moving_bag(tmp_path_factory: pytest.TempPathFactory) -> MovingBag:
    """1.8 s at 30 Hz, 640 x 480 stereo: hold, move, hold, move, hold (about 3 s to render)."""
    rig = default_rig()
    rotations, centres, hold = [], [], []
    for k in range(len(HOLDS)):
        for _ in range(HOLD_FRAMES):
            rotations.append(Rotation.from_euler("xyz", HOLDS[k][0], degrees=True))
            centres.append(np.array(HOLDS[k][1]))
            hold.append(k)
        if k + 1 == len(HOLDS):
            break
        ends = Rotation.from_euler("xyz", [HOLDS[k][0], HOLDS[k + 1][0]], degrees=True)
        for i in range(MOVE_FRAMES):
            f = (i + 1) / (MOVE_FRAMES + 1)
            rotations.append(Slerp([0.0, 1.0], ends)([f])[0])
            centres.append((1 - f) * np.array(HOLDS[k][1]) + f * np.array(HOLDS[k + 1][1]))
            hold.append(None)
    R = Rotation.concatenate(rotations)
    tvecs = np.array([c - R[i].as_matrix() @ BOARD_CENTRE for i, c in enumerate(centres)])
    n = len(R)
    left, right = frame_stamps(n, RATE_HZ, seed=0)
    scene = CalibrationScene(rig, BOARD, BOARD.describe(),
                             Trajectory("holds", R.as_rotvec(), tvecs),
                             RenderOptions(supersample=2, blur_sigma_px=0.6, noise_sigma=0.5),
                             0, RATE_HZ, left, right)
    uv = []
    for i in range(n):
        (Rl, tl), (Rr, tr) = scene.poses(i)
        vl, vr = visible_corners(rig.left, BOARD, Rl, tl), visible_corners(rig.right, BOARD, Rr, tr)
        assert len(vl.ids) == len(vr.ids) == len(BOARD.point_ids)  # whole board in both views
        uv.append(vl.uv)
    motion = np.array([np.nan] + [float(np.linalg.norm(uv[i] - uv[i - 1], axis=1).mean())
                                  for i in range(1, n)])
    path = write_image_bag(tmp_path_factory.mktemp("moving") / "holds", scene.records())
    return MovingBag(path, n, hold, motion, uv, left)


def _record_segments(monkeypatch: pytest.MonkeyPatch) -> list[offline._SegmentResult]:
    """Keep what the in-process worker returns for each segment."""
    got: list[offline._SegmentResult] = []
    original = offline._process_segment

    def process(job: offline._Job, reader: offline._Reader) -> offline._SegmentResult:
        out = original(job, reader)
        got.append(out)
        return out

    monkeypatch.setattr(offline, "_process_segment", process)
    return got


def _holds_of(bag: MovingBag, views: offline.CollectedViews) -> list[int | None]:
    return [bag.hold[bag.frame(left.stamp_ns)] for left, _ in views.pairs]


def test_the_gate_skips_moving_pairs_and_keeps_every_hold(moving_bag: MovingBag,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    assert moving_bag.n_frames / RATE_HZ < OfflineOptions().segment_s  # one in-process segment
    segments = _record_segments(monkeypatch)
    fast = collect_views(moving_bag.path, BOARD)
    assert len(segments) == 1
    slow = collect_views(moving_bag.path, BOARD,
                         options=OfflineOptions(skip_moving=False, min_interval_s=0.2))
    assert fast.stats["skipped_moving"] > 0
    assert slow.stats.get("skipped_moving", 0) == 0
    assert fast.stats["detected"] < slow.stats["detected"]
    # Skip-ahead: neither reads every frame of the bag.
    assert fast.stats["frames"] < 2 * moving_bag.n_frames
    assert slow.stats["frames"] < 2 * moving_bag.n_frames
    # Against the truth: a pair is skipped as moving only when its corners really moved
    # more than the selector allows since the previous frame, never in a still stretch.
    threshold = OfflineOptions().max_motion_px
    examined = 0
    for r in segments[0].results:
        i = moving_bag.frame(r.stamp_ns)
        if r.skipped == "moving":
            assert moving_bag.motion_px[i] > threshold, i
        if r.skipped is None:
            examined += 1
    assert examined == fast.stats["detected"]
    # Every pose held still is among the fast path's views, found where it truly is.
    holds = _holds_of(moving_bag, fast)
    assert sorted(holds) == list(range(len(HOLDS)))  # type: ignore[type-var]
    for left, right in fast.pairs:
        assert right is not None
        i = moving_bag.frame(left.stamp_ns)
        err = np.linalg.norm(left.image_points - moving_bag.uv_left[i], axis=1)
        assert np.sqrt(np.mean(err**2)) < 0.1
    assert all(h is not None for h in _holds_of(moving_bag, slow))


def test_no_skipping_reads_and_examines_every_frame(moving_bag: MovingBag) -> None:
    views = collect_views(moving_bag.path, BOARD,
                          options=OfflineOptions(skip_moving=False, skip_similar=False,
                                                 min_interval_s=0.0))
    assert views.stats["frames"] == 2 * moving_bag.n_frames
    assert views.stats["pairs"] == views.stats["detected"] == moving_bag.n_frames
    assert views.stats["boards_found"] == moving_bag.n_frames
    assert sorted(_holds_of(moving_bag, views)) == list(range(len(HOLDS)))  # type: ignore[type-var]
    # The selector's own motion test (corners tracked back) drops exactly the frames whose
    # corners truly moved fast: the moves and the first frame of each later hold.
    assert views.stats["dropped_moving"] == int(np.sum(moving_bag.motion_px > 2.0))


def test_the_gate_in_worker_processes(moving_bag: MovingBag) -> None:
    """Short segments on two processes, each keeping its bag open across segments."""
    segment_ns = 500_000_000
    views = collect_views(moving_bag.path, BOARD,
                          options=OfflineOptions(workers=2, segment_s=segment_ns / 1e9))
    assert views.stats["skipped_moving"] > 0
    assert views.stats["frames"] < 2 * moving_bag.n_frames
    assert set(_holds_of(moving_bag, views)) >= set(range(len(HOLDS)))
    for left, _ in views.pairs:
        i = moving_bag.frame(left.stamp_ns)
        if moving_bag.hold[i] is None:
            # A moving view gets in only as the first pair of a segment, which has no
            # preceding frame for the gate or for the selector's motion test.
            assert (left.stamp_ns - moving_bag.stamps[0]) % segment_ns < 1e9 / RATE_HZ, i


def test_stills_are_never_gated_and_calibrate_identically() -> None:
    bag = ROOT / "bags" / "stereo_chessboard"
    truth = read_truth(bag)
    stamps = np.array([f.stamp_ns for f in truth.frames])
    assert np.diff(stamps).min() > MOTION_GATE_MAX_GAP_NS  # 1 Hz stills
    target = truth.target()
    fast = collect_views(bag, target)
    slow = collect_views(bag, target, options=OfflineOptions(skip_moving=False,
                                                             min_interval_s=0.2))
    assert fast.stats.get("skipped_moving", 0) == 0
    assert fast.stats == slow.stats
    # Also when max_skip_s does not end the skipping first: stills never look like motion.
    patient = collect_views(bag, target, options=OfflineOptions(max_skip_s=10.0))
    assert patient.stats.get("skipped_moving", 0) == 0
    assert patient.stats["detected"] == len(stamps)
    assert len(fast.pairs) == len(slow.pairs) >= 30
    for (fl, fr), (sl, sr) in zip(fast.pairs, slow.pairs, strict=True):
        assert fr is not None and sr is not None
        assert fl.stamp_ns == sl.stamp_ns
        np.testing.assert_array_equal(fl.image_points, sl.image_points)
        np.testing.assert_array_equal(fr.image_points, sr.image_points)
    a = calibrate_stereo([(p, q) for p, q in fast.pairs if q is not None], target)
    b = calibrate_stereo([(p, q) for p, q in slow.pairs if q is not None], target)
    for cal_a, cal_b, true in ((a.left, b.left, truth.left), (a.right, b.right, truth.right)):
        np.testing.assert_array_equal(cal_a.camera.K, cal_b.camera.K)
        np.testing.assert_array_equal(cal_a.camera.D, cal_b.camera.D)
        np.testing.assert_allclose(cal_a.camera.K[[0, 1], [0, 1]], true.K[[0, 1], [0, 1]],
                                   rtol=0.01)
    np.testing.assert_array_equal(a.R, b.R)
    np.testing.assert_array_equal(a.T, b.T)
    assert np.linalg.norm(a.T) == pytest.approx(np.linalg.norm(truth.T), rel=0.01)
