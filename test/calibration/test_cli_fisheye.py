"""`calib-ros synth calibration --lens equidistant` then `calib-ros calibrate --model
equidistant` on a rendered 190 degree bag (written to tmp_path) and on the committed 150
degree sample bag (bags/fisheye_chessboard), against the bags' truth."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from calib_ros.cli.main import main

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def fisheye_run(tmp_path_factory):
    """A rendered 190 degree stereo bag and its calibration (JSON summary with truth)."""
    import contextlib
    import io

    tmp = tmp_path_factory.mktemp("fisheye")
    bag = tmp / "bag"
    assert main(["synth", "calibration", "--lens", "equidistant", "--fov", "190", "--frames",
                 "24", "--rate", "1", "--noise", "0.5", "--seed", "3", "--out", str(bag),
                 "--no-progress"]) == 0
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(["calibrate", "--no-progress", "--workers", "2", "--bag", str(bag),
                     "--model", "equidistant", "--out", str(tmp / "calib"), "--no-report",
                     "--json", "--compare-truth"])
    return tmp, bag, code, json.loads(buf.getvalue())


def _assert_within_truth(res: dict) -> None:
    """Every lens parameter within 3 sigma of the truth, baseline < 0.2 %, epipolar < 0.1 px."""
    err = res["truth_errors"]
    for side in ("left", "right"):
        for name in ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"):
            assert abs(err[side][name]["error_sigmas"]) < 3.0, (side, name, err[side][name])
    assert abs(err["baseline"]["error"]) < 0.002 * 0.12
    assert res["stereo"]["epipolar_px"] < 0.1


def test_rendered_190_degree_stereo_bag_calibrates_to_truth(fisheye_run) -> None:
    tmp, _bag, code, res = fisheye_run
    assert code == 0, res
    _assert_within_truth(res)
    left = yaml.safe_load((tmp / "calib" / "left.yaml").read_text())
    assert left["distortion_model"] == "equidistant"
    assert left["distortion_coefficients"]["cols"] == 4
    assert len(left["distortion_coefficients"]["data"]) == 4


def test_images_without_a_board_are_a_clear_error_and_write_nothing(tmp_path, capsys) -> None:
    rng = np.random.default_rng(0)
    for i in range(4):  # an image circle of grey noise, black outside: no board anywhere
        img = np.zeros((480, 640), np.uint8)
        cv2.circle(img, (320, 240), 300, 128, -1)
        img = np.clip(img + rng.normal(0, 3, img.shape) * (img > 0), 0, 255).astype(np.uint8)
        cv2.imwrite(str(tmp_path / f"f{i}.png"), img)
    out = tmp_path / "calib"
    code = main(["calibrate", "--no-progress", "--images", str(tmp_path / "*.png"),
                 "--model", "equidistant", "--cols", "9", "--rows", "6", "--square", "0.03",
                 "--out", str(out)])
    err = capsys.readouterr().err
    # exit 2 like every "board not found in any view" (README: the data were read, no result)
    assert code == 2
    assert err.strip().startswith("error:") and "Traceback" not in err
    assert "board" in err
    # the remedy: the board's inner-corner counts, and the board inside the image circle
    assert "--cols x --rows" in err and "image circle" in err
    assert not out.exists()


def test_fov_beyond_the_model_range_is_a_clear_error(tmp_path, capsys) -> None:
    out = tmp_path / "bag"
    code = main(["synth", "calibration", "--lens", "equidistant", "--fov", "300",
                 "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 1 and "beyond the model's range" in err and "Traceback" not in err
    assert not out.exists()


def test_tracking_with_a_fisheye_yaml_of_5_coefficients_is_refused(fisheye_run, tmp_path: Path,
                                                                    capsys) -> None:
    tmp, bag, code, _ = fisheye_run
    assert code == 0
    calib = tmp_path / "calib"
    shutil.copytree(tmp / "calib", calib)
    doc = yaml.safe_load((calib / "left.yaml").read_text())
    doc["distortion_coefficients"] = {"rows": 1, "cols": 5, "data": [0.0] * 5}
    (calib / "left.yaml").write_text(yaml.safe_dump(doc))
    out = tmp_path / "track.mcap"
    code = main(["track", "--bag", str(bag), "--calibration", str(calib), "--bodies",
                 str(ROOT / "config" / "bodies.yaml"), "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 1 and "equidistant needs exactly 4" in err and "Traceback" not in err
    assert not out.exists()


def test_committed_fisheye_sample_bag_calibrates_to_its_truth_with_model_auto(tmp_path,
                                                                              capsys) -> None:
    """bags/fisheye_chessboard (bags/generate.sh: 10 stereo stills, 150 deg lens): ``--model
    auto`` chooses equidistant from the field of view, says why, and reaches the truth (the
    190 degree bag above tests ``--model equidistant`` given)."""
    bag = ROOT / "bags" / "fisheye_chessboard"
    code = main(["calibrate", "--no-progress", "--workers", "2", "--bag", str(bag),
                 "--model", "auto", "--out", str(tmp_path / "calib"), "--no-report",
                 "--json", "--compare-truth"])
    res = json.loads(capsys.readouterr().out)
    assert code == 0, res
    truth = yaml.safe_load((bag / "truth.yaml").read_text())
    assert truth["left"]["distortion_model"] == "equidistant"
    choice = res["model_choice"]
    assert choice["model"] == "equidistant" and "fisheye" in choice["reason"]
    assert abs(2 * choice["half_field_deg"] - 150.0) < 3.0
    left = yaml.safe_load((tmp_path / "calib" / "left.yaml").read_text())
    assert left["distortion_model"] == "equidistant"
    _assert_within_truth(res)
