"""The library API: ``calib_ros.calibrate_bag`` and friends, used as a Python user would."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import calib_ros
from calib_ros.core.errors import InputError
from calib_ros.io.truth import read_truth

ROOT = Path(__file__).resolve().parents[2]
BAG = ROOT / "bags" / "stereo_chessboard"

# Run before the example: any import of ROS (rclpy, message packages, rosidl) fails, as in a
# Python without the ROS wheels.
_BLOCK_ROS = """
import importlib.abc, sys
class _NoRos(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        top = name.split('.')[0]
        if top in {'rclpy', 'rosidl_runtime_py', 'rosidl_parser'} or top.endswith('_msgs'):
            raise ModuleNotFoundError(f'blocked for the test: {name}', name=name)
        return None
sys.meta_path.insert(0, _NoRos())
sys.argv = sys.argv[1:]
import runpy
runpy.run_path(sys.argv[0], run_name='__main__')
"""


def test_example_calibrates_the_sample_bag_without_ros(tmp_path: Path) -> None:
    truth = read_truth(BAG / "truth.yaml")
    b = truth.board
    proc = subprocess.run(
        [sys.executable, "-c", _BLOCK_ROS, str(ROOT / "examples" / "calibrate_bag.py"),
         str(BAG), "--cols", str(b["cols"]), "--rows", str(b["rows"]),
         "--square", str(b["square"]), "--out", str(tmp_path / "calib")],
        env=os.environ.copy(), capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr
    fx = float(re.search(r"left: fx ([0-9.]+)", proc.stdout).group(1))
    baseline_mm = float(re.search(r"baseline ([0-9.]+) mm", proc.stdout).group(1))
    assert fx == pytest.approx(truth.left.fx, rel=2e-3)
    assert baseline_mm == pytest.approx(1000 * truth.baseline, rel=2e-3)
    for name in ("left.yaml", "right.yaml", "stereo.yaml", "report/report.html"):
        assert (tmp_path / "calib" / name).is_file(), name


def test_session_round_trip_gives_the_same_calibration(tmp_path: Path) -> None:
    """calibrate_bag -> write_run(save_session) -> resolve_session: same corners, same
    solve, same result; the truth of the bag is within the reported sigmas."""
    run = calib_ros.calibrate_bag(BAG, compare_truth=True)
    assert run.accepted and run.stereo
    assert run.cross_validation is None  # bags: only when folds are asked for
    session = tmp_path / "session.json"
    written = calib_ros.write_run(run, save_session=session)
    assert written == [session]
    again = calib_ros.resolve_session(session, settings=run.settings, truth_of=BAG)
    assert len(again.views.pairs) == len(run.views.pairs)
    cv = again.cross_validation  # sessions (and image files): on by default
    assert cv is not None and cv["folds"] == 5
    assert 0.5 * run.result.rms_px < cv["reprojection_px"] < 3 * run.result.rms_px
    np.testing.assert_allclose(again.result.left.camera.K, run.result.left.camera.K,
                               rtol=1e-9)
    np.testing.assert_allclose(again.result.T, run.result.T, atol=1e-12)
    errors = again.truth_errors
    assert errors is not None
    for cam in ("left", "right"):
        for p in ("fx", "fy", "cx", "cy"):
            assert abs(errors[cam][p]["error_sigmas"]) < 4, (cam, p, errors[cam][p])
    assert abs(errors["baseline"]["error_sigmas"]) < 4


def test_missing_board_names_the_argument(tmp_path: Path) -> None:
    bag = tmp_path / "bag"  # the sample bag without its truth.yaml: no board to fall back on
    bag.mkdir()
    for f in BAG.iterdir():
        if f.name != "truth.yaml":
            (bag / f.name).symlink_to(f)
    with pytest.raises(InputError, match=r"pass `board` = make_target"):
        calib_ros.calibrate_bag(bag)


def test_import_is_light_and_leaves_blas_alone() -> None:
    code = ("import os, sys; [os.environ.pop(v, None) for v in "
            "('OPENBLAS_NUM_THREADS','OMP_NUM_THREADS','MKL_NUM_THREADS')]; import calib_ros; "
            "print('numpy' in sys.modules, 'OPENBLAS_NUM_THREADS' in os.environ)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["False", "False"]


def test_a_pinhole_stereo_calibration_never_imports_scipy(repo_root: Path,
                                                          tmp_path: Path) -> None:
    # scipy.optimize or scipy.spatial cost 0.3-0.6 s of start-up, more than a small job's
    # (and numba, the tracker's compiler, 0.3 s plus its kernels' cache loads; it imports
    # scipy itself)
    # detection: the default pinhole pipeline (closed form, bundle, covariance, the
    # cross-validation and halves of a folder, the YAML files) runs on numpy and OpenCV
    images = repo_root / "test" / "data" / "real" / "stereo_usb_640x480" / "images"
    args = ["calibrate", "--left-images", str(images / "leftPic0*.jpg"),
            "--right-images", str(images / "rightPic0*.jpg"), "--board", "chessboard",
            "--cols", "8", "--rows", "11", "--square", "0.012", "--no-report",
            "--workers", "1", "--out", str(tmp_path / "out")]
    code = ("import sys; from calib_ros.cli.main import main; "
            f"code = main({args!r}); "
            "print(code, sorted(m for m in sys.modules if m.split('.')[0] in ('scipy', 'numba'))"
            "[:5])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=False)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "0 []", out.stdout[-2000:]
    assert (tmp_path / "out" / "stereo.yaml").exists()


def test_the_bag_path_reads_its_first_frame_before_scipy_loads() -> None:
    # the solver's imports (scipy) run while the detection workers read the bag
    # (calibrate_bag's `prepare`), so the modules of the reading path must not need it
    code = ("import sys; import calib_ros.cli.main, calib_ros.calibration.api, "
            "calib_ros.calibration.views, calib_ros.calibration.segments, "
            "calib_ros.calibration.detection, calib_ros.io.bag_reader; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'scipy', 'matplotlib', "
            "'numba'}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[]"
