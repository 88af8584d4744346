"""Annotated images of the calibrator: corners drawn where detected, verdict, throttled to
``annotate_rate_hz`` per second of image stamps, and nothing while nobody subscribes."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from ros_helpers import Feeder, board_parameters, image_frames, sample_bag, truth_of
from sensor_msgs.msg import Image

from calib_ros.io.images import image_to_array, to_gray8
from calib_ros.io.overlay import DROPPED_COLOUR, KEPT_COLOUR
from calib_ros.ros.calibrator_node import CalibratorNode
from calib_ros.ros.convert import ns_to_time, time_to_ns
from calib_ros.ros.qos import ANNOTATED_QOS
from calib_ros.ros.scripting import ros_session

pytestmark = pytest.mark.timeout(180)

NS = "/stereo"
CAMERA_HZ = 30
SECONDS = 2


def _restamp(msg: Image, stamp_ns: int) -> Image:
    out = copy.copy(msg)
    out.header = copy.copy(msg.header)
    out.header.stamp = ns_to_time(stamp_ns)
    return out


def test_annotated_images_show_the_corners_at_the_rate_and_only_while_subscribed(
        tmp_path_factory: pytest.TempPathFactory) -> None:
    bag = sample_bag(tmp_path_factory)
    truth = truth_of(bag)
    frames = image_frames(bag, truth)
    t0 = time_to_ns(frames[0][0].header.stamp)
    with ros_session() as s:
        calib = s.add(CalibratorNode, namespace=NS, parameters={
            **board_parameters(truth), "auto_calibrate": False, "max_motion_px": 1e6,
            "annotate_rate_hz": 5.0})
        got: dict[str, list[Image]] = {"left": [], "right": []}
        viewer = s.node("viewer")
        subs = [viewer.create_subscription(Image, f"{NS}/calibrator/{side}/annotated",
                                           got[side].append, ANNOTATED_QOS)
                for side in ("left", "right")]
        pubs = calib._annotated_pubs
        assert s.spin_until(lambda: all(p.get_subscription_count() for p in pubs.values()),
                            timeout_s=5)
        feed = Feeder(s, calib)
        sent: dict[int, Image] = {}
        n = CAMERA_HZ * SECONDS
        for k in range(n):  # a 30 Hz camera for 2 s of stamps
            stamp = t0 + k * 1_000_000_000 // CAMERA_HZ
            left, right = frames[k % len(frames)]
            sent[stamp] = left
            feed.pair(_restamp(left, stamp), _restamp(right, stamp))
        expected = 5 * SECONDS  # stamps 0, 0.2, ..., 1.8 s
        assert s.spin_until(lambda: min(len(v) for v in got.values()) >= expected,
                            timeout_s=20), {k: len(v) for k, v in got.items()}
        s.spin_for(0.2)
        for side in ("left", "right"):
            assert expected <= len(got[side]) <= expected + 1, len(got[side])
            assert len(got[side]) / SECONDS >= 4.0  # per second of camera time

        # The corners are drawn where the detector finds them in that very image.
        msg = got["left"][3]
        image = image_to_array(msg)
        assert msg.encoding == "bgr8" and image.shape == (480, 640, 3)
        assert msg.header.frame_id == truth.left_frame_id
        original = sent[time_to_ns(msg.header.stamp)]
        gray = to_gray8(image_to_array(original), original.encoding)
        det, _ = calib.collector.detect_pair(gray, gray, stamp_left_ns=0, stamp_right_ns=0)
        assert det is not None and len(det.image_points) == truth.board["cols"] * \
            truth.board["rows"]
        colours = {tuple(int(c) for c in image[round(v), round(u)])
                   for u, v in det.image_points}
        assert colours <= {KEPT_COLOUR, DROPPED_COLOUR}, colours
        # ... and nothing else is drawn between the verdict line and the coverage bars.
        vv, uu = np.mgrid[60:420:7, 0:640:7]
        far = np.min(np.hypot(uu[..., None] - det.image_points[:, 0],
                              vv[..., None] - det.image_points[:, 1]), axis=-1) > 8
        assert far.sum() > 1000
        for c in range(3):
            np.testing.assert_array_equal(image[vv[far], uu[far], c], gray[vv[far], uu[far]])

        # Nobody subscribed: nothing is drawn or published.
        for sub in subs:
            viewer.destroy_subscription(sub)
        assert s.spin_until(lambda: not any(p.get_subscription_count() for p in pubs.values()),
                            timeout_s=5)
        before = calib.annotated_published
        for k in range(n, n + 12):
            stamp = t0 + k * 1_000_000_000 // CAMERA_HZ
            left, right = frames[k % len(frames)]
            feed.pair(_restamp(left, stamp), _restamp(right, stamp))
        assert calib.annotated_published == before
