"""Fault injection on the calibrator node (real rclpy, own context) and short soaks of the
calibrator and the tracker node (bench/bench_soak.py).

The node must keep running through every fault, count it in its status, keep its
queues bounded, and still calibrate correctly; writes must never leave a half file.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rclpy.qos import QoSProfile, ReliabilityPolicy
from ros_helpers import board_parameters, image_frames, sample_bag, truth_of
from sensor_msgs.msg import CameraInfo, Image
from sensor_msgs.srv import SetCameraInfo
from std_srvs.srv import Trigger

from calib_ros.core.errors import InputError
from calib_ros.io.camera_yaml import read_camera_yaml, read_stereo_yaml
from calib_ros.io.session import load_session
from calib_ros.ros.calibrator_node import CalibratorNode
from calib_ros.ros.convert import ns_to_time
from calib_ros.ros.scripting import RosSession, ros_session

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[2]
NS = "/stereo"
T0 = 1_700_000_000_000_000_000
PERIOD = 33_333_333


def _image(stamp_ns: int, *, height: int = 48, width: int = 64, data_len: int | None = None
           ) -> Image:
    msg = Image(height=height, width=width, encoding="mono8", step=width)
    msg.header.stamp = ns_to_time(stamp_ns)
    n = height * width if data_len is None else data_len
    msg.data = bytes(np.arange(n, dtype=np.uint8))
    return msg


class Camera:
    """A left and a right publisher that can disappear and come back."""

    def __init__(self, s: RosSession, calib: CalibratorNode, depth: int = 10) -> None:
        self.s, self.calib = s, calib
        self.node = s.node(f"camera_{len(s.nodes)}")
        self.qos = QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)
        self.sent = 0
        self.pubs: dict[str, Any] = {}
        self.connect()

    def connect(self) -> None:
        self.pubs = {side: self.node.create_publisher(Image, f"{NS}/{side}/image_raw", self.qos)
                     for side in ("left", "right")}
        assert self.s.spin_until(
            lambda: all(p.get_subscription_count() for p in self.pubs.values()), timeout_s=5)

    def disconnect(self) -> None:
        for p in self.pubs.values():
            self.node.destroy_publisher(p)
        self.pubs = {}

    def send(self, side: str, msg: Image, wait: bool = True) -> None:
        self.pubs[side].publish(msg)
        self.sent += 1
        if wait:
            assert self.s.spin_until(lambda: self.calib.ready_for(self.sent), timeout_s=20)

    def pair(self, stamp_ns: int) -> None:
        self.send("left", _image(stamp_ns))
        self.send("right", _image(stamp_ns))


def test_node_survives_publisher_loss_one_camera_stopping_stamp_jumps_and_a_corrupt_burst(
        tmp_path: Path) -> None:
    (tmp_path / "file").write_text("x")
    with ros_session() as s:
        calib = s.add(CalibratorNode, namespace=NS, parameters={
            "cols": 9, "rows": 6, "square": 0.025, "auto_calibrate": False,
            "max_pending": 10, "output_dir": str(tmp_path / "file" / "out"),
            "serve_set_camera_info": True})
        cam = Camera(s, calib, depth=1000)
        k = 0
        for _ in range(5):
            cam.pair(T0 + k * PERIOD)
            k += 1
        assert calib.status().pairs == 5

        # The publisher disappears and returns.
        cam.disconnect()
        s.spin_for(0.2)
        cam.connect()
        for _ in range(5):
            cam.pair(T0 + k * PERIOD)
            k += 1
        assert calib.status().pairs == 10

        # One camera stops: left only for 40 frames; unmatched, counted, bounded.
        for _ in range(40):
            cam.send("left", _image(T0 + k * PERIOD))
            k += 1
            assert max(calib._ingest.synchronizer.pending) <= 10  # max_pending
        for _ in range(5):
            cam.pair(T0 + k * PERIOD)
            k += 1
        st = calib.status()
        assert st.pairs == 15 and st.unmatched_left + st.unpaired_dropped >= 39

        # Stamps jump backwards by 10 s: pairing restarts, pairs keep coming.
        for j in range(5):
            cam.pair(T0 - 10**10 + j * PERIOD)
        assert calib.status().pairs == 20

        # A burst of 1000 corrupt frames (data shorter than height * step).
        bad = _image(T0 + k * PERIOD, data_len=100)
        for _ in range(1000):
            cam.send("left", bad)
        st = calib.status()
        assert st.bad.get("malformed") == 1000, st.bad
        for _ in range(3):
            k += 1
            cam.pair(T0 + k * PERIOD)
        st = calib.status()
        assert st.pairs == 23 and st.processed + st.dropped == 23

        # A CameraInfo with Inf pushed remotely is refused and counted.
        helper = s.node("helper")
        client = helper.create_client(SetCameraInfo, f"{NS}/calibrator/left/set_camera_info")
        assert s.spin_until(client.service_is_ready, timeout_s=5)
        info = CameraInfo(width=64, height=48, distortion_model="plumb_bob", d=[0.0] * 5,
                          k=[float("inf"), 0, 32, 0, 100, 24, 0, 0, 1])
        fut = client.call_async(SetCameraInfo.Request(camera_info=info))
        assert s.spin_until(fut.done, timeout_s=10)
        assert not fut.result().success
        assert calib.status().bad.get("camera_info_invalid") == 1

        # Saving into an unwritable folder is a clear refusal; the node keeps running.
        assert not calib.save().ok
        cam.pair(T0 + (k + 1) * PERIOD)
        assert calib.status().pairs == 24


@pytest.mark.parametrize("name", ["../escape", "/etc/calib"])
def test_node_refuses_camera_names_that_leave_the_output_folder(name: str) -> None:
    with ros_session() as s, pytest.raises(InputError, match=r"left_camera_name: camera name"):
        s.add(CalibratorNode, namespace=NS, parameters={"left_camera_name": name})


def test_calibrate_and_save_called_concurrently(tmp_path_factory: pytest.TempPathFactory,
                                                tmp_path: Path) -> None:
    bag = sample_bag(tmp_path_factory)
    truth = truth_of(bag)
    frames = image_frames(bag, truth)
    out = tmp_path / "out"
    with ros_session() as s:
        calib = s.add(CalibratorNode, namespace=NS, parameters={
            **board_parameters(truth), "auto_calibrate": False, "min_views": 8,
            "max_motion_px": 50.0, "output_dir": str(out)})
        node = s.node("feeder")
        qos = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
        pubs = [node.create_publisher(Image, f"{NS}/{side}/image_raw", qos)
                for side in ("left", "right")]
        assert s.spin_until(lambda: all(p.get_subscription_count() for p in pubs), timeout_s=5)
        sent = 0
        for pair in frames:
            for pub, msg in zip(pubs, pair, strict=True):
                pub.publish(msg)
                sent += 1
                assert s.spin_until(lambda n=sent: calib.ready_for(n), timeout_s=20)
        helper = s.node("caller")
        clients = {n: helper.create_client(Trigger, f"{NS}/calibrator/{n}")
                   for n in ("calibrate", "save")}
        assert s.spin_until(lambda: all(c.service_is_ready() for c in clients.values()),
                            timeout_s=5)
        futures = [(n, clients[n].call_async(Trigger.Request()))
                   for n in ("calibrate", "save", "save", "calibrate", "save")]
        assert s.spin_until(lambda: all(f.done() for _, f in futures), timeout_s=90)
        answers = [(n, f.result()) for n, f in futures]
        assert all(r.success for n, r in answers if n == "calibrate"), answers
        for n, r in answers:  # a save before the first solve refuses clearly
            assert r.success or "not calibrated" in r.message, (n, r.message)
        assert calib.save().ok
    assert sorted(p.name for p in out.iterdir()) == ["left.yaml", "right.yaml", "session.json",
                                                      "stereo.yaml"]
    left = read_camera_yaml(out / "left.yaml")
    assert left.K[0, 0] == pytest.approx(truth.left.fx, rel=5e-3)
    read_stereo_yaml(out / "stereo.yaml")
    assert len(load_session(out / "session.json").pairs) >= 8


_SAVER = """
import sys
from pathlib import Path
from calib_ros.calibration.calibrate import CalibrationOptions, QualityGate, calibrate_stereo
from calib_ros.io.session import load_session
from calib_ros.io.outputs import save_outputs
session = load_session(sys.argv[1])
views = [(a, b) for a, b in session.pairs]
cal = calibrate_stereo(views, session.target,
                       options=CalibrationOptions(gate=QualityGate(enabled=False)))
out = Path(sys.argv[2])
print("ready", flush=True)
while True:
    save_outputs(out, cal, views=views, target=session.target)
"""


def test_sigterm_during_a_save_leaves_only_complete_files(tmp_path: Path) -> None:
    sys.path.insert(0, str(Path(__file__).parent))
    from test_catalogue import synthetic_pairs

    from calib_ros.core.targets import chessboard
    from calib_ros.io.session import save_session, session_from_pairs

    session = tmp_path / "s.json"
    save_session(session, session_from_pairs(synthetic_pairs(10), chessboard(9, 6, 0.025)))
    out = tmp_path / "out"
    rng = np.random.default_rng(0)
    for _round in range(3):
        proc = subprocess.Popen([sys.executable, "-c", _SAVER, str(session), str(out)],
                                stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout.readline().strip() == "ready"
            time.sleep(rng.uniform(0.05, 0.3))  # somewhere in the middle of a save loop
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=10) == -signal.SIGTERM
        finally:
            proc.kill()
        visible = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
        assert set(visible) <= {"left.yaml", "right.yaml", "stereo.yaml", "session.json"}
        assert "left.yaml" in visible
        for name in visible:  # every file under its final name is complete
            path = out / name
            if name == "session.json":
                assert len(load_session(path).pairs) == 10
            elif name == "stereo.yaml":
                read_stereo_yaml(path)
            else:
                assert read_camera_yaml(path).width == 640


def test_short_soak_memory_stays_flat_and_frames_are_counted_not_queued() -> None:
    sys.path.insert(0, str(ROOT / "bench"))
    from bench_soak import soak

    r = soak(15.0, rate_hz=30.0, warmup_s=4.0, hold=6)
    assert r.received >= 0.9 * r.published
    assert r.rss_end_mb - r.rss_start_mb < 30, (r.rss_start_mb, r.rss_end_mb)
    assert r.max_waiting <= 1  # queue_size 1: latest frame wins
    # Every pair accounted for, except at most one waiting and one being detected.
    assert r.pairs - 2 <= r.processed + r.dropped <= r.pairs
    assert r.calibrated, r.message
    assert abs(r.fx_error_rel) < 0.005 and abs(r.baseline_error_rel) < 0.01


def test_short_tracker_soak_overloaded_drops_are_counted_memory_flat_tracking_correct() -> None:
    # 30 Hz does not overload the tracker (about 6 ms per 1280x720 pair here), so this
    # streams at 300 Hz per camera (the bench runs the 30 Hz soak for 10 minutes): the
    # worker must drop frames (latest-frame-wins), count them, and still track correctly.
    sys.path.insert(0, str(ROOT / "bench"))
    from bench_soak import soak_tracker

    r = soak_tracker(10.0, rate_hz=300.0, warmup_s=2.0, last_n=30)
    assert r.received >= 0.9 * r.published
    assert r.rss_end_mb - r.rss_start_mb < 30, (r.rss_start_mb, r.rss_end_mb)
    assert r.max_waiting <= 1  # queue_size 1: latest frame wins
    # While streaming: at most one pair waiting and one being tracked are not yet counted;
    # once idle, every pair is either processed or counted as dropped.
    assert r.pairs - 2 <= r.processed + r.dropped <= r.pairs
    assert r.settled_processed + r.settled_dropped == r.settled_pairs >= r.pairs
    assert r.dropped > 0.1 * r.pairs, (r.pairs, r.processed, r.dropped)  # overloaded
    assert r.tracked_frames >= r.processed - 1  # none refused (the last may be in flight)
    for body, n in r.bodies_tracked_frames.items():  # both bodies tracked in every frame
        assert n >= 0.99 * r.tracked_frames, (body, n, r.tracked_frames)
    # The last 30 poses per body vs truth: error / published sigma per axis.
    assert r.last_frame_all_tracked and r.frames_checked == 30
    assert r.z_rms < 2.0 and r.z_max < 5.0, (r.z_rms, r.z_max)
    assert r.error_max_mm < 5.0, r.error_max_mm


# ----------------------------------------------------------------------------- issue 18


TRACKING_BAG = ROOT / "bags" / "tracking_aruco"


def _hostile_infos() -> list[CameraInfo]:
    """CameraInfos no camera can have: each broke a node or was published before."""
    from calib_ros.io.camera_yaml import read_camera_yaml as read
    from calib_ros.ros.convert import camera_info_to_msg

    good = camera_info_to_msg(read(TRACKING_BAG / "left.yaml"), frame_id="left")
    out = []
    for edit in ("d1000", "k22_zero", "fx_tiny", "r_zero", "size_2_32"):
        msg = CameraInfo()
        msg.header = good.header
        msg.width, msg.height = good.width, good.height
        msg.distortion_model = good.distortion_model
        msg.d, msg.k, msg.r, msg.p = list(good.d), list(good.k), list(good.r), list(good.p)
        if edit == "d1000":
            msg.d = [0.0] * 1000
        elif edit == "k22_zero":
            msg.k = [*good.k[:8], 0.0]
        elif edit == "fx_tiny":
            msg.k = [1e-300, *good.k[1:]]
        elif edit == "r_zero":
            msg.r = [0.0] * 9
        else:
            msg.width = msg.height = 2**32 - 1
        out.append(msg)
    return out


def test_tracker_survives_a_hostile_latched_camera_info_and_reports_it() -> None:
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import TransformStamped

    from calib_ros.io.camera_yaml import read_camera_yaml as read
    from calib_ros.ros.convert import camera_info_to_msg, extrinsics_to_transform
    from calib_ros.ros.qos import LATCHED_QOS
    from calib_ros.ros.tracker_node import TrackerNode

    with ros_session() as s:
        tracker = s.add(TrackerNode, namespace=NS, parameters={
            "use_camera_info": True, "bodies_file": str(TRACKING_BAG / "bodies.yaml"),
            "status_period_s": 0.2})
        diags: list[dict[str, str]] = []
        listener = s.node("diag_listener")
        listener.create_subscription(
            DiagnosticArray, "/diagnostics",
            lambda m: diags.extend({kv.key: kv.value for kv in st.values} for st in m.status
                                   if st.name == tracker.get_fully_qualified_name()), 10)
        pub_node = s.node("hostile_calibrator")
        # the tracker reads the calibrator's own topic names (TrackerConfig defaults)
        pubs = {side: pub_node.create_publisher(
            CameraInfo, f"{NS}/calibrator/{side}/camera_info", LATCHED_QOS)
            for side in ("left", "right")}
        ext = pub_node.create_publisher(TransformStamped, f"{NS}/calibrator/extrinsics",
                                        LATCHED_QOS)
        R, T = read_stereo_yaml(TRACKING_BAG / "stereo.yaml")
        ext.publish(extrinsics_to_transform(R, T, parent_frame="left", child_frame="right"))
        good_right = camera_info_to_msg(read(TRACKING_BAG / "right.yaml"), frame_id="right")
        pubs["right"].publish(good_right)
        hostile = _hostile_infos()
        for k, msg in enumerate(hostile):
            pubs["left"].publish(msg)  # latched: the last one stays for every late joiner
            assert s.spin_until(lambda k=k: tracker.status().bad.get(
                "camera_info_invalid", 0) >= k + 1, timeout_s=10), tracker.status()
        assert not tracker.status().calibrated
        assert s.spin_until(lambda: any(int(d.get("bad_camera_info_invalid", 0)) >= len(hostile)
                                        for d in diags), timeout_s=10)
        # Still alive: a valid calibration is taken at once.
        pubs["left"].publish(camera_info_to_msg(read(TRACKING_BAG / "left.yaml"),
                                                frame_id="left"))
        assert s.spin_until(lambda: tracker.status().calibrated and tracker.idle, timeout_s=10)


def test_set_camera_info_refuses_what_camera_model_refuses() -> None:
    with ros_session() as s:
        calib = s.add(CalibratorNode, namespace=NS, parameters={"auto_calibrate": False,
                                                                "serve_set_camera_info": True})
        del calib
        helper = s.node("setter")
        client = helper.create_client(SetCameraInfo, f"{NS}/calibrator/left/set_camera_info")
        assert s.spin_until(client.service_is_ready, timeout_s=10)
        bad_frame = _hostile_infos()[0]
        bad_frame.d = [0.0] * 5
        bad_frame.header.frame_id = "evil frame\n; rm -rf"
        for msg in [*_hostile_infos(), bad_frame]:
            future = client.call_async(SetCameraInfo.Request(camera_info=msg))
            assert s.spin_until(future.done, timeout_s=10)
            assert not future.result().success, msg
            assert future.result().status_message


def test_a_stray_small_pair_does_not_lock_the_calibrator_out(
        tmp_path_factory: pytest.TempPathFactory) -> None:
    bag = sample_bag(tmp_path_factory)
    truth = truth_of(bag)
    frames = image_frames(bag, truth)[:8]
    with ros_session() as s:
        calib = s.add(CalibratorNode, namespace=NS, parameters={
            **board_parameters(truth), "auto_calibrate": False, "max_motion_px": 50.0})
        cam = Camera(s, calib)
        cam.send("left", _image(T0, height=16, width=16))  # from anyone on the domain
        cam.send("right", _image(T0, height=16, width=16))
        for left, right in frames:
            cam.send("left", left)
            cam.send("right", right)
        st = calib.status()
        # The first real pairs are refused while the new size is confirmed, then taken.
        assert 1 <= st.bad.get("size_change", 0) < len(frames), st
        assert st.progress.views >= 1, st


def test_every_parallel_service_call_is_answered() -> None:
    with ros_session() as s:
        s.add(CalibratorNode, namespace=NS, parameters={"auto_calibrate": False})
        helper = s.node("flooder")
        names = ("reset", "calibrate", "save")
        clients = {n: helper.create_client(Trigger, f"{NS}/calibrator/{n}") for n in names}
        assert s.spin_until(lambda: all(c.service_is_ready() for c in clients.values()),
                            timeout_s=10)
        futures = [clients[names[k % 3]].call_async(Trigger.Request()) for k in range(90)]
        assert s.spin_until(lambda: all(f.done() for f in futures), timeout_s=60), \
            sum(f.done() for f in futures)
        answers = [f.result() for f in futures]
        assert all(a.message for a in answers)
        assert all(a.success for k, a in enumerate(answers) if k % 3 == 0)  # reset
        assert not any(a.success for k, a in enumerate(answers) if k % 3 == 2)  # nothing yet
