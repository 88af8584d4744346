"""``calib-ros synth calibration``: render a synthetic stereo calibration bag with ground truth.

Writes ``--out`` as a rosbag2 folder (metadata.yaml + .mcap, zstd) with
``/stereo/left/image_raw`` and ``/stereo/right/image_raw`` (sensor_msgs/Image) and
``truth.yaml`` inside (``calib_ros.io.truth``). Same arguments give identical
pixels. ``--config`` takes a YAML with any of the keys ``left``, ``right``,
``stereo``, ``board`` (a truth.yaml works), the rest defaults; the board options
given on the command line override the file's board.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from tqdm import tqdm

from calib_ros.core.errors import InputError
from calib_ros.core.targets import BOARD_TYPES, Target, make_target, target_from_description
from calib_ros.io.bags import ImageRecord, write_image_bag
from calib_ros.io.truth import load_yaml_mapping, write_truth
from calib_ros.synth.render import ENCODINGS, RenderOptions
from calib_ros.synth.rig import default_rig, fisheye_rig, rig_from_config
from calib_ros.synth.trajectory import SEQUENCES

#: Board defaults per type: (cols, rows, square m, extra).
BOARD_DEFAULTS: dict[str, dict[str, int | float | str]] = {
    "chessboard": {"cols": 9, "rows": 6, "square": 0.03},
    "charuco": {"cols": 8, "rows": 5, "square": 0.04, "marker": 0.03,
                "dictionary": "DICT_5X5_100"},
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the arguments of ``calib-ros synth``: one sub-verb per scene kind.

    Args:
        parser: the ``synth`` sub-command's parser.
    """
    sub = parser.add_subparsers(dest="scene", metavar="SCENE")
    p = sub.add_parser("calibration", help="a stereo rig watching a moving board",
                       description="Render a stereo calibration bag with truth.yaml.")
    p.add_argument("--out", type=Path, required=True, help="bag folder to create")
    p.add_argument("--config", type=Path,
                   help="rig YAML (keys left, right, stereo, board; a truth.yaml works)")
    p.add_argument("--board", choices=BOARD_TYPES, help="board type (default chessboard)")
    p.add_argument("--cols", type=int, help="inner corners across (chessboard 9, charuco 8)")
    p.add_argument("--rows", type=int, help="inner corners down (chessboard 6, charuco 5)")
    p.add_argument("--square", type=float, help="square size in m (chessboard 0.03, charuco 0.04)")
    p.add_argument("--frames", type=int, default=40, help="stereo frames (default 40)")
    p.add_argument("--rate", type=float, default=30.0, help="frame rate in Hz (default 30)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--jitter-ms", type=float, default=0.0,
                   help="jitter right stamps uniformly by up to this many ms (default 0: exact)")
    p.add_argument("--sequence", choices=tuple(SEQUENCES), default="good",
                   help="motion: good (sweeps the view, tilted), fronto (no tilt), "
                        "corner (small, one image corner)")
    p.add_argument("--encoding", choices=ENCODINGS, default="mono8")
    p.add_argument("--noise", type=float, default=1.5,
                   help="Gaussian noise sigma in grey levels (default 1.5)")
    p.add_argument("--blur", type=float, default=0.6,
                   help="defocus blur sigma in px (default 0.6)")
    p.add_argument("--vignetting", type=float, default=0.12,
                   help="brightness loss at the image corners, fraction (default 0.12)")
    p.add_argument("--force", action="store_true", help="replace an existing --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--lens", choices=("pinhole", "equidistant"), default="pinhole",
                   help="pinhole (plumb_bob USB stereo, default) or equidistant (fisheye rig, "
                        "--config cameras still override)")
    p.add_argument("--fov", type=float, default=150.0,
                   help="horizontal field of view of --lens equidistant in degrees "
                        "(default 150)")
    from calib_ros.cli.track import add_synth_arguments  # the tracking scene (issue 7)

    add_synth_arguments(sub)
    parser.set_defaults(_synth_parser=parser)


def _target(args: argparse.Namespace, config: dict[str, object]) -> Target:
    """Build the board from ``--config``'s ``board`` and the command line's board options.

    The file's board is used as given when no board option is on the command line;
    otherwise the options override the file's values (for the same board type) or the
    type's :data:`BOARD_DEFAULTS`.

    Args:
        args: parsed arguments (``board``, ``cols``, ``rows``, ``square``, ``config``).
        config: the ``--config`` mapping (empty without one).

    Raises:
        InputError: a malformed ``board`` entry or an unknown board type.
    """
    board_cfg = config.get("board")
    if board_cfg is not None and not isinstance(board_cfg, dict):
        raise InputError(f"'board' in {args.config} must be a mapping (type, cols, rows, square)")
    kind = args.board or (str(board_cfg.get("type")) if board_cfg else "chessboard")
    if board_cfg and args.board in (None, board_cfg.get("type")) and \
            args.cols is None and args.rows is None and args.square is None:
        return target_from_description(board_cfg)
    if kind not in BOARD_DEFAULTS:
        raise InputError(f"unknown board type {kind!r}; use one of {', '.join(BOARD_TYPES)}")
    d = dict(BOARD_DEFAULTS[kind])
    if board_cfg and board_cfg.get("type") == kind:
        d.update({k: v for k, v in board_cfg.items() if k != "type"})
    for key in ("cols", "rows", "square"):
        if getattr(args, key) is not None:
            d[key] = getattr(args, key)
    if args.square is not None and kind == "charuco" and "marker" in d:
        d["marker"] = 0.75 * float(args.square)
    return make_target(kind, int(d["cols"]), int(d["rows"]), float(d["square"]),
                       marker=float(d.get("marker", 0.0)),
                       dictionary=str(d.get("dictionary", "DICT_5X5_100")))


def _timing(pair_s: list[float]) -> str:
    """Describe the render time per pair: the median, and the first pair apart.

    Args:
        pair_s: render seconds of each stereo pair, in order (the first builds the
            per-camera ray grids).

    Returns:
        A phrase for the summary line.
    """
    if len(pair_s) < 2:
        return f"{1e3 * sum(pair_s):.0f} ms per stereo pair"
    return (f"{1e3 * float(np.median(pair_s[1:])):.1f} ms per stereo pair "
            f"(first pair {1e3 * pair_s[0]:.0f} ms incl. the ray-grid cache)")


def run_calibration(args: argparse.Namespace) -> int:
    """Render the calibration bag with its truth.yaml and print a one-line summary on stdout.

    Args:
        args: parsed ``calib-ros synth calibration`` arguments.

    Returns:
        The exit status (0).

    Raises:
        InputError: ``--out`` exists without ``--force``, or a malformed ``--config``.
    """
    from calib_ros.synth.scenes import calibration_scene

    config = load_yaml_mapping(args.config) if args.config else {}
    base = fisheye_rig(args.fov) if args.lens == "equidistant" else default_rig()
    rig = rig_from_config(config, base=base) if config else base
    target = _target(args, config)
    options = RenderOptions(noise_sigma=args.noise, blur_sigma_px=args.blur,
                            vignetting=args.vignetting, encoding=args.encoding)
    if args.out.exists() and not args.force:
        raise InputError(f"{args.out} exists; pass --force to replace it")
    scene = calibration_scene(rig, target, sequence=args.sequence, n_frames=args.frames,
                              rate_hz=args.rate, seed=args.seed, jitter_ms=args.jitter_ms,
                              options=options)
    truth = scene.truth()
    text = write_truth(truth)
    bar = tqdm(total=len(scene), unit="pair", desc=f"rendering {args.out.name}",
               file=sys.stderr, disable=args.no_progress)
    pair_s: list[float] = []

    def records() -> Iterator[ImageRecord]:
        it = scene.records()
        while True:
            t0 = time.perf_counter()
            try:
                first = next(it)
                second = next(it)
            except StopIteration:
                return
            pair_s.append(time.perf_counter() - t0)
            bar.update(1)
            yield first
            yield second

    t_start = time.perf_counter()
    try:
        write_image_bag(args.out, records(), extra_files={"truth.yaml": text},
                        compression="zstd", overwrite=args.force)
    finally:
        bar.close()
    total = time.perf_counter() - t_start
    n = len(scene)
    full = sum(1 for f in truth.frames
               if len(f.left.ids) == len(target.point_ids) == len(f.right.ids))
    size = sum(p.stat().st_size for p in args.out.iterdir())
    print(f"wrote {args.out}: {n} stereo frames {rig.left.image_size[0]}x"
          f"{rig.left.image_size[1]} {args.encoding}, {target.name} "
          f"{target.describe()['cols']}x{target.describe()['rows']}, sequence {args.sequence}, "
          f"{full}/{n} frames with all corners in both images, {size / 1e6:.2f} MB; "
          f"render {_timing(pair_s)}, total {total:.1f} s")
    return 0


def run(args: argparse.Namespace) -> int:
    """Dispatch ``calib-ros synth SCENE``.

    Args:
        args: parsed ``calib-ros synth`` arguments.

    Returns:
        The scene command's exit status; 1 (after printing the help) without a scene.
    """
    if getattr(args, "scene", None) == "calibration":
        return run_calibration(args)
    if getattr(args, "scene", None) == "tracking":
        from calib_ros.cli.track import run_synth

        return run_synth(args)
    args._synth_parser.print_help(sys.stderr)
    return 1


__all__ = ["BOARD_DEFAULTS", "add_arguments", "run", "run_calibration"]
