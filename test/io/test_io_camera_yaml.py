"""camera_info_manager YAML: field-for-field layout, round trips, bad files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from _scenes import BOARD, stereo_views

from calib_ros.calibration.calibrate import CalibrationOptions, QualityGate, calibrate_stereo
from calib_ros.core.errors import CalibrationFileError, InputError
from calib_ros.core.results import CameraInfoData
from calib_ros.io.camera_yaml import (
    camera_info_from_yaml,
    camera_info_to_yaml,
    read_camera_yaml,
    read_stereo_yaml,
    write_calibration_dir,
)

# What ROS camera_calibration writes (image_pipeline camera_calibration/calibrator.py, yaml()).
ROS_KEYS = ["image_width", "image_height", "camera_name", "camera_matrix", "distortion_model",
            "distortion_coefficients", "rectification_matrix", "projection_matrix"]


@pytest.fixture(scope="module")
def stereo():
    return calibrate_stereo(stereo_views(seed=4, n=12), BOARD,
                            options=CalibrationOptions(gate=QualityGate(enabled=False)))


def test_layout_matches_camera_info_manager_field_for_field(stereo) -> None:
    text = camera_info_to_yaml(stereo.camera_info("left", "narrow_stereo/left"))
    doc = yaml.safe_load(text)
    assert list(doc) == ROS_KEYS
    assert doc["camera_name"] == "narrow_stereo/left"
    for key, rows, cols in (("camera_matrix", 3, 3), ("distortion_coefficients", 1, 5),
                            ("rectification_matrix", 3, 3), ("projection_matrix", 3, 4)):
        assert list(doc[key]) == ["rows", "cols", "data"]
        assert (doc[key]["rows"], doc[key]["cols"]) == (rows, cols)
        assert len(doc[key]["data"]) == rows * cols
    assert doc["distortion_model"] == "plumb_bob"
    assert text.startswith("# generator: calib_ros")  # provenance in comments


def test_round_trip_is_exact(stereo, tmp_path: Path) -> None:
    paths = write_calibration_dir(tmp_path / "calib", stereo, provenance={"views": 12})
    assert sorted(p.name for p in paths) == ["left.yaml", "right.yaml", "stereo.yaml"]
    for side in ("left", "right"):
        info = read_camera_yaml(tmp_path / "calib" / f"{side}.yaml")
        ref = stereo.camera_info(side)
        for field in ("K", "D", "R", "P"):
            assert np.array_equal(getattr(info, field), getattr(ref, field)), field
        assert (info.width, info.height) == (640, 480)
    R, T = read_stereo_yaml(tmp_path / "calib" / "stereo.yaml")
    assert np.array_equal(R, stereo.R) and np.array_equal(T, stereo.T)
    doc = yaml.safe_load((tmp_path / "calib" / "stereo.yaml").read_text())
    assert doc["baseline_m"] == pytest.approx(stereo.baseline_m)
    assert doc["sigma"]["baseline_m"] == pytest.approx(stereo.sigma_baseline_m)
    assert not list((tmp_path / "calib").glob("*.tmp*"))  # atomic writes leave no temp


def _good_text() -> str:
    info = CameraInfoData(width=640, height=480, distortion_model="plumb_bob", D=np.zeros(5),
                          K=np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]]), R=np.eye(3),
                          P=np.hstack([np.eye(3), np.zeros((3, 1))]), camera_name="cam")
    return camera_info_to_yaml(info)


@pytest.mark.parametrize(("edit", "match"), [
    (lambda t: t.replace("rows: 3\n  cols: 3\n  data: [600.0",
                         "rows: 2\n  cols: 3\n  data: [600.0"), "camera_matrix must be 3 x 3"),
    (lambda t: t.replace("[600.0,", "[.nan,", 1), "NaN or Inf"),
    (lambda t: t + "image_width: 10\n", "duplicate key"),
    (lambda t: "!!python/object/apply:os.system ['true']\n", "invalid YAML"),
    (lambda t: t.replace("plumb_bob", "fisheye_magic"), "not supported"),
    (lambda t: t.replace("image_width: 640", "image_width: wide"), "must be integers"),
    (lambda t: t.replace("[600.0,", "[abc,", 1), "non-numeric"),
])
def test_bad_files_give_clear_errors(edit, match: str) -> None:
    with pytest.raises(CalibrationFileError, match=match):
        camera_info_from_yaml(edit(_good_text()), source="x.yaml")


def test_camera_names_cannot_escape_the_output_folder() -> None:
    info = CameraInfoData(
        width=640,
        height=480,
        distortion_model="plumb_bob",
        D=np.zeros(5),
        K=np.eye(3) * [600, 600, 1],
        R=np.eye(3),
        P=np.zeros((3, 4)),
        camera_name="../../etc/passwd",
    )
    with pytest.raises(InputError, match="not allowed"):
        camera_info_to_yaml(info)


def test_missing_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(CalibrationFileError, match="no such calibration file"):
        read_camera_yaml(tmp_path / "nope.yaml")
