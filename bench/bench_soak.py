"""Soak benchmark: the calibrator and the tracker node, each fed two 30 Hz 1280x720 streams.

    .venv/bin/python bench/bench_soak.py --minutes 10 [--node tracker|calibrator|both]

Each node runs in its own session with a publisher node in the same process (one
executor, reliable QoS, a wall-clock timer at ``--rate`` Hz per camera). When the node's
worker cannot keep up, frames must be dropped (latest-frame-wins slot), counted in the
status, and memory must stay flat. Prints RSS (and its peak) at the start and the end,
images received, pairs, frames processed and dropped, the drop rate from the node status,
the most frames ever waiting, then checks the node is still correct at the end:

- calibrator (:func:`soak`): the sample bag bags/stereo_chessboard (640x480, 36 stills)
  is upscaled to 1280x720 and replayed in a loop (each still held for ``hold`` frames);
  after streaming, ``calibrate`` must give fx, fy, baseline within 1 % of the (scaled)
  truth;
- tracker (:func:`soak_tracker`): the 30 frames of bags/tracking_aruco (2 bodies x 4 ArUco
  markers, 640x480) are scaled by 1.5 (to 960x720) and padded to 1280x720, replayed
  forwards then backwards (so the motion stays continuous), and the node tracks with the
  bag's calibration transformed exactly the same way (:func:`scaled_camera`); the poses
  of the last frames (pose_cov topics) must lie within a few of their published sigmas of
  the truth and every body must be tracked in the last frame.

``test/system/test_faults.py`` runs the calibrator soak for 15 s at 30 Hz, and the tracker soak
for 10 s at 300 Hz per camera: 30 Hz does not overload the tracker (about 6 ms per pair
here), 300 Hz does, so that test also sees frames dropped and counted.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(150 + os.getpid() % 50))
os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(ROOT / "config" / "fastdds_shm.xml"))

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from geometry_msgs.msg import PoseWithCovarianceStamped  # noqa: E402
from numpy.typing import NDArray  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import Image  # noqa: E402

from calib_ros.core.results import CameraInfoData  # noqa: E402
from calib_ros.io.bags import read_stereo  # noqa: E402
from calib_ros.io.camera_yaml import read_camera_yaml, write_camera_yaml  # noqa: E402
from calib_ros.io.truth import read_truth, tracking_truth_from_mapping  # noqa: E402
from calib_ros.io.yaml_util import load_yaml_file  # noqa: E402
from calib_ros.ros.calibrator_node import CalibratorNode  # noqa: E402
from calib_ros.ros.convert import ns_to_time, time_to_ns  # noqa: E402
from calib_ros.ros.scripting import RosSession, ros_session  # noqa: E402
from calib_ros.ros.tracker_node import TrackerNode  # noqa: E402

BAG = ROOT / "bags" / "stereo_chessboard"
TRACKING_BAG = ROOT / "bags" / "tracking_aruco"
SIZE = (1280, 720)
NODES = ("calibrator", "tracker")
T0_NS = 1_700_000_000_000_000_000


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


# ----------------------------------------------------------------------------- streaming


@dataclass
class _Run:
    """What :func:`_stream` measured (RSS in MB, wall time in s)."""

    seconds: float
    rss_start_mb: float
    rss_end_mb: float
    peak_start_mb: float
    peak_end_mb: float
    published: int
    max_waiting: int


class _Streamer:
    """A publisher node sending ``frame(k)`` (left, right mono8 bytes) at ``rate_hz``, each
    pair stamped ``T0_NS + k / rate_hz``; records the most frames waiting in the node."""

    def __init__(self, s: RosSession, frame: Callable[[int], tuple[bytes, bytes]], *,
                 rate_hz: float, size: tuple[int, int], waiting: Callable[[], int]) -> None:
        self.s, self.frame, self.rate_hz, self.size, self.waiting = s, frame, rate_hz, size, \
            waiting
        self.node: Node = s.node("soak_camera")
        qos = QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE)
        self.pubs = [self.node.create_publisher(Image, f"/stereo/{side}/image_raw", qos)
                     for side in ("left", "right")]
        s.spin_until(lambda: all(p.get_subscription_count() for p in self.pubs), timeout_s=5)
        self.k = self.published = self.max_waiting = 0
        self.timer = self.node.create_timer(1.0 / rate_hz, self._publish)

    def stamp_ns(self, k: int) -> int:
        return T0_NS + int(k * 1e9 / self.rate_hz)

    def index_of(self, stamp_ns: int) -> int:
        """The pair number ``k`` a stamp was given to."""
        return round((stamp_ns - T0_NS) * self.rate_hz / 1e9)

    def _publish(self) -> None:
        k = self.k
        stamp = ns_to_time(self.stamp_ns(k))
        w, h = self.size
        for pub, data in zip(self.pubs, self.frame(k), strict=True):
            msg = Image(height=h, width=w, encoding="mono8", step=w)
            msg.header.stamp = stamp
            msg.header.frame_id = "cam"
            msg.data = data
            pub.publish(msg)
            self.published += 1
        self.k = k + 1
        self.max_waiting = max(self.max_waiting, self.waiting())

    def run(self, seconds: float, *, warmup_s: float,
            progress: Callable[[float], str] | None) -> _Run:
        """Stream for ``warmup_s`` then ``seconds`` (measured), printing ``progress(t)`` every
        30 s; the timer keeps running (call :meth:`stop`)."""
        self.s.spin_for(warmup_s)
        rss0, peak0 = rss_mb()
        t0 = time.monotonic()
        last = t0
        while time.monotonic() - t0 < seconds:
            self.s.spin_for(min(1.0, seconds - (time.monotonic() - t0)))
            if progress is not None and time.monotonic() - last >= 30:
                last = time.monotonic()
                rss, peak = rss_mb()
                print(f"  {last - t0:6.0f} s  rss {rss:7.1f} MB  peak {peak:7.1f} MB  "
                      f"{progress(last - t0)}", flush=True)
        rss1, peak1 = rss_mb()
        return _Run(time.monotonic() - t0, rss0, rss1, peak0, peak1, self.published,
                    self.max_waiting)

    def stop(self) -> None:
        self.timer.cancel()


# ----------------------------------------------------------------------------- calibrator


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

    @property
    def correct(self) -> bool:
        """Calibrated, fx, fy and the baseline within 1 % of the truth."""
        return self.calibrated and max(abs(self.fx_error_rel), abs(self.fy_error_rel),
                                       abs(self.baseline_error_rel)) < 0.01


def soak(seconds: float, *, rate_hz: float = 30.0, size: tuple[int, int] = SIZE,
         warmup_s: float = 5.0, hold: int = 10, progress: bool = False) -> SoakResult:
    """The calibrator node: stream for ``seconds`` (after ``warmup_s``), then calibrate; see
    the module docstring.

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
        stream = _Streamer(s, lambda k: frames[(k // hold) % len(frames)], rate_hz=rate_hz,
                           size=size, waiting=lambda: calib.frames_waiting)

        def line(_t: float) -> str:
            st = calib.status()
            return (f"received {st.images_received}  processed {st.processed}  "
                    f"dropped {st.dropped}")

        run = stream.run(seconds, warmup_s=warmup_s, progress=line if progress else None)
        st = calib.status()
        stream.stop()  # stop streaming, then solve with what was kept
        s.spin_until(lambda: calib.idle, timeout_s=10)
        outcome = calib.calibrate()
        cal = calib.calibration
        ok = outcome.ok and cal is not None
        fx_err = fy_err = base_err = float("nan")
        if ok:
            fx_err = cal.left.camera.fx / (sx * truth.left.fx) - 1
            fy_err = cal.left.camera.fy / (sy * truth.left.fy) - 1
            base_err = cal.baseline_m / truth.baseline - 1
        return SoakResult(run.seconds, run.rss_start_mb, run.rss_end_mb, run.peak_start_mb,
                          run.peak_end_mb, run.published, st.images_received, st.pairs,
                          st.processed, st.dropped, run.max_waiting, ok, fx_err, fy_err,
                          base_err, outcome.message)


# ----------------------------------------------------------------------------- tracker


def fit_transform(src: tuple[int, int], dst: tuple[int, int]) -> tuple[float, int, int]:
    """(scale, pad_x, pad_y): ``src`` (w, h) scaled uniformly to fit ``dst``, centred."""
    s = min(dst[0] / src[0], dst[1] / src[1])
    w, h = round(s * src[0]), round(s * src[1])
    return s, (dst[0] - w) // 2, (dst[1] - h) // 2


def scaled_image(image: NDArray[np.uint8], dst: tuple[int, int]) -> NDArray[np.uint8]:
    """(h, w) grey image scaled uniformly (bilinear) and padded with its median grey to
    ``dst`` (w, h); the camera of the result is :func:`scaled_camera`."""
    h, w = image.shape[:2]
    s, px, py = fit_transform((w, h), dst)
    small = cv2.resize(np.ascontiguousarray(image), (round(s * w), round(s * h)),
                       interpolation=cv2.INTER_LINEAR)
    grey = int(np.median(image))
    return cv2.copyMakeBorder(small, py, dst[1] - small.shape[0] - py, px,
                              dst[0] - small.shape[1] - px, cv2.BORDER_CONSTANT, value=grey)


def scaled_camera(info: CameraInfoData, dst: tuple[int, int]) -> CameraInfoData:
    """The calibration of :func:`scaled_image`'s output: K' = A K, P' = A P (D, R unchanged:
    distortion acts on normalized coordinates).

    cv2.resize maps pixel centres as u' = s (u + 0.5) - 0.5, and the padding adds
    (pad_x, pad_y), so A = [[s, 0, s/2 - 1/2 + pad_x], [0, s, s/2 - 1/2 + pad_y], [0, 0, 1]].
    """
    s, px, py = fit_transform((info.width, info.height), dst)
    A = np.array([[s, 0.0, 0.5 * s - 0.5 + px], [0.0, s, 0.5 * s - 0.5 + py], [0, 0, 1]])
    return CameraInfoData(
        width=dst[0],
        height=dst[1],
        distortion_model=info.distortion_model,
        D=np.array(info.D),
        K=A @ info.K,
        R=np.array(info.R),
        P=A @ info.P,
        camera_name=info.camera_name,
    )


def write_scaled_calibration(src: Path, out: Path, dst: tuple[int, int]) -> Path:
    """left.yaml, right.yaml (scaled by :func:`scaled_camera`) and stereo.yaml (unchanged:
    the rig's 3-D geometry does not depend on the image size) from ``src`` into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    for side in ("left", "right"):
        write_camera_yaml(
            out / f"{side}.yaml", scaled_camera(read_camera_yaml(src / f"{side}.yaml"), dst)
        )
    (out / "stereo.yaml").write_bytes((src / "stereo.yaml").read_bytes())
    return out


def pingpong(k: int, n: int) -> int:
    """Frame index of pair ``k`` when ``n`` frames play forwards then backwards (0..n-1,
    n-2..1, 0..): the motion never jumps."""
    if n == 1:
        return 0
    j = k % (2 * n - 2)
    return j if j < n else 2 * n - 2 - j


@dataclass
class TrackerSoakResult:
    """Figures of :func:`soak_tracker` (RSS in MB, times in s, positions in m).

    The counts are the status at the end of streaming (a pair may still be waiting and one
    being tracked); ``settled_*`` are the status once the worker went idle, when
    ``settled_processed + settled_dropped == settled_pairs`` must hold exactly.
    ``z_*``: position error / the published sigma of that axis over the last
    ``frames_checked`` poses of every body; ``error_max_mm``: the largest position error
    among them.
    """

    seconds: float
    rss_start_mb: float
    rss_end_mb: float
    peak_start_mb: float
    peak_end_mb: float
    published: int
    received: int
    pairs: int
    processed: int
    tracked_frames: int
    dropped: int
    max_waiting: int
    rate_hz: float
    processing_ms: float | None
    settled_pairs: int = 0
    settled_processed: int = 0
    settled_dropped: int = 0
    bodies_tracked_frames: dict[str, int] = field(default_factory=dict)
    last_frame_all_tracked: bool = False
    frames_checked: int = 0
    z_rms: float = float("nan")
    z_max: float = float("nan")
    error_max_mm: float = float("nan")
    bad: dict[str, int] = field(default_factory=dict)

    @property
    def drop_rate(self) -> float:
        """Dropped / stereo pairs formed (from the node status)."""
        return self.dropped / max(self.pairs, 1)

    @property
    def correct(self) -> bool:
        """Every body tracked in the last frame, and the last poses within a few sigma of
        the truth (RMS of error / sigma < 2, none beyond 5 sigma)."""
        return (
            self.last_frame_all_tracked
            and self.frames_checked > 0
            and self.z_rms < 2.0
            and self.z_max < 5.0
        )


def soak_tracker(
    seconds: float,
    *,
    rate_hz: float = 30.0,
    size: tuple[int, int] = SIZE,
    warmup_s: float = 3.0,
    last_n: int = 30,
    progress: bool = False,
) -> TrackerSoakResult:
    """The tracker node: stream for ``seconds`` (after ``warmup_s``), then compare the poses
    of the last ``last_n`` tracked frames with the truth; see the module docstring."""
    data = load_yaml_file(TRACKING_BAG / "truth.yaml")
    truth = tracking_truth_from_mapping(data, source=str(TRACKING_BAG / "truth.yaml"))
    frames = [
        tuple(scaled_image(im.array, size).tobytes() for im in (f.left, f.right))
        for f in read_stereo(TRACKING_BAG)
    ]
    if len(frames) != len(truth.stamps_ns):
        raise RuntimeError(
            f"{TRACKING_BAG}: {len(frames)} stereo frames but {len(truth.stamps_ns)} truth frames"
        )
    n = len(frames)
    with tempfile.TemporaryDirectory(prefix="soak_tracker_") as tmp, ros_session() as s:
        calibration = write_scaled_calibration(TRACKING_BAG, Path(tmp), size)
        node = s.add(
            TrackerNode,
            namespace="/stereo",
            parameters={
                "calibration_dir": str(calibration),
                "bodies_file": str(TRACKING_BAG / "bodies.yaml"),
                "log_period_s": 1e6,
            },
        )
        names = [b.name for b in node.bodies]
        # Bounded: the soak must not make memory grow by itself.
        poses: dict[str, deque[PoseWithCovarianceStamped]] = {
            b: deque(maxlen=last_n) for b in names
        }
        listener = s.node("soak_listener")
        for b in names:
            listener.create_subscription(
                PoseWithCovarianceStamped,
                f"/stereo/tracker/{b}/pose_cov",
                lambda m, box=poses[b]: box.append(m),
                QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE),
            )
        stream = _Streamer(
            s,
            lambda k: frames[pingpong(k, n)],
            rate_hz=rate_hz,
            size=size,
            waiting=lambda: node.frames_waiting,
        )

        def line(_t: float) -> str:
            st = node.status()
            return (
                f"received {st.images_received}  processed {st.processed}  "
                f"dropped {st.dropped}  {st.rate_hz:.1f} Hz  "
                f"{st.processing_ms or 0.0:.1f} ms/frame  tracked {st.n_tracked}/"
                f"{len(st.bodies)}"
            )

        run = stream.run(seconds, warmup_s=warmup_s, progress=line if progress else None)
        st = node.status()
        stream.stop()
        s.spin_until(lambda: node.idle and node.images_received >= stream.published, timeout_s=10)
        final = node.status()
        counts = node.published_counts
        s.spin_until(
            lambda: all(
                len(poses[b]) >= min(last_n, counts[b][0])
                and (
                    not poses[b]
                    or time_to_ns(poses[b][-1].header.stamp) == node.last_result.stamp_ns
                )
                for b in names
            ),
            timeout_s=5,
        )
        last = node.last_result
        z: list[NDArray[np.float64]] = []
        errors: list[float] = []
        for b in names:
            for msg in poses[b]:
                j = pingpong(stream.index_of(time_to_ns(msg.header.stamp)), n)
                p = msg.pose.pose.position
                e = np.array([p.x, p.y, p.z]) - truth.states[b]["position"][j]
                sigma = np.sqrt(np.diag(np.asarray(msg.pose.covariance).reshape(6, 6))[:3])
                z.append(e / sigma)
                errors.append(float(np.linalg.norm(e)))
        zs = np.array(z).reshape(-1, 3)
        return TrackerSoakResult(
            run.seconds,
            run.rss_start_mb,
            run.rss_end_mb,
            run.peak_start_mb,
            run.peak_end_mb,
            run.published,
            st.images_received,
            st.pairs,
            st.processed,
            st.tracked_frames,
            st.dropped,
            run.max_waiting,
            st.rate_hz,
            st.processing_ms,
            final.pairs,
            final.processed,
            final.dropped,
            {bs.name: bs.tracked_frames for bs in final.bodies},
            last is not None and all(br.tracked for br in last.bodies),
            min(len(poses[b]) for b in names),
            float(np.sqrt(np.mean(zs**2))) if len(zs) else float("nan"),
            float(np.abs(zs).max()) if len(zs) else float("nan"),
            1e3 * max(errors) if errors else float("nan"),
            dict(final.bad),
        )


# ----------------------------------------------------------------------------- main


def _print_common(r: SoakResult | TrackerSoakResult) -> None:
    print(
        f"RSS start {r.rss_start_mb:.1f} MB (peak {r.peak_start_mb:.1f}), end "
        f"{r.rss_end_mb:.1f} MB (peak {r.peak_end_mb:.1f}); growth "
        f"{r.rss_end_mb - r.rss_start_mb:+.1f} MB over {r.seconds:.0f} s"
    )
    print(
        f"published {r.published} images, received {r.received}, pairs {r.pairs}, "
        f"processed {r.processed}, dropped {r.dropped} (drop rate {100 * r.drop_rate:.1f} % "
        f"of pairs), most frames waiting {r.max_waiting}"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="per node")
    ap.add_argument("--rate", type=float, default=30.0, help="Hz per camera")
    ap.add_argument("--node", choices=(*NODES, "both"), default="both")
    args = ap.parse_args(argv)
    good = True
    for which in NODES if args.node == "both" else (args.node,):
        print(
            f"{which}: streaming 2 x {args.rate:g} Hz {SIZE[0]}x{SIZE[1]} mono8 for "
            f"{args.minutes:g} min",
            flush=True,
        )
        if which == "calibrator":
            r = soak(60 * args.minutes, rate_hz=args.rate, progress=True)
            _print_common(r)
            print(f"calibrate: {r.message}")
            if r.calibrated:
                print(
                    f"vs truth: fx {100 * r.fx_error_rel:+.3f} %, "
                    f"fy {100 * r.fy_error_rel:+.3f} %, "
                    f"baseline {100 * r.baseline_error_rel:+.3f} %"
                )
        else:
            t = soak_tracker(60 * args.minutes, rate_hz=args.rate, progress=True)
            r = t
            _print_common(t)
            per_body = ", ".join(f"{b} {k}" for b, k in t.bodies_tracked_frames.items())
            ms = "?" if t.processing_ms is None else f"{t.processing_ms:.1f}"
            print(
                f"tracked frames {t.tracked_frames} (per body: {per_body}); last status "
                f"period {t.rate_hz:.1f} Hz, {ms} ms/frame; bad messages {t.bad or 'none'}"
            )
            print(
                f"last {t.frames_checked} poses per body vs truth: error / sigma RMS "
                f"{t.z_rms:.2f}, max {t.z_max:.2f}; largest error {t.error_max_mm:.2f} mm; "
                f"every body tracked in the last frame: {t.last_frame_all_tracked}"
            )
        print(
            f"{which}: " + ("correct at the end" if r.correct else "NOT correct at the end"),
            flush=True,
        )
        good = good and r.correct
    return 0 if good else 1


if __name__ == "__main__":
    sys.exit(main())
