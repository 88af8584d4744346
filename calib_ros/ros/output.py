"""What the calibrator's ``save`` service writes: camera YAML files and the session.

A thin layer over :func:`calib_ros.io.camera_yaml.write_calibration_dir` (left.yaml,
right.yaml, stereo.yaml, written atomically) and
:func:`calib_ros.io.session.save_session`, so the node has one call to make.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from calib_ros.core.observations import Detection
from calib_ros.core.results import StereoCalibration
from calib_ros.core.targets import Target


def save_outputs(out_dir: Path | str, calibration: StereoCalibration, *,
                 views: Sequence[tuple[Detection, Detection]], target: Target,
                 left_name: str = "left", right_name: str = "right") -> list[Path]:
    """Write the calibration (and, when available, the session) into ``out_dir``.

    Args:
        out_dir: folder to create or update.
        calibration: the published stereo calibration.
        views: the stereo views it was computed from (saved in the session).
        target: the target seen.
        left_name, right_name: camera names written into the YAML files.

    Returns:
        The paths written.

    Raises:
        InputError: the folder cannot be written (message names the path and reason).
    """
    from calib_ros.io.camera_yaml import write_calibration_dir

    out = Path(out_dir)
    written = write_calibration_dir(out, calibration, left_name=left_name,
                                    right_name=right_name)
    paths = [Path(p) for p in written] if written is not None else [
        out / "left.yaml", out / "right.yaml", out / "stereo.yaml"]
    try:
        from calib_ros.io.session import save_session
    except ImportError:  # sessions are optional for the node
        return paths
    session_path = out / "session.json"
    save_session(session_path, target=target, views=list(views), calibration=calibration)
    paths.append(session_path)
    return paths


__all__ = ["save_outputs"]
