"""The tracker node end to end: achievable rate, latency and drops on the sample bag.

    .venv/bin/python bench/bench_tracker_node.py [--rates 30,60,120] [--seconds 3]

A publisher node and a TrackerNode share one single-threaded executor (own context,
localhost, the shared-memory Fast DDS profile of config/). The 30 stereo frames of
bags/tracking_aruco (640x480 mono8, 2 bodies x 4 ArUco markers) are sent in a loop:

- lock-step: each pair waits until the node has published the previous one: wall time
  per frame against the tracker's own time (the rest is the node: DDS, executor, thread
  hand-off, message building);
- paced: pairs sent by a timer at each rate, restamped with the wall clock, so that
  ``latency = receipt of the pose - image stamp`` is the node's end-to-end delay (as the
  status's latency); frames the latest-frame-wins worker replaced are counted as dropped.
"""

from __future__ import annotations

import argparse
import copy
import os
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(150 + os.getpid() % 50))
os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(ROOT / "config" / "fastdds_shm.xml"))

from geometry_msgs.msg import PoseStamped  # noqa: E402
from rclpy.serialization import deserialize_message  # noqa: E402
from sensor_msgs.msg import Image  # noqa: E402

from calib_ros.io.bags import iter_raw  # noqa: E402
from calib_ros.ros.convert import ns_to_time, time_to_ns  # noqa: E402
from calib_ros.ros.scripting import RosSession, ros_session  # noqa: E402
from calib_ros.ros.tracker_node import TrackerNode  # noqa: E402

BAG = ROOT / "bags" / "tracking_aruco"


def load_frames() -> list[tuple[Image, Image]]:
    sides: dict[str, list[Image]] = {"left": [], "right": []}
    for raw in iter_raw(BAG, ["/stereo/left/image_raw", "/stereo/right/image_raw"]):
        sides["left" if "left" in raw.topic else "right"].append(
            deserialize_message(raw.data, Image))
    return list(zip(sides["left"], sides["right"], strict=True))


def restamped(msg: Image, stamp_ns: int) -> Image:
    out = copy.copy(msg)
    out.header = copy.copy(msg.header)
    out.header.stamp = ns_to_time(stamp_ns)
    return out


def setup(s: RosSession) -> tuple[TrackerNode, dict[str, object], list[float]]:
    node = s.add(TrackerNode, namespace="/stereo", parameters={
        "calibration_dir": str(BAG), "bodies_file": str(BAG / "bodies.yaml"),
        "slop": 0.0, "log_period_s": 1e6})
    helper = s.node("bench_camera")
    pubs = {side: helper.create_publisher(Image, f"/stereo/{side}/image_raw", 10)
            for side in ("left", "right")}
    latencies: list[float] = []
    helper.create_subscription(
        PoseStamped, "/stereo/tracker/helix/pose",
        lambda m: latencies.append((time.time_ns() - time_to_ns(m.header.stamp)) * 1e-6), 100)
    assert s.spin_until(lambda: all(p.get_subscription_count() for p in pubs.values()),
                        timeout_s=5)
    return node, pubs, latencies


def lock_step(frames: list[tuple[Image, Image]], n: int) -> None:
    with ros_session() as s:
        node, pubs, _ = setup(s)
        t0 = time.perf_counter()
        for k in range(n):
            left, right = frames[k % len(frames)]
            stamp = time.time_ns()
            pubs["left"].publish(restamped(left, stamp))
            pubs["right"].publish(restamped(right, stamp))
            s.spin_until(lambda k=k: node.ready_for(2 * (k + 1)), timeout_s=10)
        wall_ms = 1e3 * (time.perf_counter() - t0) / n
        st = node.status()
        tracker_ms = st.processing_ms or 0.0  # the tracker's own time (last status period)
    print(f"lock-step: {n} frames, {wall_ms:.2f} ms/frame wall ({1e3 / wall_ms:.0f} Hz), "
          f"tracker {tracker_ms:.2f} ms, node overhead {wall_ms - tracker_ms:.2f} ms; "
          f"tracked {st.tracked_frames}, bodies {[b.status for b in st.bodies]}")


def paced(frames: list[tuple[Image, Image]], rate_hz: float, seconds: float) -> None:
    with ros_session() as s:
        node, pubs, latencies = setup(s)
        sent = [0]

        def tick() -> None:
            left, right = frames[sent[0] % len(frames)]
            stamp = time.time_ns()
            pubs["left"].publish(restamped(left, stamp))
            pubs["right"].publish(restamped(right, stamp))
            sent[0] += 1

        timer = s.nodes[-1].create_timer(1.0 / rate_hz, tick)
        s.spin_for(seconds)
        timer.cancel()
        s.spin_until(lambda: node.idle, timeout_s=5)
        s.spin_for(0.2)
        st = node.status()
    lat = np.array(latencies)
    print(f"paced {rate_hz:.0f} Hz: sent {sent[0]}, pairs {st.pairs}, tracked "
          f"{st.tracked_frames}, dropped {st.dropped}; pose latency median "
          f"{np.median(lat):.1f} ms, p95 {np.percentile(lat, 95):.1f} ms, max {lat.max():.1f} ms")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rates", default="30,60,120", help="paced rates, Hz (comma separated)")
    p.add_argument("--seconds", type=float, default=3.0, help="duration of each paced run")
    p.add_argument("--frames", type=int, default=90, help="lock-step frames")
    a = p.parse_args()
    frames = load_frames()
    lock_step(frames, a.frames)
    for r in a.rates.split(","):
        paced(frames, float(r), a.seconds)


if __name__ == "__main__":
    main()
