"""Calibrate a stereo bag from a plain Python script: no ROS graph, no command line.

    python examples/calibrate_bag.py bags/stereo_chessboard --cols 9 --rows 6 --square 0.03

Calls the same library function as ``calib-ros calibrate --bag`` and prints the result,
the views used and the quality gate's verdict; with ``--out DIR`` it writes the camera YAML
files (camera_info_manager format) and the HTML report. Exit status: 0 accepted, 2 refused.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import calib_ros


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bag", type=Path, help="rosbag2 folder or .mcap with two image topics")
    parser.add_argument("--cols", type=int, required=True, help="inner corners per row")
    parser.add_argument("--rows", type=int, required=True, help="inner corners per column")
    parser.add_argument("--square", type=float, required=True, help="square side (m)")
    parser.add_argument("--out", type=Path, help="folder for the YAML files and the report")
    args = parser.parse_args(argv)

    board = calib_ros.make_target("chessboard", args.cols, args.rows, args.square)
    run = calib_ros.calibrate_bag(args.bag, board=board)
    rig = run.result
    print(f"views used: {len(run.views.pairs)} (dropped: "
          f"{ {k: v for k, v in run.views.stats.items() if k.startswith('dropped_') and v} })")
    for name, cam in (("left", rig.left.camera), ("right", rig.right.camera)):
        print(f"{name}: fx {cam.fx:.2f} fy {cam.fy:.2f} cx {cam.cx:.2f} cy {cam.cy:.2f} "
              f"D {cam.D.round(4).tolist()}")
    print(f"baseline {1000 * rig.baseline_m:.2f} mm ± {1000 * rig.sigma_baseline_m:.3f}, "
          f"epipolar {rig.epipolar_px:.3f} px")
    if run.refused is not None:
        print(f"refused by the quality gate: {run.refused}", file=sys.stderr)
    if args.out is not None:
        for path in calib_ros.write_run(run, out=args.out, report=args.out / "report"):
            print(f"wrote {path}")
    return 0 if run.accepted else 2


if __name__ == "__main__":
    sys.exit(main())
