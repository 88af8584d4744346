"""Fisheye tracking end to end: ``calib-ros synth tracking --lens equidistant`` renders the
scene with its truth, ``track_bag`` reads the equidistant CameraInfo YAML and tracks it
(dots paired along epipolar curves, fiducials by the ML pose fit through the fisheye model)."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from calib_ros.cli.main import main
from calib_ros.tracking import track_bag

N_FRAMES = 16


def _render(out: Path, *args: str) -> Path:
    assert main(["synth", "tracking", "--lens", "equidistant", "--out", str(out), "--frames",
                 str(N_FRAMES), "--no-progress", "--seed", "11", *args]) == 0
    return out


@pytest.fixture(scope="module")
def dots_190(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # bodies 10-40 degrees off the axis of a 190 degree lens
    return _render(tmp_path_factory.mktemp("fisheye") / "dots", "--markers", "dots",
                   "--fov", "190", "--spread", "2.5")


@pytest.fixture(scope="module")
def aruco_150(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _render(tmp_path_factory.mktemp("fisheye") / "aruco", "--fov", "150")


def test_fisheye_scene_writes_equidistant_calibration_and_its_truth(dots_190: Path) -> None:
    left = yaml.safe_load((dots_190 / "left.yaml").read_text())
    truth = yaml.safe_load((dots_190 / "truth.yaml").read_text())
    assert left["distortion_model"] == "equidistant"
    assert len(left["distortion_coefficients"]["data"]) == 4
    assert truth["left"]["distortion_model"] == "equidistant"
    assert len(truth["frames"]) == N_FRAMES


def test_dot_bodies_off_axis_of_a_190_degree_lens_match_the_truth(dots_190: Path) -> None:
    run = track_bag(dots_190, calibration=dots_190, bodies=dots_190 / "bodies.yaml")
    assert [t.name for t in run.tracks] == ["pendulum", "helix"]
    for t in run.tracks:
        e = t.errors
        assert t.n_tracked == N_FRAMES, (t.name, t.lost)
        assert e["position_rmse_m"] < 0.001 and e["rotation_rmse_deg"] < 0.5, (t.name, e)
        assert e["position_nees"] < 4.5 and e["position_inside_95"] >= 0.9, (t.name, e)
        assert e["angular_velocity_rmse_radps"] < 0.1, (t.name, e)


def test_fiducial_bodies_seen_by_a_150_degree_lens_match_the_truth(aruco_150: Path) -> None:
    run = track_bag(aruco_150, calibration=aruco_150, bodies=aruco_150 / "bodies.yaml")
    for t in run.tracks:
        e = t.errors
        assert t.n_tracked == N_FRAMES, (t.name, t.lost)
        # 20-25 px markers on a 242 px focal: millimetre-level, as the pinhole rig at 1 m
        assert e["position_rmse_m"] < 0.003 and e["rotation_rmse_deg"] < 2.5, (t.name, e)
