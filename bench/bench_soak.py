"""Soak benchmark: the calibrator node fed two 30 Hz 1280x720 streams for N minutes.

    .venv/bin/python bench/bench_soak.py --minutes 10

The sample bag bags/stereo_chessboard (640x480, 36 stills) is upscaled to 1280x720
and replayed in a loop (each still held for 10 frames) by a publisher node in the same
process (one executor, reliable QoS, a wall-clock timer at ``--rate`` Hz per camera).
When the detector cannot keep up, frames must be dropped (latest-frame-wins slot),
counted in the status, and memory must stay flat. Prints RSS (and its peak) at the
start and the end, images received, pairs, frames processed and dropped, the drop
rate from the node status, then calls ``calibrate`` and compares fx, fy, baseline with
the (scaled) truth. ``test/test_faults.py`` runs :func:`soak` for 20 s.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

import cv2
import numpy as np
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image

from calib_ros.io.bags import read_stereo
from calib_ros.io.truth import read_truth
from calib_ros.ros.calibrator_node import CalibratorNode
from calib_ros.ros.convert import ns_to_time
from calib_ros.ros.scripting import ros_session

ROOT = Path(__file__).resolve().parent.parent
BAG = ROOT / "bags" / "stereo_chessboard"
SIZE = (1280, 720)


def rss_mb() -> tuple[float, float]:
    """(current, peak) resident set size of this process, MB (Linux /proc)."""
    fields = dict(line.split(":", 1) for line in
                  Path("/proc/self/status").read_text().splitlines() if ":" in line)
    return int(fields["VmRSS"].split()[0]) / 1024, int(fields["VmHWM"].split()[0]) / 1024


def _frames(bag: Path, size: tuple[int, int]) -> list[tuple[bytes, bytes]]:
    out = []
    for f in read_stereo(bag):
        out.append(tuple(cv2.resize(np.ascontiguousarray(im.array), size,
                                    interpolation=cv2.INTER_LINEAR).tobytes()
                         for im in (f.left, f.right)))
    return out  # type: ignore[return-value]


@dataclass
class SoakResult:
    seconds: float
    rss_start_mb: float
    rss_end_mb: float
    peak_start_mb: float
    peak_end_mb: float
    published: int
    received: int
    pairs: int
    processed: int
    dropped: int
    max_waiting: int
    calibrated: bool
    fx_error_rel: float
    fy_error_rel: float
    baseline_error_rel: float
    message: str

    @property
    def drop_rate(self) -> float:
        """Dropped / stereo pairs formed (from the node status)."""
        return self.dropped / max(self.pairs, 1)


def soak(seconds: float, *, rate_hz: float = 30.0, size: tuple[int, int] = SIZE,
         warmup_s: float = 5.0, hold: int = 10, progress: bool = False) -> SoakResult:
    """Stream for ``seconds`` (after ``warmup_s``), then calibrate; see the module docstring.

    Each still of the sample bag is held for ``hold`` frames (the board held still for
    a moment, as by hand), so consecutive frames show no motion.
    """
    truth = read_truth(BAG / "truth.yaml")
    frames = _frames(BAG, size)
    sx, sy = size[0] / truth.left.image_size[0], size[1] / truth.left.image_size[1]
    b = truth.board
    params: dict[str, Any] = {"board": str(b["type"]), "cols": int(b["cols"]),
                              "rows": int(b["rows"]), "square": float(b["square"]),
                              "auto_calibrate": False, "min_views": 10}
    with ros_session() as s:
        calib = s.add(CalibratorNode, namespace="/stereo", parameters=params)
        pub_node = s.node("soak_camera")
        qos = QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE)
        pubs = [pub_node.create_publisher(Image, f"/stereo/{side}/image_raw", qos)
                for side in ("left", "right")]
        s.spin_until(lambda: all(p.get_subscription_count() for p in pubs), timeout_s=5)
        state = {"k": 0, "published": 0, "max_waiting": 0}

        def publish() -> None:
            k = state["k"]
            stamp = ns_to_time(1_700_000_000_000_000_000 + int(k * 1e9 / rate_hz))
            for pub, data in zip(pubs, frames[(k // hold) % len(frames)], strict=True):
                msg = Image(height=size[1], width=size[0], encoding="mono8", step=size[0])
                msg.header.stamp = stamp
                msg.header.frame_id = "cam"
                msg.data = data
                pub.publish(msg)
                state["published"] += 1
            state["k"] = k + 1
            state["max_waiting"] = max(state["max_waiting"], calib.frames_waiting)

        timer = pub_node.create_timer(1.0 / rate_hz, publish)
        s.spin_for(warmup_s)
        rss0, peak0 = rss_mb()
        t0 = time.monotonic()
        last = t0
        while time.monotonic() - t0 < seconds:
            s.spin_for(min(1.0, seconds - (time.monotonic() - t0)))
            if progress and time.monotonic() - last >= 30:
                last = time.monotonic()
                st = calib.status()
                rss, peak = rss_mb()
                print(f"  {last - t0:6.0f} s  rss {rss:7.1f} MB  peak {peak:7.1f} MB  "
                      f"received {st.images_received}  processed {st.processed}  "
                      f"dropped {st.dropped}", flush=True)
        rss1, peak1 = rss_mb()
        st = calib.status()
        elapsed = time.monotonic() - t0
        timer.cancel()  # stop streaming, then solve with what was kept
        s.spin_until(lambda: calib.idle, timeout_s=10)
        outcome = calib.calibrate()
        cal = calib.calibration
        ok = outcome.ok and cal is not None
        fx_err = fy_err = base_err = float("nan")
        if ok:
            fx_err = cal.left.camera.fx / (sx * truth.left.fx) - 1
            fy_err = cal.left.camera.fy / (sy * truth.left.fy) - 1
            base_err = cal.baseline_m / truth.baseline - 1
        return SoakResult(elapsed, rss0, rss1, peak0, peak1, state["published"],
                          st.images_received, st.pairs, st.processed, st.dropped,
                          state["max_waiting"], ok, fx_err, fy_err, base_err, outcome.message)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=30.0, help="Hz per camera")
    args = ap.parse_args(argv)
    print(f"streaming 2 x {args.rate:g} Hz {SIZE[0]}x{SIZE[1]} mono8 for {args.minutes:g} min",
          flush=True)
    r = soak(60 * args.minutes, rate_hz=args.rate, progress=True)
    print(f"RSS start {r.rss_start_mb:.1f} MB (peak {r.peak_start_mb:.1f}), end "
          f"{r.rss_end_mb:.1f} MB (peak {r.peak_end_mb:.1f}); growth "
          f"{r.rss_end_mb - r.rss_start_mb:+.1f} MB over {r.seconds:.0f} s")
    print(f"published {r.published} images, received {r.received}, pairs {r.pairs}, "
          f"processed {r.processed}, dropped {r.dropped} (drop rate {100 * r.drop_rate:.1f} % "
          f"of pairs), most frames waiting {r.max_waiting}")
    print(f"calibrate: {r.message}")
    if r.calibrated:
        print(f"vs truth: fx {100 * r.fx_error_rel:+.3f} %, fy {100 * r.fy_error_rel:+.3f} %, "
              f"baseline {100 * r.baseline_error_rel:+.3f} %")
    good = r.calibrated and max(abs(r.fx_error_rel), abs(r.fy_error_rel),
                                abs(r.baseline_error_rel)) < 0.01
    print("correct at the end" if good else "NOT correct at the end")
    return 0 if good else 1


if __name__ == "__main__":
    sys.exit(main())
