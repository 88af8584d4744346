"""``calib-ros calibrate-points``: one camera from one image's 3-D/2-D correspondences.

``calib-ros calibrate-points FILE.csv --method trihedral|dlt [--fix-skew]
[--image-size W H] [--free-distortion k1,k2] [--merge quaternion|gibbs] --out DIR [--json]``

Reads ``plane,u,v,X,Y,Z`` lines (:mod:`calib_ros.io.points_csv`), calibrates with the
trihedral method or the DLT (METHODS.md section 4), writes ``DIR/camera.yaml``
(camera_info_manager format) and ``DIR/calibration.json``, and prints a summary (or,
with ``--json``, exactly one JSON object) on stdout.
"""

from __future__ import annotations

import argparse
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from calib_ros.calibration.dlt import calibrate_dlt
from calib_ros.calibration.trihedral import MERGE_METHODS, PointCalibration, calibrate_trihedral
from calib_ros.core.errors import InputError
from calib_ros.core.results import CameraInfoData
from calib_ros.io.atomic import atomic_write_text
from calib_ros.io.camera_yaml import camera_info_to_yaml, check_camera_name
from calib_ros.io.json_text import json_text
from calib_ros.io.points_csv import check_trihedral_labels, read_points_csv

_LOG = logging.getLogger(__name__)
METHODS = ("trihedral", "dlt")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``calibrate-points`` verb's options to its sub-parser.

    Args:
        parser: the verb's argparse sub-parser.
    """
    parser.add_argument("file", type=Path, help="CSV of plane,u,v,X,Y,Z lines")
    parser.add_argument("--method", choices=METHODS, default="trihedral",
                        help="trihedral (three labelled planes XY, XZ, YZ) or dlt "
                             "(any non-coplanar 3-D points); default trihedral")
    parser.add_argument("--fix-skew", action="store_true", help="hold the skew gamma at 0")
    parser.add_argument("--image-size", type=int, nargs=2, metavar=("W", "H"),
                        help="image width and height (px); default: centred on the "
                             "principal point and holding all points")
    parser.add_argument("--free-distortion", default="", metavar="NAMES",
                        help="comma-separated distortion coefficients to estimate, e.g. "
                             "k1,k2 (needs >= 30 points); default none")
    parser.add_argument("--merge", choices=MERGE_METHODS, default="quaternion",
                        help="trihedral: merge the three plane poses by quaternion "
                             "averaging (default) or by Gibbs parameters (the paper)")
    parser.add_argument("--camera-name", default="camera", help="name in the camera YAML")
    parser.add_argument("--out", type=Path, required=True,
                        help="folder for camera.yaml and calibration.json (created)")
    parser.add_argument("--json", action="store_true",
                        help="print one JSON object on stdout instead of the summary")


def result_to_dict(result: PointCalibration, *, image_size_given: bool) -> dict[str, Any]:
    """The JSON object of ``--json`` (lists of floats; R, t world to camera)."""

    def num(x: float) -> float | None:
        return float(x) if math.isfinite(x) else None

    return {
        "method": result.method,
        "rms_px": num(result.rms_px),
        "max_px": num(result.max_px),
        "K": result.camera.K.tolist(),
        "D": result.camera.D.tolist(),
        "distortion_model": result.camera.distortion_model,
        "image_size": list(result.camera.image_size),
        "image_size_estimated": not image_size_given,
        "R": result.R.tolist(),
        "t": result.t.tolist(),
        "camera_position": result.r_cam.tolist(),
        "camera_orientation": result.A_cam.tolist(),
        "per_plane": {k: num(v) for k, v in result.per_plane_rms_px.items()},
        "sigma": {k: num(v) for k, v in result.sigma.items()},
        "n_points": result.n_points,
    }


def _free_distortion(text: str) -> tuple[str, ...]:
    return tuple(s.strip().lower() for s in text.split(",") if s.strip())


def _summary(result: PointCalibration) -> str:
    K = result.camera.K
    s = result.sigma

    def pm(name: str) -> str:
        return f" +- {s[name]:.2f}" if name in s else ""

    lines = [
        f"method {result.method}: {result.n_points} points, rms {result.rms_px:.3f} px, "
        f"max {result.max_px:.3f} px",
        f"  fx {K[0, 0]:.2f}{pm('fx')}  fy {K[1, 1]:.2f}{pm('fy')}  "
        f"cx {K[0, 2]:.2f}{pm('cx')}  cy {K[1, 2]:.2f}{pm('cy')}  skew {K[0, 1]:.3f}{pm('skew')}",
        f"  D {np.array2string(result.camera.D, precision=5)}",
        "  camera position (world units) "
        + np.array2string(result.r_cam, precision=5),
        "  per plane rms px: " + ", ".join(f"{k} {v:.3f}"
                                           for k, v in result.per_plane_rms_px.items()),
    ]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run ``calib-ros calibrate-points``: one camera from 2-D/3-D point pairs of a CSV.

    Args:
        args: the parsed command line.

    Returns:
        The exit code (0: calibrated and written).

    Raises:
        InputError: malformed points, image size or camera name.
    """
    check_camera_name(args.camera_name)
    points = read_points_csv(args.file)
    size = tuple(args.image_size) if args.image_size else None
    if size is not None and (size[0] <= 0 or size[1] <= 0):
        raise InputError(f"--image-size must be positive, got {size[0]} {size[1]}")
    free = _free_distortion(args.free_distortion)
    if args.method == "trihedral":
        check_trihedral_labels(points)
        result = calibrate_trihedral(points.object_points, points.image_points, points.planes,
                                     image_size=size, fix_skew=args.fix_skew,
                                     free_distortion=free, merge=args.merge)
    else:
        labels = points.planes if any(points.planes) else None
        result = calibrate_dlt(points.object_points, points.image_points,
                               image_size=size, fix_skew=args.fix_skew,
                               free_distortion=free, labels=labels)
    if size is None:
        _LOG.warning("image size not given; using %d x %d (centred on the principal point): pass "
                     "--image-size W H for a correct camera YAML", *result.camera.image_size)
    payload = result_to_dict(result, image_size_given=size is not None)
    out: Path = args.out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"cannot create output folder {out}: {err}") from err
    info = CameraInfoData.from_camera(result.camera, camera_name=args.camera_name)
    provenance = {"method": result.method, "source": str(args.file),
                  "rms_px": f"{result.rms_px:.4f}"}
    atomic_write_text(out / "camera.yaml", camera_info_to_yaml(info, provenance=provenance))
    atomic_write_text(out / "calibration.json", json_text(payload, indent=2) + "\n")
    if args.json:
        print(json_text(payload))
    else:
        print(_summary(result))
        print(f"wrote {out / 'camera.yaml'} and {out / 'calibration.json'}")
    return 0


__all__ = ["add_arguments", "result_to_dict", "run"]
