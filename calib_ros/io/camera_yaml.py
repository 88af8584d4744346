"""Calibration files: camera_info_manager YAML per camera and a stereo YAML.

The per-camera layout is the one ROS camera_calibration writes and
camera_info_manager / camera_calibration_parsers read (image_width, image_height,
camera_name, camera_matrix, distortion_model, distortion_coefficients,
rectification_matrix, projection_matrix; matrices as rows/cols/data), so drivers
load our files unchanged. What produced a file (package version, board, model,
number of views, RMS, date) is written as leading ``#`` comments, which those
parsers ignore. Every write is atomic (temporary file + rename).
"""

from __future__ import annotations

import datetime as _dt
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib_ros import __version__
from calib_ros.core.camera import DISTORTION_SIZES
from calib_ros.core.errors import CalibrationFileError, InputError
from calib_ros.core.results import CameraInfoData, StereoCalibration
from calib_ros.io.atomic import atomic_write_files, atomic_write_text
from calib_ros.io.yaml_util import load_yaml_file, load_yaml_text

FloatArray = NDArray[np.float64]

_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_./-]*$")


def check_camera_name(name: str) -> str:
    """A camera name safe to write in YAML and to use in file names (no ``..``, no ``/`` start)."""
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name) or ".." in name.split("/") \
            or not _round_trips(name):
        raise InputError(f"camera name {name!r} is not allowed: use letters, digits, '_', '-', "
                         "'.', and '/' between parts (no '..', no leading '/', not a YAML number, "
                         "boolean or null such as '0.10' or 'null')")
    return name


def _round_trips(name: str) -> bool:
    """The name reads back from YAML as the same string (not a number, bool or null)."""
    return load_yaml_text(name) == name


#: Largest focal length or image side accepted from a file or message (px). Real lenses
#: give focal lengths of tens to tens of thousands of pixels.
MAX_FOCAL_PX = 1e7
MIN_FOCAL_PX = 1e-2
MAX_SIDE_PX = 65535


def check_camera_info(info: CameraInfoData, *, source: str = "camera_info",
                      error: type[InputError] = InputError) -> CameraInfoData:
    """Refuse a calibration no camera can have: one rule for files, messages and services.

    The rules of :class:`~calib_ros.core.camera.CameraModel` (finite K and D, K of the
    form [[fx, s, cx], [0, fy, cy], [0, 0, 1]], fx, fy > 0, positive size), plus:
    exactly the number of distortion coefficients the model has (a shorter vector is
    refused, not zero-padded), ``MIN_FOCAL_PX <= fx, fy <= MAX_FOCAL_PX``, ``|skew| <=
    max(fx, fy)``, image sides of at most ``MAX_SIDE_PX``, R a rotation (R R^T = I,
    det R = 1, to 1e-6) and P finite with P[2] = [0, 0, 1, 0] and positive focal lengths.

    Args:
        info: the calibration.
        source: names the file or message in the error.
        error: the InputError subclass raised.

    Returns:
        ``info`` unchanged.

    Raises:
        error: the first rule broken, naming ``source``.
    """
    def bad(text: str) -> InputError:
        return error(f"{source}: {text}; send or write a valid calibration")

    n = DISTORTION_SIZES.get(info.distortion_model)
    if n is None:
        raise bad(f"distortion_model {info.distortion_model!r} is not supported (use one of "
                  f"{sorted(DISTORTION_SIZES)})")
    D = np.asarray(info.D, float).ravel()
    if len(D) != n:
        raise bad(f"{len(D)} distortion coefficients for {info.distortion_model}, which has "
                  f"exactly {n}")
    if not (0 < int(info.width) <= MAX_SIDE_PX and 0 < int(info.height) <= MAX_SIDE_PX):
        raise bad(f"image size {info.width}x{info.height} is outside 1..{MAX_SIDE_PX} px")
    try:
        cam = info.camera
    except InputError as err:
        raise bad(str(err)) from None
    for name, f in (("fx", cam.fx), ("fy", cam.fy)):
        if not MIN_FOCAL_PX <= f <= MAX_FOCAL_PX:
            raise bad(f"{name} = {f:g} px is outside {MIN_FOCAL_PX:g}..{MAX_FOCAL_PX:g} px")
    if abs(cam.skew) > max(cam.fx, cam.fy):
        raise bad(f"skew {cam.skew:g} exceeds the focal length")
    R = np.asarray(info.R, float)
    P = np.asarray(info.P, float)
    if R.shape != (3, 3) or P.shape != (3, 4) or not (np.isfinite(R).all()
                                                      and np.isfinite(P).all()):
        raise bad("R must be a finite 3 x 3 and P a finite 3 x 4 matrix")
    if not (np.allclose(R @ R.T, np.eye(3), atol=1e-6) and abs(np.linalg.det(R) - 1) < 1e-6):
        raise bad("R is not a rotation matrix (R R^T = I, det R = 1)")
    if not np.array_equal(P[2], [0.0, 0.0, 1.0, 0.0]) or P[0, 0] <= 0 or P[1, 1] <= 0:
        raise bad("P must be [[fx', 0, cx', Tx], [0, fy', cy', Ty], [0, 0, 1, 0]] with "
                  "fx', fy' > 0")
    return info


def _fmt(x: float) -> str:
    return repr(float(x))


def _matrix(name: str, M: FloatArray, rows: int, cols: int) -> str:
    data = ", ".join(_fmt(v) for v in np.asarray(M, float).ravel())
    return f"{name}:\n  rows: {rows}\n  cols: {cols}\n  data: [{data}]\n"


def _provenance(extra: Mapping[str, Any] | None) -> str:
    items: dict[str, Any] = {"generator": f"calib_ros {__version__}",
                             "date": _dt.datetime.now(_dt.timezone.utc).isoformat(
                                 timespec="seconds")}
    items.update(extra or {})
    return "".join(f"# {k}: {v}\n" for k, v in items.items())


def camera_info_to_yaml(info: CameraInfoData, *,
                        provenance: Mapping[str, Any] | None = None) -> str:
    """camera_info_manager YAML text of one camera."""
    check_camera_name(info.camera_name)
    n = len(info.D)
    return (_provenance(provenance)
            + f"image_width: {int(info.width)}\n"
            + f"image_height: {int(info.height)}\n"
            + f"camera_name: {info.camera_name}\n"
            + _matrix("camera_matrix", info.K, 3, 3)
            + f"distortion_model: {info.distortion_model}\n"
            + _matrix("distortion_coefficients", info.D, 1, n)
            + _matrix("rectification_matrix", info.R, 3, 3)
            + _matrix("projection_matrix", info.P, 3, 4))


def _read_matrix(doc: Mapping[str, Any], key: str, rows: int | None, cols: int | None,
                 source: str) -> FloatArray:
    node = doc.get(key)
    if not isinstance(node, Mapping) or "data" not in node:
        raise CalibrationFileError(f"{source}: {key} is missing or has no 'data' list")
    try:
        data = np.array(node["data"], dtype=float).ravel()
        r = int(node.get("rows", rows if rows is not None else 1))
        c = int(node.get("cols", cols if cols is not None else len(data)))
    except (TypeError, ValueError):
        raise CalibrationFileError(f"{source}: {key} holds non-numeric values") from None
    if (rows is not None and r != rows) or (cols is not None and c != cols) or r * c != len(data):
        raise CalibrationFileError(
            f"{source}: {key} must be {rows or r} x {cols or c} with {(rows or r) * (cols or c)} "
            f"numbers, found rows={r}, cols={c} and {len(data)} numbers")
    if not np.isfinite(data).all():
        raise CalibrationFileError(f"{source}: {key} contains NaN or Inf; recalibrate")
    return data.reshape(r, c)


def camera_info_from_yaml(text: str, *, source: str = "<yaml>") -> CameraInfoData:
    """Parse a camera_info_manager YAML text (strictly: shapes, finiteness, model)."""
    doc = load_yaml_text(text, source=source, error=CalibrationFileError)
    if not isinstance(doc, Mapping):
        raise CalibrationFileError(f"{source}: not a camera calibration file (no mapping)")
    try:
        width = int(doc["image_width"])
        height = int(doc["image_height"])
    except (KeyError, TypeError, ValueError):
        raise CalibrationFileError(
            f"{source}: image_width and image_height must be integers") from None
    model = str(doc.get("distortion_model", "plumb_bob"))
    if model not in DISTORTION_SIZES:
        raise CalibrationFileError(f"{source}: distortion_model {model!r} is not supported; "
                                   f"use one of {sorted(DISTORTION_SIZES)}")
    K = _read_matrix(doc, "camera_matrix", 3, 3, source)
    D = _read_matrix(doc, "distortion_coefficients", 1, None, source).ravel()
    if model == "equidistant" and len(D) != 4:  # REP 104: exactly k1..k4, no padding
        raise CalibrationFileError(
            f"{source}: distortion_model equidistant needs exactly 4 distortion coefficients "
            f"(k1, k2, k3, k4), got {len(D)}; write all four (0 for unused ones)")
    R = _read_matrix(doc, "rectification_matrix", 3, 3, source) if "rectification_matrix" in doc \
        else np.eye(3)
    P = _read_matrix(doc, "projection_matrix", 3, 4, source) if "projection_matrix" in doc \
        else np.hstack([K, np.zeros((3, 1))])
    name = str(doc.get("camera_name", "camera"))
    info = CameraInfoData(width=width, height=height, distortion_model=model, D=D, K=K, R=R,
                          P=P, camera_name=name)
    return check_camera_info(info, source=source, error=CalibrationFileError)


def read_camera_yaml(path: str | Path) -> CameraInfoData:
    """Read a camera_info YAML file (the ROS camera_calibration format).

    Args:
        path: the YAML file.

    Returns:
        Its camera_info record.

    Raises:
        CalibrationFileError: the file is missing, unreadable or malformed.
    """
    p = Path(path)
    doc_text = _read_text(p)
    return camera_info_from_yaml(doc_text, source=str(p))


def _read_text(p: Path) -> str:
    try:
        return p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CalibrationFileError(f"{p}: no such calibration file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise CalibrationFileError(f"{p}: cannot read ({err})") from None


def stereo_to_yaml(
    stereo: StereoCalibration,
    *,
    left_name: str = "left",
    right_name: str = "right",
    provenance: Mapping[str, Any] | None = None,
) -> str:
    """Stereo YAML: rig R, T (x_right = R x_left + T), baseline, errors and uncertainties."""

    def sig(d: Mapping[str, float]) -> str:
        return "{" + ", ".join(f"{k}: {_fmt(v)}" for k, v in d.items()) + "}"

    return (
        _provenance(provenance)
        + f"left_camera_name: {check_camera_name(left_name)}\n"
        + f"right_camera_name: {check_camera_name(right_name)}\n"
        + "# x_right = R x_left + T (metres)\n"
        + _matrix("R", stereo.R, 3, 3)
        + _matrix("T", stereo.T, 3, 1)
        + f"baseline_m: {_fmt(stereo.baseline_m)}\n"
        + _matrix("E", stereo.E, 3, 3)
        + _matrix("F", stereo.F, 3, 3)
        + f"rms_px: {_fmt(stereo.rms_px)}\n"
        + f"left_rms_px: {_fmt(stereo.left.rms_px)}\n"
        + f"right_rms_px: {_fmt(stereo.right.rms_px)}\n"
        + f"epipolar_px: {_fmt(stereo.epipolar_px)}\n"
        + f"epipolar_rms_px: {_fmt(stereo.epipolar_rms_px)}\n"
        + f"views: {stereo.left.n_views}\n"
        + "sigma:\n"
        + f"  baseline_m: {_fmt(stereo.sigma_baseline_m)}\n"
        + f"  T_m: [{', '.join(_fmt(v) for v in stereo.sigma_T_m)}]\n"
        + f"  rotation_rad: [{', '.join(_fmt(v) for v in stereo.sigma_rotation_rad)}]\n"
        + f"  left: {sig(stereo.left.sigma)}\n"
        + f"  right: {sig(stereo.right.sigma)}\n"
    )


def read_stereo_yaml(path: str | Path) -> tuple[FloatArray, FloatArray]:
    """(R, T) of a stereo YAML written by :func:`stereo_to_yaml`."""
    p = Path(path)
    doc = load_yaml_file(p, error=CalibrationFileError)
    if not isinstance(doc, Mapping):
        raise CalibrationFileError(f"{p}: not a stereo calibration file")
    R = _read_matrix(doc, "R", 3, 3, str(p))
    T = _read_matrix(doc, "T", 3, 1, str(p)).ravel()
    if abs(np.linalg.det(R) - 1.0) > 1e-6 or np.abs(R @ R.T - np.eye(3)).max() > 1e-6:
        raise CalibrationFileError(f"{p}: R is not a rotation matrix")
    check_baseline(T, source=str(p), error=CalibrationFileError)
    return R, T


#: Baselines accepted from a file or message, m (a stereo rig is mm to tens of m wide).
MIN_BASELINE_M = 1e-4
MAX_BASELINE_M = 1e3


def check_baseline(
    T: FloatArray, *, source: str = "stereo extrinsics", error: type[InputError] = InputError
) -> None:
    """Refuse a stereo translation of zero, non-finite or absurd length.

    A zero baseline triangulates nothing (every frame lost with a misleading reason);
    1e300 m overflows. Accepted: ``MIN_BASELINE_M <= |T| <= MAX_BASELINE_M``.

    Raises:
        error: naming ``source`` and the length.
    """
    b = float(np.linalg.norm(np.asarray(T, float)))
    if not (np.isfinite(b) and MIN_BASELINE_M <= b <= MAX_BASELINE_M):
        raise error(
            f"{source}: baseline |T| = {b:g} m is outside {MIN_BASELINE_M:g}.."
            f"{MAX_BASELINE_M:g} m; recalibrate the stereo rig"
        )


def write_calibration_dir(
    out_dir: str | Path,
    stereo: StereoCalibration,
    *,
    left_name: str = "left",
    right_name: str = "right",
    provenance: Mapping[str, Any] | None = None,
) -> list[Path]:
    """Write left.yaml, right.yaml and stereo.yaml into ``out_dir`` as one set.

    All three are written in full before any is renamed into place
    (:func:`calib_ros.io.atomic.atomic_write_files`): a failure never leaves a new
    left.yaml beside an old stereo.yaml.
    """
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(
            f"cannot create output folder {out}: {err.strerror}; choose another `out`"
        ) from None
    files = calibration_files(
        stereo, left_name=left_name, right_name=right_name, provenance=provenance
    )
    atomic_write_files(out, {name: text.encode("utf-8") for name, text in files.items()})
    return [out / name for name in files]


def calibration_files(
    stereo: StereoCalibration,
    *,
    left_name: str = "left",
    right_name: str = "right",
    provenance: Mapping[str, Any] | None = None,
) -> dict[str, str]:
    """The texts of left.yaml, right.yaml and stereo.yaml (name -> text), not written."""
    return {
        "left.yaml": camera_info_to_yaml(
            stereo.camera_info("left", left_name), provenance=provenance
        ),
        "right.yaml": camera_info_to_yaml(
            stereo.camera_info("right", right_name), provenance=provenance
        ),
        "stereo.yaml": stereo_to_yaml(
            stereo, left_name=left_name, right_name=right_name, provenance=provenance
        ),
    }


def write_camera_yaml(
    path: str | Path, info: CameraInfoData, *, provenance: Mapping[str, Any] | None = None
) -> Path:
    """Write one camera YAML atomically."""
    p = Path(path)
    atomic_write_text(p, camera_info_to_yaml(info, provenance=provenance))
    return p


__all__ = [
    "calibration_files",
    "camera_info_from_yaml",
    "camera_info_to_yaml",
    "check_baseline",
    "check_camera_info",
    "check_camera_name",
    "read_camera_yaml",
    "read_stereo_yaml",
    "stereo_to_yaml",
    "write_calibration_dir",
    "write_camera_yaml",
]
