"""Rig sanity: swapped cameras refused with the remedy, implausible sizes warned, no silent
board default; the swap on the real stereo set (published baseline 49.30 mm)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from calib_ros.calibration.rig_check import check_rig, rig_findings
from calib_ros.cli.main import main
from calib_ros.core.errors import RefusedError
from calib_ros.core.rotation import rotvec_to_matrix

ROOT = Path(__file__).resolve().parents[2]
REAL = ROOT / "test" / "data" / "real" / "stereo_usb_640x480" / "images"
#: Published baseline of the real set (reference/stereo_params.yml: |T| = 49.30 mm).
REAL_BASELINE_M = 0.04930


def test_right_camera_at_plus_x_passes_and_at_minus_x_is_swapped() -> None:
    R = rotvec_to_matrix(np.array([0.01, -0.02, 0.005]))
    c_right = np.array([0.12, 0.002, -0.001])  # right camera centre in the left frame
    T = -R @ c_right
    ok = rig_findings(R, T, square_m=0.025)
    assert not ok.swapped and ok.warnings == ()
    np.testing.assert_allclose(ok.right_centre_m, c_right, atol=1e-12)
    swapped = rig_findings(R.T, -R.T @ T, square_m=0.025)  # the same rig, roles exchanged
    assert swapped.swapped
    with pytest.raises(RefusedError, match=r"swapped.*x = -0\.1200 m.*pass --swap"):
        check_rig(R.T, -R.T @ T, square_m=0.025, swap_remedy="pass --swap")


def test_vertical_rig_is_not_judged_swapped() -> None:
    T = -np.array([-0.01, 0.2, 0.0])  # right camera below, slightly to the left
    assert not rig_findings(np.eye(3), T, square_m=0.03).swapped


def test_square_in_mm_and_huge_baseline_warn_with_the_numbers() -> None:
    warnings = check_rig(np.eye(3), np.array([-49.3, 0.0, 0.0]), square_m=12.0,
                         swap_remedy="-")
    assert any("baseline 49.300 m" in w for w in warnings)
    assert any("square 12 m" in w and "0.012 m" in w for w in warnings)


def _real(capsys: pytest.CaptureFixture[str], *extra: str) -> tuple[int, dict, str]:
    code = main(["calibrate", "--no-progress", "--json", "--no-report", "--no-gate",
                 "--cols", "8", "--rows", "11", "--square", "0.012", *extra])
    out, err = capsys.readouterr()
    return code, json.loads(out), err


def test_real_set_with_exchanged_globs_is_refused_then_calibrates_with_swap(
        capsys: pytest.CaptureFixture[str]) -> None:
    swapped = ["--left-images", str(REAL / "rightPic*.jpg"),
               "--right-images", str(REAL / "leftPic*.jpg")]
    code, res, err = _real(capsys, *swapped)
    assert code == 2
    assert "swapped" in res["error"] and "--swap" in res["error"]
    assert "error: left and right cameras look swapped" in err
    code, res, err = _real(capsys, *swapped, "--swap")
    assert code == 0, err
    T = np.array(res["stereo"]["T"])
    assert T[0] < 0  # right camera at +x of the left one
    assert res["stereo"]["baseline"] == pytest.approx(REAL_BASELINE_M, abs=0.5e-3)


def test_board_must_be_given_without_truth_or_session(capsys: pytest.CaptureFixture[str],
                                                       ) -> None:
    code = main(["calibrate", "--no-progress", "--left-images", str(REAL / "leftPic*.jpg"),
                 "--right-images", str(REAL / "rightPic*.jpg"), "--cols", "8"])
    err = capsys.readouterr().err
    assert code == 1
    assert "pass --rows --square" in err and err.count("\n") == 1
