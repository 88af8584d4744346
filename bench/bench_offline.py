"""End-to-end offline calibration of a long 30 Hz bag against a plain detect-every-frame baseline.

Run: ``.venv/bin/python bench/bench_offline.py [--duration 20] [--resolution 640x480]
[--rate 30] [--workers N] [--seed 0] [--baseline-max-views 0] [--baseline-window 11]
[--small-solve 60] [--no-skip-run] [--repeat 1] [--render-seconds 20]``, or
``... --durations 20 60 180 [--resolution 1280x720]`` for the cost per second of recording.

Renders (or reuses: cached outside the repository in ``~/.cache/calib_ros_bench``, or
``$CALIB_ROS_BENCH_CACHE``, by its arguments) a stereo chessboard bag with ``calib-ros synth
calibration --sequence good`` (smooth motion across the view, mono8, 640 x 480 with synth's
default rig or 1280 x 720 with ``bench/rig_1280x720.yaml``, ``duration * rate`` frames).
A bag longer than ``--render-seconds`` is that render repeated with every header stamp and
log time shifted by one period per copy (the cheap way to a long recording; calibrate
cannot tell). Then in one run:

1. ``calib-ros calibrate --bag BAG --out TMP --json --no-progress --board chessboard
   --cols 9 --rows 6 --square 0.03 [--workers N]`` as a user runs it (report on), and the
   same with ``--no-report`` (the report's cost is the difference): a
   subprocess on the bag's files without truth.yaml (symlinks; calibrate would otherwise
   parse the multi-MB truth.yaml for the board, and again for --compare-truth: the time
   is printed), wall clock from spawn to exit (interpreter start and imports included),
   the JSON's own timing split, its result's errors against truth.yaml computed here
   (exit code 2, a quality-gate refusal, still carries the result and is reported as
   such), and its memory: peak RSS of the largest single process of
   its tree (``os.wait4`` rusage; the detection workers are reaped by it and count) and
   the peak sum over the tree, sampled from /proc every 20 ms.
2. Optionally (``--no-skip-run``) the same with ``--no-skip`` (the detector on every
   frame), to show what skipping near-identical frames costs in accuracy.
3. The plain baseline, in this process, single-threaded Python as most scripts are:
   ``read_stereo`` of every frame, ``cv2.findChessboardCorners`` (default flags) +
   ``cornerSubPix`` (11, 11) (OpenCV's tutorial recipe) on every image of both
   cameras, then ``cv2.calibrateCamera`` x 2 + ``cv2.stereoCalibrate``
   (``CALIB_USE_INTRINSIC_GUESS``, k3 fixed, explicit criteria) on all pairs found in
   both images, or on at most ``--baseline-max-views`` evenly spaced ones (0 = all;
   all 576 pairs of the default bag take OpenCV's solver ~100 s: slow, not unbearable).
   The same detections are also solved on ``--small-solve`` (60) evenly spaced pairs, a
   second baseline column that costs little. OpenCV's corner order is fixed against the
   truth (a relabelling only, see ``bench_calibration.py``).

Printed: recorded duration / processing time (the real-time factor) of each, stereo
frames read (calibrate skips ahead between the pairs it examines: it never decompresses
most frames), pairs run through the detector, |error| against truth (fx, fy, cx, cy per
camera, baseline, rotation), RMS and epipolar error, views used, times split, memory, and
ours/baseline ratios. The bag is read from the page
cache by both (it was just written or read). Not a test.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_calibration import (  # noqa: E402
    TUTORIAL_SUBPIX,
    Detected,
    Solution,
    epipolar_ros,
    label_by_truth,
    solve_cv,
)

from calib_ros.core.observations import Detection  # noqa: E402
from calib_ros.core.rotation import rotation_angle  # noqa: E402
from calib_ros.io.bags import (  # noqa: E402
    RawMessage,
    iter_raw,
    open_bag,
    read_stereo,
    write_messages_bag,
)
from calib_ros.io.images import to_gray8  # noqa: E402
from calib_ros.io.truth import Truth, read_truth  # noqa: E402

#: Rendered bags are cached outside the repository (they are 200 MB per 20 s at 640x480).
DATA = Path(os.environ.get("CALIB_ROS_BENCH_CACHE", "~/.cache/calib_ros_bench")).expanduser()
CAMERA_KEYS = ("fx", "fy", "cx", "cy")
#: Rig of the 1280x720 bags (a rig no sample uses); 640x480 is synth's default rig.
RIGS = {"640x480": None, "1280x720": ROOT / "bench" / "rig_1280x720.yaml"}


def _rendered(args: argparse.Namespace, seconds: float) -> Path:
    """A bag rendered by ``synth calibration`` (cached by its arguments)."""
    frames = round(seconds * args.rate)
    res = "" if args.resolution == "640x480" else f"{args.resolution}_"
    out = DATA / f"offline_{res}d{seconds:g}_r{args.rate:g}_s{args.seed}"
    if (out / "truth.yaml").exists() and (out / "metadata.yaml").exists():
        return out
    DATA.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "calib_ros", "synth", "calibration", "--out", str(out),
           "--frames", str(frames), "--rate", str(args.rate), "--seed", str(args.seed),
           "--board", "chessboard", "--sequence", "good", "--force", "--no-progress"]
    if RIGS[args.resolution] is not None:
        cmd += ["--config", str(RIGS[args.resolution])]
    print(f"rendering {out.name} ({frames} stereo frames) ...", file=sys.stderr)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    print(f"  rendered in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return out


def _shift_stamp(cdr: bytes, shift_ns: int) -> bytes:
    """A sensor_msgs/Image CDR message with its header stamp moved by ``shift_ns``.

    The stamp is the message's first field (int32 sec, uint32 nanosec, little-endian
    after the 4-byte encapsulation header); nothing else changes.
    """
    if cdr[:2] != b"\x00\x01":
        raise SystemExit("only little-endian CDR bags can be concatenated")
    sec, nsec = struct.unpack_from("<iI", cdr, 4)
    total = sec * 1_000_000_000 + nsec + shift_ns
    return cdr[:4] + struct.pack("<iI", total // 1_000_000_000, total % 1_000_000_000) + cdr[12:]


def bag_path(args: argparse.Namespace, duration: float | None = None) -> Path:
    """The bench bag of ``duration`` seconds (default ``args.duration``), cached.

    Up to ``--render-seconds`` it is rendered; longer bags are that render repeated with
    every stamp shifted by a whole period per copy (header stamps and log times): the
    documented cheap way to a long recording. Their truth.yaml is the render's (the rig
    and the board; its per-frame corners are those of the first period).
    """
    duration = args.duration if duration is None else duration
    if duration <= args.render_seconds:
        return _rendered(args, duration)
    base = _rendered(args, args.render_seconds)
    copies = math.ceil(duration / args.render_seconds - 1e-9)
    out = base.parent / f"{base.name}_x{copies}"
    if (out / "truth.yaml").exists() and (out / "metadata.yaml").exists():
        return out
    period_ns = round(args.render_seconds * 1e9)
    print(f"concatenating {copies} copies of {base.name} -> {out.name} ...", file=sys.stderr)

    def messages() -> Any:
        for k in range(copies):
            for m in iter_raw(base):
                yield RawMessage(m.topic, m.msgtype, m.log_time_ns + k * period_ns,
                                 _shift_stamp(m.data, k * period_ns))

    write_messages_bag(out, messages(), overwrite=True,
                       extra_files={"truth.yaml": (base / "truth.yaml").read_bytes()})
    return out


# ----------------------------------------------------------------------------- memory


def _tree_pids(pid: int) -> list[int]:
    """pid and all its descendants (Linux /proc children lists)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as fh:
                    todo += [int(c) for c in fh.read().split()]
        except OSError:
            continue
    return out


def _rss_kb(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


class TreeRssSampler(threading.Thread):
    """Peak of the summed RSS of a process tree, sampled every ``period_s``."""

    def __init__(self, pid: int, period_s: float = 0.02) -> None:
        super().__init__(daemon=True)
        self.pid, self.period_s, self.peak_kb = pid, period_s, 0
        self.done = threading.Event()

    def run(self) -> None:
        while not self.done.is_set():
            self.peak_kb = max(self.peak_kb, sum(_rss_kb(p) for p in _tree_pids(self.pid)))
            self.done.wait(self.period_s)


# ----------------------------------------------------------------------------- ours


def user_bag(bag: Path, tmp: Path) -> Path:
    """The bag as a user has it: the same files (symlinked) without truth.yaml."""
    out = tmp / bag.name
    out.mkdir()
    for f in bag.iterdir():
        if f.name != "truth.yaml":
            (out / f.name).symlink_to(f.resolve())
    return out


def run_calibrate(bag: Path, args: argparse.Namespace, *, no_skip: bool,
                  report: bool = True) -> dict[str, Any]:
    """``calib-ros calibrate --bag`` in a subprocess: JSON, wall time, memory."""
    with tempfile.TemporaryDirectory() as tmp:
        board = read_truth_board(bag)
        cmd = [sys.executable, "-m", "calib_ros", "calibrate", "--bag",
               str(user_bag(bag, Path(tmp))), "--out", str(Path(tmp) / "out"), "--json",
               "--no-progress", "--board", str(board["type"]), "--cols", str(board["cols"]),
               "--rows", str(board["rows"]), "--square", str(board["square"])]
        if not report:
            cmd.append("--no-report")
        if args.workers:
            cmd += ["--workers", str(args.workers)]
        if no_skip:
            cmd.append("--no-skip")
        stdout = Path(tmp) / "stdout.json"
        with stdout.open("wb") as out, open(Path(tmp) / "stderr.txt", "wb") as err:
            t0 = time.perf_counter()
            proc = subprocess.Popen(cmd, cwd=ROOT, stdout=out, stderr=err)
            sampler = TreeRssSampler(proc.pid)
            sampler.start()
            _, status, usage = os.wait4(proc.pid, 0)
            wall = time.perf_counter() - t0
            proc.returncode = os.waitstatus_to_exitcode(status)
            sampler.done.set()
            sampler.join()
        text = stdout.read_text()
        result = json.loads(text) if text.strip() else {}
        if proc.returncode not in (0, 2) or "stereo" not in result:
            raise SystemExit(f"calibrate exited {proc.returncode} (a short bag may hold too few "
                             f"usable views: try a longer --duration): "
                             f"{(Path(tmp) / 'stderr.txt').read_text()[-2000:]}")
    result["_wall_s"] = wall
    result["_maxrss_mb"] = usage.ru_maxrss / 1024
    result["_tree_rss_mb"] = sampler.peak_kb / 1024
    result["_cpu_s"] = usage.ru_utime + usage.ru_stime
    result["_exit"] = proc.returncode
    return result


def best_of(bag: Path, args: argparse.Namespace, *, no_skip: bool,
            report: bool = True) -> dict[str, Any]:
    """The fastest of ``args.repeat`` calibrate runs (results are deterministic)."""
    runs = [run_calibrate(bag, args, no_skip=no_skip, report=report)
            for _ in range(max(1, args.repeat))]
    walls = ", ".join(f"{r['_wall_s']:.1f}" for r in runs)
    best = min(runs, key=lambda r: r["_wall_s"])
    best["_walls"] = walls
    return best


_BOARDS: dict[Path, dict[str, Any]] = {}


def read_truth_board(bag: Path) -> dict[str, Any]:
    if bag not in _BOARDS:
        _BOARDS[bag] = read_truth(bag / "truth.yaml").board
    return _BOARDS[bag]


def ours_metrics(res: dict[str, Any], truth: Truth, duration_s: float) -> dict[str, float]:
    """Errors of calibrate's JSON result against the truth (computed here, as for OpenCV)."""
    m: dict[str, float] = {}
    for side, key, cam in (("L", "left", truth.left), ("R", "right", truth.right)):
        K = np.asarray(res[key]["K"], float).reshape(3, 3)
        for n, est, tv in (("fx", K[0, 0], cam.fx), ("fy", K[1, 1], cam.fy),
                           ("cx", K[0, 2], cam.cx), ("cy", K[1, 2], cam.cy)):
            m[f"{side} {n}"] = abs(float(est) - float(tv))
    m["intrinsics_sum"] = sum(m[f"{s} {n}"] for s in "LR" for n in CAMERA_KEYS)
    R = np.asarray(res["stereo"]["R"], float).reshape(3, 3)
    T = np.asarray(res["stereo"]["T"], float)
    m["baseline_mm"] = 1000 * abs(float(np.linalg.norm(T)) - truth.baseline)
    m["rotation_deg"] = float(np.degrees(rotation_angle(R @ truth.R.T)))
    m["rms_px"] = res["stereo"]["rms_px"]
    m["epipolar_px"] = res["stereo"]["epipolar_px"]
    st = res["stats"]
    m["frames"] = st.get("frames", 0) / 2
    m["examined"] = st.get("detected", 0)
    m["found"] = st.get("boards_found", 0)
    m["used"] = res["views_used"]
    m["time_s"] = res["_wall_s"]
    m["rtf"] = duration_s / res["_wall_s"]
    m["maxrss_mb"] = res["_maxrss_mb"]
    m["tree_rss_mb"] = res["_tree_rss_mb"]
    m["cpu_s"] = res["_cpu_s"]
    return m


# ----------------------------------------------------------------------------- baseline


def detect_baseline(bag: Path, truth: Truth, half_window: int,
                    period_ns: int | None = None) -> tuple[list, dict[str, float]]:
    """read_stereo + findChessboardCorners/cornerSubPix on every image of both cameras.

    ``period_ns``: the stamp shift between the copies of a concatenated bag (the truth's
    corners are those of the first copy)."""
    target = truth.target()
    pattern = target.faces[0].pattern
    size = truth.left.image_size
    pat = (pattern.cols, pattern.rows)
    win = (half_window, half_window)
    true_uv = {f.stamp_ns: ({int(i): uv for i, uv in zip(f.left.ids, f.left.uv, strict=True)},
                            {int(i): uv for i, uv in zip(f.right.ids, f.right.uv, strict=True)})
               for f in truth.frames}  # built before the clock starts
    t0 = time.perf_counter()
    t_read = 0.0
    raw: list[tuple[int, Any, Any]] = []
    tr = time.perf_counter()
    for fr in read_stereo(bag):
        left = to_gray8(fr.left.array, fr.left.encoding)
        right = to_gray8(fr.right.array, fr.right.encoding)
        t_read += time.perf_counter() - tr
        found = []
        for gray in (left, right):
            ok, corners = cv2.findChessboardCorners(gray, pat)  # default flags
            if ok and corners is not None:
                corners = cv2.cornerSubPix(gray, corners, win, (-1, -1), TUTORIAL_SUBPIX)
                found.append(np.asarray(corners, float).reshape(-1, 2))
            else:
                found.append(None)
        raw.append((fr.stamp_ns, found[0], found[1]))
        tr = time.perf_counter()
    t_detect = time.perf_counter() - t0
    # Corner order against the truth: a relabelling, not timed (see bench_calibration.py).
    first = min(true_uv)
    pairs = []
    for stamp, cl, cr in raw:
        if cl is None or cr is None:
            continue
        if stamp not in true_uv and period_ns:
            stamp = first + (stamp - first) % period_ns
        dets = [Detection(label_by_truth(pattern, c, true_uv[stamp][k])[0], np.arange(len(c)),
                          size, stamp_ns=stamp) for k, c in enumerate((cl, cr))]
        pairs.append((dets[0], dets[1]))
    return pairs, {"frames": len(raw), "examined": len(raw), "found": len(pairs),
                   "read_s": t_read, "detect_s": t_detect - t_read, "read_detect_s": t_detect}


def solve_baseline(pairs: list, truth: Truth, max_views: int,
                   timing: dict[str, float]) -> tuple[dict[str, float], str]:
    """calibrateCamera x 2 + stereoCalibrate on all (or max_views evenly spaced) pairs."""
    target = truth.target()
    size = truth.left.image_size
    note = f"all {len(pairs)} found pairs"
    if max_views and len(pairs) > max_views:
        idx = np.unique(np.linspace(0, len(pairs) - 1, max_views).round().astype(int))
        note = f"{len(idx)} evenly spaced of {len(pairs)} found pairs"
        pairs = [pairs[i] for i in idx]
    sol: Solution = solve_cv(pairs, target, size)
    det = Detected(pairs, timing["read_detect_s"], 0, 0, float("nan"), 0)
    m: dict[str, float] = dict(timing)
    for side, K, cam in (("L", sol.K1, truth.left), ("R", sol.K2, truth.right)):
        for n, est, tv in (("fx", K[0, 0], cam.fx), ("fy", K[1, 1], cam.fy),
                           ("cx", K[0, 2], cam.cx), ("cy", K[1, 2], cam.cy)):
            m[f"{side} {n}"] = abs(float(est) - float(tv))
    m["intrinsics_sum"] = sum(m[f"{s} {n}"] for s in "LR" for n in CAMERA_KEYS)
    m["baseline_mm"] = 1000 * abs(float(np.linalg.norm(sol.T)) - truth.baseline)
    m["rotation_deg"] = float(np.degrees(rotation_angle(sol.R @ truth.R.T)))
    m["rms_px"] = sol.rms_px
    m["epipolar_px"] = epipolar_ros(sol, det.pairs, size)
    m["used"] = len(pairs)
    m["solve_s"] = sol.time_s
    m["time_s"] = timing["read_detect_s"] + sol.time_s
    return m, note


# ----------------------------------------------------------------------------- report

ROWS = [("time_s", "processing time (s)", 2), ("rtf", "real-time factor (x)", 1),
        ("frames", "stereo frames read", 0), ("examined", "pairs run through the detector", 0),
        ("found", "pairs with the board in both", 0), ("used", "views used by the solve", 0)] + [
    (f"{s} {n}", f"|err| {n} {'left' if s == 'L' else 'right'} (px)", 3)
    for s in ("L", "R") for n in CAMERA_KEYS] + [
    ("intrinsics_sum", "sum of the 8 |err| (px)", 3), ("baseline_mm", "|err| baseline (mm)", 4),
    ("rotation_deg", "err rotation (deg)", 4), ("rms_px", "RMS reprojection (px)", 3),
    ("epipolar_px", "epipolar error (px)", 4)]


def print_report(cols: list[tuple[str, dict[str, float]]], duration_s: float, bag: Path,
                 extra: list[str], resolution: str = "640x480") -> None:
    base = cols[-1][1]
    w = 20
    print(f"\nbag {bag.name}: {duration_s:.2f} s recorded, "
          f"{cols[-1][1]['frames']:.0f} stereo frames {resolution}")
    print(f"{'':32s}" + "".join(f"{h:>{w}s}" for h, _ in cols) + f"{'ours/baseline':>15s}")
    for key, label, prec in ROWS:
        cells = [f"{m[key]:.{prec}f}" if key in m else "-" for _, m in cols]
        a, b = cols[0][1].get(key), base.get(key)
        ratio = f"{a / b:.2f}" if a is not None and b else "-"
        print(f"{label:32s}" + "".join(f"{c:>{w}s}" for c in cells) + f"{ratio:>15s}")
    for line in extra:
        print(line)


def scaling(args: argparse.Namespace) -> int:
    """``--durations``: calibrate (report on) on bags of each duration; cost per second."""
    rows = []
    for d in args.durations:
        bag = bag_path(args, d)
        truth = read_truth(bag / "truth.yaml")
        dur = open_bag(bag).duration_ns / 1e9
        print(f"calib-ros calibrate --bag {bag.name} ...", file=sys.stderr)
        res = best_of(bag, args, no_skip=False)
        m = ours_metrics(res, truth, dur)
        rows.append((bag.name, dur, m, res))
    print(f"\ncalibrate --bag as a user runs it (report on), {args.resolution}, fastest of "
          f"{max(1, args.repeat)}")
    print(f"{'bag':34s}{'recorded s':>11s}{'wall s':>8s}{'s per s':>9s}{'x real time':>12s}"
          f"{'CPU s':>7s}{'read':>6s}{'detected':>9s}{'used':>6s}{'intr sum px':>12s}"
          f"{'base mm':>9s}{'rot deg':>9s}")
    for name, dur, m, _res in rows:
        print(f"{name:34s}{dur:11.1f}{m['time_s']:8.2f}{m['time_s'] / dur:9.4f}{m['rtf']:12.1f}"
              f"{m['cpu_s']:7.1f}{m['frames']:6.0f}{m['examined']:9.0f}{m['used']:6.0f}"
              f"{m['intrinsics_sum']:12.3f}{m['baseline_mm']:9.4f}{m['rotation_deg']:9.4f}")
    for name, _, _, res in rows:
        t = res["timing_s"]
        print(f"{name}: detect {t['detect']:.2f} s, solve {t['solve']:.2f} s, write "
              f"{t['write']:.2f} s, start-up {res['_wall_s'] - t['total']:.2f} s; walls "
              f"{res['_walls']} s")
    targets = {"640x480": {20: 20, 180: 60}, "1280x720": {60: 20}}[args.resolution]
    for name, dur, m, _ in rows:
        want = targets.get(round(dur / 10) * 10)
        if want:
            print(f"target (issue 16) {name}: >= {want}x real time: {m['rtf']:.1f}x -> "
                  f"{'met' if m['rtf'] >= want else 'NOT met'}")
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=20.0, help="recorded seconds")
    p.add_argument("--durations", type=float, nargs="+",
                   help="instead: calibrate (report on) on bags of these durations and print "
                   "the cost per second of recording (no baseline)")
    p.add_argument("--render-seconds", type=float, default=20.0,
                   help="longer bags repeat a render of this many seconds with shifted stamps")
    p.add_argument("--resolution", choices=sorted(RIGS), default="640x480")
    p.add_argument("--rate", type=float, default=30.0, help="frame rate, Hz")
    p.add_argument("--workers", type=int, help="calibrate --workers (default: all cores)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--baseline-max-views", type=int, default=0,
                   help="solve the baseline on at most N evenly spaced found pairs (0 = all)")
    p.add_argument("--baseline-window", type=int, default=11,
                   help="baseline cornerSubPix half-window (default 11, the customary one)")
    p.add_argument("--small-solve", type=int, default=60,
                   help="also solve the baseline on N evenly spaced pairs (0: off)")
    p.add_argument("--no-skip-run", action="store_true",
                   help="also run calibrate --no-skip (detector on every frame)")
    p.add_argument("--repeat", type=int, default=1, help="run calibrate N times, report the "
                   "fastest (the machine is shared); the baseline runs once")
    args = p.parse_args()
    if args.durations:
        return scaling(args)
    bag = bag_path(args)
    info = open_bag(bag)
    duration_s = info.duration_ns / 1e9
    t0 = time.perf_counter()
    truth = read_truth(bag / "truth.yaml")
    t_truth = time.perf_counter() - t0

    print("calib-ros calibrate --bag ... (report on, then --no-report)", file=sys.stderr)
    res = best_of(bag, args, no_skip=False)
    res_nr = best_of(bag, args, no_skip=False, report=False)
    cols = [("calibrate --bag", ours_metrics(res, truth, duration_s)),
            ("--no-report", ours_metrics(res_nr, truth, duration_s))]
    t = res["timing_s"]
    extra = [f"calibrate's own split: detect (open, decode, detect, select) {t['detect']:.2f} s,"
             f" solve {t['solve']:.2f} s, write {t['write']:.2f} s, total {t['total']:.2f} s "
             f"in-process (+{res['_wall_s'] - t['total']:.2f} s interpreter start and imports);"
             f" CPU {res['_cpu_s']:.1f} s over the tree; wall of each run {res['_walls']} s",
             f"the report's cost: {res['_wall_s'] - res_nr['_wall_s']:+.2f} s wall (whole "
             f"processes: {res['_wall_s']:.2f} s vs {res_nr['_wall_s']:.2f} s with "
             f"--no-report; target <= 0.25 s), {res['_cpu_s'] - res_nr['_cpu_s']:+.2f} s CPU; "
             f"write step {t['write']:.2f} s vs {res_nr['timing_s']['write']:.2f} s; "
             f"--no-report walls {res_nr['_walls']} s",
             f"seconds of processing per second of bag: {res['_wall_s'] / duration_s:.4f} "
             f"(report on), {res_nr['_wall_s'] / duration_s:.4f} (--no-report)",
             f"calibrate memory: peak RSS {res['_maxrss_mb']:.0f} MB (largest process), "
             f"{res['_tree_rss_mb']:.0f} MB summed over its process tree (sampled)",
             "calibrate stats: " + ", ".join(f"{k} {v}" for k, v in res["stats"].items())]
    if res["_exit"] == 2:
        extra.append(f"calibrate exit code 2, its quality gate refused: {res.get('error')}")
    if args.no_skip_run:
        print("calib-ros calibrate --bag ... --no-skip", file=sys.stderr)
        res2 = best_of(bag, args, no_skip=True)
        cols.append(("calibrate --no-skip", ours_metrics(res2, truth, duration_s)))
        t2 = res2["timing_s"]
        st2 = res2["stats"]
        if st2.get("detected", 0) < st2.get("pairs", 0):
            extra.append(f"note: --no-skip still left {st2['pairs'] - st2['detected']} of "
                         f"{st2['pairs']} pairs undetected ("
                         + ", ".join(f"{k} {v}" for k, v in st2.items()
                                     if k.startswith("skipped_")) + ")")
        extra.append(f"--no-skip split: detect {t2['detect']:.2f} s, solve {t2['solve']:.2f} s;"
                     f" peak RSS {res2['_maxrss_mb']:.0f} MB, tree {res2['_tree_rss_mb']:.0f} MB")
    print("baseline: read_stereo + findChessboardCorners on every image + stereoCalibrate",
          file=sys.stderr)
    period = round(args.render_seconds * 1e9) if args.duration > args.render_seconds else None
    pairs, timing = detect_baseline(bag, truth, args.baseline_window, period)
    base, note = solve_baseline(pairs, truth, args.baseline_max_views, timing)
    base["rtf"] = duration_s / base["time_s"]
    cols.append(("plain OpenCV", base))
    extra.append(f"baseline: findChessboardCorners (default flags) + cornerSubPix "
                 f"({args.baseline_window}, {args.baseline_window}) on every image; split: "
                 f"read+decode {base['read_s']:.2f} s, detect {base['detect_s']:.2f} s, "
                 f"calibrateCamera x2 + stereoCalibrate {base['solve_s']:.2f} s on {note}")
    if args.small_solve and len(pairs) > args.small_solve:
        small, note2 = solve_baseline(pairs, truth, args.small_solve, timing)
        small["rtf"] = duration_s / small["time_s"]
        cols.insert(-1, (f"OpenCV {small['used']:.0f} views", small))
        extra.append(f"'OpenCV {small['used']:.0f} views': the same detections, solved on "
                     f"{note2} ({small['solve_s']:.2f} s)")
    extra.append(f"ours epipolar: the engine's own (Newton undistortion, inliers); baseline's: "
                 f"stereoRectify + undistortPoints (ROS way). OpenCV {cv2.__version__}, "
                 f"{cv2.getNumThreads()} threads; wall times on a shared 2-core machine")
    extra.append(f"calibrate ran on the bag's files without truth.yaml (as a user's bag), "
                 f"board given on the command line; parsing this truth.yaml takes "
                 f"{t_truth:.2f} s, which calibrate pays once when truth.yaml sits in the bag "
                 f"folder and once more with --compare-truth")
    rtf = cols[0][1]["rtf"]
    acc_ok = cols[0][1]["intrinsics_sum"] <= base["intrinsics_sum"]
    extra.append(f"target (issue 16): >= 20x real time end to end, report on: {rtf:.1f}x -> "
                 f"{'met' if rtf >= 20 else 'NOT met'}; accuracy vs detecting every frame "
                 f"(intrinsics sum ours {cols[0][1]['intrinsics_sum']:.3f} px, baseline "
                 f"{base['intrinsics_sum']:.3f} px) -> "
                 f"{'met' if acc_ok else 'NOT met'}")
    print_report(cols, duration_s, bag, extra, args.resolution)
    return 0


if __name__ == "__main__":
    sys.exit(main())
