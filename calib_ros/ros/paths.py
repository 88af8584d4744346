"""File parameters of the nodes: ``package://`` URLs and paths relative to the params file.

A file parameter (``bodies_file``, ``world_file``, ``calibration_dir``) may be

- ``package://<pkg>/<path>``: ``<path>`` in the package's share folder
  (ament_index_python, as ``ros2 run``/colcon installs set up); for calib_ros itself a
  source checkout (``pip install -e .``) is used when no share folder is installed;
- absolute;
- relative: to the working directory if it exists there, else to the folder of each
  ``--params-file`` given on the command line (in order), so that
  ``--params-file install/calib_ros/share/calib_ros/config/tracker.yaml`` with
  ``bodies_file: bodies.yaml`` finds the file beside the params file.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from calib_ros.core.errors import InputError

_SCHEME = "package://"


def params_file_dirs(argv: Sequence[str]) -> list[Path]:
    """Folders of the ``--params-file FILE`` arguments in ``argv`` (ROS arguments)."""
    dirs: list[Path] = []
    args = list(argv)
    for k, flag in enumerate(args[:-1]):
        if flag == "--params-file" and args[k + 1]:
            dirs.append(Path(args[k + 1]).resolve().parent)
    return dirs


def _package_share(pkg: str) -> Path:
    try:
        from ament_index_python.packages import (
            PackageNotFoundError,
            get_package_share_directory,
        )
        try:
            return Path(get_package_share_directory(pkg))
        except (PackageNotFoundError, LookupError, ValueError, OSError):  # OSError: no index
            pass
    except ImportError:  # pragma: no cover - ament_index_python ships with rclpy
        pass
    if pkg == "calib_ros":  # a source checkout (pip install -e .): config/ beside the package
        root = Path(__file__).resolve().parents[2]
        if (root / "package.xml").is_file():
            return root
    raise InputError(f"package {pkg!r} is not found in the ament index (AMENT_PREFIX_PATH); "
                     "source the workspace's setup script (colcon), set AMENT_PREFIX_PATH to "
                     "the venv (pip installs), or give an absolute path")


def resolve_file(value: str, search_dirs: Sequence[Path] = ()) -> str:
    """The path a file parameter names (module docstring); "" stays "".

    Raises:
        InputError: a ``package://`` URL whose package is unknown or malformed.
    """
    if not value:
        return value
    if value.startswith(_SCHEME):
        pkg, _, rest = value[len(_SCHEME):].partition("/")
        if not pkg or not rest:
            raise InputError(f"{value!r} is not of the form package://<package>/<path>")
        return str(_package_share(pkg) / rest)
    path = Path(value).expanduser()
    if path.is_absolute() or path.exists():
        return str(path)
    for folder in search_dirs:
        if (folder / path).exists():
            return str(folder / path)
    return str(path)


__all__ = ["params_file_dirs", "resolve_file"]
