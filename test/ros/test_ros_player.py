"""BagPlayer and the scripting session with real rclpy nodes (own context per test)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image

from calib_ros.core.errors import BagError, InputError
from calib_ros.io.bags import ImageRecord, write_image_bag
from calib_ros.ros.convert import image_msg_to_array, time_to_ns
from calib_ros.ros.player import BagPlayer
from calib_ros.ros.qos import IMAGE_QOS
from calib_ros.ros.scripting import RosSession, ros_session

pytestmark = pytest.mark.timeout(60)

T0_NS = 1_700_000_000_000_000_000
PERIOD_NS = 20_000_000  # 50 Hz
N = 15


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rng = np.random.default_rng(11)
    records = []
    for i in range(N):
        for side in ("left", "right"):
            img = rng.integers(0, 255, size=(24, 32), dtype=np.uint8)
            img[0, 0] = i  # frame index, checked on receipt
            records.append(ImageRecord(f"/stereo/{side}/image_raw", T0_NS + i * PERIOD_NS,
                                       f"{side}_optical", img, "mono8"))
    return write_image_bag(tmp_path_factory.mktemp("bags") / "small", records)


def _collector(session: RosSession, topic: str) -> list[Image]:
    got: list[Image] = []
    node = session.node(f"sink_{len(session.nodes)}")
    node.create_subscription(Image, topic, got.append, IMAGE_QOS)
    return got


def test_fast_lockstep_replay_delivers_every_message_in_order(small_bag: Path) -> None:
    with ros_session() as s:
        left = _collector(s, "/stereo/left/image_raw")
        right = _collector(s, "/stereo/right/image_raw")
        player = s.add(BagPlayer, bag=small_bag,
                       ready=lambda published: len(left) + len(right) >= published)
        assert s.spin_until(lambda: player.finished and len(left) + len(right) == 2 * N,
                            timeout_s=20)
        assert player.published == 2 * N
    assert [int(image_msg_to_array(m)[0, 0]) for m in left] == list(range(N))
    assert [time_to_ns(m.header.stamp) for m in right] == [T0_NS + i * PERIOD_NS
                                                             for i in range(N)]
    assert right[0].header.frame_id == "right_optical"


def test_recorded_pace_follows_bag_time(small_bag: Path) -> None:
    span_s = (N - 1) * PERIOD_NS * 1e-9
    with ros_session() as s:
        got = _collector(s, "/stereo/left/image_raw")
        player = s.add(BagPlayer, bag=small_bag, topics=["/stereo/left/image_raw"],
                       pace="recorded", rate=2.0)
        assert s.spin_until(lambda: len(got) >= 1, timeout_s=10)
        t_first = time.monotonic()
        assert s.spin_until(lambda: player.finished and len(got) == N, timeout_s=10)
        elapsed = time.monotonic() - t_first
    # rate 2: half the bag's span; the lower bound cannot be beaten by a fast replay (no
    # upper bound: a loaded machine may run late, which is not what this checks).
    assert elapsed >= 0.9 * span_s / 2


def test_clock_drives_sim_time_of_a_consumer(small_bag: Path) -> None:
    with ros_session() as s:
        sim = s.add(lambda context: __import__("rclpy").node.Node(
            "sim_consumer", context=context,
            parameter_overrides=[Parameter("use_sim_time", value=True)]))
        got = _collector(s, "/remapped/left")
        player = s.add(BagPlayer, bag=small_bag, topics=["/stereo/left/image_raw"],
                       remap={"/stereo/left/image_raw": "/remapped/left"}, publish_clock=True,
                       ready=lambda published: len(got) >= published)
        assert s.spin_until(lambda: player.finished and len(got) == N, timeout_s=20)
        last_ns = T0_NS + (N - 1) * PERIOD_NS
        assert s.spin_until(lambda: sim.get_clock().now().nanoseconds == last_ns, timeout_s=5)


def test_player_refuses_unknown_topic_and_bad_options(small_bag: Path) -> None:
    with ros_session() as s:
        with pytest.raises(BagError, match="no topic /nope"):
            s.add(BagPlayer, bag=small_bag, topics=["/nope"])
        with pytest.raises(InputError, match="unknown pace 'slow'"):
            s.add(BagPlayer, bag=small_bag, pace="slow")
        with pytest.raises(InputError, match="rate = 0"):
            s.add(BagPlayer, bag=small_bag, pace="recorded", rate=0)


def test_session_timeout_and_domain_check() -> None:
    with pytest.raises(InputError, match="domain id 300"):
        RosSession(domain_id=300)
    with ros_session() as s:
        t0 = time.monotonic()
        assert not s.spin_until(lambda: False, timeout_s=0.3)
        assert time.monotonic() - t0 >= 0.25  # it waited (a lower bound load cannot break)
        assert s.ok
    assert not s.ok
    s.close()  # idempotent


def test_player_without_ready_paces_at_the_bag_rate(small_bag: Path) -> None:
    with ros_session() as s:
        assert s.add(BagPlayer, bag=small_bag).pace == "recorded"
        assert s.add(BagPlayer, bag=small_bag, node_name="p2", ready=lambda n: True).pace == \
            "fast"
