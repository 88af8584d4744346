"""``calib-ros synth tracking`` and ``calib-ros track`` end to end, outputs and bad input."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from calib_ros.cli.main import main
from calib_ros.io.bags import ImageRecord, jazzy_typestore, write_image_bag
from calib_ros.tracking.poses import CSV_COLUMNS


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "scene"
    assert main(["synth", "tracking", "--out", str(out), "--frames", "12", "--no-progress",
                 "--seed", "5"]) == 0
    return out


def _track(scene: Path, *extra: str) -> list[str]:
    return ["track", "--bag", str(scene), "--calibration", str(scene), "--bodies",
            str(scene / "bodies.yaml"), "--no-progress", *extra]


def test_synth_writes_bag_truth_calibration_and_bodies(scene_dir: Path) -> None:
    names = {p.name for p in scene_dir.iterdir()}
    assert {"metadata.yaml", "scene.mcap", "truth.yaml", "left.yaml", "right.yaml",
            "stereo.yaml", "bodies.yaml"} <= names
    from calib_ros.tracking.tracker import load_bodies, load_stereo_calibration

    left, _, _, T = load_stereo_calibration(scene_dir)
    assert left.image_size == (640, 480)
    np.testing.assert_allclose(np.linalg.norm(T), 0.12, atol=1e-12)
    assert [b.name for b in load_bodies(scene_dir / "bodies.yaml")] == ["pendulum", "helix"]


def test_track_json_csv_and_mcap(scene_dir: Path, tmp_path: Path,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "poses.mcap"
    csv_dir = tmp_path / "csv"
    assert main(_track(scene_dir, "--out", str(out), "--csv", str(csv_dir), "--json")) == 0
    summary = json.loads(capsys.readouterr().out)
    for name in ("pendulum", "helix"):
        d = summary["bodies"][name]
        assert d["frames"] == d["tracked"] == 12
        assert d["position_rmse_m"] < 0.003 and d["rotation_rmse_deg"] < 1.0
        for key in ("velocity_rmse_mps", "angular_velocity_rmse_radps", "accel_rmse_mps2"):
            assert d[key] is not None and np.isfinite(d[key])
        assert d["velocity_rmse_mps"] < 0.05
    assert summary["frame_id"] == "left_camera_optical_frame"
    # CSV: the columns, one row per frame, empty (never NaN) where unknown
    with open(csv_dir / "pendulum.csv") as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == CSV_COLUMNS and len(rows) == 13
    assert all("nan" not in v.lower() for row in rows for v in row)
    first = dict(zip(rows[0], rows[1], strict=True))
    assert first["status"] == "tracked" and first["vx_mps"] == ""  # centered: edge frames
    mid = dict(zip(rows[0], rows[6], strict=True))
    assert mid["raw_qw"] != "" and mid["e0"] != "" and mid["vx_mps"] != ""
    assert mid["sigma_wx_radps"] != "" and float(mid["sigma_wx_radps"]) > 0
    assert mid["gx"] == ""  # no gravity given
    # MCAP: pose, pose_cov, twist, accel per body, stamps = image stamps, frame_id = world
    counts: dict[str, int] = {}
    with AnyReader([out], default_typestore=jazzy_typestore()) as reader:
        for conn, t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            assert msg.header.frame_id == "left_camera_optical_frame"
            assert msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec == t
            if conn.topic.endswith("pose_cov"):
                cov = np.asarray(msg.pose.covariance).reshape(6, 6)
                assert np.all(np.linalg.eigvalsh(cov) > 0)
            if conn.topic.endswith("twist_cov"):
                cov = np.asarray(msg.twist.covariance).reshape(6, 6)
                assert cov[0, 0] == -1 or np.all(np.diag(cov) > 0)
    assert counts["/tracker/pendulum/pose"] == counts["/tracker/helix/pose_cov"] == 12
    assert 0 < counts["/tracker/pendulum/twist"] == counts["/tracker/pendulum/accel"] < 12
    assert counts["/tracker/pendulum/twist"] == counts["/tracker/pendulum/twist_cov"] == \
        counts["/tracker/pendulum/accel_cov"] == counts["/tracker/pendulum/pose_smoothed"]


def test_track_causal_text_output(scene_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(_track(scene_dir, "--mode", "causal")) == 0
    out = capsys.readouterr().out
    assert "pendulum: tracked 12/12 frames, position RMSE" in out


def _bad(capsys: pytest.CaptureFixture[str], argv: list[str], match: str) -> None:
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    assert match in err[0], err[0]


def test_wrong_calibration_size_is_refused(scene_dir: Path, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    cal = tmp_path / "cal"
    cal.mkdir()
    for n in ("left.yaml", "right.yaml", "stereo.yaml"):
        text = (scene_dir / n).read_text()
        (cal / n).write_text(text.replace("image_width: 640", "image_width: 800"))
    argv = _track(scene_dir)
    argv[argv.index("--calibration") + 1] = str(cal)
    _bad(capsys, argv, "left image is 640x480 but the calibration is for 800x480")


@pytest.mark.parametrize(("text", "match"), [
    ("bodies:\n- {name: a, kind: aruco, dictionary: DICT_4X4_50, marker_size: 0.04, markers: "
     "[{id: 1, position: [0, 0, 0]}, {id: 1, position: [0.1, 0, 0]}, {id: 2, position: "
     "[0, 0.1, 0]}]}\n", "duplicate marker ids [1]"),
    ("bodies:\n- {name: a, kind: dots, markers: [[0, 0, 0], [0.1, 0, 0]]}\n",
     "2 model points; a full pose needs at least 3"),
    ("bodies:\n- {name: a, kind: aruco, dictionary: DICT_1X1_1, marker_size: 0.04, markers: "
     "[{id: 1, position: [0, 0, 0]}]}\n", "unknown ArUco dictionary 'DICT_1X1_1'"),
])
def test_bad_bodies_files_are_refused(scene_dir: Path, tmp_path: Path, text: str, match: str,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "bodies.yaml"
    p.write_text(text)
    argv = _track(scene_dir)
    argv[argv.index("--bodies") + 1] = str(p)
    _bad(capsys, argv, match)


def test_missing_topic_is_refused(scene_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _bad(capsys, _track(scene_dir, "--left-topic", "/cam/left"), "has no topic /cam/left")


def test_unsynced_stamps_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                     scene_dir: Path) -> None:
    img = np.full((480, 640), 100, np.uint8)
    t0 = 1_700_000_000_000_000_000
    recs = [ImageRecord("/stereo/left/image_raw", t0 + i * 33_333_333, "l", img, "mono8")
            for i in range(3)]
    recs += [ImageRecord("/stereo/right/image_raw", t0 + 5_000_000_000 + i * 33_333_333, "r",
                         img, "mono8") for i in range(3)]
    bag = tmp_path / "unsynced"
    write_image_bag(bag, sorted(recs, key=lambda r: r.stamp_ns))
    for n in ("left.yaml", "right.yaml", "stereo.yaml", "bodies.yaml"):
        shutil.copy(scene_dir / n, bag / n)
    _bad(capsys, _track(bag), "no stereo pair in")


def test_single_camera_mode_tracks_the_sample_bag_and_says_so(capsys) -> None:
    from calib_ros.cli.main import main as cli_main

    bag = Path(__file__).resolve().parents[2] / "bags" / "tracking_aruco"
    code = cli_main(["track", "--bag", str(bag), "--calibration", str(bag), "--bodies",
                     str(bag / "bodies.yaml"), "--json", "--single-camera", "--no-progress"])
    assert code == 0
    res = json.loads(capsys.readouterr().out)
    assert res["cameras"] == "single"
    for body in res["bodies"].values():
        assert body["tracked"] == body["frames"] == 30
        assert body["position_rmse_m"] < 0.005


def test_track_outputs_that_cannot_be_created_are_clear_errors(tmp_path, capsys) -> None:
    from calib_ros.cli.main import main as cli_main

    bag = Path(__file__).resolve().parents[2] / "bags" / "tracking_aruco"
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    base = ["track", "--bag", str(bag), "--calibration", str(bag), "--bodies",
            str(bag / "bodies.yaml"), "--no-progress"]
    assert cli_main([*base, "--csv", str(blocker)]) == 1
    assert "cannot create the CSV folder" in capsys.readouterr().err
    assert cli_main([*base, "--out", str(tmp_path / "missing" / "poses.mcap")]) == 1
    assert "does not exist" in capsys.readouterr().err
