"""Test-wide settings: ROS 2 stays on localhost with its own domain id per test process."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
BAGS = ROOT / "bags"

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # as the CLI sets
    os.environ.setdefault(_var, "1")
# One domain per test process (ids above 232 fail); tests that spawn a second process pass it on.
os.environ.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))
# pytest-xdist workers inherit the controller's environment, domain included: each worker
# gets its own, derived from the controller's pid (the workers' parent) and the worker's
# index, so no two workers of one run share a domain (node tests would see each other's
# topics) and concurrent runs rarely do.
if (_worker := os.environ.get("PYTEST_XDIST_WORKER")) is not None:
    _count = max(1, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
    _slots = max(1, 132 // _count)
    os.environ["ROS_DOMAIN_ID"] = str(
        100 + _count * (os.getppid() % _slots) + int(_worker.removeprefix("gw")) % _count)
os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(ROOT / "config" / "fastdds_shm.xml"))


@pytest.fixture(scope="session")
def bags_dir() -> Path:
    """The committed sample bags."""
    return BAGS


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return ROOT


#: Whole-process or end-to-end test files: marked ``slow`` (the fast loop skips them).
_SLOW_FILES = {"test_ros_crossprocess.py", "test_ros_readme.py", "test_ros_example.py",
               "test_ros_entry.py",
               "test_api.py", "test_cli_fisheye.py", "test_tracking_fisheye_scene.py",
               "test_types.py"}  # mypy: about 60 s with a cold cache on a loaded machine


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Markers by layer: ``ros`` for node tests, ``slow`` for whole-process runs."""
    for item in items:
        name = item.path.name
        if name.startswith("test_ros_"):
            item.add_marker(pytest.mark.ros)
        if name in _SLOW_FILES:
            item.add_marker(pytest.mark.slow)
