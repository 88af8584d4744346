"""Offline fast paths: motion gate, detector hints, windowed bag reads, and the gate end to end.

Also the guards of those fast paths: the cross-ratio test of refined chessboard grids (with
the sector-based detector as second opinion), resuming a skip ahead at a chunk start with
the first pair read as its neighbour, and the robust passes run only when needed.

Images are rendered with :mod:`calib_ros.synth` (supersampled, exact corner truth); the
30 Hz bag of the end-to-end tests is a board held still at three poses with fast moves
in between, so that for every frame the true corner motion is known.
"""

from __future__ import annotations

import bisect
import dataclasses
import itertools
from collections.abc import Collection, Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import _scenes
import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation, Slerp

import calib_ros.calibration.calibrate as calibrate_module
import calib_ros.calibration.segments as bag_segments
import calib_ros.calibration.views as offline
from calib_ros.calibration import detection as det
from calib_ros.calibration.calibrate import (
    CalibrationOptions,
    QualityGate,
    calibrate_mono,
    calibrate_stereo,
)
from calib_ros.calibration.detection import (
    MIN_COARSE_SPACING_PX,
    DetectionHint,
    DetectorOptions,
    corner_spacing_px,
    detect,
    detect_next,
)
from calib_ros.calibration.segments import MOTION_GATE_MAX_GAP_NS
from calib_ros.calibration.selection import apparent_motion_px, motion_thumbnail
from calib_ros.calibration.views import OfflineOptions, collect_views
from calib_ros.core.errors import BagError, InputError, NotEnoughViewsError
from calib_ros.core.observations import Detection
from calib_ros.core.targets import chessboard
from calib_ros.io.bags import (
    BagWindows,
    ImageRecord,
    RawMessage,
    iter_raw,
    jazzy_typestore,
    write_image_bag,
    write_messages_bag,
)
from calib_ros.io.truth import read_truth
from calib_ros.synth.render import RenderOptions, render_view, visible_corners
from calib_ros.synth.rig import default_left_camera, default_rig
from calib_ros.synth.scenes import CalibrationScene, frame_stamps
from calib_ros.synth.trajectory import Trajectory

ROOT = Path(__file__).resolve().parents[2]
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
    """Records the OpenCV searches :mod:`calib_ros.calibration.detection` runs: (scale, methods)."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.calls: list[tuple[float, tuple[str, ...], bool]] = []
        self.thorough = 0  # full-resolution searches with the stills' thorough steps
        original = det._find_chessboard

        def find(gray: NDArray[np.uint8], pattern: det.ChessboardPattern,
                 options: DetectorOptions, *, scale: float = 1.0,
                 methods: tuple[str, ...]) -> tuple[NDArray[np.float64], str] | None:
            out = original(gray, pattern, options, scale=scale, methods=methods)
            self.calls.append((float(scale), tuple(methods), out is not None))
            self.thorough += options.thorough
            return out

        monkeypatch.setattr(det, "_find_chessboard", find)

    def clear(self) -> None:
        self.calls.clear()
        self.thorough = 0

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
             # classic first even after an sb success on a small board (see
             # DetectionHint.method)
             (DetectorOptions(), DetectionHint(spacing_px=8.0, method="sb"), ("classic", "sb"),
              "classic"),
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


def test_after_a_small_board_a_stream_keeps_the_fast_searches(
        far_board: Rendered, monkeypatch: pytest.MonkeyPatch) -> None:
    """Below THOROUGH_MIN_SPACING_PX the thorough classic search (no FAST_CHECK) grinds, up
    to a second a frame (bench_fast_paths.py part 7): after a look that had such a board a
    stream keeps the fast steps (classic with FAST_CHECK, then sector-based); the corners
    are as good. Larger boards get the thorough classic steps, stills all of theirs."""
    R, t = board_pose((10.0, 10.0, -5.0), (0.0, 0.0, 2.0))
    image = render_view(CAMERA, BOARD, R, t, options=RenderOptions(blur_sigma_px=0.6),
                        rng=np.random.default_rng(0))
    truth = visible_corners(CAMERA, BOARD, R, t)
    options = DetectorOptions(coarse_scale=0.5)
    first, hint = detect_next(image, BOARD, DetectionHint(), options=options)
    assert first is not None and hint.found and hint.spacing_px is not None
    assert hint.spacing_px < det.THOROUGH_MIN_SPACING_PX
    log = SearchLog(monkeypatch)
    second, _ = detect_next(image, BOARD, hint, options=options)
    assert second is not None
    assert log.full_methods == [("classic", "sb")] and log.thorough == 0
    uv = dict(zip(truth.ids.tolist(), truth.uv, strict=True))
    err = [np.linalg.norm(p - uv[int(i)]) for i, p in zip(second.point_ids, second.image_points,
                                                            strict=True)]
    assert len(err) == BOARD.faces[0].pattern.cols * BOARD.faces[0].pattern.rows
    assert float(np.sqrt(np.mean(np.square(err)))) < 0.1
    # a board of about 13 px: the thorough classic steps
    _, big_hint = detect_next(far_board.image, BOARD, DetectionHint(), options=options)
    assert big_hint.found and big_hint.spacing_px >= det.THOROUGH_MIN_SPACING_PX  # type: ignore
    log.clear()
    assert detect_next(far_board.image, BOARD, big_hint, options=options)[0] is not None
    assert log.full_methods == [("classic", "sb")] and log.thorough == 1
    # stills (thorough) never start with it
    log.clear()
    detect_next(image, BOARD, hint, options=DetectorOptions(thorough=True))
    assert log.full_methods[0][0] == "classic"


@pytest.mark.parametrize("hint", [DetectionHint(), DetectionHint(20.0, "sb"),
                                  DetectionHint(3.0, "classic")])
def test_the_hint_is_unchanged_when_the_board_is_absent(hint: DetectionHint) -> None:
    """...but for the stamp of the sector-based search that ran (SB_PROBE_INTERVAL_NS)."""
    for coarse in (1.0, 0.5):
        found, after = detect_next(_empty_view(), BOARD, hint, stamp_ns=7,
                                   options=DetectorOptions(coarse_scale=coarse))
        assert found is None
        assert after == replace(hint, sb_probe_ns=7)


def _empty_view() -> NDArray[np.uint8]:
    R, t = board_pose((0.0, 0.0, 0.0), (3.0, 0.0, 1.0))  # far outside the view
    return render_view(CAMERA, BOARD, R, t, options=RenderOptions(noise_sigma=1.0),
                       rng=np.random.default_rng(1))


def test_a_stream_without_the_board_runs_the_sector_based_search_once_a_second(
        near_board: Rendered, monkeypatch: pytest.MonkeyPatch) -> None:
    """Looks 0.2 s apart: on frames without the board the whole-image sector-based search
    (nearly all of a board-less look's cost) runs at the first look and then once per
    SB_PROBE_INTERVAL_NS; after a look with the board at once (the thorough steps)."""
    log = SearchLog(monkeypatch)
    empty, hint, period = _empty_view(), DetectionHint(), 200_000_000
    probes = []
    for k in range(11):  # 0 .. 2 s
        log.clear()
        found, hint = detect_next(empty, BOARD, hint, stamp_ns=k * period,
                                  options=DetectorOptions(coarse_scale=0.5))
        assert found is None
        probes.append("sb" in {m for methods in log.full_methods for m in methods})
    assert [k for k, p in enumerate(probes) if p] == [
        k for k in range(11) if k * period % det.SB_PROBE_INTERVAL_NS == 0]
    found, hint = detect_next(near_board.image, BOARD, hint, stamp_ns=11 * period)
    assert found is not None and hint.found
    log.clear()
    detect_next(empty, BOARD, hint, stamp_ns=12 * period)
    assert log.full_methods == [("classic", "sb")] and log.thorough == 1
    # stills always run it
    assert det.sb_probe_due(hint, DetectorOptions(thorough=True), 12 * period + 1)
    assert not det.sb_probe_due(replace(hint, found=False, sb_probe_ns=12 * period),
                                DetectorOptions(), 13 * period)
    assert det.sb_probe_due(replace(hint, found=False, sb_probe_ns=12 * period),
                            DetectorOptions(), 11 * period)  # the stamps went back
    # a stream without stamps (all 0: bench_real's chained stream) cannot be spaced in
    # time: every look without the board ends with the whole-image search, as before
    hint = DetectionHint()
    for _ in range(3):
        log.clear()
        found, hint = detect_next(empty, BOARD, hint, options=DetectorOptions(coarse_scale=0.5))
        assert found is None and "sb" in {m for methods in log.full_methods for m in methods}


def test_a_stream_searches_thoroughly_after_a_look_with_the_board(
        near_board: Rendered, monkeypatch: pytest.MonkeyPatch) -> None:
    R, t = board_pose((0.0, 0.0, 0.0), (3.0, 0.0, 1.0))  # far outside the view
    empty = render_view(CAMERA, BOARD, R, t, options=RenderOptions(noise_sigma=1.0),
                        rng=np.random.default_rng(1))
    log = SearchLog(monkeypatch)
    hint = DetectionHint(20.0, "classic", found=True)  # the previous frame had the board
    found, after = detect_next(empty, BOARD, hint)
    assert found is None and log.thorough == 1  # the board just vanished: thorough, once
    assert after == DetectionHint(20.0, "classic", found=False, sb_probe_ns=0)
    log.clear()
    for _ in range(3):  # the board stays away: the fast rejection only
        found, after = detect_next(empty, BOARD, after)
        assert found is None and log.thorough == 0
    assert after.found is False
    # With the board there: the same corners as the fast search finds, found thoroughly
    log.clear()
    fast, _ = detect_next(near_board.image, BOARD, DetectionHint(20.0, "classic"))
    assert log.thorough == 0
    again, kept = detect_next(near_board.image, BOARD, DetectionHint(20.0, "classic",
                                                                     found=True))
    assert log.thorough == 1 and fast is not None and again is not None and kept.found
    np.testing.assert_array_equal(again.image_points, fast.image_points)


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
    scene = CalibrationScene(
        rig=rig,
        target=BOARD,
        board=BOARD.describe(),
        trajectory=Trajectory("holds", R.as_rotvec(), tvecs),
        options=RenderOptions(supersample=2, blur_sigma_px=0.6, noise_sigma=0.5),
        seed=0,
        rate_hz=RATE_HZ,
        left_stamps_ns=left,
        right_stamps_ns=right,
    )
    uv = []
    for i in range(n):
        (Rl, tl), (Rr, tr) = scene.poses(i)
        vl, vr = visible_corners(rig.left, BOARD, Rl, tl), visible_corners(rig.right, BOARD, Rr, tr)
        assert len(vl.ids) == len(vr.ids) == len(BOARD.point_ids)  # whole board in both views
        uv.append(vl.uv)
    motion = np.array(
        [np.nan] + [float(np.linalg.norm(uv[i] - uv[i - 1], axis=1).mean()) for i in range(1, n)]
    )
    path = write_image_bag(tmp_path_factory.mktemp("moving") / "holds", scene.records())
    return MovingBag(path, n, hold, motion, uv, left)


def _record_segments(monkeypatch: pytest.MonkeyPatch) -> list[bag_segments.SegmentResult]:
    """Keep what the in-process worker returns for each segment."""
    got: list[bag_segments.SegmentResult] = []
    original = bag_segments._process_segment

    def process(job: bag_segments.SegmentJob, bag: BagWindows) -> bag_segments.SegmentResult:
        out = original(job, bag)
        got.append(out)
        return out

    monkeypatch.setattr(bag_segments, "_process_segment", process)
    return got


def test_the_right_image_of_a_pair_whose_left_has_the_board_gets_every_search(
    moving_bag: MovingBag, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The right image is searched only after the left one had the board, so the stream's
    once-a-second spacing of the whole-image sector-based search (SB_PROBE_INTERVAL_NS)
    does not apply to it: with its classic and sector-based searches failing, every right
    look still ends with the latter (with the spacing: the first one only)."""
    cam = {"now": 0}
    sb_right: list[int] = []
    real_classic, real_sb = det.cv2.findChessboardCorners, det.cv2.findChessboardCornersSB
    original_find = bag_segments._SegmentWorker.find

    def find(self: bag_segments._SegmentWorker, image: NDArray[np.uint8], c: int,
             stamp_ns: int) -> Detection | None:
        cam["now"] = c
        return original_find(self, image, c, stamp_ns)

    def classic(image: NDArray[np.uint8], size: tuple[int, int], flags: int = 0) -> object:
        return (False, None) if cam["now"] == 1 else real_classic(image, size, flags=flags)

    def sb(image: NDArray[np.uint8], size: tuple[int, int], flags: int = 0) -> object:
        if cam["now"] == 1:
            sb_right.append(image.shape[1])
            return False, None
        return real_sb(image, size, flags=flags)

    monkeypatch.setattr(bag_segments._SegmentWorker, "find", find)
    monkeypatch.setattr(det.cv2, "findChessboardCorners", classic)
    monkeypatch.setattr(det.cv2, "findChessboardCornersSB", sb)
    segments = _record_segments(monkeypatch)
    with pytest.raises(NotEnoughViewsError, match="one camera only"):  # no right board
        collect_views(moving_bag.path, BOARD, options=OfflineOptions(skip_moving=False,
                                                                     skip_similar=False))
    looks = [r for seg in segments for r in seg.results if r.left is not None]
    assert len(looks) >= 3 and all(r.right is None for r in looks)
    assert len(sb_right) == len(looks)


def _holds_of(bag: MovingBag, views: offline.CollectedViews) -> list[int | None]:
    return [bag.hold[bag.frame(left.stamp_ns)] for left, _ in views.pairs]


def test_the_gate_skips_moving_pairs_and_keeps_every_hold(
    moving_bag: MovingBag, monkeypatch: pytest.MonkeyPatch
) -> None:
    assert moving_bag.n_frames / RATE_HZ < OfflineOptions().segment_s  # one in-process segment
    segments = _record_segments(monkeypatch)
    fast = collect_views(moving_bag.path, BOARD)
    assert len(segments) == 1
    slow = collect_views(
        moving_bag.path, BOARD, options=OfflineOptions(skip_moving=False, min_interval_s=0.2)
    )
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


def test_a_long_recording_is_examined_at_most_max_examined_times(
    moving_bag: MovingBag, monkeypatch: pytest.MonkeyPatch
) -> None:
    default = collect_views(moving_bag.path, BOARD)
    unlimited = collect_views(moving_bag.path, BOARD, options=OfflineOptions(max_examined=0))
    assert default.stats == unlimited.stats  # a short bag: the budget changes nothing
    every = OfflineOptions(skip_moving=False, skip_similar=False)  # the interval alone
    many = collect_views(moving_bag.path, BOARD, options=every)
    segments = _record_segments(monkeypatch)
    budget = 2
    few = collect_views(
        moving_bag.path, BOARD, options=dataclasses.replace(every, max_examined=budget)
    )
    span_ns = (moving_bag.n_frames - 1) * 1e9 / RATE_HZ
    examined = [r.stamp_ns for seg in segments for r in seg.results if r.skipped is None]
    assert few.stats["detected"] == len(examined) <= budget + 1
    assert few.stats["detected"] < many.stats["detected"]
    assert min(np.diff(examined)) >= span_ns / budget - 1  # spread over the whole bag
    assert few.stats["frames"] < many.stats["frames"]  # and the frames between not read


def test_no_skipping_reads_and_examines_every_frame(moving_bag: MovingBag) -> None:
    views = collect_views(
        moving_bag.path,
        BOARD,
        options=OfflineOptions(skip_moving=False, skip_similar=False, min_interval_s=0.0),
    )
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
    views = collect_views(
        moving_bag.path, BOARD, options=OfflineOptions(workers=2, segment_s=segment_ns / 1e9)
    )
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
    slow = collect_views(bag, target, options=OfflineOptions(skip_moving=False, min_interval_s=0.2))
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
        np.testing.assert_allclose(
            cal_a.camera.K[[0, 1], [0, 1]], true.K[[0, 1], [0, 1]], rtol=0.01
        )
    np.testing.assert_array_equal(a.R, b.R)
    np.testing.assert_array_equal(a.T, b.T)
    assert np.linalg.norm(a.T) == pytest.approx(np.linalg.norm(truth.T), rel=0.01)


# --------------------------------------------------------------------------- cross ratio

#: Pinhole of the cross-ratio tests (640 x 480) and its plumb_bob barrel distortion.
K_GRID = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
BARREL = np.array([-0.25, 0.0, 0.0, 0.0, 0.0])
#: The board's corners in its own frame, (rows, cols, 3), ids row by row.
GRID_OBJ = BOARD.object_points.reshape(6, 9, 3)
HALF_SQUARE = 0.015  # m


@dataclass(frozen=True)
class GridPose:
    """A board pose for cv2.projectPoints and its tilt (rotation angle) in degrees."""

    rvec: NDArray[np.float64]
    tvec: NDArray[np.float64]
    tilt_deg: float


def _project(
    obj: NDArray[np.float64], pose: GridPose, dist: NDArray[np.float64] | None
) -> NDArray[np.float64]:
    """cv2.projectPoints of (..., 3) board points: (..., 2) px."""
    uv, _ = cv2.projectPoints(
        obj.reshape(-1, 3), pose.rvec, pose.tvec, K_GRID, np.zeros(5) if dist is None else dist
    )
    return uv.reshape(*obj.shape[:-1], 2)


def _grid_poses(n: int, seed: int) -> list[GridPose]:
    """Boards turned 0..70 deg about random axes, 0.45-0.8 m away, whole in the image (with
    the barrel distortion: beyond the image the k1 = -0.25 model folds back)."""
    rng = np.random.default_rng(seed)
    poses: list[GridPose] = []
    while len(poses) < n:
        angle = rng.uniform(0.0, 70.0)
        axis = rng.normal(size=3)
        rot = Rotation.from_rotvec(np.radians(angle) * axis / np.linalg.norm(axis))
        centre = np.array(
            [rng.uniform(-0.1, 0.1), rng.uniform(-0.08, 0.08), rng.uniform(0.45, 0.8)]
        )
        pose = GridPose(rot.as_rotvec(), centre - rot.as_matrix() @ BOARD_CENTRE, angle)
        uv = _project(GRID_OBJ, pose, BARREL)
        if (uv > 0).all() and (uv < [640, 480]).all():
            poses.append(pose)
    return poses


POSES = _grid_poses(40, seed=0)


def test_projected_grids_keep_the_cross_ratio_four_thirds() -> None:
    assert max(p.tilt_deg for p in POSES) > 60 and min(p.tilt_deg for p in POSES) < 10
    for pose in POSES:
        ideal = _project(GRID_OBJ, pose, None)
        assert det.grid_cross_ratio_error(ideal) < 1e-9, pose.tilt_deg
        # The transposed grid (columns as rows) reads the same.
        assert det.grid_cross_ratio_error(ideal.transpose(1, 0, 2)) < 1e-9
        assert det.grid_cross_ratio_error(_project(GRID_OBJ, pose, BARREL)) < 0.03, pose.tilt_deg


def test_swapped_or_displaced_corners_break_the_cross_ratio() -> None:
    for pose in POSES[:12]:
        grid = _project(GRID_OBJ, pose, BARREL)
        assert det.grid_cross_ratio_error(grid) < 0.03
        for r in range(6):
            for c in range(9):
                if c < 8:  # two neighbours of a row swapped
                    q = grid.copy()
                    q[r, [c, c + 1]] = q[r, [c + 1, c]]
                    assert det.grid_cross_ratio_error(q) > 0.1, (r, c)
                if r < 5:  # two neighbours of a column swapped
                    q = grid.copy()
                    q[[r, r + 1], c] = q[[r + 1, r], c]
                    assert det.grid_cross_ratio_error(q) > 0.1, (r, c)
        # One corner moved by half a square (on the board) along its row or its column.
        # Not asserted: a row's (column's) end corner moved outward along it, the cross
        # ratio's blind spot: (-1/2, 1, 2, 3) has 10/7, only 0.095 from 4/3.
        for axis, last in ((0, 8), (1, 5)):
            for sign in (-1.0, 1.0):
                shift = np.zeros(3)
                shift[axis] = sign * HALF_SQUARE
                moved = _project(GRID_OBJ + shift, pose, BARREL)
                for r in range(6):
                    for c in range(9):
                        k = c if axis == 0 else r
                        if (k == 0 and sign < 0) or (k == last and sign > 0):
                            continue
                        q = grid.copy()
                        q[r, c] = moved[r, c]
                        assert det.grid_cross_ratio_error(q) > 0.1, (r, c, axis, sign)


def test_short_grids_and_degenerate_corners() -> None:
    grid = _project(GRID_OBJ, POSES[1], None)
    # A row slid along its own line keeps its cross ratio but breaks every column through it.
    slid = grid.copy()
    slid[1] += grid[1, 1] - grid[1, 0]
    assert det.grid_cross_ratio_error(slid[:3]) < 1e-9  # 3 rows: no column has 4 corners
    assert det.grid_cross_ratio_error(slid[:4]) > 0.1  # 4 rows: the columns count
    slid = grid.copy()
    slid[:, 1] += grid[1, 1] - grid[0, 1]  # a column slid along itself
    assert det.grid_cross_ratio_error(slid[:, :3]) < 1e-9
    assert det.grid_cross_ratio_error(slid[:, :4]) > 0.1
    # No run of 4 in either direction: 0 whatever the points.
    rng = np.random.default_rng(4)
    for shape in [(3, 3, 2), (2, 3, 2), (3, 1, 2), (1, 1, 2), (0, 0, 2), (0, 9, 2), (9, 0, 2)]:
        assert det.grid_cross_ratio_error(rng.uniform(0, 640, shape)) == 0.0, shape
    # A missing (NaN) corner, coincident consecutive corners (a zero distance in the
    # denominator) and a collapsed grid (0 / 0) read inf: the grid is refused, no crash.
    nan = grid.copy()
    nan[2, 4] = np.nan
    assert det.grid_cross_ratio_error(nan) == np.inf
    assert det.grid_cross_ratio_error(np.full((6, 9, 2), np.nan)) == np.inf
    same = grid.copy()
    same[2, 5] = same[2, 4]
    assert det.grid_cross_ratio_error(same) == np.inf
    assert det.grid_cross_ratio_error(np.zeros((6, 9, 2))) == np.inf
    # A corner on top of its next-but-one neighbour: cross ratio 0, a finite error >= 4/3.
    skip = grid.copy()
    skip[2, 4] = skip[2, 6]
    err = det.grid_cross_ratio_error(skip)
    assert np.isfinite(err) and err >= 4.0 / 3.0 - 1e-9


def test_max_cross_ratio_error_is_checked() -> None:
    assert DetectorOptions().max_cross_ratio_error == 0.1
    DetectorOptions(max_cross_ratio_error=0.0)  # 0: no check
    DetectorOptions(max_cross_ratio_error=0.5)
    for bad in (-0.01, float("nan"), float("inf")):
        with pytest.raises(InputError, match="max_cross_ratio_error"):
            DetectorOptions(max_cross_ratio_error=bad)


def _misassembled(grid: NDArray[np.float64], kind: str) -> NDArray[np.float64]:
    """(6, 9, 2) corners with two rows (2, 3) or two columns (4, 5) swapped."""
    out = grid.copy()
    if kind == "rows":
        out[[2, 3]] = out[[3, 2]]
    else:
        out[:, [4, 5]] = out[:, [5, 4]]
    return out


class FakeFinder:
    """Stands in for an OpenCV chessboard finder: always "finds" the given full-resolution
    (6, 9, 2) grid, scaled to the image searched (640 px wide at full resolution)."""

    def __init__(self, grid: NDArray[np.float64]) -> None:
        self.grid = grid
        self.widths: list[int] = []  # width of each image searched

    def __call__(
        self, image: NDArray[np.uint8], pattern_size: tuple[int, int], flags: int = 0
    ) -> tuple[bool, NDArray[np.float32]]:
        assert pattern_size == (9, 6)
        self.widths.append(image.shape[1])
        s = image.shape[1] / 640
        return True, ((self.grid + 0.5) * s - 0.5).reshape(-1, 1, 2).astype(np.float32)


@pytest.mark.parametrize("coarse", [1.0, 0.5])
@pytest.mark.parametrize("kind", ["rows", "columns"])
def test_a_misassembled_classic_grid_gets_the_sb_second_opinion(
    near_board: Rendered, monkeypatch: pytest.MonkeyPatch, kind: str, coarse: float
) -> None:
    np.testing.assert_array_equal(near_board.ids, np.arange(54))
    wrong = _misassembled(near_board.uv.reshape(6, 9, 2), kind)
    assert det.grid_cross_ratio_error(wrong) > 0.5
    classic = FakeFinder(wrong)
    monkeypatch.setattr(det.cv2, "findChessboardCorners", classic)
    # auto: the classic grid is refused, the sector-based detector finds the true corners.
    found, hint = detect_next(
        near_board.image, BOARD, DetectionHint(), options=DetectorOptions(coarse_scale=coarse)
    )
    assert classic.widths[:1] == [round(640 * coarse)]  # the wrong grid was offered first
    assert found is not None and hint.method == "sb"
    np.testing.assert_array_equal(found.point_ids, near_board.ids)
    assert np.abs(found.image_points - near_board.uv).max() < 0.1
    # classic only: no second opinion, so not found (never the wrong corners).
    assert (
        detect(
            near_board.image, BOARD, options=DetectorOptions(method="classic", coarse_scale=coarse)
        )
        is None
    )
    # Without the check the mis-assembled grid comes out, refined in its wrong order.
    off = detect(
        near_board.image,
        BOARD,
        options=DetectorOptions(max_cross_ratio_error=0.0, coarse_scale=coarse),
    )
    assert off is not None
    assert np.abs(off.image_points - wrong.reshape(-1, 2)).max() < 0.1
    assert np.abs(off.image_points - near_board.uv).max() > 10.0


def test_the_second_opinion_searches_a_crop_around_the_refused_grid_first(
    far_board: Rendered, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The sector-based detector runs on a crop around the refused grid (cheaper: its cost
    grows with the area), with the corners the whole image gives, and on the whole image
    only when the crop has no board."""
    wrong = _misassembled(far_board.uv.reshape(6, 9, 2), "rows")
    monkeypatch.setattr(det.cv2, "findChessboardCorners", FakeFinder(wrong))
    real_sb = det.cv2.findChessboardCornersSB
    shapes: list[tuple[int, ...]] = []

    def sb(image: NDArray[np.uint8], pattern_size: tuple[int, int],
           flags: int = 0) -> tuple[bool, NDArray[np.float32]]:
        shapes.append(image.shape)
        return real_sb(image, pattern_size, flags=flags)

    monkeypatch.setattr(det.cv2, "findChessboardCornersSB", sb)
    found = detect(far_board.image, BOARD)
    assert found is not None and len(shapes) == 1
    h, w = far_board.image.shape
    assert shapes[0][0] * shapes[0][1] <= det.SB_CROP_MAX_AREA * h * w
    whole = detect(far_board.image, BOARD, options=DetectorOptions(method="sb"))
    assert whole is not None and shapes[1] == (h, w)
    assert np.abs(found.image_points - whole.image_points).max() < 0.03
    assert np.abs(found.image_points - far_board.uv).max() < 0.1
    # a crop without the board (the refused grid elsewhere): then the whole image
    elsewhere = wrong + np.array([0.9 * w - wrong[..., 0].max(), 0.0])  # right, off the board
    assert elsewhere[..., 0].min() > far_board.uv[:, 0].max() + 3 * 14
    shapes.clear()
    monkeypatch.setattr(det.cv2, "findChessboardCorners", FakeFinder(elsewhere))
    again = detect(far_board.image, BOARD)
    assert again is not None and [s == (h, w) for s in shapes] == [False, True]
    np.testing.assert_array_equal(again.image_points, whole.image_points)


def test_the_crop_search_declines_a_box_it_cannot_place(monkeypatch: pytest.MonkeyPatch) -> None:
    """Corners without a finite spacing or box (NaN), or a box larger than SB_CROP_MAX_AREA
    of the image: no crop (None, the whole image is searched), never an error."""
    from calib_ros.core.targets import ChessboardPattern

    def no_search(*args: object, **kw: object) -> None:
        raise AssertionError("no crop should be searched")

    monkeypatch.setattr(det.cv2, "findChessboardCornersSB", no_search)
    gray = np.zeros((480, 640), np.uint8)
    pattern, options = ChessboardPattern(9, 6, 0.025), DetectorOptions()
    u, v = np.meshgrid(np.arange(9.0), np.arange(6.0))

    def grid(x0: float, y0: float, step: float) -> NDArray[np.float64]:
        return np.stack([x0 + step * u, y0 + step * v], axis=-1).reshape(-1, 2)

    isolated = np.full((54, 2), np.nan)  # two corners, no neighbour of either: no spacing
    isolated[[0, 53]] = [[100.0, 100.0], [200.0, 180.0]]
    assert det._find_sb_near(gray, pattern, options, isolated) is None
    assert det._find_sb_near(gray, pattern, options, np.full((54, 2), np.nan)) is None
    assert det._find_sb_near(gray, pattern, options, grid(50.0, 50.0, 65.0)) is None


def test_without_a_good_second_opinion_the_board_is_not_found(
    near_board: Rendered, monkeypatch: pytest.MonkeyPatch
) -> None:
    wrong = _misassembled(near_board.uv.reshape(6, 9, 2), "rows")
    monkeypatch.setattr(det.cv2, "findChessboardCorners", FakeFinder(wrong))
    monkeypatch.setattr(
        det.cv2, "findChessboardCornersSB", lambda image, pattern_size, flags=0: (False, None)
    )
    assert detect(near_board.image, BOARD) is None
    hint = DetectionHint(20.0, "classic")
    found, after = detect_next(near_board.image, BOARD, hint)
    assert found is None and after == replace(hint, sb_probe_ns=0)
    # The sector-based detector's grid passes the same test: mis-assembled, it is refused.
    sb = FakeFinder(wrong)
    monkeypatch.setattr(det.cv2, "findChessboardCornersSB", sb)
    assert detect(near_board.image, BOARD) is None
    assert detect(near_board.image, BOARD, options=DetectorOptions(method="sb")) is None
    assert len(sb.widths) == 2


# --------------------------------------------------------------------------- chunk starts


def test_chunk_starts_are_the_first_log_times_of_the_chunks(small_bag: Path) -> None:
    (file,) = small_bag.glob("*.mcap")
    with file.open("rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    assert len(chunks) >= 3  # 1 MB chunks of 2.3 MB of incompressible frames
    times = [m.log_time_ns for m in iter_raw(small_bag)]
    with BagWindows(small_bag) as bag:
        starts = bag.chunk_starts_ns
    assert isinstance(starts, tuple) and len(starts) == len(chunks)
    assert list(starts) == sorted(starts) and len(set(starts)) == len(starts)
    assert starts[0] == times[0]
    assert set(starts) <= set(times)
    assert list(starts) == sorted(c.message_start_time for c in chunks)
    # Each chunk ends just before the next one starts: a chunk start is where reading
    # from the chunk index begins.
    for c in chunks:
        later = [t for t in times if t > c.message_end_time]
        assert not later or min(later) in starts
    # A property of the file, whatever topics are read.
    with BagWindows(small_bag, [RIGHT]) as bag:
        assert bag.chunk_starts_ns == starts


def test_a_db3_bag_has_no_chunk_starts(tmp_path: Path) -> None:
    records = list(itertools.islice(_small_records(), 6))
    path = write_image_bag(tmp_path / "db3", records, storage="sqlite3")
    with BagWindows(path) as bag:
        assert bag.info.storage == "sqlite3"
        assert bag.chunk_starts_ns == ()
        assert [m.log_time_ns for m in bag.messages()] == [r.stamp_ns for r in records]


# --------------------------------------------------------------------------- resume, neighbour


@pytest.fixture(scope="module")
def moving_db3(moving_bag: MovingBag, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The moving bag's messages in a sqlite3 bag: no chunk index, so every skip ahead
    resumes two frame periods before the pair due."""
    return write_messages_bag(
        tmp_path_factory.mktemp("moving_db3") / "holds",
        iter_raw(moving_bag.path),
        storage="sqlite3",
        compression="none",
    )


def _record_windows(monkeypatch: pytest.MonkeyPatch) -> list[tuple[int | None, int | None]]:
    """The (start, stop) of every window the segment workers read (in-process only)."""
    got: list[tuple[int | None, int | None]] = []
    original = BagWindows.messages

    def messages(
        self: BagWindows,
        start_ns: int | None = None,
        stop_ns: int | None = None,
        *,
        topics: Collection[str] | None = None,
    ) -> Iterator[RawMessage]:
        if topics is None:  # (the slop estimate reads one topic from the start)
            got.append((start_ns, stop_ns))
        return original(self, start_ns, stop_ns, topics=topics)

    monkeypatch.setattr(BagWindows, "messages", messages)
    return got


@pytest.mark.parametrize("segment_s", [2.0, 0.5])
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_after_a_skip_ahead_every_examined_pair_has_its_neighbour(
    moving_bag: MovingBag,
    moving_db3: Path,
    storage: str,
    segment_s: float,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    path = moving_bag.path if storage == "mcap" else moving_db3
    options = OfflineOptions(workers=1, segment_s=segment_s)
    segments = _record_segments(monkeypatch)
    windows = _record_windows(monkeypatch)
    views = collect_views(path, BOARD, options=options)
    with BagWindows(path) as bag:
        chunks, info = bag.chunk_starts_ns, bag.info
    assert (len(chunks) > 20) == (storage == "mcap")  # 2 frames per chunk
    jobs = bag_segments.segment_windows(info.start_ns, info.end_ns, int(segment_s * 1e9))
    assert len(segments) == len(jobs) == (1 if segment_s == 2.0 else 4)
    stamps = moving_bag.stamps  # = log times in this bag
    period = int(np.diff(stamps).max())
    examined = resumes = 0
    for (a, b), seg in zip(jobs, segments, strict=True):
        for r in seg.results:
            if r.skipped is not None or r.left is None:
                continue
            examined += 1
            i = moving_bag.frame(r.stamp_ns)
            if i == 0:  # the bag's first pair has no predecessor
                continue
            assert r.previous is not None, (storage, i)
            assert r.previous.stamp_ns == stamps[i - 1]
            # The detection's corners tracked into the preceding frame: where they were.
            err = np.linalg.norm(
                r.previous.image_points - moving_bag.uv_left[i - 1][r.previous.point_ids], axis=1
            )
            assert len(err) >= 50 and np.median(err) < 0.2, (i, np.median(err))
        starts = [s for s, stop in windows if stop == b]
        assert starts[0] == a - MOTION_GATE_MAX_GAP_NS
        for s in starts[1:]:  # the skips ahead: s is a log time (= stamp here)
            assert s is not None
            resumes += 1
            before = [r for r in seg.results if r.stamp_ns < s]
            after = [r for r in seg.results if r.stamp_ns >= s]
            setter = before[-1]  # the pair that set the next one due
            assert setter.skipped in (None, "moving")
            wait_s = options.min_interval_s if setter.skipped is None else options.moving_stride_s
            due = setter.stamp_ns + int(wait_s * 1e9)
            # Never past the pair due nor more than its neighbour's neighbour before it ...
            assert due - 2 * period <= s <= due
            # ... and never in the chunk before the one holding it (MCAP).
            assert bisect.bisect_right(chunks, s) == bisect.bisect_right(chunks, due)
            if storage == "sqlite3":
                assert due - s >= 2 * period - 2  # no chunk to start at: two periods early
            if not after:
                continue
            # The first pair read is only the neighbour of the next one examined ...
            assert after[0].skipped == "interval"
            nxt = next((r for r in after if r.skipped != "interval"), None)
            if nxt is not None:  # ... which is the pair due, or the one after it.
                j = int(np.searchsorted(stamps, due))
                assert moving_bag.frame(nxt.stamp_ns) in (j, j + 1), (s, due, nxt.stamp_ns)
    assert resumes >= 4 and examined >= 3
    assert examined == views.stats["boards_found"]


def test_one_or_two_workers_select_the_same_views(moving_bag: MovingBag) -> None:
    def run(workers: int) -> offline.CollectedViews:
        return collect_views(
            moving_bag.path, BOARD, options=OfflineOptions(workers=workers, segment_s=0.5)
        )

    # Bit-identical: a segment's result depends on its window only (hints start afresh in
    # each segment), whatever worker processes it and in whatever order.
    one, two, again = run(1), run(2), run(2)
    assert one.stats == two.stats == again.stats
    assert one.stats["detected"] >= 4 and one.stats["used"] >= 3
    assert len(one.pairs) == len(two.pairs) == len(again.pairs)
    for (l1, r1), (l2, r2), (l3, r3) in zip(one.pairs, two.pairs, again.pairs, strict=True):
        assert r1 is not None and r2 is not None and r3 is not None
        assert (
            (l1.stamp_ns, r1.stamp_ns) == (l2.stamp_ns, r2.stamp_ns) == (l3.stamp_ns, r3.stamp_ns)
        )
        for a, b, c in ((l1, l2, l3), (r1, r2, r3)):
            np.testing.assert_array_equal(a.image_points, b.image_points)
            np.testing.assert_array_equal(a.image_points, c.image_points)


# --------------------------------------------------------------------------- robust passes

NO_GATE = CalibrationOptions(gate=QualityGate(enabled=False))
PLAIN = CalibrationOptions(robust=False, gate=QualityGate(enabled=False))


def _record_losses(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The loss of every bundle adjustment calibrate_* runs ("linear" or "soft_l1")."""
    got: list[str] = []
    original = calibrate_module.refine

    def refine(*args: object, **kwargs: object) -> object:
        got.append(str(kwargs.get("loss", "linear")))
        return original(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(calibrate_module, "refine", refine)
    return got


def _stereo_pairs() -> list[tuple[Detection, Detection]]:
    """15 synthetic stereo views (test/_scenes.py), 0.2 px noise."""
    return _scenes.stereo_views(seed=1, n=15, noise_px=0.2)


def test_robust_passes_are_skipped_on_clean_data(monkeypatch: pytest.MonkeyPatch) -> None:
    pairs = _stereo_pairs()
    losses = _record_losses(monkeypatch)
    robust = calibrate_stereo(pairs, BOARD, options=NO_GATE)
    robust_losses = list(losses)
    losses.clear()
    plain = calibrate_stereo(pairs, BOARD, options=PLAIN)
    # Two mono fits and the joint one each way: no soft-L1 pass, no refit on inliers.
    assert robust_losses == losses == ["linear"] * 3
    assert robust.left.outliers == robust.right.outliers == 0
    assert robust.left.n_points == robust.right.n_points == 15 * 54
    # The same minimum. Not bit-identical: the robust path starts the joint fit from the
    # mono-refined poses, the plain one from the closed-form poses, so the solver stops
    # within its tolerance of the minimum (measured: 1e-8 relative on K, 1e-6 sigma).
    assert robust.rms_px == pytest.approx(plain.rms_px, rel=1e-12)
    for a, b in ((robust.left, plain.left), (robust.right, plain.right)):
        for name in ("fx", "fy", "cx", "cy"):
            assert abs(getattr(a.camera, name) - getattr(b.camera, name)) < 1e-4 * a.sigma[name]
        np.testing.assert_allclose(a.camera.D, b.camera.D, rtol=1e-4, atol=1e-7)
        assert a.sigma == pytest.approx(b.sigma, rel=1e-6)
    assert abs(robust.baseline_m - plain.baseline_m) < 1e-4 * robust.sigma_baseline_m
    np.testing.assert_allclose(robust.R, plain.R, atol=1e-7)
    # Mono: one least-squares fit (with its covariance), no soft-L1 pass, no refit.
    losses.clear()
    mono = calibrate_mono([p[0] for p in pairs], BOARD, options=NO_GATE)
    assert losses == ["linear"]
    assert np.isfinite(mono.sigma["fx"]) and mono.sigma["fx"] > 0
    mono_plain = calibrate_mono([p[0] for p in pairs], BOARD, options=PLAIN)
    assert mono.outliers == 0
    assert mono.rms_px == pytest.approx(mono_plain.rms_px, rel=1e-12)
    assert abs(mono.camera.fx - mono_plain.camera.fx) < 1e-4 * mono.sigma["fx"]


def test_gross_outliers_in_one_right_view_are_dropped(monkeypatch: pytest.MonkeyPatch) -> None:
    pairs = _stereo_pairs()
    clean = calibrate_stereo(pairs, BOARD, options=NO_GATE)
    rng = np.random.default_rng(51)
    left, right = pairs[7]
    uv = right.image_points.copy()
    bad = rng.choice(len(uv), 3, replace=False)
    uv[bad] += rng.uniform(5.0, 10.0, (3, 2)) * rng.choice([-1.0, 1.0], (3, 2))
    dirty = [*pairs[:7], (left, Detection(uv, right.point_ids, right.image_size)), *pairs[8:]]
    losses = _record_losses(monkeypatch)
    robust = calibrate_stereo(dirty, BOARD, options=NO_GATE)
    assert losses.count("soft_l1") == 1  # the right camera's robust pass; the left one skips it
    plain = calibrate_stereo(dirty, BOARD, options=PLAIN)
    assert 3 <= robust.right.outliers <= 4 and robust.left.outliers == 0
    assert robust.right.n_points == 15 * 54 - robust.right.outliers
    assert plain.right.outliers == 0
    true_baseline = float(np.linalg.norm(_scenes.T_RIG))
    assert abs(robust.right.camera.fx - _scenes.RIGHT.fx) < 3 * robust.right.sigma["fx"]
    assert abs(robust.baseline_m - true_baseline) < 3 * robust.sigma_baseline_m
    # Least squares is bent by the three points: it moves away from the outlier-free fit
    # (in its standard deviations) many times more than the robust fit does, and its RMS
    # doubles. (Against the truth 3 of 810 points hide within the noise of 15 views.)
    estimates = {
        "right fx": (
            robust.right.camera.fx,
            plain.right.camera.fx,
            clean.right.camera.fx,
            clean.right.sigma["fx"],
        ),
        "baseline": (robust.baseline_m, plain.baseline_m, clean.baseline_m, clean.sigma_baseline_m),
    }
    for name, (with_robust, with_plain, outlier_free, sigma) in estimates.items():
        dev_robust = abs(with_robust - outlier_free) / sigma
        dev_plain = abs(with_plain - outlier_free) / sigma
        assert dev_robust < 0.1 and dev_plain > 0.3 and dev_plain > 5 * dev_robust, name
    assert robust.rms_px == pytest.approx(clean.rms_px, rel=0.01)
    assert plain.rms_px > 1.5 * clean.rms_px


# --------------------------------------------------------------------------- zero stamps


def test_header_stamps_that_never_advance_fall_back_to_log_times(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A driver that leaves every header stamp 0: pairing and the detection interval use the
    bag's log times, so every still of the sample bag is used as with real stamps."""
    src = ROOT / "bags" / "stereo_chessboard"
    store = jazzy_typestore()
    msgs = []
    for raw in iter_raw(src, [LEFT, RIGHT]):
        m = store.deserialize_cdr(raw.data, raw.msgtype)
        m.header.stamp.sec = 0
        m.header.stamp.nanosec = 0
        msgs.append(
            RawMessage(
                raw.topic, raw.msgtype, raw.log_time_ns, bytes(store.serialize_cdr(m, raw.msgtype))
            )
        )
    zero = write_messages_bag(tmp_path / "zero", msgs)
    target = read_truth(src).target()
    real = collect_views(src, target)
    with caplog.at_level("WARNING", logger="calib_ros.calibration.views"):
        fixed = collect_views(zero, target)
    assert any("do not advance" in r.getMessage() for r in caplog.records)
    assert fixed.stats["pairs"] == real.stats["pairs"] == 36
    assert fixed.stats["detected"] == real.stats["detected"]
    assert len(fixed.pairs) == len(real.pairs) >= 30
    for (fl, fr), (rl, rr) in zip(fixed.pairs, real.pairs, strict=True):
        assert fr is not None and rr is not None
        np.testing.assert_array_equal(fl.image_points, rl.image_points)
        np.testing.assert_array_equal(fr.image_points, rr.image_points)


# --------------------------------------------------------------------------- review fixes


def _still_board(z: float) -> tuple[np.ndarray, object]:
    from scipy.spatial.transform import Rotation

    from calib_ros.synth.render import RenderOptions, render_view
    from calib_ros.synth.rig import default_left_camera

    board = chessboard(9, 6, 0.03)
    R = Rotation.from_euler("xyz", (10, -15, 0), degrees=True).as_matrix()
    t = np.array([-0.1, 0.0, z]) - R @ np.array([4 * 0.03, 2.5 * 0.03, 0.0])
    img = render_view(
        default_left_camera(),
        board,
        R,
        t,
        options=RenderOptions(blur_sigma_px=0.6, noise_sigma=1.0),
        rng=np.random.default_rng(0),
    )
    return img, board


@pytest.mark.parametrize("z", [0.6, 1.2])
def test_the_motion_gate_ignores_exposure_changes_and_motion_away_from_the_board(z: float) -> None:
    img, board = _still_board(z)
    base = motion_thumbnail(img)
    found = detect(img, board)
    assert found is not None
    box = bag_segments._grown_box(found.image_points)
    # Exposure: a gain is taken out (x 1.3 saturates the white squares: not a pure gain,
    # which the board's region still absorbs; the whole image read 0.77 px at 1.2 m).
    for gain, region, limit in ((1.1, None, 0.1), (1.3, box, 0.3)):
        brighter = np.clip(img.astype(np.float32) * gain, 0, 255).astype(np.uint8)
        assert apparent_motion_px(motion_thumbnail(brighter), base, 640, region=region) < limit, (
            gain,
            region,
        )

    def with_stripes(shift: int) -> np.ndarray:
        a = img.copy()
        x = np.arange(640)
        a[:, 440:] = (128 + 100 * np.sign(np.sin((x + shift) / 6.0)))[None, 440:]
        return a

    now, then = motion_thumbnail(with_stripes(4)), motion_thumbnail(with_stripes(0))
    assert apparent_motion_px(now, then, 640) > 2.0  # the whole image: "moving"
    assert apparent_motion_px(now, then, 640, region=box) < 2.0  # around the board: still
    # A region off the image, or too small, falls back to the whole image.
    assert apparent_motion_px(
        now, then, 640, region=(-500, -500, -400, -400)
    ) == apparent_motion_px(now, then, 640)


def test_small_noisy_boards_pass_the_scaled_cross_ratio_limit() -> None:
    """Corner noise moves a cross ratio by noise / spacing: far boards (corners 3.5-6 px
    apart, noise 6 grey levels) read up to ~0.26 while within 1 px of the truth."""
    from scipy.spatial.transform import Rotation

    from calib_ros.synth.render import RenderOptions, render_view, visible_corners
    from calib_ros.synth.rig import default_left_camera

    board, cam = chessboard(9, 6, 0.03), default_left_camera()
    accurate = refused = 0
    for seed in range(24):
        rng = np.random.default_rng(seed)
        R = Rotation.from_euler(
            "xyz", (rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(-30, 30)), degrees=True
        ).as_matrix()
        t = np.array(
            [rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(2.3, 3.3)]
        ) - R @ np.array([0.12, 0.075, 0.0])
        vis = visible_corners(cam, board, R, t)
        if len(vis.ids) != 54:
            continue
        img = render_view(
            cam, board, R, t, options=RenderOptions(blur_sigma_px=1.2, noise_sigma=6.0), rng=rng
        )
        unchecked = detect(img, board, options=DetectorOptions(max_cross_ratio_error=0))
        if unchecked is None:
            continue
        uv = vis.uv[np.argsort(vis.ids)]
        if np.abs(unchecked.image_points - uv).max() > 1.0:
            continue
        accurate += 1
        refused += detect(img, board) is None
    assert accurate >= 10
    assert refused == 0
