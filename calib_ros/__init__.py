"""calib_ros: stereo camera calibration and rigid-body tracking for ROS 2 labs.

The mathematics lives in :mod:`calib_ros.core` (numpy, scipy and OpenCV only, no
ROS import), file formats and bags in :mod:`calib_ros.io`, the renderer of
synthetic ground-truth data in :mod:`calib_ros.synth`, ROS 2 nodes in
:mod:`calib_ros.ros` and the command line in :mod:`calib_ros.cli`.
"""

import os as _os

# Calibration and tracking solve many small dense problems, and the offline path runs a
# process per core: multi-threaded BLAS only oversubscribes the cores there (measured: a
# 1300 x 80 SVD 20x slower on a loaded 2-core machine). Set before numpy loads; an
# explicit setting in the environment wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

__version__ = "0.1.0"

__all__ = ["__version__"]
