"""The tracker node's tf, markers and annotated image (real rclpy, the sample tracking bag).

A world frame is given (world.yaml: x_left = R x_world + t); the bodies must arrive on /tf
as tf2_msgs/msg/TFMessage in that frame at the true poses, the left camera on /tf_static,
a MarkerArray of the bodies, and ~/annotated with the points drawn.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from ros_helpers import Feeder
from sensor_msgs.msg import Image
from tf2_msgs.msg import TFMessage
from visualization_msgs.msg import Marker, MarkerArray

from calib_ros.core.rotation import quaternion_to_matrix, rotvec_to_matrix
from calib_ros.io.bags import iter_raw
from calib_ros.io.images import image_to_array
from calib_ros.io.truth import tracking_truth_from_mapping
from calib_ros.io.yaml_util import load_yaml_file
from calib_ros.ros.convert import time_to_ns
from calib_ros.ros.qos import ANNOTATED_QOS, LATCHED_QOS
from calib_ros.ros.scripting import ros_session
from calib_ros.ros.tracker_node import TrackerNode

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[2]
BAG = ROOT / "bags" / "tracking_aruco"
NS = "/stereo"
R_LW = rotvec_to_matrix(np.array([0.3, -0.2, 0.1]))
T_LW = np.array([0.1, -0.05, 1.2])


def _frames(n: int) -> list[tuple[Image, Image]]:
    sides: dict[str, list[Image]] = {"left": [], "right": []}
    for raw in iter_raw(BAG, ["/stereo/left/image_raw", "/stereo/right/image_raw"]):
        sides["left" if "left" in raw.topic else "right"].append(
            deserialize_message(raw.data, Image))
        if len(sides["right"]) >= n and len(sides["left"]) >= n:
            break
    return list(zip(sides["left"][:n], sides["right"][:n], strict=True))


def test_bodies_on_tf_in_the_world_frame_camera_on_tf_static_markers_and_annotated(
        tmp_path: Path) -> None:
    truth = tracking_truth_from_mapping(load_yaml_file(BAG / "truth.yaml"))
    world = tmp_path / "world.yaml"
    world.write_text(f"frame_id: lab\nR: {R_LW.ravel().tolist()}\nt: {T_LW.tolist()}\n")
    frames = _frames(12)
    with ros_session() as s:
        node = s.add(TrackerNode, namespace=NS, parameters={
            "calibration_dir": str(BAG), "bodies_file": str(BAG / "bodies.yaml"),
            "world_file": str(world), "body_frame_prefix": "mocap/"})
        listener = s.node("tf_listener")
        tfs: list[TFMessage] = []
        static: list[TFMessage] = []
        markers: list[MarkerArray] = []
        annotated: list[Image] = []
        listener.create_subscription(TFMessage, "/tf", tfs.append,
                                     QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        listener.create_subscription(TFMessage, "/tf_static", static.append, LATCHED_QOS)
        listener.create_subscription(MarkerArray, f"{NS}/tracker/markers", markers.append,
                                     ANNOTATED_QOS)
        listener.create_subscription(Image, f"{NS}/tracker/annotated", annotated.append,
                                     ANNOTATED_QOS)
        assert s.spin_until(lambda: node._annotated_pub.get_subscription_count() > 0 and
                            node._markers_pub.get_subscription_count() > 0, timeout_s=5)
        feed = Feeder(s, node)
        for left, right in frames:
            feed.pair(left, right)
        counts = node.published_counts
        poses = sum(n for n, _ in counts.values())
        assert poses > 0, node.status()
        assert s.spin_until(lambda: sum(len(m.transforms) for m in tfs) == poses and
                            bool(static) and bool(markers) and bool(annotated), timeout_s=10), \
            (len(tfs), len(static), len(markers), len(annotated), counts)

    # The left camera in the lab frame: x_lab = R_LW^T (x_left - T_LW).
    (cam,) = static[-1].transforms
    assert (cam.header.frame_id, cam.child_frame_id) == ("lab", "left_camera_optical_frame")
    t = cam.transform.translation
    np.testing.assert_allclose([t.x, t.y, t.z], -R_LW.T @ T_LW, atol=1e-9)
    q = cam.transform.rotation
    np.testing.assert_allclose(quaternion_to_matrix(np.array([q.x, q.y, q.z, q.w])), R_LW.T,
                               atol=1e-9)

    # Each body's transform: in the lab frame, at the true pose (within 1 cm).
    stamps = [int(v) for v in truth.stamps_ns]
    seen = {name: 0 for name in truth.states}
    for msg in tfs:
        for tf in msg.transforms:
            assert tf.header.frame_id == "lab" and tf.child_frame_id.startswith("mocap/")
            body = tf.child_frame_id.removeprefix("mocap/")
            i = stamps.index(time_to_ns(tf.header.stamp))
            p_left = np.asarray(truth.states[body]["position"][i])
            p = tf.transform.translation
            assert np.linalg.norm(np.array([p.x, p.y, p.z]) - R_LW.T @ (p_left - T_LW)) < 0.01
            seen[body] += 1
    assert seen == {b: n for b, (n, _) in counts.items()}, (seen, counts)

    # Markers: a sphere per tracked body, in the lab frame.
    spheres = [m for m in markers[-1].markers if m.type == Marker.SPHERE]
    assert spheres and all(m.header.frame_id == "lab" for m in spheres)
    # Annotated image: bgr8 left image with coloured drawings on it.
    img = image_to_array(annotated[-1])
    assert annotated[-1].encoding == "bgr8" and img.shape[2] == 3
    assert np.any(img[..., 0] != img[..., 2])  # colour was drawn on a gray image
