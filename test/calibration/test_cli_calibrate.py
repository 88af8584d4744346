"""`calib-ros calibrate` end to end on the committed sample bags, against their truth."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib_ros.cli.main import main
from calib_ros.io.bags import ImageRecord, read_stereo, write_image_bag
from calib_ros.io.session import load_session
from calib_ros.io.truth import read_truth

ROOT = Path(__file__).resolve().parents[2]
BAGS = ROOT / "bags"


def _run(args: list[str], capsys) -> tuple[int, dict | None, str]:
    code = main(["calibrate", "--no-progress", "--workers", "2", *args])
    out, err = capsys.readouterr()
    return code, (json.loads(out) if out.strip() else None), err


@pytest.fixture(scope="module")
def chessboard_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("chess")
    code = main(["calibrate", "--no-progress", "--bag", str(BAGS / "stereo_chessboard"),
                 "--out", str(out / "calib"), "--json", "--compare-truth",
                 "--save-session", str(out / "session.json")])
    return code, out


def test_sample_chessboard_bag_recovers_truth_within_reported_sigma(chessboard_run, capsys) -> None:
    code, out = chessboard_run
    assert code == 0
    for name in ("left.yaml", "right.yaml", "stereo.yaml", "report/report.html"):
        assert (out / "calib" / name).is_file(), name
    code, res, _ = _run(["--session", str(out / "session.json"), "--json", "--no-report",
                         "--bag", str(BAGS / "stereo_chessboard"), "--compare-truth"], capsys)
    assert code == 0
    errors = res["truth_errors"]
    for side in ("left", "right"):
        for p in ("fx", "fy", "cx", "cy", "k1", "k2"):
            e = errors[side][p]
            assert abs(e["error"]) < 3 * e["sigma"], (side, p, e)
        assert res[side]["rms_px"] < 0.15
    assert abs(errors["baseline"]["error"]) < 3 * errors["baseline"]["sigma"]
    assert errors["rotation_error_deg"] < 0.05
    assert res["stereo"]["epipolar_px"] < 0.15
    assert set(res) >= {"left", "right", "stereo", "views_used", "views_rejected", "timing_s"}
    assert set(res["stereo"]) >= {"rms_px", "R", "T", "baseline", "epipolar_px",
                                  "epipolar_rms_px"}


def test_json_gives_projection_sigma_and_each_measure_beside_its_limit(chessboard_run,
                                                                       capsys) -> None:
    _, out = chessboard_run
    code, res, _ = _run(["--session", str(out / "session.json"), "--json", "--no-report"],
                        capsys)
    assert code == 0
    m, lim = res["measures"], res["measure_limits"]
    for side in ("left", "right"):
        ps = res["projection_sigma_px"][side]
        assert 0 < ps["median"] < ps["worst"] < lim[f"{side}_projection_sigma_worst_px"]["limit"]
        assert ps["worst"] == pytest.approx(m[f"{side}_projection_sigma_worst_px"])
        for p in ("fx", "cx"):  # renders: the reported sigma is near the white-noise one
            assert 0.5 < res[side]["sigma"][p] / res["sigma_model"][side][p] < 1.5
    for key in ("rel_sigma_baseline", "sigma_rotation_deg", "epipolar_px", "left_rms_px"):
        assert m[key] <= lim[key]["limit"] and lim[key]["kind"] == "max", key
    assert lim["left_views"] == {"limit": 8, "kind": "min"}
    assert lim["left_coverage_x"]["kind"] == "advised_min" and "left_sigma_cx_px" not in lim
    assert 0 < res["sigma_model"]["baseline"] and res["advice"] == []


def test_no_worse_than_opencv_on_the_same_detected_corners(chessboard_run) -> None:
    """Issue 3: our errors are no worse than calibrateCamera + stereoCalibrate (joint)."""
    _, out = chessboard_run
    session = load_session(out / "session.json")
    truth = read_truth(BAGS / "stereo_chessboard")
    target = session.target
    obj = [target.points_for_ids(a.point_ids).astype(np.float32) for a, _ in session.pairs]
    il = [a.image_points.astype(np.float32) for a, _ in session.pairs]
    ir = [b.image_points.astype(np.float32) for _, b in session.pairs]
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    flags = cv2.CALIB_FIX_K3
    _, K1, D1, _, _ = cv2.calibrateCamera(obj, il, (640, 480), None, None, flags=flags,
                                          criteria=crit)
    _, K2, D2, _, _ = cv2.calibrateCamera(obj, ir, (640, 480), None, None, flags=flags,
                                          criteria=crit)
    res = cv2.stereoCalibrate(obj, il, ir, K1, D1, K2, D2, (640, 480), criteria=crit,
                              flags=flags | cv2.CALIB_USE_INTRINSIC_GUESS)
    K1, K2, T = res[1], res[3], res[6].ravel()
    ours = json.loads((out / "calib" / "report" / "report.html").exists() and "{}")
    assert ours == {}
    from calib_ros.io.camera_yaml import read_camera_yaml, read_stereo_yaml

    mine_l = read_camera_yaml(out / "calib" / "left.yaml").K
    mine_r = read_camera_yaml(out / "calib" / "right.yaml").K
    _, T_mine = read_stereo_yaml(out / "calib" / "stereo.yaml")

    def err(K, true) -> float:
        return float(np.abs(np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
                            - np.array([true.fx, true.fy, true.cx, true.cy])).sum())

    ours_err = err(mine_l, truth.left) + err(mine_r, truth.right)
    cv_err = err(K1, truth.left) + err(K2, truth.right)
    assert ours_err <= 1.05 * cv_err + 0.05, (ours_err, cv_err)
    b_true = np.linalg.norm(truth.T)
    assert abs(np.linalg.norm(T_mine) - b_true) <= abs(np.linalg.norm(T) - b_true) + 2e-5


def test_sample_charuco_bag_calibrates(tmp_path: Path, capsys) -> None:
    code, res, err = _run(["--bag", str(BAGS / "stereo_charuco"), "--json", "--compare-truth",
                           "--out", str(tmp_path / "c"), "--no-report"], capsys)
    assert code == 0, err
    for side in ("left", "right"):
        for p in ("fx", "cx"):
            e = res["truth_errors"][side][p]
            assert abs(e["error"]) < 3 * e["sigma"] + 0.05, (side, p, e)


@pytest.mark.parametrize(("bag", "reason"), [("fronto_chessboard", "tilt"),
                                             ("corner_chessboard", "projection uncertainty")])
def test_quality_gate_refuses_poor_sequences(bag: str, reason: str, tmp_path: Path,
                                             capsys) -> None:
    code, res, err = _run(["--bag", str(BAGS / bag), "--json", "--out", str(tmp_path / "o"),
                           "--no-report"], capsys)
    assert code == 2
    assert reason in res["error"] and res["reasons"]
    assert "measures" in res
    assert not (tmp_path / "o" / "left.yaml").exists()
    assert "error:" in err


def test_session_resolve_reproduces_and_is_fast(chessboard_run, capsys) -> None:
    _, out = chessboard_run
    code, res, _ = _run(["--session", str(out / "session.json"), "--json", "--no-report"],
                        capsys)
    assert code == 0
    left = (out / "calib" / "left.yaml").read_text()
    k = [float(x) for x in re.search(r"camera_matrix:\n.*\n.*\n  data: \[(.*)\]",
                                     left).group(1).split(",")]
    assert np.allclose(res["left"]["K"], k, rtol=1e-9)
    assert res["timing_s"]["detect"] < 1.0


def test_report_references_existing_plots(chessboard_run) -> None:
    _, out = chessboard_run
    html = (out / "calib" / "report" / "report.html").read_text()
    imgs = re.findall(r'<img src="([^"]+)"', html) + re.findall(r'<script src="([^"]+)"', html)
    assert "rectified.jpg" in imgs and "plotly.min.js" in imgs
    for name in imgs:
        p = out / "calib" / "report" / name
        assert p.is_file() and p.stat().st_size > 1000, name
    figures = json.loads(re.search(r'<script id="figure-data" type="application/json">(.*?)'
                                   r"</script>", html, re.S).group(1))
    placed = re.findall(r'data-figure="([^"]+)"', html)
    assert sorted(placed) == sorted(figures) and len(figures) >= 14
    assert {"uncertainty_left", "uncertainty_right", "poses_3d", "epipolar"} <= set(figures)
    assert "ACCEPTED" in html and "&lt;= 1 px" in html  # the gate's limits beside the measures


# ----------------------------------------------------------------------------- bad inputs


@pytest.fixture(scope="module")
def frames():
    """Three real stereo frames of the sample bag."""
    out = []
    for f in read_stereo(BAGS / "stereo_chessboard"):
        out.append((f.left.stamp_ns, f.left.array, f.right.array))
        if len(out) == 3:
            break
    return out


def _bag(path: Path, records: list[ImageRecord]) -> Path:
    write_image_bag(path, records)
    return path


L, R = "/stereo/left/image_raw", "/stereo/right/image_raw"


def _bad_bags(tmp: Path, frames) -> dict[str, tuple[Path, list[str], str]]:
    rec = ImageRecord
    one = _bag(tmp / "one_topic", [rec(L, s, "l", a, "mono8") for s, a, _ in frames])
    sizes = _bag(tmp / "sizes", [x for s, a, b in frames for x in (
        rec(L, s, "l", a, "mono8"), rec(R, s, "r", cv2.resize(b, (320, 240)), "mono8"))])
    change = _bag(tmp / "change", [x for i, (s, a, b) in enumerate(frames) for x in (
        rec(L, s, "l", a if i < 2 else cv2.resize(a, (320, 240)), "mono8"),
        rec(R, s, "r", b if i < 2 else cv2.resize(b, (320, 240)), "mono8"))])
    nomatch = _bag(tmp / "nomatch", [x for s, a, b in frames for x in (
        rec(L, s, "l", a, "mono8"), rec(R, s + 300_000_000, "r", b, "mono8"))])
    rng = np.random.default_rng(0)
    noise = [rng.integers(0, 255, (480, 640), dtype=np.uint8) for _ in range(6)]
    noboard = _bag(tmp / "noboard", [x for k in range(3) for x in (
        rec(L, (k + 1) * 10**9, "l", noise[2 * k], "mono8"),
        rec(R, (k + 1) * 10**9, "r", noise[2 * k + 1], "mono8"))])
    return {
        "one_topic": (one, [], "Pass --left-topic / --right-topic"),
        "sizes": (sizes, [], "640x480 but right images are 320x240"),
        "change": (change, [], "changes"),
        "nomatch": (nomatch, ["--slop-ms", "5"], "pass a larger --slop-ms"),
        "noboard": (noboard, [], "was found in 0"),
    }


@pytest.mark.parametrize("case", ["one_topic", "sizes", "change", "nomatch", "noboard"])
def test_bad_bags_give_one_clear_error_and_write_nothing(case: str, frames, tmp_path: Path,
                                                         capsys) -> None:
    bag, extra, match = _bad_bags(tmp_path, frames)[case]
    out = tmp_path / "out"
    code, res, err = _run(["--bag", str(bag), "--out", str(out), "--cols", "9", "--rows", "6",
                           "--square", "0.025", *extra], capsys)
    assert code in (1, 2)
    assert res is None
    lines = [x for x in err.strip().splitlines() if x]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert match in lines[0]
    assert not out.exists()


def test_bad_sessions_are_clear_errors(chessboard_run, tmp_path: Path, capsys) -> None:
    _, out = chessboard_run
    text = (out / "session.json").read_text()
    (tmp_path / "cut.json").write_text(text[: len(text) // 2])
    code, _, err = _run(["--session", str(tmp_path / "cut.json")], capsys)
    assert code == 1 and "truncated" in err
    code, _, err = _run(["--session", str(out / "session.json"), "--board", "chessboard",
                         "--cols", "7", "--rows", "5"], capsys)
    assert code == 1 and "board" in err


def test_command_line_has_no_traceback_on_bad_input(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "calib_ros", "calibrate", "--bag",
                           str(tmp_path / "missing")], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr and proc.stderr.startswith("error: ")


def test_mono_calibration_from_one_bag_topic(tmp_path: Path, capsys) -> None:
    code, res, err = _run(["--bag", str(BAGS / "stereo_chessboard"), "--topic", L, "--json",
                           "--compare-truth", "--out", str(tmp_path / "m"), "--no-report"],
                          capsys)
    assert code == 0, err
    assert set(res) >= {"camera", "views_used", "timing_s"} and "stereo" not in res
    for p in ("fx", "fy", "cx", "cy"):
        e = res["truth_errors"]["camera"][p]
        assert abs(e["error"]) < 3 * e["sigma"], (p, e)
    assert (tmp_path / "m" / "camera.yaml").is_file()


@pytest.mark.parametrize(("flags", "match"), [
    (["--cols", "0"], "at least 2 x 2 inner corners"),
    (["--square", "0"], "positive length"),
    (["--square", "-0.03"], "positive length"),
])
def test_board_flags_are_validated_not_replaced(flags: list[str], match: str, capsys) -> None:
    code, _, err = _run(["--bag", str(BAGS / "stereo_chessboard"), *flags], capsys)
    assert code == 1 and match in err


def test_a_board_flag_alone_overrides_the_truth_board(capsys) -> None:
    """--square alone must be honoured on a bag with truth.yaml (the rig scales with it)."""
    code, res, err = _run(["--bag", str(BAGS / "stereo_chessboard"), "--square", "0.06",
                           "--json", "--no-report", "--no-gate"], capsys)
    assert code == 0, err
    assert res["stereo"]["baseline"] == pytest.approx(0.24, rel=0.01)  # 2 x 0.12 m


def test_outputs_that_cannot_be_created_are_clear_errors(tmp_path: Path, capsys) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    code, _, err = _run(["--bag", str(BAGS / "stereo_chessboard"), "--topic", L, "--out",
                         str(blocker), "--no-report"], capsys)
    assert code == 1 and "cannot create output folder" in err
    report = tmp_path / "taken"
    report.mkdir()
    (report / "precious.txt").write_text("keep me")
    out = tmp_path / "calib"
    code, _, err = _run(["--bag", str(BAGS / "stereo_chessboard"), "--out", str(out),
                         "--report", str(report)], capsys)
    # A folder of the user's receives the report beside its files (issue 18: never deleted).
    assert code == 0, err
    assert (report / "report.html").is_file() and (report / "precious.txt").read_text() == "keep me"


def test_cross_validation_is_reported_and_can_be_turned_off(chessboard_run, capsys) -> None:
    _, out = chessboard_run
    session = ["--session", str(out / "session.json"), "--json", "--no-report"]
    code, res, _ = _run([*session, "--folds", "3"], capsys)
    assert code == 0
    cv = res["cross_validation"]
    assert cv["folds"] == 3 and len(cv["per_fold_reprojection_px"]) == 3
    # of the order of the in-sample figures on a clean render (held-out poses are refitted
    # per camera, free of the rig, so the reprojection figure may come out a little lower)
    assert 0.5 * res["stereo"]["rms_px"] < cv["reprojection_px"] < 3 * res["stereo"]["rms_px"]
    assert res["stereo"]["epipolar_px"] < cv["epipolar_px"] < 3 * res["stereo"]["epipolar_px"]
    assert "halves" in cv and "cross_validation" in res["timing_s"]
    code, res, _ = _run([*session, "--no-cross-validation"], capsys)
    assert code == 0 and "cross_validation" not in res
    assert "cross_validation" not in res["timing_s"]
    code, res, err = _run([*session, "--folds", "1"], capsys)
    assert code == 1 and "at least 2 folds" in res["error"]
    code, _, err = _run([*session[:2], "--no-report"], capsys)
    assert code == 0 and "out-of-sample" in err and "halves" in err
