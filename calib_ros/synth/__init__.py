"""Synthetic ground truth: a stereo rig, a ray-cast renderer, target motions, scenes.

``calib-ros synth calibration`` (``calib_ros.cli.synth``) renders a bag with a
``truth.yaml`` (``calib_ros.io.truth``); the same seed gives identical pixels.
"""

from calib_ros.synth.render import RenderOptions, VisibleCorners, render_view, visible_corners
from calib_ros.synth.rig import StereoRig, default_rig, rig_from_config
from calib_ros.synth.scenes import CalibrationScene, calibration_scene, scene_from_truth, trihedral
from calib_ros.synth.trajectory import Keyframe, Trajectory, make_sequence

__all__ = [
    "CalibrationScene",
    "Keyframe",
    "RenderOptions",
    "StereoRig",
    "Trajectory",
    "VisibleCorners",
    "calibration_scene",
    "default_rig",
    "make_sequence",
    "render_view",
    "rig_from_config",
    "scene_from_truth",
    "trihedral",
    "visible_corners",
]
