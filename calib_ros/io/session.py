"""Saved sessions: the detected corners of a run, so a calibration can be re-solved.

A session is a JSON file (format documented in ``docs/SESSION_FORMAT.md``) holding
the target, the image size of each camera, the detector options, the view-selection
statistics and, per kept view, the detected corner ids and pixel coordinates of each
camera — never images. Floats are written by Python's ``repr`` (shortest string that
reads back to the same double), so a loaded session reproduces the original
:class:`~calib_ros.core.observations.Detection` arrays bit for bit and a re-solve gives
the original result exactly.

Every problem with a file is a :class:`~calib_ros.core.errors.SessionError` whose one-line
message names the file and the fix.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calib_ros import __version__
from calib_ros.core.errors import InputError, SessionError
from calib_ros.core.observations import Detection
from calib_ros.core.targets import Target, target_from_description
from calib_ros.io.atomic import atomic_write_text

#: Value of the ``format`` key of every session file.
SESSION_FORMAT = "calib_ros.session"
#: Version written by this build.
SESSION_VERSION = 1
#: Versions this build reads.
SUPPORTED_VERSIONS: tuple[int, ...] = (1,)

_RESAVE = "re-run with `save_session`"

Pair = tuple[Detection, Detection | None]


def _now_utc() -> str:
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


@dataclass(frozen=True, slots=True, eq=False, kw_only=True)
class Session:
    """The detections of one run and how they were obtained.

    Attributes:
        target: the target detected.
        image_size_left: (width, height) of the left (or only) camera, px.
        image_size_right: (width, height) of the right camera, px; None for a mono session.
        pairs: per kept view, (left detection, right detection or None for mono), in
            the order the views are handed to the solver.
        source: where the frames came from (e.g. ``{"bag": ..., "topics": [...]}`` or
            ``{"images": [globs]}``); JSON-able values.
        detector: the detector options, by name; JSON-able values.
        stats: view-selection counts by reason (e.g. ``{"kept": 60, "blurred": 12}``).
        created: creation time, ISO 8601 (UTC).
        version: session format version (:data:`SESSION_VERSION` when written here).
        package_version: calib_ros version that wrote the file.
    """

    target: Target
    image_size_left: tuple[int, int]
    image_size_right: tuple[int, int] | None
    pairs: tuple[Pair, ...]
    source: dict[str, Any] = field(default_factory=dict)
    detector: dict[str, Any] = field(default_factory=dict)
    stats: dict[str, int] = field(default_factory=dict)
    created: str = field(default_factory=_now_utc)
    version: int = SESSION_VERSION
    package_version: str = __version__

    @property
    def is_stereo(self) -> bool:
        """True when the session holds two cameras."""
        return self.image_size_right is not None

    @property
    def left(self) -> tuple[Detection, ...]:
        """The left (or only) camera's detections, in view order."""
        return tuple(p[0] for p in self.pairs)

    @property
    def right(self) -> tuple[Detection, ...]:
        """The right camera's detections, in view order (empty for mono)."""
        return tuple(p[1] for p in self.pairs if p[1] is not None)


# ---------------------------------------------------------------------------- writing


def _jsonable(value: object) -> object:
    """``json.dumps`` fallback for paths and numpy values found in source/detector dicts."""
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (set, frozenset)):
        return sorted(value)
    raise TypeError(f"{type(value).__name__} value {value!r} cannot be written to JSON")


def _camera_entry(det: Detection, size: tuple[int, int], view_stamp: int,
                  where: str) -> dict[str, object]:
    if det.image_size != tuple(size):
        raise SessionError(f"{where}: detection from a {det.image_size} image in a session of "
                           f"{tuple(size)} images; calibrate one resolution per session")
    entry: dict[str, object] = {
        "ids": [int(i) for i in det.point_ids],
        "uv": [[float(u), float(v)] for u, v in det.image_points],
        "sharpness": float(det.sharpness) if math.isfinite(det.sharpness) else None,
    }
    if det.stamp_ns != view_stamp:
        entry["stamp_ns"] = int(det.stamp_ns)
    return entry


def session_to_json(session: Session) -> str:
    """The JSON text of a session (header indented, one line per view).

    Raises:
        SessionError: a detection's image size differs from its camera's, a mono/stereo
            mismatch between ``image_size_right`` and the pairs, or a non-JSON value.
    """
    stereo = session.is_stereo
    sizes = {"left": [int(v) for v in session.image_size_left]}
    if session.image_size_right is not None:
        sizes["right"] = [int(v) for v in session.image_size_right]
    head: dict[str, object] = {
        "format": SESSION_FORMAT,
        "version": SESSION_VERSION,
        "package_version": session.package_version,
        "created": session.created,
        "source": dict(session.source),
        "board": session.target.describe(),
        "image_size": sizes,
        "detector": dict(session.detector),
        "stats": {str(k): int(v) for k, v in session.stats.items()},
    }
    views = []
    for k, (left, right) in enumerate(session.pairs):
        where = f"session view {k}"
        if (right is not None) != stereo:
            kind = "stereo" if stereo else "mono"
            raise SessionError(f"{where}: a {kind} session needs "
                               + ("a right detection in every pair" if stereo else
                                  "None as the right detection of every pair"))
        view: dict[str, object] = {"stamp_ns": int(left.stamp_ns),
                                   "left": _camera_entry(left, session.image_size_left,
                                                         left.stamp_ns, where)}
        if right is not None and session.image_size_right is not None:
            view["right"] = _camera_entry(right, session.image_size_right, left.stamp_ns, where)
        views.append(view)
    try:
        text = json.dumps(head, indent=2, allow_nan=False, default=_jsonable)
        lines = [json.dumps(v, allow_nan=False, separators=(",", ":")) for v in views]
    except (TypeError, ValueError) as err:
        raise SessionError(f"session metadata cannot be written as JSON: {err}; pass plain "
                           "numbers, strings, lists and dicts as source/detector") from None
    # One view per line keeps files diff-able without one number per line.
    body = ",\n".join(f"    {line}" for line in lines)
    views_text = f'"views": [\n{body}\n  ]' if lines else '"views": []'
    return f"{text[:-2]},\n  {views_text}\n}}\n"


def save_session(path: Path | str, session: Session) -> None:
    """Write a session file atomically (a reader sees the old file or the complete new one).

    Args:
        path: destination (``.json`` by convention); its folder must exist.
        session: what to write.

    Raises:
        SessionError: the session is inconsistent (see :func:`session_to_json`).
        InputError: the folder is missing or read-only, or the disk is full.
    """
    atomic_write_text(path, session_to_json(session))


# ---------------------------------------------------------------------------- reading


def _fail(path: Path, what: str, fix: str = _RESAVE) -> SessionError:
    return SessionError(f"{path}: {what}; {fix}")


def _size(value: object, path: Path, name: str) -> tuple[int, int]:
    if not (isinstance(value, list) and len(value) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value)):
        raise _fail(path, f"image_size.{name} is {value!r}, expected [width, height] in pixels")
    return int(value[0]), int(value[1])


def _detection(entry: object, *, path: Path, where: str, size: tuple[int, int],
               stamp_ns: int, valid_ids: set[int]) -> Detection:
    if not isinstance(entry, dict):
        raise _fail(path, f"{where} is {type(entry).__name__}, expected an object with ids, uv")
    ids, uv = entry.get("ids"), entry.get("uv")
    if not isinstance(ids, list) or not isinstance(uv, list):
        raise _fail(path, f"{where} lacks the 'ids' and 'uv' lists")
    if len(ids) != len(uv):
        raise _fail(path, f"{where} has {len(ids)} ids but {len(uv)} uv points")
    if not all(isinstance(i, int) and not isinstance(i, bool) for i in ids):
        raise _fail(path, f"{where}: ids must be integers")
    if not all(isinstance(p, list) and len(p) == 2
               and all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in p)
               for p in uv):
        raise _fail(path, f"{where}: uv must be a list of [u, v] number pairs")
    pts = np.array(uv, dtype=np.float64).reshape(-1, 2)
    if not np.isfinite(pts).all():
        raise _fail(path, f"{where} holds non-finite (NaN/Infinity) pixel coordinates")
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise _fail(path, f"{where} lists point id(s) {dup[:5]} more than once")
    unknown = sorted(set(ids) - valid_ids)
    if unknown:
        raise _fail(path, f"{where} has point id(s) {unknown[:5]} that are not on the board")
    sharp = entry.get("sharpness")
    if sharp is None:
        sharp = float("nan")
    elif not isinstance(sharp, (int, float)) or isinstance(sharp, bool):
        raise _fail(path, f"{where}: sharpness is {sharp!r}, expected a number or null")
    stamp = entry.get("stamp_ns", stamp_ns)
    if not isinstance(stamp, int) or isinstance(stamp, bool):
        raise _fail(path, f"{where}: stamp_ns is {stamp!r}, expected an integer (ns)")
    try:
        return Detection(pts, np.array(ids, dtype=np.int64), size, float(sharp), stamp)
    except InputError as err:  # checked above; kept so nothing escapes unnamed
        raise _fail(path, f"{where}: {err}") from None


def _same_board(a: Mapping[str, object], b: Mapping[str, object]) -> bool:
    if set(a) != set(b):
        return False
    for key, va in a.items():
        vb = b[key]
        if isinstance(va, float) or isinstance(vb, float):
            if not (isinstance(va, (int, float)) and isinstance(vb, (int, float))
                    and math.isclose(float(va), float(vb), rel_tol=1e-9, abs_tol=0.0)):
                return False
        elif va != vb:
            return False
    return True


def _describe(d: Mapping[str, object]) -> str:
    return ", ".join(f"{k}={v}" for k, v in d.items())


def _read_document(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SessionError(f"{path}: no such session file; pass the file written by "
                           "`save_session`") from None
    except IsADirectoryError:
        raise SessionError(f"{path} is a folder, not a session file; pass the .json file "
                           "written by `save_session`") from None
    except UnicodeDecodeError:
        raise SessionError(f"{path} is truncated or not a calib_ros session (not UTF-8 text); "
                           f"{_RESAVE}") from None
    except OSError as err:
        raise SessionError(f"{path}: cannot read the session file ({err.strerror or err}); "
                           "check the path and its permissions") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        raise SessionError(f"{path} is truncated or not a calib_ros session (invalid JSON at "
                           f"line {err.lineno} column {err.colno}); {_RESAVE}") from None
    except RecursionError:
        raise SessionError(f"{path} is not a calib_ros session (nested too deeply); "
                           f"{_RESAVE}") from None
    if not isinstance(doc, dict):
        raise SessionError(f"{path} is not a calib_ros session (top level is "
                           f"{type(doc).__name__}, not an object); {_RESAVE}")
    return doc


def _check_header(doc: dict[str, Any], path: Path) -> int:
    fmt = doc.get("format")
    if fmt != SESSION_FORMAT:
        raise SessionError(f"{path} is not a calib_ros session (format {fmt!r}, expected "
                           f"{SESSION_FORMAT!r}); {_RESAVE}")
    version = doc.get("version")
    readable = ", ".join(str(v) for v in SUPPORTED_VERSIONS)
    if not isinstance(version, int) or isinstance(version, bool):
        raise _fail(path, f"session version {version!r} is not an integer "
                          f"(this build reads version {readable})")
    if version not in SUPPORTED_VERSIONS:
        writer = doc.get("package_version", "unknown")
        if version > max(SUPPORTED_VERSIONS):
            fix = f"upgrade calib_ros (written by calib_ros {writer}) or {_RESAVE}"
            age = "newer than"
        else:
            fix = _RESAVE
            age = "older than"
        raise _fail(path, f"session format version {version} is {age} this build of "
                          f"calib_ros {__version__} supports (it reads version {readable})", fix)
    return version


def load_session(path: Path | str, *, expect_target: Target | None = None,
                 expect_image_size: tuple[int, int] | None = None) -> Session:
    """Read a session file written by :func:`save_session`.

    Args:
        path: the session file.
        expect_target: when given, the session's board must describe the same target
            (type, inner corners, square and marker sizes, dictionary).
        expect_image_size: when given, (width, height) every camera of the session
            must have.

    Returns:
        The session; its detections equal the saved ones bit for bit.

    Raises:
        SessionError: missing/unreadable file, not JSON or truncated, wrong format, an
            unsupported version, another board or image size than expected, malformed
            views (ids/uv length mismatch, non-finite numbers, duplicate or unknown ids).
    """
    path = Path(path)
    doc = _read_document(path)
    version = _check_header(doc, path)
    target = _session_target(doc, path, expect_target)
    size_l, size_r = _session_sizes(doc, path, expect_image_size)
    pairs = _session_pairs(doc, path, target, size_l, size_r)
    source, detector, stats = doc.get("source", {}), doc.get("detector", {}), doc.get("stats", {})
    for name, value in (("source", source), ("detector", detector), ("stats", stats)):
        if not isinstance(value, dict):
            raise _fail(path, f"'{name}' is {type(value).__name__}, expected an object")
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in stats.values()):
        raise _fail(path, "'stats' must map each reason to an integer count")
    created = doc.get("created", "")
    return Session(target=target, image_size_left=size_l, image_size_right=size_r,
                   pairs=tuple(pairs), source=source, detector=detector, stats=dict(stats),
                   created=str(created), version=version,
                   package_version=str(doc.get("package_version", "unknown")))


def _session_target(doc: dict[str, Any], path: Path, expect_target: Target | None) -> Target:
    """The session's board, checked against ``expect_target`` (see :func:`load_session`)."""
    board = doc.get("board")
    if not isinstance(board, dict):
        raise _fail(path, "the session has no 'board' object")
    try:
        target = target_from_description(board)
    except InputError as err:
        raise _fail(path, f"invalid board ({err})") from None
    if expect_target is not None and not _same_board(board, expect_target.describe()):
        raise SessionError(
            f"{path} was recorded with board [{_describe(board)}] but the requested board is "
            f"[{_describe(expect_target.describe())}]; pass the session's board options or "
            "the session of this board")
    return target


def _session_sizes(doc: dict[str, Any], path: Path, expect_image_size: tuple[int, int] | None
                   ) -> tuple[tuple[int, int], tuple[int, int] | None]:
    """(left, right or None) image sizes, checked against ``expect_image_size``."""
    sizes = doc.get("image_size")
    if not isinstance(sizes, dict) or "left" not in sizes:
        raise _fail(path, "the session has no 'image_size' object with a 'left' entry")
    size_l = _size(sizes["left"], path, "left")
    size_r = _size(sizes["right"], path, "right") if "right" in sizes else None
    if expect_image_size is not None:
        want = (int(expect_image_size[0]), int(expect_image_size[1]))
        for name, got in (("left", size_l), ("right", size_r)):
            if got is not None and got != want:
                raise SessionError(
                    f"{path}: the {name} camera's images are {got[0]}x{got[1]} but "
                    f"{want[0]}x{want[1]} is expected; use a session recorded at this "
                    "resolution or re-detect with `save_session`")
    return size_l, size_r


def _session_pairs(doc: dict[str, Any], path: Path, target: Target, size_l: tuple[int, int],
                   size_r: tuple[int, int] | None) -> list[Pair]:
    """The views of the session as (left, right or None) detections, validated."""
    views = doc.get("views")
    if not isinstance(views, list):
        raise _fail(path, "the session has no 'views' list")
    valid_ids = {int(i) for i in target.point_ids}
    pairs: list[Pair] = []
    for k, view in enumerate(views):
        if not isinstance(view, dict):
            raise _fail(path, f"view {k} is not an object")
        stamp = view.get("stamp_ns", 0)
        if not isinstance(stamp, int) or isinstance(stamp, bool):
            raise _fail(path, f"view {k}: stamp_ns is {stamp!r}, expected an integer (ns)")
        if "left" not in view:
            raise _fail(path, f"view {k} has no 'left' detection")
        left = _detection(view["left"], path=path, where=f"view {k} left", size=size_l,
                          stamp_ns=stamp, valid_ids=valid_ids)
        right = None
        if size_r is not None:
            if "right" not in view:
                raise _fail(path, f"view {k} of a stereo session has no 'right' detection")
            right = _detection(view["right"], path=path, where=f"view {k} right", size=size_r,
                               stamp_ns=stamp, valid_ids=valid_ids)
        elif "right" in view:
            raise _fail(path, f"view {k} has a 'right' detection but image_size has no "
                              "'right' camera")
        pairs.append((left, right))
    return pairs


def session_from_pairs(pairs: Sequence[Pair], target: Target, *,
                       source: Mapping[str, Any] | None = None,
                       detector: Mapping[str, Any] | None = None,
                       stats: Mapping[str, int] | None = None) -> Session:
    """A session from detections, image sizes taken from the first pair.

    Raises:
        SessionError: no pairs (nothing to save).
    """
    if not pairs:
        raise SessionError("no views to save in a session; the board was never kept in a view")
    first_l, first_r = pairs[0]
    return Session(target=target, image_size_left=first_l.image_size,
                   image_size_right=None if first_r is None else first_r.image_size,
                   pairs=tuple((l_, r_) for l_, r_ in pairs), source=dict(source or {}),
                   detector=dict(detector or {}), stats=dict(stats or {}))


__all__ = [
    "SESSION_FORMAT",
    "SESSION_VERSION",
    "SUPPORTED_VERSIONS",
    "Session",
    "load_session",
    "save_session",
    "session_from_pairs",
    "session_to_json",
]
