"""ament_python package setup: installs into the ament layout for colcon, and works with pip."""

from glob import glob

from setuptools import find_packages, setup

package_name = "calib_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(include=[package_name, f"{package_name}.*"]),
    package_data={package_name: ["py.typed"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{package_name}"]),
        (f"share/{package_name}", ["package.xml"]),
        (f"share/{package_name}/config", sorted(glob("config/*.yaml") + glob("config/*.xml"))),
    ],
    python_requires=">=3.10",
    install_requires=[
        "numpy",
        "numba",  # compiles the tracker's per-frame kernels (hand-written loops)
        "scipy",
        "opencv-python-headless",
        "PyYAML",
        "rosbags",
        "mcap",
        "zstandard",
        "lz4",
        "tqdm",
        "matplotlib",
        "plotly",  # its plotly.js bundle draws the report's figures in the browser
    ],
    extras_require={
        "ros": ["ros-jazzy-rclpy[fastrtps]", "ros-jazzy-common-interfaces"],
        "test": [
            "pytest",
            "pytest-timeout",
            "pytest-xdist",
            "hypothesis",
            "ruff",
            "mypy",
            "mcap-ros2-support",
            "catkin_pkg",
            "colcon-core",
            "colcon-python-setup-py",
            "colcon-ros",
            "colcon-package-selection",
            "colcon-library-path",
        ],
    },
    zip_safe=False,
    maintainer="calib_ros developers",
    maintainer_email="calib_ros@example.org",
    description="Stereo calibration and rigid-body tracking for ROS 2.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "calib-ros = calib_ros.cli.main:entry",
            "calibrator_node = calib_ros.ros.entry:calibrator_main",
            "tracker_node = calib_ros.ros.entry:tracker_main",
        ],
    },
)
