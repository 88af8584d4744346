"""Ingest overhead of the calibrator node: time per stereo frame outside detection and solve.

    .venv/bin/python bench/bench_node.py [--frames 40] [--repeat 2]

A publisher node and a CalibratorNode share one single-threaded executor (own
context, localhost, the shared-memory Fast DDS profile of config/); each stereo
frame is published and the script spins until the node has processed it
(lock-step), for boards rendered at 640x480 and scaled to 1280x720, mono8 and
bgr8. Two figures per case:

- cpu: the node's own stage times (callbacks = validation + pairing + queueing
  on the executor; convert = to gray on the worker; select = view selection and
  coverage) against detection.
- wall: wall time per frame minus the publisher's own publish() calls (DDS
  serialization happens in the *camera* process in real use) and minus
  detection, which adds DDS transport, executor wake-ups and the thread hand-off;
  lock-step (each frame waits for the previous one: latency) and pipelined (the
  next frame is sent once the worker took the previous one: throughput).

Goal: under 10 % at both sizes.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(150 + os.getpid() % 50))
os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(ROOT / "config" / "fastdds_shm.xml"))

from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import Image  # noqa: E402

from calib_ros.core.targets import chessboard  # noqa: E402
from calib_ros.ros.calibrator_node import CalibratorNode  # noqa: E402
from calib_ros.ros.convert import array_to_image_msg  # noqa: E402
from calib_ros.ros.scripting import ros_session  # noqa: E402
from calib_ros.synth.rig import default_rig  # noqa: E402
from calib_ros.synth.scenes import calibration_scene  # noqa: E402

T0_NS = 1_700_000_000_000_000_000


def render(n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    scene = calibration_scene(default_rig(), chessboard(9, 6, 0.03), n_frames=n, seed=7)
    return [scene.render_frame(i) for i in range(n)]


def frames_for(base: list[tuple[np.ndarray, np.ndarray]], size: tuple[int, int],
               encoding: str) -> list[tuple[Image, Image]]:
    out = []
    for i, pair in enumerate(base):
        msgs = []
        for img in pair:
            a = img if img.shape[::-1] == size else cv2.resize(img, size,
                                                                interpolation=cv2.INTER_LINEAR)
            if encoding == "bgr8":
                a = cv2.cvtColor(a, cv2.COLOR_GRAY2BGR)
            msgs.append(array_to_image_msg(a, encoding, stamp_ns=T0_NS + i * 33_333_333))
        out.append((msgs[0], msgs[1]))
    return out


def run_case(frames: list[tuple[Image, Image]], *, pipelined: bool) -> dict[str, float]:
    with ros_session() as s:
        calib = s.add(CalibratorNode, namespace="/bench", parameters={
            "square": 0.03, "auto_calibrate": False, "max_motion_px": 1e6,
            "status_period_s": 10.0, "log_period_s": 1e6})
        node = s.node("bench_pub")
        qos = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
        pubs = [node.create_publisher(Image, f"/bench/{side}/image_raw", qos)
                for side in ("left", "right")]
        s.spin_until(lambda: all(p.get_subscription_count() for p in pubs), timeout_s=10)
        publish_s = 0.0
        sent = 0
        t_start = time.perf_counter()
        for left, right in frames:
            t0 = time.perf_counter()
            pubs[0].publish(left)
            pubs[1].publish(right)
            publish_s += time.perf_counter() - t0
            sent += 2
            # Lock-step: wait until this frame is processed. Pipelined: until it was
            # received and taken by the worker, so transport overlaps detection.
            done = ((lambda sent=sent: calib.images_received >= sent
                     and calib.frames_waiting == 0) if pipelined
                    else (lambda sent=sent: calib.ready_for(sent)))
            if not s.spin_until(done, timeout_s=30, poll_s=0.001):
                raise RuntimeError(f"frame {sent // 2} was not processed: {calib.status()}")
        s.spin_until(lambda: calib.ready_for(sent), timeout_s=30, poll_s=0.001)
        wall_s = time.perf_counter() - t_start
        t = calib.timing
        st = calib.status()
    n = len(frames)
    if st.processed != n:
        raise RuntimeError(f"processed {st.processed} of {n} frames")
    overhead_cpu = t.callback_s + t.convert_s + t.select_s
    wall_node = wall_s - publish_s
    return {
        "callback_ms": 1e3 * t.callback_s / n, "convert_ms": 1e3 * t.convert_s / n,
        "select_ms": 1e3 * t.select_s / n, "detect_ms": 1e3 * t.detect_s / n,
        "publish_ms": 1e3 * publish_s / n, "wall_ms": 1e3 * wall_node / n,
        "ingest_fraction": (t.callback_s + t.convert_s) / (overhead_cpu + t.detect_s),
        "cpu_fraction": overhead_cpu / (overhead_cpu + t.detect_s),
        "wall_fraction": (wall_node - t.detect_s - t.solve_s) / wall_node,
        "views": float(st.progress.views),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--repeat", type=int, default=2, help="runs per case (best kept)")
    args = parser.parse_args(argv)
    base = render(args.frames)
    print(f"{args.frames} stereo frames per case, best of {args.repeat}; times per stereo "
          "frame (ms); wall = per frame minus the publisher's publish() calls")
    print(f"{'case':<16}{'callbk':>7}{'convert':>8}{'select':>7}{'detect':>7}{'publish':>8}"
          f"{'wall-ls':>8}{'det-pl':>7}{'wall-pl':>8}{'ingest%':>8}{'+sel%':>7}{'ls%':>7}{'pl%':>7}")
    for size in ((640, 480), (1280, 720)):
        for encoding in ("mono8", "bgr8"):
            frames = frames_for(base, size, encoding)
            ls = min((run_case(frames, pipelined=False) for _ in range(args.repeat)),
                     key=lambda x: x["wall_fraction"])
            pl = min((run_case(frames, pipelined=True) for _ in range(args.repeat)),
                     key=lambda x: x["wall_fraction"])
            print(f"{f'{size[0]}x{size[1]} {encoding}':<16}{ls['callback_ms']:7.3f}"
                  f"{ls['convert_ms']:8.3f}{ls['select_ms']:7.2f}{ls['detect_ms']:7.2f}"
                  f"{ls['publish_ms']:8.3f}{ls['wall_ms']:8.2f}{pl['detect_ms']:7.2f}"
                  f"{pl['wall_ms']:8.2f}"
                  f"{100 * ls['ingest_fraction']:8.2f}{100 * ls['cpu_fraction']:7.2f}"
                  f"{100 * ls['wall_fraction']:7.2f}{100 * pl['wall_fraction']:7.2f}")
    print("ingest% = (callbacks + convert) / (callbacks + convert + select + detect): the "
          "node's conversion, pairing and queueing\n+sel% = the same with view selection and "
          "coverage added\nls% / pl% = wall time outside detection, lock-step / pipelined "
          "(adds DDS transport, wake-ups, thread hand-off)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
