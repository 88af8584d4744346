"""``calib-ros track``: track rigid bodies through a stereo bag; ``calib-ros synth tracking``.

``track`` is argparse, one call of the library (:func:`calib_ros.tracking.api.track_bag`),
the writers of :mod:`calib_ros.tracking.poses` and printing:

- ``--out FILE.mcap``: the pose, smoothed pose, twist and accel messages per body, with
  and without covariance (a path ending in ``.mcap`` is one MCAP file, Foxglove opens it;
  any other path becomes a rosbag2 folder);
- ``--csv FILE_OR_DIR``: one CSV per body for a dynamics code (columns in
  :data:`calib_ros.tracking.poses.CSV_COLUMNS`, documented in the README);
- ``--json``: a summary on stdout; with a tracking ``truth.yaml`` in the bag folder, the
  errors against the truth.

Exit codes: 0 success, 1 bad input (calibration not matching the images, invalid
bodies, no synchronized pairs, missing topics).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from calib_ros.core.errors import InputError
from calib_ros.io.json_text import json_text
from calib_ros.tracking.api import DEFAULT_LEFT_TOPIC, DEFAULT_RIGHT_TOPIC, POINTS, track_bag
from calib_ros.tracking.kinematics import MODES
from calib_ros.tracking.poses import CSV_COLUMNS, write_poses_csv, write_poses_mcap


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Add the arguments of ``calib-ros track``.

    Args:
        p: the subcommand's parser.
    """
    p.add_argument("--bag", type=Path, required=True, help="rosbag2 folder or bare .mcap")
    p.add_argument("--calibration", type=Path, required=True,
                   help="folder with left.yaml, right.yaml, stereo.yaml")
    p.add_argument("--bodies", type=Path, required=True, help="bodies YAML (config/bodies.yaml)")
    p.add_argument("--out", type=Path, help="output MCAP file (FILE.mcap) or bag folder")
    p.add_argument("--csv", type=Path, help="CSV file (one body) or folder (one CSV per body)")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.add_argument("--mode", choices=MODES, default="centered",
                   help="kinematics: centered (offline, default) or causal (as live)")
    p.add_argument("--window-s", type=float, default=0.35,
                   help="kinematics window (s, default 0.35)")
    p.add_argument("--degree", type=int, choices=(2, 3), default=3,
                   help="local polynomial degree (default 3)")
    p.add_argument("--world", type=Path,
                   help="world frame YAML (frame_id, t, R or rvec: the world's pose in the "
                        "left camera; optional gravity); default: the left optical frame")
    p.add_argument("--point", choices=POINTS, default="origin",
                   help="body point of the exported velocity and acceleration (default origin; "
                        "center_of_mass from the bodies file)")
    p.add_argument("--gravity", type=float, nargs=3, metavar=("GX", "GY", "GZ"),
                   help="gravity direction in the world frame (default: the world file's)")
    p.add_argument("--sigma-px", type=float, help="pixel noise (default: estimated online)")
    p.add_argument("--single-camera", action="store_true",
                   help="use the left camera only (fiducial bodies by PnP; flagged, depth "
                   "much less certain)")
    p.add_argument("--left-topic", default=DEFAULT_LEFT_TOPIC)
    p.add_argument("--right-topic", default=DEFAULT_RIGHT_TOPIC)
    p.add_argument("--slop-ms", type=float, help="stereo pairing tolerance (default half a frame)")
    p.add_argument("--force", action="store_true", help="replace existing outputs")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def run(args: argparse.Namespace) -> int:
    """Track, write the outputs, print the summary.

    Args:
        args: the parsed arguments of :func:`add_arguments`.

    Returns:
        The exit code, 0.

    Raises:
        InputError: ``--out`` exists without ``--force`` or its folder is missing; and
            everything :func:`~calib_ros.tracking.api.track_bag` raises.
    """
    if args.out is not None and args.out.exists() and not args.force:  # before tracking
        raise InputError(f"{args.out} exists; pass --force to replace it")
    if args.out is not None and args.out.suffix == ".mcap" and not args.out.parent.is_dir():
        raise InputError(f"the folder of {args.out} does not exist; create it or choose "
                         "another --out")
    with tqdm(unit="pair", desc="tracking", file=sys.stderr, disable=args.no_progress) as bar:
        def progress(done: int, total: int) -> None:
            bar.total = total
            bar.update(done - bar.n)

        result = track_bag(args.bag, calibration=args.calibration, bodies=args.bodies,
                           world=args.world, mode=args.mode, window_s=args.window_s,
                           degree=args.degree, sigma_px=args.sigma_px,
                           single_camera=args.single_camera, left_topic=args.left_topic,
                           right_topic=args.right_topic, slop_ms=args.slop_ms,
                           point=args.point, gravity=args.gravity, progress=progress)
    files: list[str] = []
    if args.out is not None:
        files.append(str(write_poses_mcap(args.out, result, overwrite=args.force)))
    if args.csv is not None:
        files += [str(p) for p in write_poses_csv(args.csv, result)]
    summary = result.summary()
    summary["outputs"] = files
    if args.json:
        print(json_text(summary, indent=2))
    else:
        for name, d in summary["bodies"].items():
            line = f"{name}: tracked {d['tracked']}/{d['frames']} frames"
            if d.get("position_rmse_m") is not None:
                line += (f", position RMSE {1e3 * d['position_rmse_m']:.2f} mm, rotation "
                         f"{d['rotation_rmse_deg']:.3f} deg")
            print(line)
        for f in files:
            print(f"wrote {f}")
    return 0


# ----------------------------------------------------------------------------- synth tracking


def add_synth_arguments(sub: Any) -> None:
    """Add ``calib-ros synth tracking`` (registered by ``calib_ros.cli.synth``).

    Args:
        sub: the ``synth`` subparsers (``argparse`` ``add_subparsers`` result).
    """
    from calib_ros.synth.tracking import MARKER_KINDS

    p = sub.add_parser("tracking", help="rigid bodies with markers on analytic trajectories",
                       description="Render a stereo tracking bag with truth.yaml, the rig's "
                                   "calibration files and bodies.yaml.")
    p.add_argument("--out", type=Path, required=True, help="bag folder to create")
    p.add_argument("--markers", choices=MARKER_KINDS, default="aruco")
    p.add_argument("--frames", type=int, default=60, help="stereo frames (default 60)")
    p.add_argument("--rate", type=float, default=30.0, help="frame rate in Hz (default 30)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--bodies", type=int, default=2, choices=(1, 2, 3, 4),
                   help="number of bodies (default 2: a pendulum and a helix)")
    p.add_argument("--noise", type=float, default=1.5, help="image noise sigma (grey levels)")
    p.add_argument("--blur", type=float, default=0.6, help="defocus blur sigma (px)")
    p.add_argument("--lens", choices=("pinhole", "equidistant"), default="pinhole",
                   help="pinhole (plumb_bob USB stereo, default) or equidistant (fisheye rig)")
    p.add_argument("--fov", type=float, default=150.0,
                   help="horizontal field of view of --lens equidistant in degrees "
                        "(default 150)")
    p.add_argument("--distance", type=float, default=None,
                   help="depth of the scene in m (default 1.0; 0.45 for --lens equidistant, "
                        "whose focal is short)")
    p.add_argument("--spread", type=float, default=None,
                   help="lateral factor on the bodies' positions (default 1; 1.5 for --lens "
                        "equidistant: bodies towards the edge of the field)")
    p.add_argument("--force", action="store_true", help="replace an existing --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def calibration_files(rig: Any) -> dict[str, str]:
    """left.yaml, right.yaml, stereo.yaml of a synthetic rig, as the calibrator writes them.

    Args:
        rig: the :class:`~calib_ros.synth.rig.StereoRig` (its exact cameras and extrinsics).

    Returns:
        File name to YAML text.
    """
    from calib_ros.core.results import MonoCalibration, StereoCalibration
    from calib_ros.core.stereo import rectify
    from calib_ros.io.camera_yaml import camera_info_to_yaml, stereo_to_yaml

    rect = rectify(rig.left, rig.right, rig.R, rig.T)

    def mono(cam: Any) -> MonoCalibration:
        return MonoCalibration(
            camera=cam,
            rms_px=0.0,
            sigma={},
            per_view_rms_px=np.zeros(0),
            rvecs=np.zeros((0, 3)),
            tvecs=np.zeros((0, 3)),
            init_method="synthetic ground truth",
        )

    stereo = StereoCalibration(
        left=mono(rig.left),
        right=mono(rig.right),
        R=rig.R,
        T=rig.T,
        rms_px=0.0,
        sigma_baseline_m=0.0,
        sigma_rotation_rad=np.zeros(3),
        sigma_T_m=np.zeros(3),
        R1=rect.R1,
        R2=rect.R2,
        P1=rect.P1,
        P2=rect.P2,
        epipolar_px=0.0,
        epipolar_rms_px=0.0,
    )
    prov = {"source": "synthetic ground truth (calib-ros synth tracking)"}
    return {
        "left.yaml": camera_info_to_yaml(stereo.camera_info("left"), provenance=prov),
        "right.yaml": camera_info_to_yaml(stereo.camera_info("right"), provenance=prov),
        "stereo.yaml": stereo_to_yaml(stereo, provenance=prov),
    }


def run_synth(args: argparse.Namespace) -> int:
    """Render the tracking bag with its truth, bodies and calibration files.

    Prints a one-line summary on stdout.

    Args:
        args: the parsed arguments of :func:`add_synth_arguments`.

    Returns:
        The exit code, 0.

    Raises:
        InputError: ``--out`` exists without ``--force``, or invalid scene options.
    """
    import yaml

    from calib_ros.io.bags import write_image_bag
    from calib_ros.synth.render import RenderOptions
    from calib_ros.synth.rig import default_rig, fisheye_rig
    from calib_ros.synth.tracking import FISHEYE_DISTANCE_M, FISHEYE_SPREAD, tracking_scene
    from calib_ros.tracking.bodies import bodies_to_mapping

    if args.out.exists() and not args.force:
        raise InputError(f"{args.out} exists; pass --force to replace it")
    options = RenderOptions(noise_sigma=args.noise, blur_sigma_px=args.blur, vignetting=0.12)
    fisheye = args.lens == "equidistant"
    scene = tracking_scene(
        markers=args.markers,
        n_frames=args.frames,
        rate_hz=args.rate,
        seed=args.seed,
        n_bodies=args.bodies,
        rig=fisheye_rig(args.fov) if fisheye else default_rig(),
        options=options,
        distance_m=(FISHEYE_DISTANCE_M if fisheye else 1.0) if args.distance is None
        else args.distance,
        spread=(FISHEYE_SPREAD if fisheye else 1.0) if args.spread is None else args.spread,
    )
    extra = {
        "truth.yaml": yaml.safe_dump(
            scene.truth_mapping(), sort_keys=False, default_flow_style=None, width=100
        ),
        "bodies.yaml": "# bodies of `calib-ros synth tracking` (see config/bodies.yaml)\n"
        + yaml.safe_dump(
            bodies_to_mapping(scene.bodies), sort_keys=False, default_flow_style=None, width=100
        ),
        **calibration_files(scene.rig),
    }
    t0 = time.perf_counter()
    with tqdm(
        total=len(scene),
        unit="pair",
        desc=f"rendering {args.out.name}",
        file=sys.stderr,
        disable=args.no_progress,
    ) as bar:

        def records() -> Iterator[Any]:
            for k, rec in enumerate(scene.records()):
                if k % 2:
                    bar.update(1)
                yield rec

        write_image_bag(args.out, records(), extra_files=extra, overwrite=args.force)
    size = sum(p.stat().st_size for p in args.out.iterdir())
    print(
        f"wrote {args.out}: {len(scene)} stereo frames, {len(scene.bodies)} bodies with "
        f"{args.markers} markers, {size / 1e6:.2f} MB in {time.perf_counter() - t0:.1f} s"
    )
    return 0


__all__ = [
    "CSV_COLUMNS",
    "add_arguments",
    "add_synth_arguments",
    "calibration_files",
    "run",
    "run_synth",
]
