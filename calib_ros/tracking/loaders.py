"""Tracker input files: bodies YAML, stereo calibration folder, world frame YAML."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import CalibrationFileError, InputError
from calib_ros.core.rotation import rotvec_to_matrix
from calib_ros.tracking.bodies import Body, bodies_from_mapping
from calib_ros.tracking.frames import WorldFrame

FloatArray = NDArray[np.float64]


def load_bodies(path: Path | str) -> tuple[Body, ...]:
    """Bodies of a ``bodies.yaml`` (strict YAML: duplicate keys are errors).

    Args:
        path: the ``bodies.yaml`` file.

    Returns:
        The validated bodies, in file order.

    Raises:
        InputError: unreadable file or invalid bodies (the message names file and body).
    """
    from calib_ros.io.yaml_util import load_yaml_file

    p = Path(path)
    return bodies_from_mapping(load_yaml_file(p), source=str(p))


def load_stereo_calibration(folder: Path | str
                            ) -> tuple[CameraModel, CameraModel, FloatArray, FloatArray]:
    """(left, right, R, T) from ``left.yaml``, ``right.yaml``, ``stereo.yaml`` in ``folder``.

    Args:
        folder: the calibration folder, as the calibrator writes it.

    Returns:
        The left and right cameras and the extrinsics, x_right = R x_left + T (T in m).

    Raises:
        CalibrationFileError: a missing or malformed file.
    """
    from calib_ros.io.camera_yaml import read_camera_yaml, read_stereo_yaml

    d = Path(folder)
    if not d.is_dir():
        raise CalibrationFileError(f"{d} is not a folder; `calibration` takes the folder "
                                   "holding left.yaml, right.yaml and stereo.yaml")
    left = read_camera_yaml(d / "left.yaml").camera
    right = read_camera_yaml(d / "right.yaml").camera
    R, T = read_stereo_yaml(d / "stereo.yaml")
    return left, right, R, T


def load_world_frame(path: Path | str) -> WorldFrame:
    """Load a world frame YAML file.

    Keys: ``frame_id``, ``t`` (3, m) and ``R`` (9, row-major) or ``rvec`` (3): the pose of
    the world in the left camera, x_left = R x_world + t; optional ``gravity`` (3 numbers:
    its direction in the world frame, any length).

    Args:
        path: the YAML file.

    Returns:
        The world frame.

    Raises:
        InputError: unreadable or malformed.
    """
    from calib_ros.io.yaml_util import load_yaml_file

    p = Path(path)
    d = load_yaml_file(p)
    if not isinstance(d, dict) or "t" not in d or ("R" not in d and "rvec" not in d):
        raise InputError(f"{p}: a world frame needs frame_id, t (3 numbers, m) and R (9 "
                         "numbers) or rvec (3 numbers): the pose of the world in the left camera")
    try:
        R = np.array(d["R"], float).reshape(3, 3) if "R" in d else \
            rotvec_to_matrix(np.array(d["rvec"], float).reshape(3))
        t = np.array(d["t"], float).reshape(3)
        g = None if d.get("gravity") is None else np.array(d["gravity"], float).reshape(3)
    except (TypeError, ValueError) as err:
        raise InputError(f"{p}: malformed world pose ({err})") from None
    try:
        return WorldFrame(str(d.get("frame_id", "world")), R, t, g)
    except InputError as err:
        raise InputError(f"{p}: {err}") from None


__all__ = ["load_bodies", "load_stereo_calibration", "load_world_frame"]
