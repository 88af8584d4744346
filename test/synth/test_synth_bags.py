"""The committed sample bags (bags/) agree with their truth.yaml."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from calib_ros.io.bags import read_stereo
from calib_ros.io.truth import read_truth
from calib_ros.synth.scenes import scene_from_truth

BAGS = {  # name: (sequence, board type, frames)
    "stereo_chessboard": ("good", "chessboard", 36),
    "stereo_charuco": ("good", "charuco", 26),
    "fronto_chessboard": ("fronto", "chessboard", 8),
    "corner_chessboard": ("corner", "chessboard", 8),
}


@pytest.fixture(scope="module", params=sorted(BAGS))
def bag(request: pytest.FixtureRequest, bags_dir: Path) -> tuple[str, Path]:
    path = bags_dir / request.param
    if not (path / "metadata.yaml").is_file():
        pytest.fail(f"{path} is missing: run bags/generate.sh")
    return request.param, path


def test_bag_frames_stamps_and_images_match_truth(bag: tuple[str, Path]) -> None:
    name, path = bag
    sequence, board, n = BAGS[name]
    truth = read_truth(path)
    assert (truth.sequence, truth.board["type"], len(truth.frames)) == (sequence, board, n)
    stream = read_stereo(path)
    frames = list(stream)
    assert len(frames) == n and stream.stats.unmatched_left == 0  # type: ignore[attr-defined]
    period = 1e9 / truth.rate_hz
    for f, t in zip(frames, truth.frames, strict=True):
        assert f.left.stamp_ns == t.stamp_ns and f.right.stamp_ns == t.right_stamp_ns
        assert f.left.frame_id == truth.left_frame_id == "left_camera_optical_frame"
        assert f.right.frame_id == truth.right_frame_id == "right_camera_optical_frame"
        assert f.left.encoding == f.right.encoding == truth.encoding == "mono8"
        assert f.left.image_size == truth.left.image_size == (640, 480)
        assert f.right.image_size == truth.right.image_size
        assert abs(t.stamp_ns - truth.frames[0].stamp_ns - t.index * period) <= 1
    # chessboard frames show the whole board in both images; ChArUco boards are kept close
    # enough to decode their markers and may leave the image near its corners
    n_points = len(truth.target().point_ids)
    whole = [len(t.left.ids) == len(t.right.ids) == n_points for t in truth.frames]
    assert np.mean(whole) >= (1.0 if board == "chessboard" else 0.8)


def test_bag_pixels_rerender_from_truth(bag: tuple[str, Path]) -> None:
    _, path = bag
    truth = read_truth(path)
    scene = scene_from_truth(truth)
    frames = list(read_stereo(path))
    for i in range(2):
        left, right = scene.render_frame(i)
        for mine, stored in ((left, frames[i].left.array), (right, frames[i].right.array)):
            # Identical on the machine that wrote the bags; another numpy/OpenCV build may
            # round a few float32 operations differently, hence the small allowance.
            diff = np.abs(mine.astype(int) - stored.astype(int))
            assert np.mean(diff != 0) < 1e-3 and diff.max() <= 2


def test_bag_corners_detected_by_opencv_match_truth(bag: tuple[str, Path]) -> None:
    name, path = bag
    truth = read_truth(path)
    target = truth.target()
    frames = list(read_stereo(path))
    pattern = target.faces[0].pattern
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    errors = []
    for i in (0, len(frames) // 2, len(frames) - 1):
        for img, tr in ((frames[i].left.array, truth.frames[i].left),
                        (frames[i].right.array, truth.frames[i].right)):
            if truth.board["type"] == "chessboard":
                found, c = cv2.findChessboardCorners(np.ascontiguousarray(img),
                                                     (pattern.cols, pattern.rows))
                assert found, f"{name} frame {i}: chessboard not found"
                c = cv2.cornerSubPix(np.ascontiguousarray(img),
                                     c.reshape(-1, 1, 2).astype(np.float32), (5, 5), (-1, -1),
                                     crit).reshape(-1, 2)
                d = np.linalg.norm(c[:, None] - tr.uv[None], axis=2).min(axis=1)
            else:
                c, ids, _, _ = cv2.aruco.CharucoDetector(pattern.cv_board).detectBoard(
                    np.ascontiguousarray(img))
                # measured on frames 0, 18, 35: 21 to 40 of the 40 visible corners
                assert ids is not None and len(ids) >= 0.4 * len(tr.ids)
                assert set(ids.ravel().tolist()) <= set(tr.ids.tolist())
                lookup = dict(zip(tr.ids.tolist(), tr.uv, strict=True))
                d = np.linalg.norm(c.reshape(-1, 2) - np.array([lookup[k] for k in ids.ravel()]),
                                   axis=1)
            errors.append(d)
    d = np.concatenate(errors)
    # measured: median 0.058-0.069 px, max 0.14-0.22 px (noise 0.5, blur 0.6)
    assert np.median(d) < 0.15 and d.max() < 0.3, (np.median(d), d.max())


def test_truth_header_is_the_mapping_without_frames(bag: tuple[str, Path],
                                                    tmp_path: Path) -> None:
    """load_truth_header parses only the text before ``frames`` and gives the same keys."""
    from calib_ros.io.truth import load_truth_header, load_yaml_mapping

    path = bag[1] / "truth.yaml"
    full = load_yaml_mapping(path)
    assert full["frames"]
    header = load_truth_header(path)
    assert header == {k: v for k, v in full.items() if k != "frames"}
    # a key after the frames (a hand-edited file): the whole file is parsed
    edited = tmp_path / "truth.yaml"
    edited.write_text(path.read_text() + "note: hand-edited\n")
    assert load_truth_header(edited)["note"] == "hand-edited"
    assert "frames" not in load_truth_header(edited)
