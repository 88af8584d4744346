"""The ROS 2 side of calib_ros: the only subpackage that imports rclpy and messages.

Modules (imported on use, so ``import calib_ros.ros.qos`` stays light):

- :mod:`~calib_ros.ros.calibrator_node`: ``CalibratorNode`` and the ``calibrator_node`` script.
- :mod:`~calib_ros.ros.tracker_node`: ``TrackerNode`` and the ``tracker_node`` script.
- :mod:`~calib_ros.ros.player`: ``BagPlayer``, a bag replayed as raw CDR (fast / recorded pace).
- :mod:`~calib_ros.ros.scripting`: ``ros_session()``, nodes composed in one process.
- :mod:`~calib_ros.ros.convert`: Image / CameraInfo / TransformStamped / Time conversions.
- :mod:`~calib_ros.ros.qos`: the image (best-effort) and latched QoS profiles.
- helpers of the node: ``calibrator_config``, ``calibrator_status``,
  ``worker``, ``driver``; of the tracker: ``tracker_config``,
  ``tracker_status``.
"""

import os as _os

# The command line and the nodes solve many small dense problems, the offline path with a
# process per core: multi-threaded BLAS only oversubscribes the cores there. Set before
# numpy loads, for these processes only (importing the library leaves BLAS alone); the
# environment wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")
