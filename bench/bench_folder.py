"""A small job as a user runs it: a folder of 13 real stereo pairs against a plain OpenCV script.

Run: ``.venv/bin/python bench/bench_folder.py [--pairs 13] [--repeat 3] [--code DIR ...]``

On the first ``--pairs`` pairs of the in-repo real set ``test/data/real/stereo_usb_640x480``
(640 x 480 JPEG, chessboard 8 x 11 inner corners, 12 mm), each a whole process, wall clock
from spawn to exit and CPU time (user + system, ``os.wait4``), the fastest of ``--repeat``
runs of each, interleaved in one run:

1. ``calib-ros calibrate --left-images 'L/*.jpg' --right-images 'R/*.jpg' --board chessboard
   --cols 8 --rows 11 --square 0.012 --out TMP --json`` (default options: report on);
2. the same with ``--no-report`` (and with ``--no-report --no-cross-validation``: what the
   default out-of-sample figures cost);
3. ``bench/opencv_stereo.py``: findChessboardCorners + cornerSubPix (11, 11) +
   calibrateCamera x2 + stereoCalibrate on the same files.

Every command runs once untimed first, and all run with Python's bytecode cache on (in a
temporary ``PYTHONPYCACHEPREFIX``, whatever ``PYTHONDONTWRITEBYTECODE`` says): an installed
package has its ``.pyc`` files, and compiling calib_ros's sources on every start would be
timed otherwise. ``--code DIR`` (repeatable): also time 1 and 2 with the calib_ros of
another checkout (e.g. ``git archive BASE | tar -x -C DIR``), run from DIR, in the same
interleaved run: before/after ratios on the same load.

Printed: the times, ours/OpenCV ratios of wall and CPU time (targets of issue 16: wall
<= 1.0 without the report, <= 1.5 with it), the report's cost, calibrate's own split (its
start-up before the first frame is the wall time minus its in-process total; it is also
timed alone, as ``python -c "import calib_ros.cli.main, calib_ros.cli.calibrate"`` beside
``python -c "import numpy, cv2"``, the script's own start, and with ``scipy.optimize``,
which the solver imports while the images are detected, and ``scipy.sparse.linalg``, the
part of it that ``least_squares`` itself needs), and both
results against the published calibration of the set (all 29 complete pairs,
test/data/real/.../PROVENANCE.txt): fx, fy, cx, cy per camera and the baseline. A
quality-gate refusal (exit 2) still carries its result and is reported as such. Not a test.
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


def run(cmd: list[str], cwd: Path, env: dict[str, str]) -> tuple[float, dict[str, Any], int]:
    """Wall time, the JSON printed and the exit code of one whole process; its CPU time
    (user + system, ``os.wait4``) is stored in the JSON as ``_cpu_s``."""
    t0 = time.perf_counter()
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=out, stderr=err)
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
    p.add_argument("--code", type=Path, action="append", default=[], metavar="DIR",
                   help="another checkout whose calib_ros is timed too (run from DIR)")
    args = p.parse_args()
    if not IMAGES.is_dir():
        raise SystemExit(f"{IMAGES} missing: mkdir -p test/data/real && cp -r "
                         "/work/shared/real/stereo_usb_640x480 test/data/real/")
    for code in args.code:
        if not (code / "calib_ros" / "__main__.py").is_file():
            raise SystemExit(f"--code {code}: no calib_ros package there")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
        env["PYTHONPYCACHEPREFIX"] = str(folder / "pycache")
        for side, prefix in (("L", "leftPic"), ("R", "rightPic")):
            (folder / side).mkdir()
            for i in range(1, args.pairs + 1):
                (folder / side / f"{prefix}{i:02d}.jpg").symlink_to(IMAGES / f"{prefix}{i:02d}.jpg")
        lg, rg = str(folder / "L" / "*.jpg"), str(folder / "R" / "*.jpg")
        ours = [sys.executable, "-m", "calib_ros", "calibrate", "--left-images", lg,
                "--right-images", rg, "--board", "chessboard", "--cols", "8", "--rows", "11",
                "--square", "0.012", "--json"]
        cmds: dict[str, tuple[list[str], Path]] = {}
        for k, (label, root) in enumerate([("", ROOT)] + [(f" [{c}]", c.resolve())
                                                          for c in args.code]):
            cmds[f"calibrate (report){label}"] = ([*ours, "--out", str(folder / f"o{k}")], root)
            cmds[f"calibrate --no-report{label}"] = (
                [*ours, "--out", str(folder / f"n{k}"), "--no-report"], root)
            if not k:  # what the default cross-validation costs (this checkout only)
                cmds["calibrate --no-report --no-cross-validation"] = (
                    [*ours, "--out", str(folder / "c"), "--no-report", "--no-cross-validation"],
                    root)
        cmds["plain OpenCV script"] = ([sys.executable, str(ROOT / "bench" / "opencv_stereo.py"),
                                        lg, rg, "8", "11", "0.012"], ROOT)
        # Start-up alone, as whole processes: what calibrate imports before its first frame
        # (the verb's module, as ``calib-ros calibrate`` loads it), and the script's imports.
        startup = "import calib_ros.cli.main, calib_ros.cli.calibrate; print('{}')"
        for k, root in enumerate([ROOT] + [c.resolve() for c in args.code]):
            label = "" if not k else f" [{args.code[k - 1]}]"
            cmds[f"start-up: calibrate's imports{label}"] = ([sys.executable, "-c", startup],
                                                              root)
        for mods in ("numpy, cv2", "numpy, cv2, scipy.sparse.linalg",
                     "numpy, cv2, scipy.optimize"):
            # scipy.optimize: what the solver imports (while the images are detected);
            # scipy.sparse.linalg: the part of it least_squares itself uses
            cmds[f"start-up: import {mods}"] = ([sys.executable, "-c",
                                                  f"import {mods}; print('{{}}')"], ROOT)
        for cmd, cwd in cmds.values():  # untimed: fills the bytecode and file caches
            run(cmd, cwd, env)
        best: dict[str, tuple[float, dict[str, Any], int]] = {}
        walls: dict[str, list[float]] = {k: [] for k in cmds}
        cpus: dict[str, list[float]] = {k: [] for k in cmds}
        for _ in range(max(1, args.repeat)):
            for name, (cmd, cwd) in cmds.items():
                r = run(cmd, cwd, env)
                walls[name].append(r[0])
                cpus[name].append(r[1]["_cpu_s"])
                if name not in best or r[0] < best[name][0]:
                    best[name] = r
    print_results(args, best, walls, cpus)
    return 0


def print_results(args: argparse.Namespace, best: dict[str, tuple[float, dict[str, Any], int]],
                  walls: dict[str, list[float]], cpus: dict[str, list[float]]) -> None:
    """Print the table, the start-up, the splits and the verdicts of one run."""
    cv_wall = best["plain OpenCV script"][0]
    cv_cpu = min(cpus["plain OpenCV script"])
    print(f"\n{args.pairs} real stereo pairs 640x480 (test/data/real/stereo_usb_640x480), "
          f"fastest of {args.repeat} whole processes each (CPU: the least of the runs)")
    keys = ["L fx", "L fy", "L cx", "L cy", "R fx", "R fy", "R cx", "R cy", "baseline_mm"]
    width = max(24, *(len(k) + 2 for k in best))
    print(f"{'':{width}s}{'wall (s)':>10s}{'x OpenCV':>10s}{'CPU (s)':>9s}{'x OpenCV':>10s}"
          + "".join(f"{k:>12s}" for k in keys)
          + "   (|diff| to the published result, px / mm)")
    for name, (wall, res, code) in best.items():
        if name.startswith("start-up"):
            continue
        err = errors(res)
        cpu = min(cpus[name])
        print(f"{name:{width}s}{wall:10.2f}{wall / cv_wall:10.2f}{cpu:9.2f}{cpu / cv_cpu:10.2f}"
              + "".join(f"{err[k]:12.3f}" for k in keys)
              + ("   exit 2: refused by the gate" if code == 2 else ""))
    print("walls: " + "; ".join(f"{k} " + ", ".join(f"{w:.2f}" for w in v)
                                for k, v in walls.items() if not k.startswith("start-up")))
    print("start-up, whole processes `python -c` (wall / CPU, s): " + "; ".join(
        f"{k.removeprefix('start-up: ')} {best[k][0]:.3f} / {min(cpus[k]):.3f}"
        for k in best if k.startswith("start-up")))
    for k, label in enumerate([""] + [f" [{c}]" for c in args.code]):
        rep, norep = best[f"calibrate (report){label}"][0], best[f"calibrate --no-report{label}"][0]
        t = best[f"calibrate --no-report{label}"][1]["timing_s"]
        split = ", ".join(f"{n} {v:.2f} s" for n, v in t.items() if n != "total")
        print(f"{'this checkout' if not k else label.strip()}: report cost {rep - norep:+.2f} s "
              f"(whole processes; target <= 0.25 s); --no-report split: {split}, total "
              f"{t['total']:.2f} s in-process (+{norep - t['total']:.2f} s start-up: "
              f"interpreter and imports before the first frame); views used "
              f"{best[f'calibrate --no-report{label}'][1].get('views_used')}, OpenCV pairs "
              f"{best['plain OpenCV script'][1]['pairs']}")
        print(f"  targets (issue 16): --no-report <= 1.0x OpenCV: {norep / cv_wall:.2f}x -> "
              f"{'met' if norep <= cv_wall else 'NOT met'}; with the report <= 1.5x: "
              f"{rep / cv_wall:.2f}x -> {'met' if rep <= 1.5 * cv_wall else 'NOT met'}")


if __name__ == "__main__":
    sys.exit(main())
