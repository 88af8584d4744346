"""The calibrator node with real rclpy nodes: the sample bag replayed through BagPlayer.

One module-scoped session replays the sample calibration bag (lock-step) into a
CalibratorNode in automatic mode with ``commit_to_driver``, beside a fake camera driver
with camera_info_manager's behaviour in the same namespace (it publishes
``left/camera_info`` and ``right/camera_info`` and serves ``left/set_camera_info`` and
``right/set_camera_info``); the tests then check that no topic or service has two owners,
what was published against truth.yaml, what the driver received, /tf_static, the save
service and the status.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TransformStamped
from rclpy.node import Node
from rclpy.qos import QoSProfile
from ros_helpers import board_parameters, call, sample_bag, truth_of
from sensor_msgs.msg import CameraInfo
from sensor_msgs.srv import SetCameraInfo
from std_srvs.srv import Trigger
from tf2_msgs.msg import TFMessage

from calib_ros.core.rotation import rotation_angle
from calib_ros.io.session import load_session
from calib_ros.io.truth import Truth
from calib_ros.ros.calibrator_node import CalibratorNode
from calib_ros.ros.convert import camera_info_from_msg, time_to_ns, transform_to_extrinsics
from calib_ros.ros.player import BagPlayer
from calib_ros.ros.qos import LATCHED_QOS
from calib_ros.ros.scripting import RosSession, ros_session

pytestmark = pytest.mark.timeout(120)

NS = "/stereo"
#: Topics every node publishes by design (one per node, not a collision).
_EVERY_NODE = {"/rosout", "/parameter_events"}


class FakeDriver:
    """A stereo camera driver with camera_info_manager's behaviour, in namespace ``NS``:
    publishes its current CameraInfo on ``left/camera_info`` and ``right/camera_info``
    (volatile, as drivers do with each image) and stores what ``left/set_camera_info``
    and ``right/set_camera_info`` receive (then publishes that)."""

    def __init__(self, session: RosSession) -> None:
        self.node: Node = session.node("stereo_driver", namespace=NS)
        self.got: dict[str, CameraInfo] = {}
        self.current = {side: CameraInfo(width=640, height=480) for side in ("left", "right")}
        self.pubs = {side: self.node.create_publisher(CameraInfo, f"{side}/camera_info",
                                                      QoSProfile(depth=10))
                     for side in ("left", "right")}
        for side in ("left", "right"):
            self.node.create_service(SetCameraInfo, f"{side}/set_camera_info",
                                     lambda req, resp, side=side: self._set(side, req, resp))
        self.node.create_timer(0.1, self._publish)

    def _set(self, side: str, req: SetCameraInfo.Request,
             resp: SetCameraInfo.Response) -> SetCameraInfo.Response:
        self.got[side] = req.camera_info
        self.current[side] = req.camera_info
        resp.success, resp.status_message = True, "stored"
        return resp

    def _publish(self) -> None:
        for side, pub in self.pubs.items():
            pub.publish(self.current[side])


@dataclass
class Replay:
    session: RosSession
    calibrator: CalibratorNode
    player: BagPlayer
    truth: Truth
    out_dir: Path
    driver: FakeDriver
    image_stamps_ns: set[int] = field(default_factory=set)

    @property
    def driver_got(self) -> dict[str, CameraInfo]:
        return self.driver.got


@pytest.fixture(scope="module")
def replay(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Replay]:
    bag = sample_bag(tmp_path_factory)
    truth = truth_of(bag)
    out_dir = tmp_path_factory.mktemp("calibration")
    with ros_session() as s:
        driver = FakeDriver(s)
        calib = s.add(CalibratorNode, namespace=NS, parameters={
            **board_parameters(truth), "min_views": 12, "max_views": 25, "max_motion_px": 50.0,
            "auto_calibrate": True, "commit_to_driver": True, "output_dir": str(out_dir)})
        player = s.add(BagPlayer, bag=bag, topics=[truth.topics["left"], truth.topics["right"]],
                       ready=calib.ready_for)
        assert s.spin_until(lambda: calib.calibration is not None or
                            (player.finished and calib.idle), timeout_s=90)
        assert calib.calibration is not None, f"no calibration: {calib.status()}"
        assert s.spin_until(lambda: len(calib.commit_results) == 2, timeout_s=10)
        from calib_ros.io.bags import iter_raw
        stamps = {raw.log_time_ns for raw in iter_raw(bag, [truth.topics["left"]])}
        yield Replay(s, calib, player, truth, out_dir, driver, stamps)


def test_no_topic_or_service_has_two_owners_beside_a_driver(replay: Replay) -> None:
    node = replay.driver.node
    for topic, _types in node.get_topic_names_and_types():
        if topic in _EVERY_NODE:
            continue
        owners = [f"{i.node_namespace}/{i.node_name}"
                  for i in node.get_publishers_info_by_topic(topic)]
        assert len(owners) <= 1, f"{topic} has publishers {owners}"
    served: dict[str, list[str]] = {}
    for name, ns in node.get_node_names_and_namespaces():
        for srv, _types in node.get_service_names_and_types_by_node(name, ns):
            served.setdefault(srv, []).append(f"{ns}/{name}")
    assert {k: v for k, v in served.items() if len(v) > 1} == {}
    assert served[f"{NS}/left/set_camera_info"] == [f"{NS}/stereo_driver"]
    assert served[f"{NS}/calibrator/calibrate"] == [f"{NS}/calibrator"]
    publishers = node.get_publishers_info_by_topic(f"{NS}/left/camera_info")
    assert [p.node_name for p in publishers] == ["stereo_driver"]


def test_camera_info_stamp_and_frame_follow_the_images(replay: Replay) -> None:
    infos, tf = _latched(replay)
    for side, frame in (("left", replay.truth.left_frame_id),
                        ("right", replay.truth.right_frame_id)):
        assert infos[side].header.frame_id == frame  # from the image headers
        assert time_to_ns(infos[side].header.stamp) in replay.image_stamps_ns
    assert time_to_ns(tf.header.stamp) == time_to_ns(infos["left"].header.stamp)


def test_tf_static_carries_the_rig_as_tf2_msgs_tfmessage(replay: Replay) -> None:
    s = replay.session
    got: list[TFMessage] = []
    late = s.node(f"tf_listener_{len(s.nodes)}")
    late.create_subscription(TFMessage, "/tf_static", got.append, LATCHED_QOS)
    assert s.spin_until(lambda: bool(got), timeout_s=10), "nothing on /tf_static"
    (tf,) = got[-1].transforms
    truth = replay.truth
    assert (tf.header.frame_id, tf.child_frame_id) == (truth.left_frame_id, truth.right_frame_id)
    R, T = transform_to_extrinsics(tf)
    assert np.degrees(rotation_angle(R @ truth.R.T)) < 0.2
    assert np.linalg.norm(T - truth.T) < 0.003  # m


def _latched(replay: Replay) -> tuple[dict[str, CameraInfo], TransformStamped]:
    """What a subscriber created after the calibration receives."""
    s = replay.session
    late = s.node(f"late_{len(s.nodes)}", namespace=NS)
    infos: dict[str, CameraInfo] = {}
    tfs: list[TransformStamped] = []
    for side in ("left", "right"):
        late.create_subscription(CameraInfo, f"calibrator/{side}/camera_info",
                                 lambda m, side=side: infos.__setitem__(side, m), LATCHED_QOS)
    late.create_subscription(TransformStamped, "calibrator/extrinsics", tfs.append, LATCHED_QOS)
    assert s.spin_until(lambda: len(infos) == 2 and tfs, timeout_s=10), \
        "a late subscriber got no latched CameraInfo/extrinsics"
    return infos, tfs[-1]


def test_late_subscriber_gets_camera_info_matching_truth(replay: Replay) -> None:
    infos, _ = _latched(replay)
    truth = replay.truth
    for side, cam, frame in (("left", truth.left, truth.left_frame_id),
                             ("right", truth.right, truth.right_frame_id)):
        msg = infos[side]
        assert msg.header.frame_id == frame
        assert (msg.width, msg.height) == cam.image_size
        info = camera_info_from_msg(msg)
        # Intrinsics: focal lengths within 0.5 %, principal point within 3 px.
        np.testing.assert_allclose([info.K[0, 0], info.K[1, 1]], [cam.fx, cam.fy], rtol=5e-3)
        np.testing.assert_allclose([info.K[0, 2], info.K[1, 2]], [cam.cx, cam.cy], atol=3.0)
        # Radial k1 within 0.02, k2 within 0.08, tangential within 2e-3.
        D, Dt = np.asarray(info.D), np.asarray(cam.D)
        assert abs(D[0] - Dt[0]) < 0.02 and abs(D[1] - Dt[1]) < 0.08, (side, D, Dt)
        np.testing.assert_allclose(D[2:4], Dt[2:4], atol=2e-3)
    # Rectification: R2 R R1^T = I for the true rig rotation (within 0.3 deg).
    R1 = camera_info_from_msg(infos["left"]).R
    R2 = camera_info_from_msg(infos["right"]).R
    assert np.degrees(rotation_angle(R2 @ truth.R @ R1.T)) < 0.3
    # REP 104: P_right[0, 3] = -fx' * baseline; left Tx = 0.
    P1 = camera_info_from_msg(infos["left"]).P
    P2 = camera_info_from_msg(infos["right"]).P
    assert P1[0, 3] == 0.0
    assert P2[0, 3] == pytest.approx(-P2[0, 0] * truth.baseline, rel=0.01)
    assert P2[0, 3] == pytest.approx(-P2[0, 0] * replay.calibrator.calibration.baseline_m,
                                     rel=1e-9)


def test_late_subscriber_gets_extrinsics_matching_truth(replay: Replay) -> None:
    _, tf = _latched(replay)
    truth = replay.truth
    assert (tf.header.frame_id, tf.child_frame_id) == (truth.left_frame_id, truth.right_frame_id)
    R, T = transform_to_extrinsics(tf)
    assert np.degrees(rotation_angle(R @ truth.R.T)) < 0.2
    assert np.linalg.norm(T) == pytest.approx(truth.baseline, rel=0.01)
    assert np.linalg.norm(T - truth.T) < 0.003  # m


def test_commit_to_driver_sent_the_published_camera_info(replay: Replay) -> None:
    assert replay.calibrator.commit_results == {"left": "ok", "right": "ok"}
    for side in ("left", "right"):
        sent = replay.driver_got[side]
        published = replay.calibrator.camera_infos[side]
        np.testing.assert_array_equal(np.asarray(sent.k), np.asarray(published.k))
        np.testing.assert_array_equal(np.asarray(sent.p), np.asarray(published.p))
        assert sent.header.frame_id == published.header.frame_id


def test_save_service_writes_camera_yaml(replay: Replay) -> None:
    s = replay.session
    client_node = s.node(f"saver_{len(s.nodes)}")
    resp = call(s, client_node, Trigger, f"{NS}/calibrator/save", Trigger.Request())
    assert resp.success, resp.message
    left = yaml.safe_load((replay.out_dir / "left.yaml").read_text())
    K = np.array(left["camera_matrix"]["data"]).reshape(3, 3)
    np.testing.assert_allclose(K, replay.calibrator.calibration.left.camera.K, rtol=1e-6)
    assert (replay.out_dir / "right.yaml").exists() and (replay.out_dir / "stereo.yaml").exists()
    session = load_session(replay.out_dir / "session.json")
    assert len(session.pairs) == len(replay.calibrator.calibration_views) >= 12
    stream = session.source["stream"]  # what the node saw, for the report
    assert 2 * len(session.pairs) <= stream["images_received"] <= replay.player.published
    assert stream["lost"] == "" and stream["skipped_busy"] == 0
    assert session.source["frames"] == {"left": replay.truth.left_frame_id,
                                        "right": replay.truth.right_frame_id}


def test_status_topic_reports_views_coverage_and_verdict(replay: Replay) -> None:
    s = replay.session
    got: list[DiagnosticArray] = []
    listener = s.node(f"diag_{len(s.nodes)}")
    listener.create_subscription(DiagnosticArray, "/diagnostics", got.append, 10)

    def values_of(msg: DiagnosticArray) -> dict[str, str]:
        return {kv.key: kv.value for kv in msg.status[0].values}

    def settled() -> bool:  # the last pair may still be in the worker: wait until it is counted
        if not got:
            return False
        v = values_of(got[-1])
        return int(v["pairs"]) == int(v["processed"]) + int(v["dropped_frames"])

    assert s.spin_until(settled, timeout_s=10), values_of(got[-1]) if got else "no status"
    status = got[-1].status[0]
    values = values_of(got[-1])
    assert status.name == "/stereo/calibrator"
    assert int(values["views"]) >= 12
    assert values["calibrated"] == "True" and values["gate"] == "passed"
    for axis in ("x", "y", "size", "skew"):
        assert 0.0 < float(values[f"coverage_{axis}"]) <= 1.0
    assert values["unmatched_left"] == "0" and float(values["baseline_m"]) > 0
