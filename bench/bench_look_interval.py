"""What the offline reader's look interval trades: CPU against views and accuracy.

Run: ``OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_look_interval.py
[--bag DIR] [--intervals 0.1 0.2 0.3 0.4 0.6] [--profile]``.

The offline reader (``calib_ros.calibration.views.OfflineOptions.min_interval_s``, default
0.2 s) runs the detector at most once per interval of stamps; everything it reads between
looks is skipped ahead of (chunks not even decompressed). Fewer looks cost less and leave
the selector fewer views to choose from. For each interval this runs the library's bag
pipeline as ``calib-ros calibrate --bag`` does (default options otherwise; detection in this
process, ``workers=1``, so the CPU figure is one core's) on a rendered bag with its
truth.yaml (default: bench_offline.py's cached 20 s 640x480 render,
``~/.cache/calib_ros_bench/offline_d20_r30_s0``; run ``bench/bench_offline.py`` once to
render it) and prints: thread CPU of the reading and detection, stereo frames read, pairs
examined, views kept, the sum of the |error| of fx, fy, cx, cy of both cameras against the
truth, the mean of their sigmas, and the baseline and rotation errors.

``--profile`` adds, for the default interval, how that CPU divides between the C
functions that must run (zstd decompression of the chunks read, OpenCV's chessboard
detectors, corner refinement, optical flow, resizing, the chunk CRCs) and everything else
(Python: rosbags' record parsing, the skip tests, the refinement's bookkeeping): the part
a faster Python could remove at most. Not a test; no timing is asserted anywhere.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from calib_ros.calibration.api import solve  # noqa: E402
from calib_ros.calibration.run import CollectedInput, SolveSettings  # noqa: E402
from calib_ros.calibration.views import OfflineOptions, collect_views  # noqa: E402
from calib_ros.core.targets import target_from_description  # noqa: E402
from calib_ros.io.truth import load_truth_header  # noqa: E402

DEFAULT_BAG = Path.home() / ".cache" / "calib_ros_bench" / "offline_d20_r30_s0"
#: C functions of the bag path (cProfile names) that do the work itself.
NATIVE = ("decompress", "findChessboardCorners", "findChessboardCornersSB", "cornerSubPix",
          "calcOpticalFlowPyrLK", "resize", "crc32", "Sobel", "absdiff", "remap", "calcHist")


def run_once(bag: Path, interval_s: float, header: dict) -> dict[str, float]:
    """Collect and solve the bag with one look interval; the figures of the table."""
    target = target_from_description(header["board"])
    opts = OfflineOptions(detector=SolveSettings().detector(stills=False), workers=1,
                          min_interval_s=interval_s)
    t0 = time.thread_time()
    views = collect_views(bag, target, options=opts)
    cpu = time.thread_time() - t0
    run = solve(CollectedInput(views=views, target=target, source={"bag": str(bag)},
                               truth=header), SolveSettings())
    te = run.truth_errors or {}
    cams = [te["left"], te["right"]]
    keys = ("fx", "fy", "cx", "cy")
    st = views.stats
    return {"cpu_s": cpu, "frames": st.get("frames", 0) / 2, "examined": st.get("detected", 0),
            "kept": st.get("kept", 0), "used": st.get("used", 0),
            "intr_sum_px": sum(abs(c[k]["error"]) for c in cams for k in keys),
            "intr_sigma_px": float(np.mean([c[k]["sigma"] for c in cams for k in keys])),
            "baseline_mm": 1000 * abs(te["baseline"]["error"]),
            "rotation_deg": te["rotation_error_deg"]}


def native_split(bag: Path, header: dict) -> tuple[float, dict[str, float]]:
    """(total profiled CPU, own time of each :data:`NATIVE` function) of one default run."""
    target = target_from_description(header["board"])
    opts = OfflineOptions(detector=SolveSettings().detector(stills=False), workers=1)
    prof = cProfile.Profile(time.thread_time)
    prof.enable()
    collect_views(bag, target, options=opts)
    prof.disable()
    stats = pstats.Stats(prof).stats  # type: ignore[attr-defined]
    total = sum(v[2] for v in stats.values())
    own: dict[str, float] = {}
    by_length = sorted(NATIVE, key=len, reverse=True)  # findChessboardCornersSB first
    for (file, _line, name), v in stats.items():
        if file != "~":  # C functions only
            continue
        n = next((n for n in by_length if n in name), None)
        if n is not None:
            own[n] = own.get(n, 0.0) + v[2]
    return total, own


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bag", type=Path, default=DEFAULT_BAG)
    ap.add_argument("--intervals", type=float, nargs="+", default=[0.1, 0.2, 0.3, 0.4, 0.6])
    ap.add_argument("--profile", action="store_true")
    args = ap.parse_args()
    if not (args.bag / "truth.yaml").is_file():
        raise SystemExit(f"{args.bag} has no truth.yaml: run bench/bench_offline.py once "
                         "(it renders and caches the bag), or pass --bag")
    header = load_truth_header(args.bag / "truth.yaml")
    run_once(args.bag, OfflineOptions().min_interval_s, header)  # warm the page cache
    print(f"bag {args.bag.name}; default interval {OfflineOptions().min_interval_s} s; "
          "detection in one process (thread CPU of one core)")
    print(f"{'interval s':>10s}{'CPU s':>8s}{'read':>6s}{'examined':>9s}{'kept':>6s}"
          f"{'used':>6s}{'intr sum px':>12s}{'mean sigma px':>14s}{'base mm':>9s}{'rot deg':>9s}")
    for iv in args.intervals:
        m = run_once(args.bag, iv, header)
        print(f"{iv:10.2f}{m['cpu_s']:8.2f}{m['frames']:6.0f}{m['examined']:9.0f}"
              f"{m['kept']:6.0f}{m['used']:6.0f}{m['intr_sum_px']:12.3f}"
              f"{m['intr_sigma_px']:14.4f}{m['baseline_mm']:9.4f}{m['rotation_deg']:9.4f}",
              flush=True)
    if args.profile:
        total, own = native_split(args.bag, header)
        native = sum(own.values())
        print(f"\ndefault interval, profiled: {total:.2f} s of thread CPU (profiling adds to the "
              f"Python part); C functions {native:.2f} s ({100 * native / total:.0f} %), "
              f"the rest {total - native:.2f} s ({100 * (total - native) / total:.0f} %)")
        for n, t in sorted(own.items(), key=lambda kv: -kv[1]):
            print(f"  {n:24s}{t:7.3f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
