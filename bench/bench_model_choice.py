"""``--model auto`` on rendered lenses of known model and on real image folders.

Run: ``.venv/bin/python bench/bench_model_choice.py [--seeds 3] [--frames 20]
[--lenses pinhole,150,190] [--real DIR:GLOB:COLSxROWS:SQUARE ...]``

1. Rendered: for each lens (``pinhole``: the default rig, ~55 deg across; a number: the
   equidistant lens of that field, ``calib-ros synth calibration --lens equidistant
   --fov N``) and seed, a stereo bag of ``--frames`` stills is rendered to a temporary
   folder, its views are collected as ``calibrate --model auto`` does (the fisheye
   detector) and :func:`calib_ros.calibration.model_choice.choose_model` picks the model
   for the rig. Printed: the choice, its field and held-out figures, the right answer
   (the renderer's model) and the CPU time of the choice (``time.process_time``: the
   machine is shared, wall time is noise).
2. Real (``--real``, repeatable; default: the repository's normal-lens
   ``test/data/real/stereo_usb_640x480`` left images): the same on one camera's image
   folder, e.g. the fisheye sets of bench/bench_fisheye.py's docstring.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from calib_ros.calibration.api import SolveSettings, collect_bag, collect_images, detections_of
from calib_ros.calibration.model_choice import ModelChoice, choose_model
from calib_ros.cli.main import main as cli
from calib_ros.core.targets import chessboard

ROOT = Path(__file__).resolve().parent.parent
AUTO = SolveSettings(model="auto")


def _line(name: str, views: int, choice: ModelChoice, cpu_s: float, truth: str = "") -> str:
    held = ", ".join(f"{m} {v:.4f}" for m, v in choice.held_out_px.items()) or "-"
    mark = "" if not truth else (" (right)" if choice.model == truth else f" (WRONG: {truth})")
    # "deg across": twice the larger angle of the image's left/right edge rays to the axis
    return (f"  {name}: {views} views -> {choice.model}{mark}; {2 * choice.half_field_deg:.0f} "
            f"deg across, corners to {choice.max_corner_deg:.0f} deg; held-out px: {held}; "
            f"{cpu_s:.1f} s CPU")


def rendered(lens: str, seed: int, frames: int) -> str:
    """Render one stereo bag of ``lens`` and choose its model."""
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / "bag"
        extra = [] if lens == "pinhole" else ["--lens", "equidistant", "--fov", lens]
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            code = cli(["synth", "calibration", "--frames", str(frames), "--rate", "1",
                        "--seed", str(seed), "--noise", "1.0", "--no-progress", "--out",
                        str(bag), *extra])
        if code != 0:
            raise SystemExit(f"synth failed for lens {lens}")
        col = collect_bag(bag, detector=AUTO.detector(stills=False))
        t0 = time.process_time()
        choice = choose_model(detections_of(col.views), col.target)
        return _line(f"{lens} seed {seed}", len(col.views.pairs), choice,
                     time.process_time() - t0,
                     "plumb_bob" if lens == "pinhole" else "equidistant")


def real(spec: str) -> str:
    """``DIR:GLOB:COLSxROWS:SQUARE``: choose the model of one camera's image folder."""
    folder, pattern, grid, square = spec.rsplit(":", 3)
    cols, rows = (int(v) for v in grid.lower().split("x"))
    col = collect_images(str(Path(folder).expanduser() / pattern),
                         board=chessboard(cols, rows, float(square)),
                         detector=AUTO.detector(stills=True))
    t0 = time.process_time()
    choice = choose_model(detections_of(col.views), col.target)
    return _line(f"{folder} {pattern}", len(col.views.pairs), choice, time.process_time() - t0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--lenses", default="pinhole,150,190")
    ap.add_argument("--real", action="append", default=None,
                    metavar="DIR:GLOB:COLSxROWS:SQUARE")
    args = ap.parse_args()
    lenses = [v.strip() for v in args.lenses.split(",") if v.strip()]
    if lenses:
        print(f"== rendered stereo bags, {args.frames} stills, noise 1 grey level")
    for lens in lenses:
        for seed in range(args.seeds):
            print(rendered(lens, seed, args.frames), flush=True)
    specs = args.real if args.real is not None else [
        f"{ROOT}/test/data/real/stereo_usb_640x480/images:left*.jpg:8x11:0.012"]
    if specs:
        print("== real image folders (one camera)")
    for spec in specs:
        print(real(spec), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
