"""``python -m calib_ros`` is the ``calib-ros`` command."""

from calib_ros.cli.main import entry

entry()
