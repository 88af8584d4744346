"""What the calibrator's ``save`` service writes: camera YAML files and the session.

left.yaml, right.yaml, stereo.yaml (:func:`calib_ros.io.camera_yaml.calibration_files`)
and session.json (:func:`calib_ros.io.session.session_to_json`: the corners of the views
used) are written as one atomic set (:func:`calib_ros.io.atomic.atomic_write_files`), so
the node has one call to make and a failure leaves the old set whole.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from calib_ros.core.observations import Detection
from calib_ros.core.results import StereoCalibration
from calib_ros.core.targets import Target
from calib_ros.io.atomic import atomic_write_files, check_writable_folder
from calib_ros.io.camera_yaml import calibration_files
from calib_ros.io.session import Session, session_to_json


def save_outputs(out_dir: Path | str, calibration: StereoCalibration, *,
                 views: Sequence[tuple[Detection, Detection]], target: Target,
                 left_name: str = "left", right_name: str = "right",
                 source: Mapping[str, Any] | None = None,
                 detector: Mapping[str, Any] | None = None,
                 stats: Mapping[str, int] | None = None) -> list[Path]:
    """Write the camera YAML files and the session into ``out_dir``.

    Args:
        out_dir: folder to create or update.
        calibration: the published stereo calibration.
        views: the stereo views it was computed from (saved in the session).
        target: the target seen.
        left_name: left camera name written into its YAML file.
        right_name: right camera name written into its YAML file.
        source: where the images came from, written into the session (JSON-able).
        detector: detector settings, written into the session (JSON-able).
        stats: counts of views kept and dropped, written into the session.

    Returns:
        The paths written.

    Raises:
        InputError: the folder cannot be written (message names the path and reason).
    """
    out = check_writable_folder(out_dir)
    files = calibration_files(calibration, left_name=left_name, right_name=right_name)
    if views:
        session = Session(target=target, image_size_left=views[0][0].image_size,
                          image_size_right=views[0][1].image_size,
                          pairs=tuple((left, right) for left, right in views),
                          source=dict(source or {}), detector=dict(detector or {}),
                          stats=dict(stats or {}))
        files["session.json"] = session_to_json(session)
    # One set: a full disk leaves all four old files, never new YAML beside an old session.
    atomic_write_files(out, {name: text.encode("utf-8") for name, text in files.items()})
    return [out / name for name in files]


__all__ = ["save_outputs"]
