"""File parameters (package:// and relative to the params file) and the nodes' --help."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from calib_ros.core.errors import InputError
from calib_ros.ros.paths import params_file_dirs, resolve_file
from calib_ros.ros.scripting import ros_session
from calib_ros.ros.tracker_node import TrackerNode

pytestmark = pytest.mark.timeout(60)

ROOT = Path(__file__).resolve().parents[2]
BAG = ROOT / "bags" / "tracking_aruco"


def test_package_url_names_the_config_shipped_with_calib_ros() -> None:
    path = Path(resolve_file("package://calib_ros/config/bodies.yaml"))
    assert path.is_file() and path.read_bytes() == (ROOT / "config" / "bodies.yaml").read_bytes()
    with pytest.raises(InputError, match="not found in the ament index"):
        resolve_file("package://no_such_package_here/x.yaml")
    with pytest.raises(InputError, match="package://<package>/<path>"):
        resolve_file("package://calib_ros")


def test_relative_file_parameters_are_found_beside_the_params_file(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    conf = tmp_path / "install" / "share" / "config"
    conf.mkdir(parents=True)
    shutil.copy(BAG / "bodies.yaml", conf / "my_bodies.yaml")
    shutil.copytree(BAG, conf / "calib", ignore=shutil.ignore_patterns("*.mcap"))
    params = conf / "tracker.yaml"
    params.write_text("/**:\n  ros__parameters:\n    bodies_file: my_bodies.yaml\n"
                      "    calibration_dir: calib\n")
    elsewhere = tmp_path / "cwd"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    args = ["--ros-args", "--params-file", str(params)]
    assert params_file_dirs(args) == [conf.resolve()]
    assert params_file_dirs([]) == params_file_dirs(["--params-file"]) == []
    with ros_session(args=args) as s:
        node = s.add(TrackerNode, namespace="/stereo")
        assert Path(node.config.bodies_file) == conf.resolve() / "my_bodies.yaml"
        assert [b.name for b in node.bodies] == ["pendulum", "helix"]
        assert node.status().calibrated


@pytest.mark.parametrize("exe", ["calibrator_node", "tracker_node"])
def test_node_executables_print_help_without_starting(exe: str) -> None:
    path = Path(sys.executable).parent / exe
    proc = subprocess.run([str(path), "--help"], capture_output=True, text=True, timeout=30,
                          env=os.environ.copy())
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith(f"``{exe}``") and "Parameters" in proc.stdout
    assert "left_topic (default 'left/image_raw')" in proc.stdout
    assert "[INFO]" not in proc.stdout + proc.stderr  # no node was started
