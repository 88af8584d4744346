"""The tracker node with real rclpy nodes: the sample tracking bag replayed through BagPlayer
(lock-step), and bad input fed message by message (own context and domain, one process).

Bounds: positions within 1.5x of the sigma the published covariance states (RMS of
error / sigma per axis < 1.5). Velocities and accelerations: the error of a local-polynomial
estimate is its truncation bias (the same fit applied to the exact truth poses,
``core.kinematics.estimate_trajectory``) plus the position noise propagated through the fit's
linear gains (from the published covariances); the RMS error must stay below 1.5x the RMS of
that prediction, in causal and in centered mode.
"""

from __future__ import annotations

import copy
import re
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import ros_helpers
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import (
    AccelStamped,
    AccelWithCovarianceStamped,
    PoseStamped,
    PoseWithCovarianceStamped,
    TransformStamped,
    TwistStamped,
    TwistWithCovarianceStamped,
)
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CameraInfo, Image, PointCloud2

from calib_ros.core.errors import InputError
from calib_ros.core.rotation import quaternion_to_matrix, rotation_angle
from calib_ros.io.bags import iter_raw
from calib_ros.io.camera_yaml import read_camera_yaml
from calib_ros.io.truth import TrackingTruth, tracking_truth_from_mapping
from calib_ros.io.yaml_util import load_yaml_file
from calib_ros.ros.convert import (
    camera_info_to_msg,
    extrinsics_to_transform,
    ns_to_time,
    time_to_ns,
)
from calib_ros.ros.player import BagPlayer
from calib_ros.ros.qos import LATCHED_QOS
from calib_ros.ros.scripting import RosSession, ros_session
from calib_ros.ros.tracker_node import TrackerNode
from calib_ros.ros.tracker_status import diagnostic_status
from calib_ros.tracking.kinematics import estimate_trajectory
from calib_ros.tracking.tracker import load_bodies, load_stereo_calibration

pytestmark = pytest.mark.timeout(60)

ROOT = Path(__file__).resolve().parents[2]
BAG = ROOT / "bags" / "tracking_aruco"
NS = "/stereo"
WINDOW_S = 0.25
BODIES = ("pendulum", "helix")
FRAME = "left_camera_optical_frame"


def _params(**extra: Any) -> dict[str, Any]:
    return {"calibration_dir": str(BAG), "bodies_file": str(BAG / "bodies.yaml"),
            "window_s": WINDOW_S, **extra}


@pytest.fixture(scope="module")
def truth() -> TrackingTruth:
    return tracking_truth_from_mapping(load_yaml_file(BAG / "truth.yaml"))


@pytest.fixture(scope="module")
def frames() -> list[tuple[Image, Image]]:
    """(left, right) Image messages of the sample bag, in order."""
    sides: dict[str, list[Image]] = {"left": [], "right": []}
    for raw in iter_raw(BAG, ["/stereo/left/image_raw", "/stereo/right/image_raw"]):
        sides["left" if "left" in raw.topic else "right"].append(
            deserialize_message(raw.data, Image))
    return list(zip(sides["left"], sides["right"], strict=True))


@dataclass
class Outputs:
    """Everything the node published that a subscriber received."""

    pose: dict[str, list[PoseStamped]] = field(default_factory=dict)
    pose_cov: dict[str, list[PoseWithCovarianceStamped]] = field(default_factory=dict)
    twist: dict[str, list[TwistStamped]] = field(default_factory=dict)
    accel: dict[str, list[AccelStamped]] = field(default_factory=dict)
    twist_cov: dict[str, list[TwistWithCovarianceStamped]] = field(default_factory=dict)
    accel_cov: dict[str, list[AccelWithCovarianceStamped]] = field(default_factory=dict)
    points: list[PointCloud2] = field(default_factory=list)
    diagnostics: list[DiagnosticArray] = field(default_factory=list)

    def complete(self, node: TrackerNode) -> bool:
        """Every pose and twist/accel the node published has arrived."""
        return all(len(self.pose[b]) == len(self.pose_cov[b]) == n_pose and
                   len(self.twist[b]) == len(self.accel[b]) == n_kin ==
                   len(self.twist_cov[b]) == len(self.accel_cov[b])
                   for b, (n_pose, n_kin) in node.published_counts.items())


def _listen(s: RosSession, ns: str = NS) -> Outputs:
    out = Outputs()
    node = s.node(f"listener_{len(s.nodes)}")
    qos = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)
    for body in BODIES:
        for kind, msg_type in (("pose", PoseStamped), ("pose_cov", PoseWithCovarianceStamped),
                               ("twist", TwistStamped), ("accel", AccelStamped),
                               ("twist_cov", TwistWithCovarianceStamped),
                               ("accel_cov", AccelWithCovarianceStamped)):
            box: list[Any] = []
            getattr(out, kind)[body] = box
            node.create_subscription(msg_type, f"{ns}/tracker/{body}/{kind}", box.append, qos)
    node.create_subscription(PointCloud2, f"{ns}/tracker/points", out.points.append, qos)
    node.create_subscription(DiagnosticArray, "/diagnostics", out.diagnostics.append, 10)
    return out


@dataclass
class Replay:
    node: TrackerNode
    out: Outputs
    seconds: float


def _replay(mode: str) -> Iterator[Replay]:
    t0 = time.monotonic()
    with ros_session() as s:
        node = s.add(TrackerNode, namespace=NS, parameters=_params(mode=mode))
        out = _listen(s)
        player = s.add(BagPlayer, bag=BAG, ready=node.ready_for)
        assert s.spin_until(lambda: player.finished and node.ready_for(player.published)
                            and out.complete(node), timeout_s=30), node.status()
        # One status message published after the replay (period 1 s).
        n_diag = len(out.diagnostics)
        assert s.spin_until(lambda: len(out.diagnostics) > n_diag, timeout_s=3)
        yield Replay(node, out, time.monotonic() - t0)


@pytest.fixture(scope="module")
def centered() -> Iterator[Replay]:
    yield from _replay("centered")


@pytest.fixture(scope="module")
def causal() -> Iterator[Replay]:
    yield from _replay("causal")


# ----------------------------------------------------------------------------- replay


def _xyz(v: Any) -> np.ndarray:
    return np.array([v.x, v.y, v.z])


def _stamp(msg: Any) -> int:
    return time_to_ns(msg.header.stamp)


def test_replayed_poses_match_truth_within_published_covariance(
        centered: Replay, truth: TrackingTruth) -> None:
    index = {int(s): i for i, s in enumerate(truth.stamps_ns)}
    for body in BODIES:
        st = truth.states[body]
        poses, covs = centered.out.pose[body], centered.out.pose_cov[body]
        assert len(poses) == len(truth.stamps_ns) == 30  # every frame tracked
        assert [_stamp(p) for p in poses] == [int(s) for s in truth.stamps_ns]  # image stamps
        z, rot = [], []
        for p, c in zip(poses, covs, strict=True):
            assert p.header.frame_id == c.header.frame_id == FRAME
            assert _stamp(c) == _stamp(p) and p.pose == c.pose.pose
            i = index[_stamp(p)]
            C = np.asarray(c.pose.covariance).reshape(6, 6)
            assert np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)
            z.append((_xyz(p.pose.position) - st["position"][i]) / np.sqrt(np.diag(C)[:3]))
            o = p.pose.orientation
            R = quaternion_to_matrix(np.array([o.x, o.y, o.z, o.w]))
            rot.append(np.degrees(rotation_angle(R @ st["R"][i].T)))
        z_rms = np.sqrt(np.mean(np.square(z), axis=0))
        assert np.all(z_rms < 1.5), (body, z_rms)  # measured 0.6 to 0.9
        assert np.sqrt(np.mean(np.square(rot))) < 1.0, (body, rot)  # measured ~0.4 deg


def _predicted_errors(stamps_q: np.ndarray, truth: TrackingTruth, body: str, covs: dict[int,
                      np.ndarray], mode: str) -> dict[str, np.ndarray]:
    """Per query stamp and quantity, the expected squared error: |truncation bias|^2 (the
    same fit on the exact poses) + noise variance (position and rotation covariances
    propagated through the fit's linear gains; small rotations in a window)."""
    st = truth.states[body]
    stamps = truth.stamps_ns.astype(np.int64)
    exact = estimate_trajectory(stamps, st["R"], st["position"], window_s=WINDOW_S,
                                mode=mode, query_stamps_ns=stamps_q)
    assert len(exact.stamps_ns) == len(stamps_q)
    idx = np.searchsorted(stamps, stamps_q)
    w_ns = round(WINDOW_S * 1e9)
    out: dict[str, list[float]] = {k: [] for k in ("v", "a", "w", "alpha")}
    for j, q in enumerate(stamps_q):
        lo, hi = (q - w_ns, q) if mode == "causal" else (q - w_ns // 2, q + w_ns // 2)
        sel = stamps[(stamps >= lo) & (stamps <= hi)]
        tau = (sel - q) * 1e-9
        G = np.linalg.pinv(tau[:, None] ** np.arange(3)[None, :])  # rows: value, rate, c2
        var_p = np.array([np.trace(covs[int(s)][:3, :3]) for s in sel])
        var_r = np.array([np.trace(covs[int(s)][3:, 3:]) for s in sel])
        i = idx[j]
        for key, got, true, gain, var in (
                ("v", exact.velocities, "velocity", G[1], var_p),
                ("a", exact.accelerations, "acceleration", 2 * G[2], var_p),
                ("w", exact.angular_velocities, "angular_velocity", G[1], var_r),
                ("alpha", exact.angular_accelerations, "angular_acceleration", 2 * G[2], var_r)):
            bias2 = float(np.sum((got[j] - st[true][i]) ** 2))
            out[key].append(bias2 + float(np.sum(gain**2 * var)))
    return {k: np.array(v) for k, v in out.items()}


def _check_kinematics(replay: Replay, truth: TrackingTruth, mode: str) -> dict[str, float]:
    ratios: dict[str, float] = {}
    for body in BODIES:
        st = truth.states[body]
        twists, accels = replay.out.twist[body], replay.out.accel[body]
        pose_stamps = [_stamp(p) for p in replay.out.pose[body]]
        covs = {_stamp(c): np.asarray(c.pose.covariance).reshape(6, 6)
                for c in replay.out.pose_cov[body]}
        q = np.array([_stamp(t) for t in twists], np.int64)
        assert [_stamp(a) for a in accels] == q.tolist()
        assert set(q.tolist()) <= set(pose_stamps)  # stamped with image stamps of posed frames
        assert np.all(np.diff(q) > 0)  # one estimate per frame
        assert all(t.header.frame_id == FRAME for t in twists + accels)
        # the covariance twins: the same stamps and values, the fit's variances alongside
        for plain, twin, attr in ((twists, replay.out.twist_cov[body], "twist"),
                                  (accels, replay.out.accel_cov[body], "accel")):
            assert [_stamp(m) for m in twin] == q.tolist()
            for p_msg, c_msg in zip(plain, twin, strict=True):
                inner = getattr(c_msg, attr)
                assert getattr(inner, attr) == getattr(p_msg, attr)
                cov = np.asarray(inner.covariance).reshape(6, 6)
                assert cov[0, 0] == -1.0 or np.all(np.diag(cov) > 0)
        i = np.searchsorted(truth.stamps_ns, q)
        pred = _predicted_errors(q, truth, body, covs, mode)
        for key, msgs, attr, true in (("v", twists, "twist.linear", "velocity"),
                                      ("w", twists, "twist.angular", "angular_velocity"),
                                      ("a", accels, "accel.linear", "acceleration"),
                                      ("alpha", accels, "accel.angular", "angular_acceleration")):
            group, comp = attr.split(".")
            est = np.array([_xyz(getattr(getattr(m, group), comp)) for m in msgs])
            rmse = np.sqrt(np.mean(np.sum((est - st[true][i]) ** 2, axis=1)))
            bound = np.sqrt(np.mean(pred[key]))
            ratios[f"{body}.{key}"] = float(rmse / bound)
            assert rmse < 1.5 * bound, (mode, body, key, rmse, bound)
    return ratios


def test_centered_twist_and_accel_match_truth_and_lag_half_a_window(
        centered: Replay, truth: TrackingTruth) -> None:
    for body in BODIES:
        q = [_stamp(t) for t in centered.out.twist[body]]
        # Frames 0..29 at 30 Hz: a centered estimate needs poses window_s / 8 on each side,
        # so the first is for frame 1; the last is for the newest frame window_s / 2 (4
        # frames) before the last image; all frames in between get one.
        assert q == [int(v) for v in truth.stamps_ns[1:-4]]
    _check_kinematics(centered, truth, "centered")


def test_causal_twist_and_accel_come_with_each_pose_after_warmup(
        causal: Replay, truth: TrackingTruth) -> None:
    for body in BODIES:
        q = [_stamp(t) for t in causal.out.twist[body]]
        poses = [_stamp(p) for p in causal.out.pose[body]]
        # no delay: the same frames, from the sixth pose on (the pilot of eq. 21b bounds the
        # bias of a degree-2 fit from degree + 4 poses)
        assert q == poses[len(poses) - len(q):] and len(q) >= 25
    _check_kinematics(causal, truth, "causal")


def test_point_cloud_holds_every_marker_center(centered: Replay, truth: TrackingTruth) -> None:
    bodies = load_bodies(BAG / "bodies.yaml")
    clouds = centered.out.points
    assert [_stamp(c) for c in clouds] == [int(s) for s in truth.stamps_ns]
    for i, cloud in enumerate(clouds):
        assert cloud.header.frame_id == FRAME and cloud.height == 1
        assert [(f.name, f.offset, f.datatype) for f in cloud.fields] == \
            [("x", 0, 7), ("y", 4, 7), ("z", 8, 7)]
        xyz = np.frombuffer(bytes(cloud.data), "<f4").reshape(-1, 3).astype(float)
        # 2 bodies x 4 marker centres, less a point the triangulation rejected (k sigma).
        assert cloud.width == len(xyz) in (7, 8)
        true = np.concatenate([b.points @ truth.states[b.name]["R"][i].T
                               + truth.states[b.name]["position"][i] for b in bodies])
        d = np.linalg.norm(xyz[:, None] - true[None], axis=2).min(axis=1)
        assert d.max() < 0.01, (i, d)  # metres: each point is near a true marker centre
    assert sum(c.width == 8 for c in clouds) >= 27


def test_status_topic_reports_rate_bodies_and_counts(centered: Replay) -> None:
    status = centered.out.diagnostics[-1].status[0]
    values = {kv.key: kv.value for kv in status.values}
    assert status.name == "/stereo/tracker" and status.level == DiagnosticStatus.OK
    assert status.message == "tracking 2/2 bodies"
    assert values["processed"] == values["tracked_frames"] == values["pairs"] == "30"
    assert values["dropped_frames"] == "0" and values["unmatched_left"] == "0"
    assert values["pendulum"] == values["helix"] == "tracked"
    assert values["pendulum_tracked_frames"] == "30" and values["helix_lost_frames"] == "0"
    assert 0.02 < float(values["sigma_px"]) < 1.0
    assert values["frame_id"] == FRAME and values["points_last"] == "8"
    assert float(values["latency_ms"]) > 0  # now - 2023 image stamps: large, but measured
    assert not any(k.startswith("bad_") for k in values)
    assert centered.seconds < 20


# ----------------------------------------------------------------------------- bad input


class Feeder(ros_helpers.Feeder):
    """The shared feeder, plus waiting for the node's outputs to be complete."""

    def settle(self, out: Outputs) -> None:
        assert self.session.spin_until(lambda: out.complete(self.node), timeout_s=5)


def _with(msg: Image, *, data: bytes | None = None, stamp_ns: int | None = None,
          encoding: str | None = None) -> Image:
    out = copy.copy(msg)
    out.header = copy.copy(msg.header)
    if data is not None:
        out.data = data
    if stamp_ns is not None:
        out.header.stamp = ns_to_time(stamp_ns)
    if encoding is not None:
        out.encoding = encoding
    return out


def _blank_around(msg: Image, body: str, i: int, truth: TrackingTruth) -> Image:
    """The right image with the body's markers painted over (grey box, 80 px half side)."""
    _, right, R, T = load_stereo_calibration(BAG)
    p = R @ truth.states[body]["position"][i] + T
    uv, _ = cv2.projectPoints(p.reshape(1, 3), np.zeros(3), np.zeros(3), right.K,
                              np.asarray(right.D))
    u, v = uv.reshape(2).astype(int)
    img = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.width).copy()
    img[max(v - 80, 0):v + 80, max(u - 80, 0):u + 80] = 110
    return _with(msg, data=img.tobytes())


def _stamps(out: Outputs, body: str) -> set[int]:
    return {_stamp(p) for p in out.pose[body]}


def _logged(text: str, kind: str) -> int:
    return len(re.findall(rf"skipping bad message \({kind}\)", text))


def test_markers_seen_in_one_camera_only_still_give_poses_with_wider_covariance(
        frames: list[tuple[Image, Image]], truth: TrackingTruth) -> None:
    blank = bytes([110]) * len(frames[0][1].data)
    with ros_session() as s:
        node = s.add(TrackerNode, namespace=NS, parameters=_params())
        out = _listen(s)
        feed = Feeder(s, node, best_effort=True)  # a best-effort camera driver is received
        for i, (left, right) in enumerate(frames[:12]):
            if i in (3, 4, 5):  # right camera sees nothing
                feed.pair(left, _with(right, data=blank))
            elif i == 8:  # right camera misses the helix only
                feed.pair(left, _blank_around(right, "helix", i, truth))
            else:
                feed.pair(left, right)
            if i == 5:  # the reprojection fit poses both bodies from the left image alone
                st = node.status()
                assert st.n_tracked == 2, [b.reason for b in st.bodies]
        feed.settle(out)
        st = node.status()
    stamps = [int(s) for s in truth.stamps_ns[:12]]
    for body in BODIES:
        assert _stamps(out, body) == set(stamps)
        cov = {_stamp(c): np.asarray(c.pose.covariance).reshape(6, 6)
               for c in out.pose_cov[body]}
        pos = {_stamp(p): _xyz(p.pose.position) for p in out.pose[body]}
        for i in (3, 4, 5):  # one camera: depth much less certain, and the covariance says so
            assert np.max(np.diag(cov[stamps[i]])[:3]) > 2.0 * np.max(
                np.diag(cov[stamps[2]])[:3])
            e = pos[stamps[i]] - truth.states[body]["position"][i]
            assert e @ np.linalg.solve(cov[stamps[i]][:3, :3], e) < 16.0  # within 4 sigma
    assert [(b.name, b.status, b.tracked_frames, b.lost_frames) for b in st.bodies] == \
        [("pendulum", "tracked", 12, 0), ("helix", "tracked", 12, 0)]
    assert st.bad == {}


def test_storm_of_empty_images_is_counted_logged_once_and_survived(
        frames: list[tuple[Image, Image]], truth: TrackingTruth,
        capfd: pytest.CaptureFixture[str]) -> None:
    period = int(1e9 / 30)
    t0 = int(truth.stamps_ns[0])
    with ros_session() as s:
        node = s.add(TrackerNode, namespace=NS, parameters=_params())
        out = _listen(s)
        feed = Feeder(s, node)
        feed.pair(*frames[0])
        for _ in range(15):  # zero-byte images on both sides
            feed.pair(_with(frames[0][0], data=b""), _with(frames[0][1], data=b""))
        for _ in range(3):  # an unknown encoding
            feed.send("left", _with(frames[0][0], encoding="yuv422_unknown"))
        black = bytes(len(frames[0][0].data))
        for k in range(4):  # valid but black images with their own stamps
            stamp = t0 + period * (k + 1) - period // 2
            feed.pair(_with(frames[0][0], data=black, stamp_ns=stamp),
                      _with(frames[0][1], data=black, stamp_ns=stamp))
        for left, right in frames[1:6]:
            feed.pair(left, right)
        feed.settle(out)
        st = node.status()
    assert st.bad == {"empty": 30, "encoding": 3}
    assert st.pairs == st.processed == st.tracked_frames == 1 + 4 + 5
    for body in BODIES:  # the black frames gave no pose; the good ones all did
        assert _stamps(out, body) == {int(s) for s in truth.stamps_ns[:6]}
    assert [b.status for b in st.bodies] == ["tracked", "tracked"]
    assert [b.lost_frames for b in st.bodies] == [4, 4]
    err = capfd.readouterr().err
    assert _logged(err, "empty") == 1 and _logged(err, "encoding") == 1, err[-2000:]


def _wrong_size_calibration(folder: Path) -> Path:
    """The sample calibration claiming 1280x720 images (K scaled by 2)."""
    for name in ("left.yaml", "right.yaml"):
        info = read_camera_yaml(BAG / name)
        text = (BAG / name).read_text()
        K = np.asarray(info.K) * np.array([[2, 1, 2], [1, 2, 2], [1, 1, 1]])
        text = text.replace("image_width: 640", "image_width: 1280").replace(
            "image_height: 480", "image_height: 720")
        text = re.sub(r"(camera_matrix:\n  rows: 3\n  cols: 3\n  data: )\[[^\]]*\]",
                      lambda m, K=K: m.group(1) + str([float(v) for v in K.ravel()]), text)
        (folder / name).write_text(text)
    (folder / "stereo.yaml").write_text((BAG / "stereo.yaml").read_text())
    assert read_camera_yaml(folder / "left.yaml").camera.image_size == (1280, 720)
    return folder


def test_calibration_for_another_image_size_refuses_every_pair_clearly(
        frames: list[tuple[Image, Image]], tmp_path: Path,
        capfd: pytest.CaptureFixture[str]) -> None:
    calib = _wrong_size_calibration(tmp_path)
    with ros_session() as s:
        node = s.add(TrackerNode, namespace=NS, parameters=_params(calibration_dir=str(calib)))
        out = _listen(s)
        feed = Feeder(s, node)
        for left, right in frames[:5]:
            feed.pair(left, right)
        s.spin_for(0.1)
        st = node.status()
    assert st.bad == {"size_mismatch": 5} and st.tracked_frames == 0 and st.pairs == 5
    assert all(not out.pose[b] and not out.twist[b] for b in BODIES) and not out.points
    d = diagnostic_status(st, name="t")
    assert d.level == DiagnosticStatus.ERROR
    assert "left image is 640x480 but the calibration is for 1280x720" in d.message
    assert _logged(capfd.readouterr().err, "size_mismatch") == 1


def test_unsynced_stamps_pair_nothing_and_say_so(
        frames: list[tuple[Image, Image]]) -> None:
    with ros_session() as s:
        node = s.add(TrackerNode, namespace=NS, parameters=_params(slop=0.005))
        out = _listen(s)
        feed = Feeder(s, node)
        for left, right in frames[:8]:  # right stamps 20 ms late: beyond the 5 ms slop
            feed.pair(left, _with(right, stamp_ns=time_to_ns(right.header.stamp) + 20_000_000))
        s.spin_for(0.1)
        st = node.status()
    assert st.pairs == 0 and st.tracked_frames == 0
    assert st.unmatched_left >= 6 and st.unmatched_right >= 6
    assert all(not out.pose[b] for b in BODIES)
    d = diagnostic_status(st, name="t")
    assert d.level == DiagnosticStatus.WARN and "no stereo pairs from 16 images" in d.message
    assert "slop" in d.message


def test_calibration_from_latched_camera_info_and_extrinsics_topics(
        frames: list[tuple[Image, Image]], truth: TrackingTruth) -> None:
    left_info = read_camera_yaml(BAG / "left.yaml")
    right_info = read_camera_yaml(BAG / "right.yaml")
    _, _, R, T = load_stereo_calibration(BAG)
    with ros_session() as s:
        node = s.add(TrackerNode, namespace=NS, parameters={
            "use_camera_info": True, "bodies_file": str(BAG / "bodies.yaml")})
        out = _listen(s)
        feed = Feeder(s, node)
        for left, right in frames[:2]:  # before any calibration: counted, skipped
            feed.pair(left, right)
        assert node.status().waiting_for_calibration == 2
        assert "waiting for the calibration" in diagnostic_status(node.status(), name="t").message
        pub_node = s.node("calibrator", namespace=NS)  # publishes as calibrator_node does
        pubs = {side: pub_node.create_publisher(CameraInfo, f"~/{side}/camera_info",
                                                LATCHED_QOS) for side in ("left", "right")}
        ext = pub_node.create_publisher(TransformStamped, "~/extrinsics", LATCHED_QOS)
        bad = camera_info_to_msg(left_info, frame_id="cam_left")
        bad.k = np.full(9, np.nan)
        pubs["left"].publish(bad)  # refused and counted
        assert s.spin_until(lambda: node.status().bad.get("camera_info_invalid") == 1,
                            timeout_s=5)
        pubs["left"].publish(camera_info_to_msg(left_info, frame_id="cam_left"))
        pubs["right"].publish(camera_info_to_msg(right_info, frame_id="cam_right"))
        ext.publish(extrinsics_to_transform(R, T, parent_frame="cam_left",
                                            child_frame="cam_right"))
        assert s.spin_until(lambda: node.status().calibrated and node.idle, timeout_s=5)
        for left, right in frames[2:6]:
            feed.pair(left, right)
        feed.settle(out)
    for body in BODIES:
        assert [_stamp(p) for p in out.pose[body]] == [int(v) for v in truth.stamps_ns[2:6]]
        assert all(p.header.frame_id == "cam_left" for p in out.pose[body])
        err = [np.linalg.norm(_xyz(p.pose.position) - truth.states[body]["position"][i + 2])
               for i, p in enumerate(out.pose[body])]
        assert max(err) < 0.01  # m


def test_invalid_parameters_raise_one_clear_error(tmp_path: Path) -> None:
    with ros_session() as s:
        with pytest.raises(InputError, match=r"exactly one calibration source.*bodies_file is "
                                             r"empty.*mode 'live' is unknown"):
            s.add(TrackerNode, parameters={"mode": "live"})
        with pytest.raises(InputError, match="exactly one calibration source"):
            s.add(TrackerNode, parameters=_params(use_camera_info=True))
        with pytest.raises(InputError, match=r"degree = 5.*window_s = -1.0"):
            s.add(TrackerNode, parameters=_params(degree=5, window_s=-1.0))
        with pytest.raises(InputError, match="parameter slop = 'fast'"):
            s.add(TrackerNode, parameters=_params(slop="fast"))
        bad = tmp_path / "bodies.yaml"
        bad.write_text("version: 1\nbodies: []\n")
        with pytest.raises(InputError, match="bodies"):
            s.add(TrackerNode, parameters=_params(bodies_file=str(bad)))


def test_params_file_and_command_line_overrides_are_read() -> None:
    args = ["--ros-args", "--params-file", str(ROOT / "config" / "tracker.yaml"),
            "-p", f"bodies_file:={BAG / 'bodies.yaml'}", "-p", "window_s:=1"]
    with ros_session(args=args) as s:
        node = s.add(TrackerNode, namespace=NS)
        assert node.config.use_camera_info and node.config.mode == "causal"
        assert node.config.window_s == 1.0  # an integer on the command line is accepted
        assert [b.name for b in node.bodies] == list(BODIES)
        assert node.get_fully_qualified_name() == "/stereo/tracker"
        assert not node.status().calibrated
