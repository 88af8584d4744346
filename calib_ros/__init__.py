"""calib_ros: stereo camera calibration and rigid-body tracking for ROS 2 labs.

The mathematics lives in :mod:`calib_ros.core` (numpy, scipy and OpenCV only, no
ROS import), file formats and bags in :mod:`calib_ros.io`, the renderer of
synthetic ground-truth data in :mod:`calib_ros.synth`, ROS 2 nodes in
:mod:`calib_ros.ros` and the command line in :mod:`calib_ros.cli`.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
