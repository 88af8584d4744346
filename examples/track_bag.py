"""Track the rigid bodies of a stereo bag from Python, without ROS, and write the CSVs.

    python examples/track_bag.py bags/tracking_aruco --csv /tmp/poses

Calls the library API (``calib_ros.tracking.track_bag``) as a notebook or a lab pipeline
would: the bag folder holds the calibration (left.yaml, right.yaml, stereo.yaml) and
bodies.yaml, as ``calib-ros synth tracking`` writes them. Prints, per body, the frames
tracked and with kinematics, the first lost reason, and the errors against a tracking
truth.yaml when the bag has one; ``--csv`` writes the inverse-dynamics export
(``calib_ros.tracking.poses``), one CSV per body.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from calib_ros.tracking import track_bag
from calib_ros.tracking.poses import write_poses_csv


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bag", type=Path, help="bag folder with the calibration and bodies.yaml")
    parser.add_argument("--csv", type=Path, help="folder for one CSV per body")
    args = parser.parse_args(argv)
    run = track_bag(args.bag, calibration=args.bag, bodies=args.bag / "bodies.yaml")
    for track in run.tracks:
        line = (f"{track.name}: tracked {track.n_tracked}/{track.n_frames}, kinematics for "
                f"{track.n_kinematics}")
        if track.errors.get("position_rmse_m") is not None:
            line += (f", position RMSE {1e3 * track.errors['position_rmse_m']:.2f} mm, "
                     f"angular velocity RMSE "
                     f"{track.errors['angular_velocity_rmse_radps']:.3f} rad/s")
        if track.lost:
            line += f"; first lost: {track.lost[0][1]}"
        print(line)
    if args.csv is not None:
        for path in write_poses_csv(args.csv, run):
            print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
