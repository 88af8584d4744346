"""What the calibrator's ``save`` service writes: camera YAML files and the session.

A thin layer over :func:`calib_ros.io.camera_yaml.write_calibration_dir` (left.yaml,
right.yaml, stereo.yaml, written atomically) and
:func:`calib_ros.io.session.save_session` (session.json: the corners
of the views used), so the node has one call to make.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from calib_ros.core.observations import Detection
from calib_ros.core.results import StereoCalibration
from calib_ros.core.targets import Target
from calib_ros.io.camera_yaml import write_calibration_dir
from calib_ros.io.session import Session, save_session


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
        left_name, right_name: camera names written into the YAML files.
        source, detector, stats: provenance written into the session (JSON-able).

    Returns:
        The paths written.

    Raises:
        InputError: the folder cannot be written (message names the path and reason).
    """
    out = Path(out_dir)
    paths = [Path(p) for p in write_calibration_dir(out, calibration, left_name=left_name,
                                                     right_name=right_name)]
    if views:
        session_path = out / "session.json"
        session = Session(target=target, image_size_left=views[0][0].image_size,
                          image_size_right=views[0][1].image_size,
                          pairs=tuple((left, right) for left, right in views),
                          source=dict(source or {}), detector=dict(detector or {}),
                          stats=dict(stats or {}))
        save_session(session_path, session)
        paths.append(session_path)
    return paths


__all__ = ["save_outputs"]
