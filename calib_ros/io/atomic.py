"""Atomic file and folder writes: a temporary sibling, fsync, then one rename.

Hand-written (the standard library has no atomic-write helper): a reader never
sees a half-written file or folder, and a failure leaves nothing behind. The
temporary lives in the destination's own folder so that ``os.replace`` is a
rename on one filesystem, never a copy.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path

from calib_ros.core.errors import InputError

_REASONS = {
    errno.EACCES: "permission denied (read-only folder?)",
    errno.EPERM: "permission denied",
    errno.EROFS: "read-only filesystem",
    errno.ENOSPC: "no space left on device",
    errno.EDQUOT: "disk quota exceeded",
    errno.ENOENT: "parent folder does not exist",
    errno.ENOTDIR: "a parent of the path is not a folder",
}


def _input_error(path: Path, err: OSError, *, action: str = "write") -> InputError:
    reason = _REASONS.get(err.errno or -1, err.strerror or str(err))
    return InputError(f"cannot {action} {path}: {reason}; choose another output path")


def _fsync_dir(folder: Path) -> None:
    # Make the rename itself durable; not every filesystem allows opening a folder.
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def atomic_write_bytes(path: Path | str, data: bytes) -> None:
    """Write ``data`` to ``path`` so that ``path`` is either old or complete.

    Args:
        path: destination file; its parent folder must exist.
        data: the whole content.

    Raises:
        InputError: the folder is missing or read-only, or the disk is full
            (the message names ``path``); no temporary file is left.
    """
    path = Path(path)
    atomic_write_files(path.parent if str(path.parent) else Path("."), {path.name: data})


def atomic_write_files(folder: Path | str, files: Mapping[str, bytes]) -> None:
    """Write a set of files into ``folder``: every file is either old or complete.

    All contents are written and synced to temporary files first; only then are they
    renamed into place, one after the other. A failure while writing (full disk, a kill)
    leaves every old file untouched and no temporary behind; the renames themselves take
    microseconds, so a set (e.g. left.yaml, right.yaml, stereo.yaml) is never left with a
    mix of old and new files except by a crash inside that window.

    Raises:
        InputError: the folder is missing or read-only, or the disk is full.
    """
    folder = Path(folder)
    temps: list[tuple[Path, Path]] = []
    try:
        for name, data in files.items():
            path = folder / name
            try:
                fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp",
                                                dir=folder)
            except OSError as err:
                raise _input_error(path, err) from err
            tmp = Path(tmp_name)
            temps.append((tmp, path))
            try:
                with os.fdopen(fd, "wb") as fh:
                    fh.write(data)
                    fh.flush()
                    os.fsync(fh.fileno())
                os.chmod(tmp, 0o644)
            except OSError as err:
                raise _input_error(path, err) from err
        for tmp, path in temps:
            try:
                os.replace(tmp, path)
            except OSError as err:
                raise _input_error(path, err) from err
    except BaseException:
        for tmp, _ in temps:
            with contextlib.suppress(OSError):
                tmp.unlink()
        raise
    _fsync_dir(folder)


def atomic_write_text(path: Path | str, text: str, *, encoding: str = "utf-8") -> None:
    """Write ``text`` atomically (see :func:`atomic_write_bytes`)."""
    atomic_write_bytes(path, text.encode(encoding))


@contextlib.contextmanager
def atomic_directory(final: Path | str, *, overwrite: bool = False) -> Iterator[Path]:
    """Build a folder under a temporary name next to ``final``, then rename it into place.

    Missing parent folders of ``final`` are created. On success the temporary
    folder becomes ``final``; with ``overwrite`` an existing ``final`` is first
    moved aside, then removed after the rename (restored if the rename fails).
    On an exception the temporary folder is removed and ``final`` is untouched.

    Args:
        final: the folder to create.
        overwrite: replace an existing ``final`` instead of refusing.

    Yields:
        The (existing, empty) temporary folder to fill, on the same filesystem.

    Raises:
        InputError: ``final`` exists and ``overwrite`` is false, or the folder
            cannot be created (read-only, full disk).
    """
    final = Path(final)
    if final.exists() and not overwrite:
        raise InputError(f"{final} exists; set `overwrite` or choose another `out`")
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".partial",
                                    dir=final.parent))
    except OSError as err:
        raise _input_error(final, err, action="create") from err
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    try:
        if final.exists():
            if not overwrite:  # appeared while we were writing
                raise InputError(f"{final} exists; set `overwrite` or choose another `out`")
            old = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".old",
                                        dir=final.parent))
            os.replace(final, old / final.name)
            try:
                os.replace(tmp, final)
            except OSError:
                os.replace(old / final.name, final)
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
    except OSError as err:
        shutil.rmtree(tmp, ignore_errors=True)
        raise _input_error(final, err) from err
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _fsync_dir(final.parent)

__all__ = ["atomic_directory", "atomic_write_bytes", "atomic_write_files", "atomic_write_text"]
