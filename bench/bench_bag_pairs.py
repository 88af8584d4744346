"""CPU per examined pair of the bag path, in one process, with a digest of every result.

Run: ``PYTHONPATH=$PWD .venv/bin/python bench/bench_bag_pairs.py [--bag DIR] [--repeat 5]
[--profile 25]``.

Runs :func:`calib_ros.calibration.views.collect_views` with ``workers=1`` (every segment
in this thread, default options, the 9 x 6 board of 30 mm) on a bag (default: bench_offline's
cached 20 s 640 x 480 render, ``~/.cache/calib_ros_bench/offline_d20_r30_s0``; run
``bench/bench_offline.py`` once to render it) ``--repeat`` times and prints the median
thread CPU time (``time.thread_time``), the examined pairs, the CPU per examined pair, the
part of it spent outside OpenCV's chessboard detectors (``findChessboardCorners`` and
``findChessboardCornersSB``, timed by wrapping them: the part this code controls), and
a SHA-256 digest of every segment result (each pair's stamp, skip reason, the corners,
ids and sharpness of both detections and the tracked-back corners, bit for bit) and of
the selected views. Two checkouts print the same digest iff they give bit-identical
results: run it with ``PYTHONPATH`` set to each (it imports calib_ros from there).
``--profile N`` adds a cProfile of one more run (its N costliest functions by own time).
Not a test.
"""

from __future__ import annotations

import argparse
import cProfile
import hashlib
import io
import os
import pstats
import statistics
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

import calib_ros
import calib_ros.calibration.segments as segments
from calib_ros.calibration.views import OfflineOptions, collect_views
from calib_ros.core.observations import Detection
from calib_ros.core.targets import chessboard

DATA = Path(os.environ.get("CALIB_ROS_BENCH_CACHE", "~/.cache/calib_ros_bench")).expanduser()


def _feed(h: Any, det: Detection | None) -> None:
    """Add one detection (or its absence) to the digest, bit for bit."""
    if det is None:
        h.update(b"-")
        return
    h.update(np.ascontiguousarray(det.image_points, np.float64).tobytes())
    h.update(np.ascontiguousarray(det.point_ids, np.int64).tobytes())
    h.update(np.float64(det.sharpness).tobytes())
    h.update(repr((det.image_size, det.stamp_ns)).encode())


class _DetectorClock:
    """Wraps OpenCV's chessboard detectors to add up their thread CPU time."""

    NAMES = ("findChessboardCorners", "findChessboardCornersSB")

    def __init__(self) -> None:
        self.seconds = 0.0
        self.originals = {name: getattr(cv2, name) for name in self.NAMES}

    def __enter__(self) -> _DetectorClock:
        for name, fn in self.originals.items():
            setattr(cv2, name, self._timed(fn))
        return self

    def _timed(self, fn: Any) -> Any:
        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.thread_time()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds += time.thread_time() - t0
        return timed

    def __exit__(self, *exc: object) -> None:
        for name, fn in self.originals.items():
            setattr(cv2, name, fn)


def run_once(bag: Path) -> tuple[float, float, int, str, str]:
    """One collect_views run: (thread CPU s, of it in the detectors, examined pairs, pairs
    digest, views digest)."""
    results: list[segments.SegmentResult] = []
    original = segments.run_segments

    def recording(*args: Any, **kwargs: Any) -> Iterator[segments.SegmentResult]:
        for seg in original(*args, **kwargs):
            results.append(seg)
            yield seg

    segments.run_segments = recording
    try:
        with _DetectorClock() as clock:
            c0 = time.thread_time()
            views = collect_views(bag, chessboard(9, 6, 0.03), options=OfflineOptions(workers=1))
            cpu = time.thread_time() - c0
    finally:
        segments.run_segments = original
    hp, hv = hashlib.sha256(), hashlib.sha256()
    examined = 0
    for seg in results:
        for r in seg.results:
            examined += r.skipped is None
            hp.update(repr((r.stamp_ns, r.skipped)).encode())
            for det in (r.left, r.right, r.previous):
                _feed(hp, det)
        hp.update(repr((sorted(seg.frames.items()), seg.unmatched)).encode())
    for left, right in views.pairs:
        _feed(hv, left)
        _feed(hv, right)
    hv.update(repr(sorted(views.stats.items())).encode())
    return cpu, clock.seconds, examined, hp.hexdigest()[:16], hv.hexdigest()[:16]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bag", type=Path, default=DATA / "offline_d20_r30_s0")
    p.add_argument("--repeat", type=int, default=5, help="timed runs; the median counts")
    p.add_argument("--profile", type=int, default=0, metavar="N",
                   help="also profile one run and print its N costliest functions")
    args = p.parse_args()
    if not (args.bag / "metadata.yaml").exists():
        raise SystemExit(f"no bag at {args.bag}: run bench/bench_offline.py once to render it")
    print(f"calib_ros from {Path(calib_ros.__file__).parent.parent}")
    run_once(args.bag)  # warm-up: imports, page cache
    runs = [run_once(args.bag) for _ in range(args.repeat)]
    cpu = statistics.median(r[0] for r in runs)
    outside = statistics.median(r[0] - r[1] for r in runs)
    examined = max(runs[0][2], 1)
    digests = {r[3:] for r in runs}
    print(f"bag {args.bag.name}: {runs[0][2]} pairs examined; thread CPU median of "
          f"{args.repeat}: {cpu:.3f} s (min {min(r[0] for r in runs):.3f}), "
          f"{1e3 * cpu / examined:.2f} ms per examined pair; outside the chessboard "
          f"detectors {outside:.3f} s (min {min(r[0] - r[1] for r in runs):.3f}), "
          f"{1e3 * outside / examined:.2f} ms per examined pair")
    for pairs, chosen in sorted(digests):
        print(f"digest: segment results {pairs}, selected views {chosen}")
    if args.profile:
        prof = cProfile.Profile(time.thread_time)
        prof.enable()
        run_once(args.bag)
        prof.disable()
        out = io.StringIO()
        pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(args.profile)
        print(out.getvalue())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
