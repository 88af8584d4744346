"""calib_ros: stereo camera calibration and rigid-body tracking for ROS 2 labs.

The library API (ROS-free, typed keyword arguments):

- :func:`calibrate_bag`, :func:`calibrate_images`, :func:`resolve_session` return a
  :class:`CalibrationRun`; :func:`write_run` writes its YAML files, session and report;
  :func:`make_target` describes the board (:mod:`calib_ros.calibration.api`).
- :func:`track_bag` returns a :class:`TrackRun` (:mod:`calib_ros.tracking.api`).

Layers: :mod:`calib_ros.core` (shared geometry: camera models, rotations, targets,
observations, triangulation, errors), :mod:`calib_ros.calibration` and
:mod:`calib_ros.tracking` (the two pipelines), :mod:`calib_ros.io` (files and bags),
:mod:`calib_ros.synth` (renderer of ground-truth data), :mod:`calib_ros.ros` (the rclpy
nodes) and :mod:`calib_ros.cli` (the ``calib-ros`` command). Names are imported on first
use, so ``import calib_ros`` stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

#: public name -> module that defines it (imported on first access)
_EXPORTS: dict[str, str] = {
    "CalibrationRun": "calib_ros.calibration.api",
    "SolveSettings": "calib_ros.calibration.api",
    "calibrate_bag": "calib_ros.calibration.api",
    "calibrate_images": "calib_ros.calibration.api",
    "resolve_session": "calib_ros.calibration.api",
    "write_run": "calib_ros.calibration.api",
    "make_target": "calib_ros.core.targets",
    "TrackRun": "calib_ros.tracking.api",
    "track_bag": "calib_ros.tracking.api",
}


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'calib_ros' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])


__all__ = ["__version__", *sorted(_EXPORTS)]
