"""A Ctrl-C at any moment of a node's start-up is a clean stop: exit 0, no traceback.

The node modules import rclpy, OpenCV and scipy (seconds on a loaded machine); the signal
may land during those imports, while the node is built, or once it spins. (Before the entry
point runs, while the interpreter itself starts, a Ctrl-C is Python's to report.)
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


def _wait_mapped(proc: subprocess.Popen[str], needle: str, timeout_s: float = 60.0) -> None:
    """Wait until the child has loaded a shared object whose path contains ``needle``.

    What the child is doing is read from /proc/PID/maps, not guessed from a sleep: a
    signal that lands before the entry point runs (while the interpreter itself starts)
    is Python's, not the node's, to handle.
    """
    deadline = time.monotonic() + timeout_s
    maps = Path(f"/proc/{proc.pid}/maps")
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"the node exited early ({proc.returncode})"
        try:
            if needle in maps.read_text():
                return
        except OSError:
            pass
        time.sleep(0.002)
    raise AssertionError(f"the node never loaded {needle!r} within {timeout_s:.0f} s")


# When the signal lands: while numpy's core loads (the node module's first heavy import),
# while rclpy's extension loads, and 1.2 s after that (the node being built or spinning).
@pytest.mark.parametrize("stage", ["numpy", "rclpy", "rclpy+1.2s"])
def test_sigint_during_start_up_exits_cleanly(stage: str) -> None:
    script = Path(sys.executable).parent / "calibrator_node"
    proc = subprocess.Popen([str(script), "--ros-args", "-p", "board:=chessboard",
                             "-p", "cols:=9", "-p", "rows:=6", "-p", "square:=0.025"],
                            env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)
    try:
        _wait_mapped(proc, "_multiarray_umath" if stage == "numpy" else "_rclpy_pybind11")
        if stage == "rclpy+1.2s":
            time.sleep(1.2)
        os.killpg(proc.pid, signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    assert proc.returncode == 0, out
    assert "Traceback" not in out, out
