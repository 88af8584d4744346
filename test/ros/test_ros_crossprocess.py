"""The calibrator as a separate process (the ``calibrator_node`` console script): images,
services and latched topics across processes over DDS, and a clean exit on SIGTERM."""

from __future__ import annotations

import copy
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.qos import QoSProfile, ReliabilityPolicy
from ros_helpers import board_parameters, call, image_frames, sample_bag, truth_of
from sensor_msgs.msg import CameraInfo, Image
from sensor_msgs.srv import SetCameraInfo
from std_msgs.msg import String

from calib_ros.ros.convert import ns_to_time, time_to_ns
from calib_ros.ros.qos import LATCHED_QOS
from calib_ros.ros.scripting import RosSession, ros_session

pytestmark = pytest.mark.timeout(300)  # a loaded 2-core machine detects slowly

ROOT = Path(__file__).resolve().parents[2]
NS = "/xproc"
PROBE = """
import rclpy, time
from rclpy.context import Context
from std_msgs.msg import String
ctx = Context(); rclpy.init(context=ctx)
node = rclpy.create_node("probe", context=ctx)
pub = node.create_publisher(String, "/calib_ros_probe", 10)
end = time.monotonic() + 10
while time.monotonic() < end:
    pub.publish(String(data="hello")); time.sleep(0.1)
node.destroy_node(); ctx.try_shutdown()
"""


def _discovery_works(session: RosSession) -> bool:
    """Whether a plain second rclpy process can reach this one (decides skip vs failure)."""
    got: list[String] = []
    session.node("probe_listener").create_subscription(String, "/calib_ros_probe", got.append, 10)
    child = subprocess.Popen([sys.executable, "-c", PROBE], env=os.environ.copy())
    try:
        return session.spin_until(lambda: bool(got), timeout_s=12)
    finally:
        child.kill()
        child.wait(5)


def _idle(st: dict[str, str]) -> bool:
    """Every pair the node formed has been processed or dropped (its queue is empty)."""
    return int(st["processed"]) + int(st["dropped_frames"]) >= int(st["pairs"])


def test_calibrator_process_receives_images_serves_and_exits_on_sigterm(
        tmp_path_factory: pytest.TempPathFactory, tmp_path: Path) -> None:
    bag = sample_bag(tmp_path_factory)
    truth = truth_of(bag)
    frames = image_frames(bag, truth)[:10]
    board = board_parameters(truth)
    args = [sys.executable, "-m", "calib_ros.ros.calibrator_node", "--ros-args",
            "-r", f"__ns:={NS}", "--params-file", str(ROOT / "config" / "calibrator.yaml"),
            "-p", "auto_calibrate:=false", "-p", "status_period_s:=0.2",
            "-p", "serve_set_camera_info:=true",
            *[x for k, v in board.items() for x in ("-p", f"{k}:={v}")]]
    log = tmp_path / "calibrator.log"
    with ros_session() as s, log.open("w") as log_file:
        status: list[dict[str, str]] = []
        listener = s.node("xproc_listener")
        listener.create_subscription(
            DiagnosticArray, "/diagnostics",
            lambda m: status.extend({kv.key: kv.value for kv in st.values}
                                    for st in m.status if st.name == f"{NS}/calibrator"), 10)
        child = subprocess.Popen(args, env=os.environ.copy(), stdout=log_file,
                                 stderr=subprocess.STDOUT)
        try:
            if not s.spin_until(lambda: bool(status), timeout_s=25):
                if child.poll() is not None:
                    pytest.fail(f"calibrator_node exited with {child.returncode}: "
                                f"{log.read_text()}")
                if not _discovery_works(s):
                    pytest.skip("DDS discovery between two processes does not work on this "
                                "machine (a plain rclpy publisher process was not heard either)")
                pytest.fail(f"no status from the calibrator process: {log.read_text()}")

            # Images across processes, lock-step on the reported count.
            node = s.node("xproc_feeder")
            qos = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
            pubs = [node.create_publisher(Image, f"{NS}/{side}/image_raw", qos)
                    for side in ("left", "right")]
            assert s.spin_until(lambda: all(p.get_subscription_count() for p in pubs),
                                timeout_s=10)
            # Warm-up: a reliable writer may see the reader before the reader has matched
            # the writer, and a sample sent in that window is lost; resend distinct
            # warm-up pairs until one arrives, then count from there.
            t0 = time_to_ns(frames[0][0].header.stamp) - 1_000_000_000
            for k in range(50):
                stamp = ns_to_time(t0 + k * 1_000_000)
                for pub, msg in zip(pubs, frames[0], strict=True):
                    warm = copy.copy(msg)
                    warm.header = copy.copy(msg.header)
                    warm.header.stamp = stamp
                    pub.publish(warm)
                if s.spin_until(lambda: int(status[-1]["images_received"]) >= 2, timeout_s=0.5):
                    break
            s.spin_for(0.6)  # late warm-up copies arrive
            # Wait until the node is idle (every pair so far processed or dropped) on a
            # status published after that, so the counts below start from a still state.
            assert s.spin_until(lambda: _idle(status[-1]), timeout_s=30), status[-1]
            n_seen = len(status)
            assert s.spin_until(lambda: len(status) > n_seen and _idle(status[-1]),
                                timeout_s=30), status[-1]
            base = status[-1]
            received0, pairs0 = int(base["images_received"]), int(base["pairs"])
            processed0, dropped0 = int(base["processed"]), int(base["dropped_frames"])
            assert received0 >= 2, "no image reached the calibrator process"
            # Lock-step on what the node reports as processed: the node's queue keeps the
            # latest frame, so feeding faster than a loaded machine detects would drop some.
            for i, (left, right) in enumerate(frames):
                pubs[0].publish(left)
                pubs[1].publish(right)
                assert s.spin_until(
                    lambda i=i: int(status[-1]["processed"]) >= processed0 + i + 1,
                    timeout_s=30), f"frame {i} was not processed: {status[-1]}"
            last = status[-1]
            assert int(last["images_received"]) == received0 + 2 * len(frames), last
            assert int(last["pairs"]) == pairs0 + len(frames), last
            assert int(last["processed"]) == processed0 + len(frames), last
            assert int(last["dropped_frames"]) == dropped0, last
            assert int(last["views"]) >= 1

            # A service call and a latched topic across processes.
            cam = truth.left
            info = CameraInfo(width=cam.image_size[0], height=cam.image_size[1],
                              distortion_model="plumb_bob", d=[float(v) for v in cam.D],
                              k=cam.K.ravel(), r=np.eye(3).ravel(),
                              p=np.hstack([cam.K, np.zeros((3, 1))]).ravel())
            resp = call(s, node, SetCameraInfo, f"{NS}/calibrator/right/set_camera_info",
                        SetCameraInfo.Request(camera_info=info), timeout_s=10)
            assert resp.success, resp.status_message
            got: list[CameraInfo] = []
            node.create_subscription(CameraInfo, f"{NS}/calibrator/right/camera_info", got.append,
                                     LATCHED_QOS)
            assert s.spin_until(lambda: bool(got), timeout_s=10)
            np.testing.assert_allclose(np.asarray(got[0].k).reshape(3, 3), cam.K)

            # SIGTERM: rclpy shuts the context down and main() returns 0.
            child.send_signal(signal.SIGTERM)
            assert child.wait(timeout=15) == 0, log.read_text()
        finally:
            if child.poll() is None:
                child.kill()
                child.wait(5)
