"""The type hints of calib_ros/ are checked: mypy (configured in setup.cfg) finds no error."""

from __future__ import annotations

import configparser
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_mypy_config_checks_the_package_strictly_enough() -> None:
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / "setup.cfg")
    assert cfg.get("mypy", "files") == "calib_ros"
    for option in ("check_untyped_defs", "warn_unused_ignores", "warn_redundant_casts",
                   "no_implicit_optional"):
        assert cfg.getboolean("mypy", option), option
    # A per-module section may only switch errors off for named modules, never for all.
    ignored = [s for s in cfg.sections() if s.startswith("mypy-")
               and cfg.getboolean(s, "ignore_errors", fallback=False)]
    assert "mypy-calib_ros.*" not in ignored and "mypy-calib_ros" not in ignored, ignored


@pytest.mark.timeout(600)
def test_mypy_clean() -> None:
    pytest.importorskip("mypy")
    proc = subprocess.run([sys.executable, "-m", "mypy"], cwd=ROOT, capture_output=True,
                          text=True, timeout=590)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Success: no issues found" in proc.stdout, proc.stdout
