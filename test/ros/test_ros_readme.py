"""The README's commands run as written after ``./dev setup``.

Blocks preceded by ``<!-- readme-test: runs -->`` are run and must exit 0; blocks preceded by
``<!-- readme-test: starts -->`` start a node, which must log its start-up line and stop
cleanly on Ctrl-C. Every other command line of the README that calls one of our executables
must name it as set-up leaves it (``.venv/bin/...``, ``ros2 run calib_ros ...``, ``./dev``).
"""

from __future__ import annotations

import os
import re
import selectors
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from ros_helpers import truth_of

pytestmark = pytest.mark.timeout(300)

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / "README.md").read_text()
_BLOCK = re.compile(r"(?:<!-- readme-test: (\w+) -->\n)?```(\w*)\n(.*?)```", re.S)
_EXECUTABLES = ("calib-ros", "calibrator_node", "tracker_node")


def _blocks(kind: str) -> list[tuple[str, str]]:
    return [(lang, body) for mark, lang, body in _BLOCK.findall(README) if mark == kind]


def _env() -> dict[str, str]:
    env = os.environ.copy()
    env["PATH"] = f"{Path(sys.executable).parent}:{env.get('PATH', '')}"
    return env


def test_readme_names_our_executables_as_set_up_installs_them() -> None:
    bad = []
    for _mark, lang, body in _BLOCK.findall(README):
        if lang != "bash":
            continue
        for line in body.splitlines():
            words = line.split()
            for exe in _EXECUTABLES:
                if exe in words or any(w.endswith(f"/{exe}") for w in words):
                    ok = any(w in (f".venv/bin/{exe}",) for w in words) or \
                        "ros2 run calib_ros" in line
                    if not ok:
                        bad.append(line)
    assert bad == []


def test_readme_blocks_marked_runs_exit_zero() -> None:
    blocks = _blocks("runs")
    assert len(blocks) >= 2
    for lang, body in blocks:
        cmd = ["bash", "-euo", "pipefail", "-c", body] if lang == "bash" else \
            [sys.executable, "-c", body]
        proc = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True,
                              timeout=200, check=False)
        assert proc.returncode == 0, f"{body}\n--- stderr:\n{proc.stderr[-3000:]}"
        if lang == "python":  # the scripting example prints the baseline it calibrated
            truth = truth_of(ROOT / "bags" / "stereo_chessboard")
            assert float(proc.stdout.split()[-1]) == pytest.approx(truth.baseline, rel=0.01)


@pytest.mark.parametrize("index", [0, 1])
def test_readme_node_commands_start_and_stop_on_ctrl_c(index: int) -> None:
    blocks = _blocks("starts")
    assert len(blocks) == 2
    _lang, body = blocks[index]
    proc = subprocess.Popen(["bash", "-c", body], cwd=ROOT, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    assert proc.stdout is not None
    out: list[str] = []
    started = False
    try:
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            if sel.select(timeout=1.0):
                line = proc.stdout.readline()
                out.append(line)
                if re.search(r"\[INFO\].*\]: (calibrating|tracking) ", line):
                    started = True
                    break
        assert started, "".join(out)
        os.killpg(proc.pid, signal.SIGINT)
        assert proc.wait(timeout=30) == 0, "".join(out) + proc.stdout.read()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
