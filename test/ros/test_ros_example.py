"""examples/calibrate_from_bag.py (player + calibrator in one process) runs and calibrates."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from ros_helpers import sample_bag, truth_of

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[2]


def test_example_calibrates_the_sample_bag(tmp_path_factory: pytest.TempPathFactory,
                                           tmp_path: Path) -> None:
    bag = sample_bag(tmp_path_factory)
    truth = truth_of(bag)
    b = truth.board
    out = tmp_path / "calib"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "calibrate_from_bag.py"), str(bag),
         "--cols", str(b["cols"]), "--rows", str(b["rows"]), "--square", str(b["square"]),
         "--out", str(out)],
        env=os.environ.copy(), capture_output=True, text=True, timeout=100, check=False)
    assert proc.returncode == 0, proc.stderr
    baseline = float(re.search(r"baseline ([0-9.]+) m", proc.stdout).group(1))
    fx = float(re.search(r"left  fx ([0-9.]+)", proc.stdout).group(1))
    assert baseline == pytest.approx(truth.baseline, rel=0.01)
    assert fx == pytest.approx(truth.left.fx, rel=5e-3)
    for name in ("left.yaml", "right.yaml", "stereo.yaml", "session.json"):
        assert (out / name).is_file(), name


def test_example_calibrates_the_charuco_bag_with_marker(tmp_path: Path) -> None:
    bag = ROOT / "bags" / "stereo_charuco"
    truth = truth_of(bag)
    b = truth.board
    cmd = [sys.executable, str(ROOT / "examples" / "calibrate_from_bag.py"), str(bag),
           "--board", "charuco", "--cols", str(b["cols"]), "--rows", str(b["rows"]),
           "--square", str(b["square"])]
    proc = subprocess.run(cmd, env=os.environ.copy(), capture_output=True, text=True,
                          timeout=30, check=False)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("error: calibrator parameters: "
                                                           "marker = 0.0")
    proc = subprocess.run([*cmd, "--marker", str(b["marker"])], env=os.environ.copy(),
                          capture_output=True, text=True, timeout=100, check=False)
    assert proc.returncode == 0, proc.stderr
    baseline = float(re.search(r"baseline ([0-9.]+) m", proc.stdout).group(1))
    assert baseline == pytest.approx(truth.baseline, rel=0.01)
    assert "lost" not in proc.stderr  # lock-step: every image reached the calibrator
