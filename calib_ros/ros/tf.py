"""tf2_msgs/msg/TFMessage, and why it may be missing.

There is no tf2_msgs wheel on PyPI: ``./dev setup`` builds the message package from its
.msg with the rosidl generators of the wheels (tools/build_tf2_msgs.sh); a ROS install
has it from rosdep (package.xml). Without it the nodes log :data:`TF_MISSING` once at
start-up and publish no /tf or /tf_static.
"""

from __future__ import annotations

try:
    from tf2_msgs.msg import TFMessage
except ImportError:  # depends on the environment: see TF_MISSING
    TFMessage = None

#: The start-up log line's reason and remedy when tf2_msgs is missing.
TF_MISSING = ("tf2_msgs is not installed in this Python, so no tf is published; install it "
              "with tools/build_tf2_msgs.sh (pip installs; ./dev setup runs it) or rosdep "
              "(ROS installs: ros-jazzy-tf2-msgs)")

__all__ = ["TF_MISSING", "TFMessage"]
