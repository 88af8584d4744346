"""Checks on input paths shared by every reader (bags, image files, YAML files).

A path that is not a regular file is refused before it is opened: opening a FIFO for
reading blocks until a writer appears (a hang), and a device may never end.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from calib_ros.core.errors import InputError


def check_regular_file(path: Path | str, *, what: str = "file",
                       error: type[InputError] = InputError) -> os.stat_result:
    """``os.stat`` of ``path``, refusing anything that is not an existing regular file.

    Args:
        path: the file to read.
        what: how the message names it ("bag file", "image", ...).
        error: the InputError subclass raised.

    Returns:
        The stat result (size, times) of the file.

    Raises:
        error: missing or not a regular file (a FIFO, device or folder).
    """
    p = Path(path)
    try:
        st = os.stat(p)
    except OSError as err:
        raise error(f"cannot read {what} {p}: {err.strerror or err}; check the path") from None
    if not stat.S_ISREG(st.st_mode):
        raise error(f"{what} {p} is not a regular file (a FIFO, device or folder); pass a "
                    "regular file")
    return st


__all__ = ["check_regular_file"]
