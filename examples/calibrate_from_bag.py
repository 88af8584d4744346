"""Replay a stereo bag into a live calibrator node, all in one Python process (no launch).

    .venv/bin/python examples/calibrate_from_bag.py bags/stereo_chessboard \
        --cols 9 --rows 6 --square 0.03
    .venv/bin/python examples/calibrate_from_bag.py bags/stereo_charuco --board charuco \
        --cols 8 --rows 5 --square 0.04 --marker 0.03

The bag player publishes the bag's two image topics in lock-step with the
calibrator (each frame once the previous one was processed), the calibrator
solves automatically when its coverage suffices, and the script prints the
result it published. With ``--out DIR`` it also calls the node's ``save``
service. Exit status: 0 calibrated, 2 not calibrated (the node's last verdict is
printed; 1 bad input, one line). Images the calibrator never received (lost on the way)
are reported as such.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from calib_ros.core.errors import CalibError
from calib_ros.io.bags import open_bag
from calib_ros.ros.calibrator_node import CalibratorNode
from calib_ros.ros.player import BagPlayer
from calib_ros.ros.scripting import ros_session


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bag", help="rosbag2 folder or .mcap file with two image topics")
    parser.add_argument("--left", default="/stereo/left/image_raw", help="left image topic")
    parser.add_argument("--right", default="/stereo/right/image_raw", help="right image topic")
    parser.add_argument("--board", default="chessboard", choices=("chessboard", "charuco"))
    parser.add_argument("--cols", type=int, default=9, help="inner corners per row")
    parser.add_argument("--rows", type=int, default=6, help="inner corners per column")
    parser.add_argument("--square", type=float, default=0.025, help="square side, m")
    parser.add_argument("--marker", type=float, default=0.0, help="ChArUco marker side, m")
    parser.add_argument("--dictionary", default="DICT_5X5_100", help="ChArUco dictionary")
    parser.add_argument("--swap", action="store_true",
                        help="the --left topic comes from the right camera")
    parser.add_argument("--min-views", type=int, default=12)
    parser.add_argument("--out", default="", help="also save YAML files and the session here")
    parser.add_argument("--timeout", type=float, default=120.0, help="give up after this, s")
    args = parser.parse_args(argv)
    try:
        return _run(args)
    except CalibError as err:
        print(f"error: {err}", file=sys.stderr)
        return err.exit_code


def _run(args: argparse.Namespace) -> int:
    open_bag(args.bag)  # a clear error for a wrong path before any ROS set-up
    with ros_session() as session:
        # The calibrator lives in /stereo; the player remaps the bag topics onto it.
        calibrator = session.add(CalibratorNode, namespace="/stereo", parameters={
            "board": args.board, "cols": args.cols, "rows": args.rows, "square": args.square,
            "marker": args.marker, "dictionary": args.dictionary, "swap": args.swap,
            "min_views": args.min_views, "max_motion_px": 50.0, "output_dir": args.out})
        player = session.add(BagPlayer, bag=args.bag, topics=[args.left, args.right],
                             remap={args.left: "/stereo/left/image_raw",
                                    args.right: "/stereo/right/image_raw"},
                             ready=calibrator.ready_for)
        session.spin_until(lambda: calibrator.calibration is not None
                           or (player.finished and calibrator.idle), timeout_s=args.timeout)
        if calibrator.calibration is None and player.finished:
            # Bag over without an automatic solve: ask for one with what was collected.
            calibrator.get_logger().info("bag finished; calling calibrate")
            print(calibrator.calibrate().message, file=sys.stderr)
        # Images published just before the loop ended may still be in flight: wait for them
        # (bounded) before calling the rest lost.
        session.spin_until(lambda: calibrator.images_received >= player.published,
                           timeout_s=10.0)
        result = calibrator.calibration
        lost = player.published - calibrator.images_received
        if lost > 0:
            print(f"{lost} of {player.published} images were lost before reaching the "
                  "calibrator", file=sys.stderr)
        if result is None:
            print(f"not calibrated: {calibrator.status().gate}", file=sys.stderr)
            return 2
        if args.out:
            print(calibrator.save().message)
        K = result.left.camera.K
        print(f"views {result.left.n_views}  rms {result.rms_px:.3f} px  "
              f"epipolar {result.epipolar_px:.3f} px")
        print(f"left  fx {K[0, 0]:.2f} fy {K[1, 1]:.2f} cx {K[0, 2]:.2f} cy {K[1, 2]:.2f}  "
              f"D {' '.join(f'{d:+.4f}' for d in result.left.camera.D)}")
        print(f"baseline {result.baseline_m:.5f} m  T {' '.join(f'{t:+.5f}' for t in result.T)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
