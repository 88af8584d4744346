"""A bag where the board is out of view half of the time, as in a user's recording.

Run: ``.venv/bin/python bench/bench_board_absent.py [--absent-s 2] [--repeat 3] [--code DIR ...]``

bench_offline.py's 20 s, 30 Hz, 640 x 480 bench bag has the board in view in every frame.
A user's recording has stretches without it (walking to the rig, turning the board over).
This bench copies that bag with the board taken out of both images in alternate
``--absent-s`` stretches (from ``--absent-s`` on): the board's area (the truth corners'
bounding box, grown by 2 squares) is replaced by a strong blur of the frame, so the
frames keep their texture, noise and differences, and only the board is gone. Cached
beside the bench bag. Then, interleaved in one run, the fastest of ``--repeat`` whole
processes of ``calib-ros calibrate --bag BAG --json --no-progress --board chessboard ...``
(default options, report on, on the bag's files without truth.yaml, as bench_offline runs
it) on the original and on the copy, with this checkout and each ``--code DIR`` (another
checkout, e.g. ``git archive BASE | tar -x -C DIR``: before/after on the same load).

Printed per bag and code: wall and CPU time (user + system of the process tree), times
real time, pairs examined and with the board, views used, and the errors against the
truth (sum of the intrinsics' absolute errors, px; baseline, mm; rotation, deg). Not a test.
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

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_offline import (  # noqa: E402
    bag_path,
    ours_metrics,
    read_truth_board,
    user_bag,
)

from calib_ros.io.bag_reader import RawMessage, decode_image, iter_raw  # noqa: E402
from calib_ros.io.bag_writer import write_messages_bag  # noqa: E402
from calib_ros.io.truth import read_truth  # noqa: E402


def blur_board(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """``image`` with the board's area (corners ``uv``' box grown by 2 squares) blurred away."""
    # 2 squares: twice the median distance of consecutive corners (a row's)
    grow = 2.0 * float(np.median(np.linalg.norm(np.diff(uv, axis=0), axis=1)))
    lo = np.floor(uv.min(axis=0) - grow).astype(int).clip(0)
    hi = np.ceil(uv.max(axis=0) + grow).astype(int)
    out = image.copy()
    blur = cv2.GaussianBlur(image, (0, 0), 25)
    out[lo[1]:hi[1], lo[0]:hi[0]] = blur[lo[1]:hi[1], lo[0]:hi[0]]
    return out


def absent_copy(bag: Path, absent_s: float) -> Path:
    """``bag`` with the board blurred away in [S, 2S), [3S, 4S), ... (cached)."""
    out = bag.parent / f"{bag.name}_absent{absent_s:g}"
    if (out / "metadata.yaml").exists() and (out / "truth.yaml").exists():
        return out
    truth = read_truth(bag)
    corners: dict[tuple[str, int], np.ndarray] = {}
    for f in truth.frames:
        corners[("left", f.stamp_ns)] = f.left.uv
        corners[("right", f.right_stamp_ns)] = f.right.uv
    t0 = truth.frames[0].stamp_ns
    print(f"writing {out.name} (board out of view in alternate {absent_s:g} s) ...",
          file=sys.stderr)

    def messages() -> Any:
        for raw in iter_raw(bag):
            img = decode_image(raw.data, raw.msgtype)
            side = "left" if "left" in raw.topic else "right"
            phase = int((img.stamp_ns - t0) / (absent_s * 1e9))
            uv = corners.get((side, img.stamp_ns))
            if phase % 2 == 0 or uv is None or len(uv) == 0 or img.encoding != "mono8":
                yield raw
                continue
            a = img.array
            n = a.size
            if raw.data[-n:] != a.tobytes():
                raise SystemExit("the image data is not the CDR's tail; cannot patch it")
            yield RawMessage(raw.topic, raw.msgtype, raw.log_time_ns,
                             raw.data[:-n] + blur_board(a, uv).tobytes())

    write_messages_bag(out, messages(), overwrite=True,
                       extra_files={"truth.yaml": (bag / "truth.yaml").read_bytes()})
    return out


def run(bag: Path, code: Path) -> dict[str, Any]:
    """One whole ``calibrate`` process of ``code`` on ``bag``: its JSON, wall and CPU."""
    board = read_truth_board(bag)
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "calib_ros", "calibrate", "--bag",
               str(user_bag(bag, Path(tmp))), "--out", str(Path(tmp) / "out"), "--json",
               "--no-progress", "--board", str(board["type"]), "--cols", str(board["cols"]),
               "--rows", str(board["rows"]), "--square", str(board["square"])]
        env = dict(os.environ, PYTHONPATH=str(code), PYTHONPYCACHEPREFIX=str(Path(tmp) / "pyc"))
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=code, env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.DEVNULL)
        out = proc.stdout.read() if proc.stdout is not None else b""
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
    code_rc = os.waitstatus_to_exitcode(status)
    if code_rc not in (0, 2):
        raise SystemExit(f"calibrate ({code}) exited {code_rc} on {bag}")
    res: dict[str, Any] = json.loads(out)
    # (ours_metrics reads the memory keys too: the largest process's peak, from wait4; the
    # tree's sum is not sampled here)
    res.update(_wall_s=wall, _cpu_s=usage.ru_utime + usage.ru_stime,
               _maxrss_mb=usage.ru_maxrss / 1024, _tree_rss_mb=float("nan"))
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--absent-s", type=float, default=2.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--code", type=Path, action="append", default=[], metavar="DIR")
    args = ap.parse_args()
    bench_args = argparse.Namespace(duration=20.0, rate=30.0, seed=0, resolution="640x480",
                                    render_seconds=20.0)
    bag = bag_path(bench_args)
    bags = [bag, absent_copy(bag, args.absent_s)]
    codes = [ROOT, *[c.resolve() for c in args.code]]
    for code in codes:
        if not (code / "calib_ros" / "__init__.py").is_file():
            raise SystemExit(f"--code {code}: no calib_ros package there")
    truth = read_truth(bag)
    for b in bags:  # untimed first runs (page cache, bytecode)
        for c in codes:
            run(b, c)
    best: dict[tuple[Path, Path], dict[str, Any]] = {}
    for _ in range(args.repeat):
        for b in bags:
            for c in codes:
                r = run(b, c)
                if (b, c) not in best or r["_wall_s"] < best[(b, c)]["_wall_s"]:
                    best[(b, c)] = r
    print(f"\ncalibrate --bag, whole processes (report on), fastest of {args.repeat}; 20 s bag; "
          f"the copy has the board out of view in alternate {args.absent_s:g} s")
    print(f"{'bag':<34} {'code':<22} {'wall s':>7} {'CPU s':>6} {'x real':>7} {'examined':>8} "
          f"{'found':>6} {'used':>5} {'intr px':>8} {'base mm':>8} {'rot deg':>8}")
    for b in bags:
        for c in codes:
            r = best[(b, c)]
            m = ours_metrics(r, truth, 20.0)
            name = "this checkout" if c == ROOT else c.name
            print(f"{b.name:<34} {name:<22} {r['_wall_s']:7.2f} {r['_cpu_s']:6.2f} "
                  f"{m['rtf']:7.1f} {m['examined']:8.0f} {m['found']:6.0f} {m['used']:5.0f} "
                  f"{m['intrinsics_sum']:8.3f} {m['baseline_mm']:8.4f} {m['rotation_deg']:8.4f}")
    for c in codes[1:]:
        for b in bags:
            print(f"{b.name}: this checkout / {c.name} wall "
                  f"{best[(b, ROOT)]['_wall_s'] / best[(b, c)]['_wall_s']:.2f}x, CPU "
                  f"{best[(b, ROOT)]['_cpu_s'] / best[(b, c)]['_cpu_s']:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
