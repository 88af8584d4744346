"""The calibrator node's inputs and services: best-effort publishers, jittered stamps,
bad messages, Trigger/SetCameraInfo services, parameters (real rclpy, own context)."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rclpy.node import Node
from ros_helpers import Feeder, board_parameters, call, image_frames, sample_bag, truth_of
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from sensor_msgs.srv import SetCameraInfo
from std_srvs.srv import Trigger

from calib_ros.core.errors import InputError
from calib_ros.io.truth import Truth
from calib_ros.ros.calibrator_node import CalibratorNode
from calib_ros.ros.convert import (
    array_to_compressed_msg,
    image_msg_to_array,
    ns_to_time,
    time_to_ns,
)
from calib_ros.ros.qos import LATCHED_QOS
from calib_ros.ros.scripting import RosSession, ros_session

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[2]
NS = "/stereo"


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> tuple[Truth, list[tuple[Image, Image]]]:
    bag = sample_bag(tmp_path_factory)
    truth = truth_of(bag)
    return truth, image_frames(bag, truth)


def _calibrator(s: RosSession, truth: Truth, **params: Any) -> CalibratorNode:
    return s.add(CalibratorNode, namespace=NS, parameters={
        **board_parameters(truth), "auto_calibrate": False, "min_views": 8,
        "max_motion_px": 50.0, "serve_set_camera_info": True, **params})


def _restamp(msg: Image, stamp_ns: int) -> Image:
    out = copy.copy(msg)
    out.header = copy.copy(msg.header)
    out.header.stamp = ns_to_time(stamp_ns)
    return out


def test_best_effort_publisher_is_received(data: tuple[Truth, list[tuple[Image, Image]]]) -> None:
    truth, frames = data
    with ros_session() as s:
        calib = _calibrator(s, truth)
        feed = Feeder(s, calib, best_effort=True)
        for left, right in frames[:8]:
            feed.pair(left, right)
        st = calib.status()
    assert st.images_received == 16 and st.pairs == 8 and st.processed == 8
    assert st.dropped == 0 and st.bad == {}
    assert st.progress.views >= 1  # the board was detected in frames that came best-effort


def test_jittered_stamps_pair_within_slop_and_count_the_rest(
        data: tuple[Truth, list[tuple[Image, Image]]]) -> None:
    truth, frames = data
    rng = np.random.default_rng(5)
    n = 12
    with ros_session() as s:
        calib = _calibrator(s, truth, slop=0.005)
        feed = Feeder(s, calib)
        for i, (left, right) in enumerate(frames[:n]):
            t = time_to_ns(left.header.stamp)
            # Right stamps jitter by up to 3 ms (inside the 5 ms slop); frame 5 is 12 ms late.
            dt = 12_000_000 if i == 5 else int(rng.uniform(-3e6, 3e6))
            feed.pair(left, _restamp(right, t + dt))
        st = calib.status()
    # Frame 5 pairs with nothing; the last pair may still wait for a later message.
    assert st.pairs in (n - 2, n - 1), st
    assert (st.unmatched_left, st.unmatched_right) == (1, 1), st


def _half_size(msg: Image, *, stamp_ns: int | None = None) -> Image:
    """A mono8 image of half the resolution with the same (or the given) stamp."""
    w, h = msg.width // 2, msg.height // 2
    out = Image(height=h, width=w, encoding="mono8", step=w, data=bytes(w * h))
    out.header.frame_id = msg.header.frame_id
    out.header.stamp = msg.header.stamp if stamp_ns is None else ns_to_time(stamp_ns)
    return out


def _bad_messages(good: Image) -> list[tuple[str, Image]]:
    """One bad message of each per-message kind, as (side, message)."""
    wrong_enc = copy.copy(good)
    wrong_enc.encoding = "yuv422_yuy2_unknown"
    empty = copy.copy(good)
    empty.data = b""
    truncated = copy.copy(good)
    truncated.data = bytes(good.data)[: len(good.data) // 2]
    return [("left", wrong_enc), ("right", empty), ("left", truncated)]


def test_storm_of_bad_messages_is_counted_and_the_node_still_calibrates(
        data: tuple[Truth, list[tuple[Image, Image]]]) -> None:
    truth, frames = data
    with ros_session() as s:
        # commit_to_driver with no driver: never blocks, reports "no service".
        calib = _calibrator(s, truth, commit_to_driver=True, driver_timeout_s=0.5)
        feed = Feeder(s, calib)
        for i, (left, right) in enumerate(frames):
            if i == 0:  # before any good pair: the two cameras disagree on the resolution
                t = time_to_ns(left.header.stamp) - 1_000_000
                feed.pair(_restamp(left, t), _half_size(right, stamp_ns=t))
            if i % 3 == 0 and i > 0:
                for side, bad in _bad_messages(left):
                    feed.send(side, bad)
            if i == 10:  # the right camera changes resolution for one frame
                feed.pair(left, _half_size(right, stamp_ns=time_to_ns(left.header.stamp)))
                continue
            if i == 20:  # a whole pair at another resolution, just before the good one
                t = time_to_ns(left.header.stamp) - 1_000_000
                feed.pair(_half_size(left, stamp_ns=t), _half_size(right, stamp_ns=t))
            feed.pair(left, right)
        # A CameraInfo with NaN pushed through the service is refused and counted.
        helper = s.node("nan_pusher")
        bad_info = CameraInfo(width=640, height=480, distortion_model="plumb_bob",
                              d=[0.0] * 5, k=[float("nan")] + [0.0] * 8)
        resp = call(s, helper, SetCameraInfo, f"{NS}/calibrator/left/set_camera_info",
                    SetCameraInfo.Request(camera_info=bad_info))
        assert not resp.success and "NaN" in resp.status_message
        st = calib.status()
        for kind in ("encoding", "empty", "malformed", "size_change", "mismatched_sizes",
                     "camera_info_invalid"):
            assert st.bad.get(kind, 0) >= 1, (kind, st.bad)
        assert st.bad["size_change"] >= 2  # the odd right image and the small pair
        assert st.bad["encoding"] == len(range(3, len(frames), 3))
        assert st.bad["mismatched_sizes"] == 1
        resp = call(s, helper, Trigger, f"{NS}/calibrator/calibrate", Trigger.Request())
        assert resp.success, resp.message
        assert calib.calibration is not None
        fx = calib.calibration.left.camera.fx
        assert fx == pytest.approx(truth.left.fx, rel=5e-3)
        assert s.spin_until(lambda: len(calib.commit_results) == 2, timeout_s=5)
        assert calib.commit_results == {"left": "no service", "right": "no service"}


def test_auto_mode_keeps_collecting_when_the_gate_refuses(
        data: tuple[Truth, list[tuple[Image, Image]]]) -> None:
    truth, frames = data
    with ros_session() as s:
        calib = _calibrator(s, truth, auto_calibrate=True, gate_max_rms_px=1e-4,
                            auto_retry_views=1000)
        feed = Feeder(s, calib)
        for left, right in frames:
            feed.pair(left, right)
        st = calib.status()
        assert calib.calibration is None
        assert st.gate.startswith("refused") and "RMS reprojection error" in st.gate, st.gate
        assert st.processed == st.pairs == len(frames)  # frames after the refusal still processed
        assert calib.timing.solve_s > 0


def test_compressed_topics_are_decoded_and_corrupt_data_is_counted(
        data: tuple[Truth, list[tuple[Image, Image]]]) -> None:
    truth, frames = data
    with ros_session() as s:
        calib = _calibrator(s, truth, left_topic="left/image_raw/compressed",
                            right_topic="right/image_raw/compressed")
        node = s.node("compressed_feeder")
        pubs = {side: node.create_publisher(CompressedImage, f"{NS}/{side}/image_raw/compressed",
                                            10) for side in ("left", "right")}
        assert s.spin_until(lambda: all(p.get_subscription_count() for p in pubs.values()),
                            timeout_s=5)
        sent = 0
        for i, (left, right) in enumerate(frames[:6]):
            for side, msg in (("left", left), ("right", right)):
                out = array_to_compressed_msg(image_msg_to_array(msg), msg.encoding, fmt="png",
                                              stamp_ns=time_to_ns(msg.header.stamp))
                if i == 3 and side == "right":
                    out.data = b"not a png at all"
                pubs[side].publish(out)
                sent += 1
                assert s.spin_until(lambda sent=sent: calib.ready_for(sent), timeout_s=20)
        st = calib.status()
    assert st.pairs == 6 and st.processed == 6
    assert st.bad == {"decode": 1}
    assert st.progress.views >= 1


def test_services_refuse_clearly_before_calibration_and_reset_clears_views(
        data: tuple[Truth, list[tuple[Image, Image]]], tmp_path: Path) -> None:
    truth, frames = data
    with ros_session() as s:
        calib = _calibrator(s, truth, output_dir=str(tmp_path))
        helper = s.node("caller")
        resp = call(s, helper, Trigger, f"{NS}/calibrator/calibrate", Trigger.Request())
        assert not resp.success and "views" in resp.message
        resp = call(s, helper, Trigger, f"{NS}/calibrator/save", Trigger.Request())
        assert not resp.success and "not calibrated" in resp.message
        feed = Feeder(s, calib)
        for left, right in frames[:10]:
            feed.pair(left, right)
        assert calib.status().progress.views >= 1
        resp = call(s, helper, Trigger, f"{NS}/calibrator/reset", Trigger.Request())
        assert resp.success
        assert calib.status().progress.views == 0
        assert calib.calibration is None
    assert not any(tmp_path.iterdir())


def _camera_info(truth: Truth) -> CameraInfo:
    cam = truth.left
    msg = CameraInfo(width=cam.image_size[0], height=cam.image_size[1],
                     distortion_model="plumb_bob", d=[float(v) for v in cam.D],
                     k=cam.K.ravel(), r=np.eye(3).ravel(),
                     p=np.hstack([cam.K, np.zeros((3, 1))]).ravel())
    msg.header.frame_id = "pushed_frame"
    return msg


def test_set_camera_info_is_opt_in_under_the_node_name_and_publishes_latched(
        data: tuple[Truth, list[tuple[Image, Image]]]) -> None:
    truth, _ = data
    with ros_session() as s:
        _calibrator(s, truth)
        default = s.add(CalibratorNode, namespace="/plain", parameters=board_parameters(truth))
        helper = s.node("pusher")
        resp = call(s, helper, SetCameraInfo, f"{NS}/calibrator/left/set_camera_info",
                    SetCameraInfo.Request(camera_info=_camera_info(truth)))
        assert resp.success, resp.status_message
        got: list[CameraInfo] = []
        late: Node = s.node("late_info")
        late.create_subscription(CameraInfo, f"{NS}/calibrator/left/camera_info", got.append,
                                 LATCHED_QOS)
        assert s.spin_until(lambda: bool(got), timeout_s=5)
        np.testing.assert_allclose(np.asarray(got[0].k).reshape(3, 3), truth.left.K)
        assert got[0].header.frame_id == "pushed_frame"
        # By default the node serves no SetCameraInfo at all (the driver's names stay free).
        served = default.get_service_names_and_types_by_node("calibrator", "/plain")
        assert [n for n, types in served if "sensor_msgs/srv/SetCameraInfo" in types] == []
        assert "/plain/calibrator/calibrate" in [n for n, _ in served]


def test_invalid_parameters_raise_one_clear_error() -> None:
    with ros_session() as s:
        with pytest.raises(InputError, match=r"cols x rows = 1 x 6.*model 'fisheye' is unknown"):
            s.add(CalibratorNode, parameters={"cols": 1, "model": "fisheye"})
        with pytest.raises(InputError, match="parameter slop = 'fast'"):
            s.add(CalibratorNode, parameters={"slop": "fast"})
        with pytest.raises(InputError, match="both 'cam'"):
            s.add(CalibratorNode, parameters={"left_frame_id": "cam", "right_frame_id": "cam"})


def test_params_file_and_command_line_overrides_are_read() -> None:
    args = ["--ros-args", "--params-file", str(ROOT / "config" / "calibrator.yaml"),
            "-p", "cols:=7", "-p", "square:=1"]
    with ros_session(args=args) as s:
        calib = s.add(CalibratorNode, namespace=NS)
        assert calib.config.cols == 7 and calib.config.rows == 6
        assert calib.config.square == 1.0  # an integer on the command line is accepted
        assert calib.get_fully_qualified_name() == "/stereo/calibrator"


def test_status_reports_lost_frames_as_lost() -> None:
    from calib_ros.calibration.collector import Progress
    from calib_ros.ros.calibrator_status import CalibratorStatus, diagnostic_status, status_line

    progress = Progress(views=3, x=0.2, y=0.3, size=0.1, skew=0.0, sharpness=1.0, ready=False,
                        hints=("move the board across the whole image width",))
    st = CalibratorStatus(progress=progress, images_received=16, pairs=8, processed=5,
                          dropped=3, unmatched_left=2, unmatched_right=1)
    line = status_line(st, min_views=15)
    assert "lost: 3 of 8 stereo frames skipped while the detector was busy" in line
    assert "3 images without their partner" in line and "ready=" in line
    assert "frames lost" in diagnostic_status(st, name="c", calibration=None).message
    clean = CalibratorStatus(progress=progress, images_received=16, pairs=8, processed=8,
                             dropped=0, unmatched_left=0, unmatched_right=0)
    assert "lost" not in status_line(clean, min_views=15)
