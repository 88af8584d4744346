"""A Ctrl-C at any moment of a node's start-up is a clean stop: exit 0, no traceback.

The node modules import rclpy, OpenCV and scipy (seconds on a loaded machine); the signal
may land during those imports, while the node is built, or once it spins.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest


def _env() -> dict[str, str]:
    env = os.environ.copy()
    env["PATH"] = f"{Path(sys.executable).parent}:{env.get('PATH', '')}"
    return env


@pytest.mark.parametrize("delay_s", [0.05, 0.4, 1.2])
def test_sigint_during_start_up_exits_cleanly(delay_s: float) -> None:
    script = Path(sys.executable).parent / "calibrator_node"
    proc = subprocess.Popen([str(script), "--ros-args", "-p", "board:=chessboard",
                             "-p", "cols:=9", "-p", "rows:=6", "-p", "square:=0.025"],
                            env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)
    try:
        time.sleep(delay_s)
        os.killpg(proc.pid, signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    assert proc.returncode == 0, out
    assert "Traceback" not in out, out
