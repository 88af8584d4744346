"""Reproduce every figure the README quotes: run each benchmark with the README's arguments.

    ./dev bench              # all of them (tens of minutes on 2 cores)
    ./dev bench offline real # only those whose name contains one of the words

Each benchmark prints its own table (ratios against a baseline measured in the same run);
this script only runs them one after the other, with the arguments the README gives, and
says which failed. Nothing here gates a test.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

BENCH = Path(__file__).resolve().parent

#: (name, script, arguments): the commands the README and bench/README.md quote.
RUNS: list[tuple[str, str, list[str]]] = [
    ("calibration", "bench_calibration.py", ["--seeds", "3", "--repeat", "2"]),
    ("offline", "bench_offline.py", ["--durations", "20", "60", "180", "--repeat", "3"]),
    ("offline_720p", "bench_offline.py", ["--durations", "20", "60", "--resolution",
                                          "1280x720", "--repeat", "2"]),
    ("folder", "bench_folder.py", ["--repeat", "3"]),
    ("solve", "bench_solve.py", ["--seeds", "0", "1", "2", "--repeat", "5"]),
    ("real", "bench_real.py", []),
    ("uncertainty", "bench_uncertainty.py", ["--splits", "10", "--seeds", "10", "--bags"]),
    ("fisheye", "bench_fisheye.py", []),
    ("tracker_baseline", "bench_tracker_baseline.py", ["--frames", "45"]),
    ("fast_paths", "bench_fast_paths.py", []),
    ("look_interval", "bench_look_interval.py", ["--profile"]),
    ("tracker", "bench_tracker.py", []),
    ("tracker_fisheye", "bench_tracker.py", ["--fisheye", "150", "190"]),
    ("fiducial_corners", "bench_fiducial_corners.py", []),
    ("tracker_math", "bench_tracker_math.py", []),
    ("node", "bench_node.py", []),
    ("tracker_node", "bench_tracker_node.py", []),
    ("bag_read", "bench_bag_read.py", ["--generate", "--frames", "300"]),
    ("subpix_window", "bench_subpix_window.py", ["--seeds", "3", "--k", "0.4", "--cap", "11"]),
    ("vanishing", "bench_vanishing.py", []),
]


def main(argv: list[str]) -> int:
    wanted = [a for a in argv if not a.startswith("-")]
    failed = []
    for name, script, args in RUNS:
        if wanted and not any(w in name for w in wanted):
            continue
        if not (BENCH / script).exists():
            continue
        cmd = [sys.executable, str(BENCH / script), *args]
        print(f"\n=== {name}: {' '.join(['python', 'bench/' + script, *args])}", flush=True)
        t0 = time.perf_counter()
        code = subprocess.call(cmd)
        print(f"=== {name}: exit {code} after {time.perf_counter() - t0:.0f} s", flush=True)
        if code != 0:
            failed.append(name)
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
