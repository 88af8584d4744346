"""Rigid-body tracking: markers, bodies, rigid fits, kinematics, the trackers and the API."""

import logging
import os
import sys
from pathlib import Path


def _compile_pending(package_dir: Path) -> bool:
    """Whether importing the tracker will compile its numba kernels (no cache for this Python).

    numba caches each kernel in ``__pycache__`` beside its module (``*.py311.nbi`` and
    ``.nbc`` for Python 3.11); without an index for this Python there, the imports compile
    every kernel (about a minute; docs/ARCHITECTURE.md "Compiled kernels"). Only where that
    folder can be written (numba then uses it): a read-only install caches in numba's user
    folder, which this does not look into (no message there).
    """
    cache = package_dir / "__pycache__"
    if not os.access(cache if cache.is_dir() else package_dir, os.W_OK):
        return False
    tag = f".py{sys.version_info[0]}{sys.version_info[1]}.nbi"
    return not (cache.is_dir() and any(p.name.endswith(tag) for p in cache.iterdir()))


if _compile_pending(Path(__file__).parent):
    # a minute's silence at the first start after an install would look like a hang
    logging.getLogger(__name__).warning(
        "compiling the tracker's numba kernels once (the first start after an install or an "
        "update: about a minute; later starts load them from numba's cache) ...")

from calib_ros.tracking.api import BodyTrack, TrackRun, track_bag  # noqa: E402

__all__ = ["BodyTrack", "TrackRun", "track_bag"]
