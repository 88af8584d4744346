"""One image (pair) of a rendered trihedral target through `calib-ros calibrate --board trihedral`,
and the vanishing-point paths of the engine and the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib_ros.calibration import calibrate as calibrate_module
from calib_ros.cli.main import main
from calib_ros.core.errors import DegenerateGeometryError
from calib_ros.core.targets import trihedral
from calib_ros.synth.render import RenderOptions, render_view
from calib_ros.synth.rig import default_rig

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A stereo pair looking into the corner from r_cam = (0.55, 0.5, 0.45) m."""
    target = trihedral(5, 4, 0.04)
    rig = default_rig()
    c = np.array([0.55, 0.5, 0.45])
    z = -c / np.linalg.norm(c)
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    R = np.column_stack([x, np.cross(z, x), z]).T
    t = -R @ c
    out = tmp_path_factory.mktemp("tri")
    for k, (cam, pose) in enumerate(((rig.left, (R, t)), (rig.right, rig.right_pose(R, t)))):
        img = render_view(cam, target, *pose, options=RenderOptions(noise_sigma=1.0,
                                                                     blur_sigma_px=0.5),
                          rng=np.random.default_rng(k))
        cv2.imwrite(str(out / f"{'lr'[k]}.png"), img)
    return out, rig, c


def _json(capsys) -> dict:
    return json.loads(capsys.readouterr().out)


def test_one_stereo_pair_of_a_trihedral_calibrates_the_rig(scene, capsys) -> None:
    out, rig, r_cam = scene
    code = main(["calibrate", "--left-images", str(out / "l.png"), "--right-images",
                 str(out / "r.png"), "--board", "trihedral", "--json", "--out",
                 str(out / "calib"), "--no-report"])
    assert code == 0
    res = _json(capsys)
    for side, cam in (("left", rig.left), ("right", rig.right)):
        K = np.array(res[side]["K"]).reshape(3, 3)
        s = res[side]["sigma"]
        assert abs(K[0, 0] - cam.fx) < 3 * s["fx"] and abs(K[0, 2] - cam.cx) < 3 * s["cx"]
        assert abs(K[1, 1] - cam.fy) < 3 * s["fy"] and abs(K[1, 2] - cam.cy) < 3 * s["cy"]
    assert abs(res["stereo"]["baseline"] - rig.baseline) < max(
        3 * res["stereo"]["sigma_baseline"], 2e-4)
    assert np.linalg.norm(np.array(res["world"]["r_cam"]) - r_cam) < 0.005
    A = np.array(res["world"]["A_cam"]).reshape(3, 3)
    assert np.allclose(A.T @ A, np.eye(3), atol=1e-9)
    assert (out / "calib" / "left.yaml").is_file()


def test_one_image_calibrates_one_camera(scene, capsys) -> None:
    out, rig, r_cam = scene
    code = main(["calibrate", "--images", str(out / "l.png"), "--board", "trihedral",
                 "--json", "--no-report"])
    assert code == 0
    res = _json(capsys)
    K = np.array(res["camera"]["K"]).reshape(3, 3)
    assert abs(K[0, 0] - rig.left.fx) < 3 * res["camera"]["sigma"]["fx"]
    assert np.linalg.norm(np.array(res["world"]["r_cam"]) - r_cam) < 0.01


def test_vanishing_method_reports_intrinsics_near_truth(capsys) -> None:
    code = main(["calibrate", "--bag", str(ROOT / "bags" / "stereo_chessboard"), "--method",
                 "vanishing", "--json", "--no-progress"])
    assert code == 0
    res = _json(capsys)
    rig = default_rig()
    assert res["method"] == "vanishing"
    # The sample lens has k1 = -0.25: its curved lines bias the vanishing points (measured
    # about 10 % in f). That is why this is an estimate and an initializer, not the result.
    assert abs(res["left"]["f_px"] - rig.left.fx) / rig.left.fx < 0.15
    assert abs(res["left"]["u0"] - rig.left.cx) < 40 and abs(res["left"]["v0"] - rig.left.cy) < 40


def test_engine_falls_back_to_vanishing_points_when_zhang_fails(monkeypatch) -> None:
    import sys
    sys.path.insert(0, str(ROOT / "test"))
    from _scenes import BOARD, LEFT, stereo_views

    def broken(*args, **kwargs):
        raise DegenerateGeometryError("ill-conditioned")

    monkeypatch.setattr(calibrate_module, "intrinsics_from_homographies", broken)
    left = [a for a, _ in stereo_views(seed=3, n=6)]
    cal = calibrate_module.calibrate_mono(left, BOARD, options=calibrate_module.CalibrationOptions(
        gate=calibrate_module.QualityGate(enabled=False)))
    assert cal.init_method == "vanishing"
    assert abs(cal.camera.fx - LEFT.fx) < 3 * cal.sigma["fx"]


def test_trihedral_paths_respect_the_parameter_mask(scene, capsys) -> None:
    out, _, _ = scene
    code = main(["calibrate", "--left-images", str(out / "l.png"), "--right-images",
                 str(out / "r.png"), "--board", "trihedral", "--json", "--no-report",
                 "--fix", "k1", "k2", "p1", "p2", "k3", "--equal-focal"])
    assert code == 0
    res = _json(capsys)
    for side in ("left", "right"):
        K = np.array(res[side]["K"]).reshape(3, 3)
        assert K[0, 0] == K[1, 1]
        assert res[side]["D"] == [0.0] * 5
        assert "k1" not in res[side]["sigma"] and "k2" not in res[side]["sigma"]
    code = main(["calibrate", "--images", str(out / "l.png"), "--board", "trihedral",
                 "--json", "--no-report", "--fix", "k1", "k2", "p1", "p2", "k3"])
    assert code == 0
    res = _json(capsys)
    assert res["camera"]["D"] == [0.0] * 5 and "k1" not in res["camera"]["sigma"]


def test_trihedral_calibration_writes_the_world_frame_the_tracker_reads(scene, capsys) -> None:
    from calib_ros.tracking.tracker import load_world_frame

    out, _, r_cam = scene
    code = main(["calibrate", "--left-images", str(out / "l.png"), "--right-images",
                 str(out / "r.png"), "--board", "trihedral", "--out", str(out / "w"),
                 "--no-report"])
    assert code == 0
    capsys.readouterr()
    world = load_world_frame(out / "w" / "world.yaml")
    assert world.frame_id == "trihedral"
    # x_left = R x_world + t: the camera centre in the world is -R^T t.
    assert np.linalg.norm(-world.R_left_world.T @ world.t_left_world - r_cam) < 0.005
