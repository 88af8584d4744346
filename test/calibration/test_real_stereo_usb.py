"""The real stereo set (test/data/real/stereo_usb_640x480: 30 JPEG pairs of a dual-lens USB
camera, chessboard 8 x 11 inner corners, 12 mm, published baseline 49.30 mm) through the
real CLI, against OpenCV measured in the same test (bench/bench_real.py's recipes)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib_ros.calibration import detection as det
from calib_ros.cli.main import main
from calib_ros.core.targets import chessboard
from calib_ros.io.session import load_session

ROOT = Path(__file__).resolve().parents[2]
IMAGES = ROOT / "test" / "data" / "real" / "stereo_usb_640x480" / "images"
BOARD = chessboard(8, 11, 0.012)
PATTERN = BOARD.faces[0].pattern
PUBLISHED_BASELINE_M = 0.04930  # reference/stereo_params.yml: |T| = 49.30 mm

sys.path.insert(0, str(ROOT / "bench"))
from bench_real import StereoSet, compare, judge_corners  # noqa: E402

FAST = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK


def gray(name: str) -> np.ndarray:
    img = cv2.imread(str(IMAGES / name), cv2.IMREAD_GRAYSCALE)
    assert img is not None, name
    return img


def _max_corner_gap(a, b) -> float:
    assert np.array_equal(a.point_ids, b.point_ids)
    return float(np.linalg.norm(a.image_points - b.image_points, axis=1).max())


# ----------------------------------------------------------------------------- failure modes


def test_fast_check_loses_a_dark_low_contrast_board_the_thorough_search_finds() -> None:
    # leftPic17: dark (mean grey 91, 5-95 % range 22-147). FAST_CHECK rejects it; the
    # classic detector without it finds it.
    g = gray("leftPic17.jpg")
    assert not cv2.findChessboardCorners(g, (8, 11), flags=FAST)[0]
    assert cv2.findChessboardCorners(g, (8, 11), flags=FAST & ~cv2.CALIB_CB_FAST_CHECK)[0]
    found = det.detect(g, BOARD, options=det.DetectorOptions(method="classic", thorough=True))
    assert found is not None and len(found) == 88
    assert det.detect(g, BOARD, options=det.DetectorOptions(method="classic")) is None
    # the same corners as a different detector's, in the same canonical order
    judge = judge_corners(g, PATTERN, None)
    assert judge is not None and _max_corner_gap(found, judge) < 1.0


def test_sb_with_normalize_or_no_flags_loses_a_board_exhaustive_finds() -> None:
    # rightPic05: SB with NORMALIZE_IMAGE (the stream fallback) and with flags 0 miss it;
    # SB EXHAUSTIVE | NORMALIZE_IMAGE and the classic detector find it.
    g = gray("rightPic05.jpg")
    for flags in (cv2.CALIB_CB_NORMALIZE_IMAGE, 0):
        assert not cv2.findChessboardCornersSB(g, (8, 11), flags=flags)[0]
    assert det.detect(g, BOARD, options=det.DetectorOptions(method="sb")) is None
    sb = det.detect(g, BOARD, options=det.DetectorOptions(method="sb", thorough=True))
    auto = det.detect(g, BOARD, options=det.DetectorOptions(thorough=True))
    assert sb is not None and auto is not None and len(sb) == len(auto) == 88
    assert _max_corner_gap(sb, auto) < 1.0


def test_a_stream_finds_the_dark_board_after_a_frame_with_the_board() -> None:
    # The real set served as a stream (stream options, hints chained). A single method's
    # fast step loses leftPic17 (classic: FAST_CHECK) and rightPic05 (SB: NORMALIZE_IMAGE
    # only); the thorough retry after a frame that had the board finds both, as the
    # stills' detector does. (The stream's "auto" finds both already: each board is found
    # by the other method.)
    for method, prev, name in (("classic", "leftPic16.jpg", "leftPic17.jpg"),
                               ("sb", "rightPic04.jpg", "rightPic05.jpg")):
        stream = det.DetectorOptions(method=method)
        assert det.detect(gray(name), BOARD, options=stream) is None
        first, hint = det.detect_next(gray(prev), BOARD, det.DetectionHint(), options=stream)
        assert first is not None and hint.found
        found, after = det.detect_next(gray(name), BOARD, hint, options=stream)
        still = det.detect(gray(name), BOARD,
                           options=det.DetectorOptions(method=method, thorough=True))
        assert found is not None and still is not None and after.found
        assert _max_corner_gap(found, still) < 1e-9
        # the whole set as one stream per camera: every board the stills' detector finds
        n = 0
        for side in ("left", "right"):
            hint = det.DetectionHint()
            for k in range(1, 31):
                got, hint = det.detect_next(gray(f"{side}Pic{k:02d}.jpg"), BOARD, hint,
                                            options=stream)
                n += got is not None
        assert n == 59, method  # leftPic07: no OpenCV detector finds it


def test_a_board_no_opencv_detector_finds_is_not_invented(monkeypatch) -> None:
    # leftPic07: no flag combination of either OpenCV detector finds it (bench_real --flags).
    g = gray("leftPic07.jpg")
    assert not cv2.findChessboardCorners(g, (8, 11))[0]
    # The stills' search tries each detector's fullest flags once, nothing before them
    # (FAST_CHECK, SB with NORMALIZE_IMAGE or flags 0 find no board that these miss).
    tried = []

    def spy(name: str):
        real = getattr(cv2, name)

        def find(img, size, flags):
            tried.append((name, flags))
            return real(img, size, flags=flags)
        return find

    for name in ("findChessboardCorners", "findChessboardCornersSB"):
        monkeypatch.setattr(det.cv2, name, spy(name))
    assert det.detect(g, BOARD, options=det.DetectorOptions(thorough=True)) is None
    assert tried == [("findChessboardCorners", FAST & ~cv2.CALIB_CB_FAST_CHECK),
                     ("findChessboardCornersSB",
                      cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_NORMALIZE_IMAGE)]


def test_the_stills_search_finds_the_corners_of_the_fast_search() -> None:
    # Without FAST_CHECK the classic detector finds the same corners whenever it finds a
    # board with it (FAST_CHECK only rejects early): dropping that step changes no corner.
    for name in ("leftPic01.jpg", "rightPic05.jpg", "leftPic23.jpg"):
        fast = det.detect(gray(name), BOARD, options=det.DetectorOptions())
        still = det.detect(gray(name), BOARD, options=det.DetectorOptions(thorough=True))
        assert fast is not None and still is not None
        assert np.array_equal(fast.image_points, still.image_points)


# ----------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("real")
    session = out / "session.json"
    argv = ["calibrate", "--no-progress", "--left-images", str(IMAGES / "leftPic*.jpg"),
            "--right-images", str(IMAGES / "rightPic*.jpg"), "--board", "chessboard",
            "--cols", "8", "--rows", "11", "--square", "0.012", "--json", "--no-report",
            "--save-session", str(session)]
    return argv, session


@pytest.mark.slow
def test_real_set_uses_every_pair_opencv_finds_and_matches_opencv(cli_run, capsys) -> None:
    argv, session = cli_run
    code = main(argv)
    out, err = capsys.readouterr()
    res = json.loads(out)
    lefts = sorted(IMAGES.glob("leftPic*.jpg"))
    verdicts = {v["files"][0]: v["verdict"] for v in res["image_verdicts"]}
    assert len(verdicts) == len(lefts)
    assert not any("moving" in v for v in verdicts.values()), verdicts  # stills
    # Exit 0 (the gate passes the default command); depends on the gate as merged.
    assert code in (0,), (res.get("error"), err)
    # OpenCV's best recipe measured here on every pair, and cross-validated with ours on
    # the same views and folds, judged on a third detector's corners (SB EXHAUSTIVE |
    # NORMALIZE_IMAGE: bench_real's judge without ACCURACY, 5x faster)
    ours = {int(a.stamp_ns): (a, b) for a, b in load_session(session).pairs}
    assert len(ours) == res["views_used"]
    c = compare(StereoSet(IMAGES, "leftPic*.jpg", "rightPic*.jpg", BOARD), folds=5, ours=ours,
                judge_flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_NORMALIZE_IMAGE)
    # every pair where OpenCV finds both boards is used, at most one lost
    assert c.pairs_opencv >= 29 and len(c.lost) <= 1, c.lost
    assert all(verdicts[name] != "used" for name in c.lost)
    assert res["views_used"] >= c.pairs_opencv - 1
    # baseline: within 1 % of OpenCV's (same images, measured here) and of the published
    baseline = res["stereo"]["baseline"]
    assert abs(baseline / c.baseline_cv_m - 1) < 0.01
    assert abs(baseline / PUBLISHED_BASELINE_M - 1) < 0.01
    # ... and the published baseline within 2 of our sigmas
    sigma = res["stereo"]["sigma_baseline"]
    assert abs(baseline - PUBLISHED_BASELINE_M) <= 2 * sigma, (baseline, sigma)
    # out-of-sample figures in the JSON, beside the in-sample ones
    cv = res["cross_validation"]
    assert cv["folds"] == 5 and len(cv["per_fold_epipolar_px"]) == 5
    assert res["stereo"]["epipolar_px"] <= cv["epipolar_px"] < 0.2
    assert res["stereo"]["rms_px"] <= cv["reprojection_px"] < 0.5
    assert set(cv["halves"]["z"]) == {f"{s}_{p}" for s in ("left", "right")
                                      for p in ("fx", "fy", "cx", "cy")} | {"baseline"}
    assert "cross_validation" in res["timing_s"]
    # cross-validated epipolar error no worse than OpenCV's best recipe
    assert c.common >= c.pairs_opencv - 1
    assert c.ours_epipolar_px <= c.cv_epipolar_px, (c.ours_epipolar_px, c.cv_epipolar_px)
    assert c.ours_epipolar_px < 0.2
