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
import re
import shutil
import stat
import tempfile
import time
from collections.abc import Callable, Collection, Iterator, Mapping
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


#: Name of the marker file inside every folder the package built itself (a report folder,
#: a bag folder): only such a folder, or a regular file, is ever replaced.
MARKER = ".calib_ros"

#: Leftovers of a killed write older than this are removed by the next write there, s.
LEFTOVER_AGE_S = 60.0

# mkstemp/mkdtemp names made here: "." + target name + "." + 8 random characters + suffix.
_LEFTOVER = re.compile(r"^\..+\.[A-Za-z0-9_]{8}\.(tmp|partial|old)$")


def umask_mode(base: int = 0o666) -> int:
    """``base`` with the process umask applied (what ``open()`` would give a new file)."""
    mask = os.umask(0)
    os.umask(mask)
    return base & ~mask


def check_replaceable(path: Path | str) -> None:
    """Refuse a destination that is neither missing nor a regular file.

    A rename replaces whatever sits at the target: a device node, a FIFO, a socket or a
    symbolic link would be destroyed (or, for a folder, the rename fails late). Checked
    with ``lstat`` so that a symlink is refused, not followed.

    Raises:
        InputError: ``path`` exists and is not a regular file.
    """
    p = Path(path)
    try:
        st = os.lstat(p)
    except FileNotFoundError:
        return
    except OSError as err:
        raise _input_error(p, err) from err
    if not stat.S_ISREG(st.st_mode):
        kind = ("a folder" if stat.S_ISDIR(st.st_mode) else
                "a symbolic link" if stat.S_ISLNK(st.st_mode) else
                "a device, FIFO or socket")
        raise InputError(f"cannot write {p}: it is {kind}, not a regular file; calib_ros only "
                         "replaces regular files; choose another output path")


def clean_leftovers(folder: Path | str, *, max_age_s: float = LEFTOVER_AGE_S) -> int:
    """Remove the hidden temporaries a killed write left in ``folder``.

    Only names this module makes are touched: files ``.NAME.XXXXXXXX.tmp`` and folders
    ``.NAME.XXXXXXXX.partial`` / ``.NAME.XXXXXXXX.old`` (8 random characters), and only
    when older than ``max_age_s`` (a younger one may belong to a write running now).

    Returns:
        The number of leftovers removed.
    """
    removed = 0
    now = time.time()
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return 0
    for entry in entries:
        name = entry.name
        if not _LEFTOVER.match(name):
            continue
        try:
            st = entry.stat(follow_symlinks=False)
        except OSError:
            continue
        if now - st.st_mtime < max_age_s:
            continue
        with contextlib.suppress(OSError):
            if name.endswith(".tmp") and stat.S_ISREG(st.st_mode):
                os.unlink(entry.path)
                removed += 1
            elif name.endswith((".partial", ".old")) and stat.S_ISDIR(st.st_mode):
                shutil.rmtree(entry.path)
                removed += 1
    return removed


def check_writable_folder(folder: Path | str, *, what: str = "output folder") -> Path:
    """Create ``folder`` (and parents) if missing and check a file can be made there.

    Called before a run writes its first file, so that a folder that cannot be written
    fails at once, not after other outputs were written.

    Raises:
        InputError: the folder cannot be created, is not a folder, or is not writable.
    """
    p = Path(folder)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        reason = _REASONS.get(err.errno or -1, err.strerror or str(err))
        raise InputError(f"cannot create {what} {p}: {reason}; choose another path") from None
    try:
        fd, probe = tempfile.mkstemp(prefix=".calib_ros.", suffix=".tmp", dir=p)
    except OSError as err:
        reason = _REASONS.get(err.errno or -1, err.strerror or str(err))
        raise InputError(f"cannot write into {what} {p}: {reason}; choose another "
                         "path") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)
    return p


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

    A destination that exists and is not a regular file (a device node, FIFO, symlink or
    folder) is refused before anything is written (:func:`check_replaceable`); new files
    get the mode the process umask gives (``0666 & ~umask``); hidden leftovers of an
    earlier killed write in ``folder`` are removed first (:func:`clean_leftovers`).

    Raises:
        InputError: the folder is missing or read-only, the disk is full, or a
            destination is not a regular file.
    """
    folder = Path(folder)
    for name in files:
        check_replaceable(folder / name)
    clean_leftovers(folder)
    mode = umask_mode()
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
                os.chmod(tmp, mode)  # mkstemp makes 0600; a new file honours the umask
            except OSError as err:
                raise _input_error(path, err) from err
        for tmp, path in temps:
            try:
                check_replaceable(path)  # may have appeared while we were writing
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


def check_replaceable_folder(final: Path, owned: Callable[[Path], bool] | None = None) -> None:
    """Refuse to replace ``final`` unless it is a plain folder the tool may replace.

    Refused: anything that is not a folder (a file, device, FIFO, symlink), the working
    folder or one of its parents, a mount point, and (when ``owned`` is given) a folder
    for which ``owned`` is false.

    Raises:
        InputError: naming ``final`` and why it is kept.
    """
    try:
        st = os.lstat(final)
    except FileNotFoundError:
        return
    except OSError as err:
        raise _input_error(final, err) from err
    if not stat.S_ISDIR(st.st_mode):
        raise InputError(f"cannot replace {final}: it is not a folder (a file, link or "
                         "device); choose another output path")
    here = Path.cwd().resolve()
    real = final.resolve()
    if real == here or real in here.parents or os.path.ismount(real):
        raise InputError(f"cannot replace {final}: it is the working folder, one of its "
                         "parents or a mount point; choose another output path")
    if owned is not None and not owned(final):
        raise InputError(f"cannot replace {final}: it holds files calib_ros did not write; "
                         "choose another output path (nothing was deleted)")


@contextlib.contextmanager
def atomic_directory(final: Path | str, *, overwrite: bool = False,
                     owned: Callable[[Path], bool] | None = None) -> Iterator[Path]:
    """Build a folder under a temporary name next to ``final``, then rename it into place.

    Missing parent folders of ``final`` are created. On success the temporary
    folder becomes ``final``; with ``overwrite`` an existing ``final`` is first
    moved aside, then removed after the rename (restored if the rename fails).
    On an exception the temporary folder is removed and ``final`` is untouched.

    Only a plain folder is ever replaced (:func:`check_replaceable_folder`: never a file,
    device, symlink, the working folder or a mount point; with ``owned``, only a folder
    it accepts). Leftovers of an earlier killed build next to ``final`` are removed.

    Args:
        final: the folder to create.
        overwrite: replace an existing ``final`` instead of refusing.
        owned: predicate telling whether an existing ``final`` may be replaced.

    Yields:
        The (existing, empty) temporary folder to fill, on the same filesystem.

    Raises:
        InputError: ``final`` exists and ``overwrite`` is false, or the folder
            cannot be created (read-only, full disk).
    """
    final = Path(final)
    if final.exists() and not overwrite:
        raise InputError(f"{final} exists; set `overwrite` or choose another `out`")
    if overwrite:
        check_replaceable_folder(final, owned)
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        clean_leftovers(final.parent)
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
            check_replaceable_folder(final, owned)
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


@contextlib.contextmanager
def atomic_merge(folder: Path | str, *, ours: Collection[str] = (),
                 overwrite: bool = False, last: str | None = None) -> Iterator[Path]:
    """Add a set of files to an existing folder without touching anything else in it.

    The files are built in a hidden ``.NAME.XXXXXXXX.partial`` folder inside ``folder``
    (same filesystem), then each is renamed into place (``last`` after all others, so
    that e.g. report.html only appears once its images are there). Files listed in
    ``ours`` (written by an earlier run) that the new set does not contain are removed;
    nothing else is ever deleted. A name that exists, is not in ``ours`` and is not
    ``overwrite``-able is refused before anything is moved; so is any destination that
    is not a regular file (:func:`check_replaceable`).

    Args:
        folder: an existing folder (``.`` works).
        ours: names of the files an earlier run of the same writer left there.
        overwrite: also replace same-named files not in ``ours``.
        last: the name to rename last.

    Yields:
        The temporary folder to fill (plain files only).

    Raises:
        InputError: a name collides with a file calib_ros did not write (without
            ``overwrite``), a destination is not a regular file, or a write fails.
    """
    folder = Path(folder)
    clean_leftovers(folder)
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{folder.resolve().name or 'out'}.",
                                    suffix=".partial", dir=folder))
    except OSError as err:
        raise _input_error(folder, err) from err
    try:
        yield tmp
        names = sorted(os.listdir(tmp), key=lambda n: n == last)
        for name in names:
            target = folder / name
            check_replaceable(target)
            if target.exists() and name not in ours and not overwrite:
                raise InputError(f"{target} exists and was not written by calib_ros; "
                                 "pass --force or choose another folder (nothing was "
                                 "changed)")
        for name in names:
            try:
                os.replace(tmp / name, folder / name)
            except OSError as err:
                raise _input_error(folder / name, err) from err
        for name in set(ours) - set(names):
            stale = folder / name
            if os.sep not in name and name not in (".", "..") and stale.is_file() \
                    and not stale.is_symlink():
                with contextlib.suppress(OSError):
                    stale.unlink()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    _fsync_dir(folder)


__all__ = [
    "LEFTOVER_AGE_S",
    "MARKER",
    "atomic_directory",
    "atomic_merge",
    "atomic_write_bytes",
    "atomic_write_files",
    "atomic_write_text",
    "check_replaceable",
    "check_replaceable_folder",
    "check_writable_folder",
    "clean_leftovers",
    "umask_mode",
]
