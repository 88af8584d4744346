"""A small job as a user runs it: a folder of 13 real stereo pairs against a plain OpenCV script.

Run: ``.venv/bin/python bench/bench_folder.py [--pairs 13] [--repeat 3]``

On the first ``--pairs`` pairs of the in-repo real set ``test/data/real/stereo_usb_640x480``
(640 x 480 JPEG, chessboard 8 x 11 inner corners, 12 mm), each a whole process, wall clock
from spawn to exit, the fastest of ``--repeat`` runs of each, interleaved in one run:

1. ``calib-ros calibrate --left-images 'L/*.jpg' --right-images 'R/*.jpg' --board chessboard
   --cols 8 --rows 11 --square 0.012 --out TMP --json`` (default options: report on);
2. the same with ``--no-report``;
3. ``bench/opencv_stereo.py``: findChessboardCorners + cornerSubPix (11, 11) +
   calibrateCamera x2 + stereoCalibrate on the same files.

Printed: the times, ours/OpenCV ratios (targets of issue 16: <= 1.0 without the report,
<= 1.5 with it), the report's cost, calibrate's own split, and both results against the
published calibration of the set (all 29 complete pairs, test/data/real/.../PROVENANCE.txt):
fx, fy, cx, cy per camera and the baseline. A quality-gate refusal (exit 2) still carries
its result and is reported as such. Not a test.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
IMAGES = ROOT / "test" / "data" / "real" / "stereo_usb_640x480" / "images"
#: The set's published result (PROVENANCE.txt: OpenCV stereoCalibrate on 29 pairs).
PUBLISHED = {"L": (387.125, 388.166, 324.902, 236.331), "R": (387.165, 388.222, 324.665, 234.320),
             "baseline_mm": 49.30}


def run(cmd: list[str]) -> tuple[float, dict[str, Any], int]:
    """Wall time, the JSON printed and the exit code of one whole process; its CPU time
    (user + system, ``os.wait4``) is stored in the JSON as ``_cpu_s``."""
    t0 = time.perf_counter()
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=out, stderr=err)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
        code = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        text, errors_text = out.read().decode(), err.read().decode()
    if code not in (0, 2) or not text.strip():
        raise SystemExit(f"{' '.join(cmd)} exited {code}: {errors_text[-2000:]}")
    res = json.loads(text.strip().splitlines()[-1])
    res["_cpu_s"] = usage.ru_utime + usage.ru_stime
    return wall, res, code


def errors(res: dict[str, Any]) -> dict[str, float]:
    """|difference| to the published result: fx, fy, cx, cy per camera (px), baseline (mm)."""
    if "K1" in res:  # the OpenCV script
        Ks, T = (np.reshape(res["K1"], (3, 3)), np.reshape(res["K2"], (3, 3))), res["T"]
        T = np.asarray(T, float) * 1000  # metres in (square given in m), mm out
    else:
        Ks = (np.reshape(res["left"]["K"], (3, 3)), np.reshape(res["right"]["K"], (3, 3)))
        T = np.asarray(res["stereo"]["T"], float) * 1000
    out = {}
    for side, K in zip("LR", Ks, strict=True):
        for n, est, pub in zip(("fx", "fy", "cx", "cy"), (K[0, 0], K[1, 1], K[0, 2], K[1, 2]),
                               PUBLISHED[side], strict=True):
            out[f"{side} {n}"] = abs(float(est) - pub)
    out["baseline_mm"] = abs(float(np.linalg.norm(T)) - PUBLISHED["baseline_mm"])
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pairs", type=int, default=13)
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args()
    if not IMAGES.is_dir():
        raise SystemExit(f"{IMAGES} missing: mkdir -p test/data/real && cp -r "
                         "/work/shared/real/stereo_usb_640x480 test/data/real/")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for side, prefix in (("L", "leftPic"), ("R", "rightPic")):
            (folder / side).mkdir()
            for i in range(1, args.pairs + 1):
                (folder / side / f"{prefix}{i:02d}.jpg").symlink_to(IMAGES / f"{prefix}{i:02d}.jpg")
        lg, rg = str(folder / "L" / "*.jpg"), str(folder / "R" / "*.jpg")
        ours = [sys.executable, "-m", "calib_ros", "calibrate", "--left-images", lg,
                "--right-images", rg, "--board", "chessboard", "--cols", "8", "--rows", "11",
                "--square", "0.012", "--json"]
        cmds = {"calibrate (report)": [*ours, "--out", str(folder / "o1")],
                "calibrate --no-report": [*ours, "--out", str(folder / "o2"), "--no-report"],
                "plain OpenCV script": [sys.executable, str(ROOT / "bench" / "opencv_stereo.py"),
                                        lg, rg, "8", "11", "0.012"]}
        best: dict[str, tuple[float, dict[str, Any], int]] = {}
        walls: dict[str, list[float]] = {k: [] for k in cmds}
        for _ in range(max(1, args.repeat)):
            for name, cmd in cmds.items():
                r = run(cmd)
                walls[name].append(r[0])
                if name not in best or r[0] < best[name][0]:
                    best[name] = r
    cv_wall = best["plain OpenCV script"][0]
    print(f"\n{args.pairs} real stereo pairs 640x480 (test/data/real/stereo_usb_640x480), "
          f"fastest of {args.repeat} whole processes each")
    keys = ["L fx", "L fy", "L cx", "L cy", "R fx", "R fy", "R cx", "R cy", "baseline_mm"]
    print(f"{'':24s}{'wall (s)':>10s}{'x OpenCV':>10s}{'CPU (s)':>9s}"
          + "".join(f"{k:>12s}" for k in keys)
          + "   (|diff| to the published result, px / mm)")
    for name, (wall, res, code) in best.items():
        err = errors(res)
        print(f"{name:24s}{wall:10.2f}{wall / cv_wall:10.2f}{res['_cpu_s']:9.2f}"
              + "".join(f"{err[k]:12.3f}" for k in keys)
              + ("   exit 2: refused by the gate" if code == 2 else ""))
    rep, norep = best["calibrate (report)"][0], best["calibrate --no-report"][0]
    t = best["calibrate --no-report"][1]["timing_s"]
    print(f"report cost: {rep - norep:+.2f} s (whole processes; target <= 0.25 s)")
    print(f"calibrate --no-report split: detect {t['detect']:.2f} s, solve {t['solve']:.2f} s, "
          f"total {t['total']:.2f} s in-process (+{norep - t['total']:.2f} s interpreter start "
          f"and imports); views used {best['calibrate --no-report'][1].get('views_used')}, "
          f"OpenCV pairs {best['plain OpenCV script'][1]['pairs']}")
    print("walls: " + "; ".join(f"{k} " + ", ".join(f"{w:.2f}" for w in v)
                                for k, v in walls.items()))
    print(f"targets (issue 16): --no-report <= 1.0x OpenCV: {norep / cv_wall:.2f}x -> "
          f"{'met' if norep <= cv_wall else 'NOT met'}; with the report <= 1.5x: "
          f"{rep / cv_wall:.2f}x -> {'met' if rep <= 1.5 * cv_wall else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
