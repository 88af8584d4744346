"""Saved sessions: bit-exact round trips, an identical re-solve, one clear error per bad file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from calib_ros.calibration.calibrate import CalibrationOptions, QualityGate, calibrate_stereo
from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import SessionError
from calib_ros.core.observations import Detection
from calib_ros.core.rotation import rotvec_to_matrix
from calib_ros.core.targets import Target, charuco, chessboard
from calib_ros.io.session import (
    SESSION_FORMAT,
    SESSION_VERSION,
    Session,
    load_session,
    save_session,
    session_from_pairs,
)

SIZE = (640, 480)
TARGET = chessboard(9, 6, 0.03)


def _pairs(n: int, *, seed: int = 0, noise_px: float = 0.1
           ) -> list[tuple[Detection, Detection]]:
    """n synthetic stereo views of TARGET, all corners inside both images."""
    rng = np.random.default_rng(seed)
    left = CameraModel(SIZE, [[600, 0, 320], [0, 605, 240], [0, 0, 1]],
                       [-0.2, 0.05, 0.001, -0.001, 0])
    right = CameraModel(SIZE, [[610, 0, 315], [0, 612, 245], [0, 0, 1]],
                        [-0.18, 0.04, 0, 0.001, 0])
    R = rotvec_to_matrix(np.array([0.01, -0.02, 0.005]))
    T = np.array([-0.1, 0.002, 0.001])
    obj, ids = TARGET.object_points, TARGET.point_ids
    out: list[tuple[Detection, Detection]] = []
    while len(out) < n:
        Rb = rotvec_to_matrix(np.array([*rng.uniform(-0.5, 0.5, 2), rng.uniform(-0.3, 0.3)]))
        z = rng.uniform(0.45, 0.8)
        t = np.array([rng.uniform(-0.1, 0.1) * z / 0.6, rng.uniform(-0.07, 0.07) * z / 0.6, z])
        t = t - Rb @ obj.mean(axis=0)
        dets = []
        for cam, Rc, Tc in ((left, np.eye(3), np.zeros(3)), (right, R, T)):
            uv = cam.project_world(Rc @ Rb, Rc @ t + Tc, obj)
            uv = uv + rng.normal(0, noise_px, uv.shape)
            if not (np.isfinite(uv).all() and (uv > 1).all() and (uv[:, 0] < SIZE[0] - 2).all()
                    and (uv[:, 1] < SIZE[1] - 2).all()):
                break
            stamp = 1_700_000_000_000_000_000 + 33_333_333 * len(out) + 17 * len(dets)
            dets.append(Detection(uv, ids, SIZE, float(rng.uniform(10, 100)), stamp))
        if len(dets) == 2:
            out.append((dets[0], dets[1]))
    return out


def _session(pairs: list[tuple[Detection, Detection]] | None = None) -> Session:
    return session_from_pairs(
        pairs if pairs is not None else _pairs(4), TARGET,
        source={"bag": Path("/data/rig.mcap"), "topics": ["/left/image_raw", "/right/image_raw"]},
        detector={"subpix_window": 5, "downscale": 0.5, "fast_check": True},
        stats={"kept": 4, "blurred": 7, "moving": 2, "one_camera_only": 1})


def _assert_same(a: Detection, b: Detection) -> None:
    assert np.array_equal(a.image_points, b.image_points)  # bit for bit: no tolerance
    assert a.image_points.tobytes() == b.image_points.tobytes()
    assert np.array_equal(a.point_ids, b.point_ids)
    assert a.point_ids.dtype == b.point_ids.dtype == np.int64
    assert a.image_size == b.image_size
    assert a.stamp_ns == b.stamp_ns
    assert a.sharpness == b.sharpness or (np.isnan(a.sharpness) and np.isnan(b.sharpness))


def _write_doc(path: Path, doc: dict) -> Path:
    path.write_text(json.dumps(doc), encoding="utf-8")
    return path


@pytest.fixture
def saved(tmp_path: Path) -> tuple[Path, Session]:
    session = _session()
    path = tmp_path / "session.json"
    save_session(path, session)
    return path, session


def test_round_trip_is_bit_exact_with_metadata(saved: tuple[Path, Session]) -> None:
    path, session = saved
    loaded = load_session(path, expect_target=TARGET, expect_image_size=SIZE)
    assert loaded.is_stereo
    assert len(loaded.pairs) == len(session.pairs)
    for (al, ar), (bl, br) in zip(session.pairs, loaded.pairs, strict=True):
        _assert_same(al, bl)
        assert ar is not None and br is not None
        _assert_same(ar, br)
    assert loaded.target.describe() == TARGET.describe()
    assert loaded.image_size_left == loaded.image_size_right == SIZE
    assert loaded.source == {"bag": "/data/rig.mcap",
                             "topics": ["/left/image_raw", "/right/image_raw"]}
    assert loaded.detector == session.detector
    assert loaded.stats == session.stats
    assert loaded.created == session.created and loaded.version == SESSION_VERSION
    doc = json.loads(path.read_text())
    assert doc["format"] == SESSION_FORMAT and doc["version"] == SESSION_VERSION
    assert set(doc["views"][0]) == {"stamp_ns", "left", "right"}


def test_mono_session_round_trip_and_nan_sharpness(tmp_path: Path) -> None:
    dets = [p[0] for p in _pairs(3, seed=4)]
    dets[1] = Detection(dets[1].image_points, dets[1].point_ids, SIZE)  # NaN sharpness, stamp 0
    session = session_from_pairs([(d, None) for d in dets], TARGET)
    path = tmp_path / "mono.json"
    save_session(path, session)
    loaded = load_session(path)
    assert not loaded.is_stereo and loaded.image_size_right is None
    assert all(r is None for _, r in loaded.pairs)
    for a, b in zip(dets, loaded.left, strict=True):
        _assert_same(a, b)
    assert "right" not in json.loads(path.read_text())["views"][0]
    assert "NaN" not in path.read_text()  # strict JSON: NaN is written as null


def test_partial_charuco_views_keep_their_ids(tmp_path: Path) -> None:
    board = charuco(7, 5, 0.04, marker=0.03, dictionary="DICT_5X5_100")
    rng = np.random.default_rng(2)
    keep = np.sort(rng.choice(len(board.point_ids), 11, replace=False))
    det = Detection(rng.uniform(0, 600, (11, 2)), board.point_ids[keep], SIZE, 3.5, 42)
    path = tmp_path / "charuco.json"
    save_session(path, session_from_pairs([(det, None)], board))
    loaded = load_session(path, expect_target=board)
    _assert_same(det, loaded.pairs[0][0])


def test_loaded_session_reproduces_the_calibration_exactly(tmp_path: Path) -> None:
    pairs = _pairs(10, seed=0)
    options = CalibrationOptions(gate=QualityGate(enabled=False))
    first = calibrate_stereo(pairs, TARGET, options=options)
    path = tmp_path / "s.json"
    save_session(path, _session(pairs))
    loaded = load_session(path, expect_target=TARGET)
    again = calibrate_stereo(loaded.pairs, loaded.target, options=options)  # type: ignore[arg-type]
    assert np.array_equal(first.left.camera.K, again.left.camera.K)
    assert np.array_equal(first.right.camera.D, again.right.camera.D)
    assert np.array_equal(first.R, again.R) and np.array_equal(first.T, again.T)
    assert first.rms_px == again.rms_px and first.epipolar_px == again.epipolar_px


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(SessionError, match=r"nope\.json: no such session file.*`save_session`"):
        load_session(tmp_path / "nope.json")


def test_folder_instead_of_file(tmp_path: Path) -> None:
    with pytest.raises(SessionError, match="is a folder"):
        load_session(tmp_path)


def test_truncated_file(saved: tuple[Path, Session]) -> None:
    path, _ = saved
    text = path.read_text()
    path.write_text(text[: len(text) // 2])
    with pytest.raises(SessionError,
                       match=r"session\.json is truncated or not a calib_ros session.*"
                             r"re-run with `save_session`"):
        load_session(path)


def test_not_json_at_all(tmp_path: Path) -> None:
    path = tmp_path / "bag.mcap"
    path.write_bytes(b"\x89MCAP0\r\n\x00\x01binary")
    with pytest.raises(SessionError, match="truncated or not a calib_ros session"):
        load_session(path)


def test_wrong_format(saved: tuple[Path, Session], tmp_path: Path) -> None:
    doc = json.loads(saved[0].read_text())
    doc["format"] = "kalibr.observations"
    with pytest.raises(SessionError, match=r"format 'kalibr\.observations', expected "
                                           r"'calib_ros\.session'"):
        load_session(_write_doc(tmp_path / "x.json", doc))
    with pytest.raises(SessionError, match="top level is list"):
        load_session(_write_doc(tmp_path / "y.json", [1, 2]))  # type: ignore[arg-type]


@pytest.mark.parametrize(("version", "words"), [
    (SESSION_VERSION + 1, r"version 2 is newer than .*reads version 1\).*upgrade calib_ros"),
    (0, r"version 0 is older than .*reads version 1\); re-run with `save_session`"),
])
def test_other_version(saved: tuple[Path, Session], tmp_path: Path, version: int,
                       words: str) -> None:
    doc = json.loads(saved[0].read_text())
    doc["version"] = version
    with pytest.raises(SessionError, match=words):
        load_session(_write_doc(tmp_path / "v.json", doc))


def test_another_board_prints_both(saved: tuple[Path, Session]) -> None:
    other: Target = chessboard(8, 6, 0.03)
    with pytest.raises(SessionError, match=r"board \[type=chessboard, cols=9, rows=6, "
                                           r"square=0\.03\].*requested board is \[type="
                                           r"chessboard, cols=8, rows=6, square=0\.03\]"):
        load_session(saved[0], expect_target=other)
    with pytest.raises(SessionError, match=r"square=0\.025"):
        load_session(saved[0], expect_target=chessboard(9, 6, 0.025))
    with pytest.raises(SessionError, match="type=charuco"):
        load_session(saved[0], expect_target=charuco(9, 6, 0.03))


def test_another_image_size(saved: tuple[Path, Session]) -> None:
    with pytest.raises(SessionError, match=r"left camera's images are 640x480 but 1280x720 is "
                                           "expected"):
        load_session(saved[0], expect_image_size=(1280, 720))


def _corrupt(saved: tuple[Path, Session], tmp_path: Path, edit) -> Path:
    doc = json.loads(saved[0].read_text())
    edit(doc)
    return _write_doc(tmp_path / "bad.json", doc)


def test_ids_uv_length_mismatch(saved: tuple[Path, Session], tmp_path: Path) -> None:
    path = _corrupt(saved, tmp_path, lambda d: d["views"][2]["right"]["uv"].pop())
    with pytest.raises(SessionError, match=r"view 2 right has 54 ids but 53 uv points"):
        load_session(path)


def test_non_finite_numbers(saved: tuple[Path, Session], tmp_path: Path) -> None:
    def edit(d: dict) -> None:
        d["views"][1]["left"]["uv"][5][0] = float("nan")
    path = _corrupt(saved, tmp_path, edit)
    assert "NaN" in path.read_text()  # json.dumps writes the NaN literal Python reads back
    with pytest.raises(SessionError, match="view 1 left holds non-finite"):
        load_session(path)


def test_duplicate_ids(saved: tuple[Path, Session], tmp_path: Path) -> None:
    def edit(d: dict) -> None:
        d["views"][0]["left"]["ids"][3] = d["views"][0]["left"]["ids"][4]
    with pytest.raises(SessionError, match=r"view 0 left lists point id\(s\) \[4\] more than"):
        load_session(_corrupt(saved, tmp_path, edit))


def test_ids_not_on_the_board(saved: tuple[Path, Session], tmp_path: Path) -> None:
    def edit(d: dict) -> None:
        d["views"][0]["left"]["ids"][0] = 999
    with pytest.raises(SessionError, match=r"id\(s\) \[999\] that are not on the board"):
        load_session(_corrupt(saved, tmp_path, edit))


def test_missing_right_camera_in_stereo_session(saved: tuple[Path, Session],
                                                tmp_path: Path) -> None:
    path = _corrupt(saved, tmp_path, lambda d: d["views"][3].pop("right"))
    with pytest.raises(SessionError, match="view 3 of a stereo session has no 'right'"):
        load_session(path)


def test_bad_uv_entries(saved: tuple[Path, Session], tmp_path: Path) -> None:
    def edit(d: dict) -> None:
        d["views"][0]["left"]["uv"][0] = [1.0, "2"]
    with pytest.raises(SessionError, match="uv must be a list of"):
        load_session(_corrupt(saved, tmp_path, edit))


def test_save_refuses_mixed_image_sizes(tmp_path: Path) -> None:
    pairs = _pairs(2)
    small = Detection(pairs[1][0].image_points / 2, pairs[1][0].point_ids, (320, 240))
    with pytest.raises(SessionError, match=r"detection from a \(320, 240\) image in a session of "
                                           r"\(640, 480\) images"):
        save_session(tmp_path / "s.json", _session([pairs[0], (small, pairs[1][1])]))
    assert not list(tmp_path.iterdir())  # nothing written


def test_save_is_atomic_and_leaves_no_temporary(saved: tuple[Path, Session]) -> None:
    path, session = saved
    save_session(path, session)  # overwrite in place
    assert [p.name for p in path.parent.iterdir()] == ["session.json"]
