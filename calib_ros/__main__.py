"""``python -m calib_ros`` is the ``calib-ros`` command."""

import sys

from calib_ros.cli.main import main

sys.exit(main())
