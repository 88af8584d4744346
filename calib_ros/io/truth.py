"""``truth.yaml``: ground truth of a synthetic bag (cameras, stereo pose, board, poses, corners).

Layout (all numbers at full float precision, so a file reproduces its render)::

    version: 1
    left:   {width, height, distortion_model, K: [9, row-major], D: [...], frame_id}
    right:  {... same ...}
    stereo: {R: [9, row-major], T: [3, m], baseline: m}    # x_right = R x_left + T
    board:  Target.describe(): {type, cols, rows, square[, marker, dictionary]}
    rate_hz, seed, sequence, encoding
    topics: {left, right}
    render: the renderer options (calib_ros.synth.render.RenderOptions)
    frames:
      - {index, stamp_ns, right_stamp_ns, rvec_left_target: [3], t_left_target: [3, m],
         left: {ids: [...], uv: [[u, v], ...]}, right: {ids, uv}}

``rvec_left_target``/``t_left_target`` give the target in the left optical frame:
x_left = R(rvec) x_target + t. ``uv`` are exact projections (METHODS.md eq. 1) of the
visible corners, pixel (0, 0) = centre of the top-left pixel. The ``left``,
``right``, ``stereo`` and ``board`` keys double as a rig config for
``calib-ros synth calibration --config``.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import InputError
from calib_ros.core.rotation import rotvec_to_matrix
from calib_ros.core.targets import Target, target_from_description
from calib_ros.io.yaml_util import load_yaml_file, load_yaml_text, read_yaml_text

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

TRUTH_VERSION = 1

_Dumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)


@dataclass(frozen=True, slots=True, eq=False)
class CornerTruth:
    """Visible true corners of one image: ``ids`` (N,) and ``uv`` (N, 2) pixels."""

    ids: IntArray
    uv: FloatArray

    def __post_init__(self) -> None:
        ids = np.asarray(self.ids, dtype=np.int64).ravel()
        uv = np.asarray(self.uv, dtype=float).reshape(-1, 2)
        if len(ids) != len(uv):
            raise InputError(f"{len(ids)} corner ids but {len(uv)} uv rows")
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "uv", uv)


@dataclass(frozen=True, slots=True, eq=False, kw_only=True)
class FrameTruth:
    """One stereo frame: stamps (ns), target pose in the left camera, visible corners."""

    index: int
    stamp_ns: int
    right_stamp_ns: int
    rvec_left_target: FloatArray
    t_left_target: FloatArray
    left: CornerTruth
    right: CornerTruth


@dataclass(frozen=True, slots=True, eq=False, kw_only=True)
class Truth:
    """Ground truth of a synthetic stereo bag.

    Attributes:
        left, right: the camera models.
        left_frame_id, right_frame_id: optical frame ids.
        R: (3, 3), T: (3,) m, x_right = R x_left + T.
        board: ``Target.describe()`` of the target.
        rate_hz: frame rate of the left stream.
        seed: the render seed.
        sequence: sequence name (good, fronto, corner).
        frames: per-frame truth.
        encoding: image encoding (mono8, bgr8).
        topics: {"left": topic, "right": topic}.
        render: renderer options (see ``calib_ros.synth.render.RenderOptions``).
    """

    left: CameraModel
    right: CameraModel
    R: FloatArray
    T: FloatArray
    board: dict[str, Any]
    rate_hz: float
    seed: int
    sequence: str
    frames: tuple[FrameTruth, ...]
    left_frame_id: str = "left_camera_optical_frame"
    right_frame_id: str = "right_camera_optical_frame"
    encoding: str = "mono8"
    topics: dict[str, str] = field(default_factory=lambda: {
        "left": "/stereo/left/image_raw", "right": "/stereo/right/image_raw"})
    render: dict[str, Any] = field(default_factory=dict)

    @property
    def baseline(self) -> float:
        """Distance between the optical centres (m)."""
        return float(np.linalg.norm(self.T))

    def target(self) -> Target:
        """The target of ``board``."""
        return target_from_description(self.board)


def _floats(values: object, n: int | None, what: str) -> list[float]:
    try:
        out = [float(v) for v in np.asarray(values, dtype=float).ravel()]
    except (TypeError, ValueError) as err:
        raise InputError(f"{what} must be numbers, got {values!r}") from err
    if n is not None and len(out) != n:
        raise InputError(f"{what} must have {n} numbers, got {len(out)}")
    return out


def camera_to_mapping(camera: CameraModel, frame_id: str) -> dict[str, Any]:
    """The truth.yaml / rig config form of a camera."""
    w, h = camera.image_size
    return {"width": w, "height": h, "distortion_model": camera.distortion_model,
            "K": [float(v) for v in camera.K.ravel()], "D": [float(v) for v in camera.D],
            "frame_id": frame_id}


def camera_from_mapping(d: object, *, key: str, base: CameraModel | None = None,
                        base_frame_id: str = "") -> tuple[CameraModel, str]:
    """Camera and frame id from a mapping; missing keys come from ``base``.

    Args:
        d: mapping with width, height, distortion_model, K (9), D, frame_id.
        key: its name in the file (for messages), e.g. "left".
        base: defaults for missing keys; None requires all of width, height, K.
        base_frame_id: default frame id.

    Raises:
        InputError: malformed values, naming ``key``.
    """
    if not isinstance(d, Mapping):
        raise InputError(f"'{key}' must be a mapping of camera keys (width, height, K, D, ...), "
                         f"got {d!r}")
    try:
        if base is None:
            if not {"width", "height", "K"} <= set(d):
                raise InputError("a camera needs width, height and K")
            w, h = int(d["width"]), int(d["height"])
            K = np.asarray(_floats(d["K"], 9, f"{key}.K"), dtype=np.float64)
        else:
            w = int(d["width"]) if "width" in d else base.image_size[0]
            h = int(d["height"]) if "height" in d else base.image_size[1]
            K = np.asarray(_floats(d["K"], 9, f"{key}.K") if "K" in d else base.K,
                           dtype=np.float64)
        model = str(d.get("distortion_model", base.distortion_model if base else "plumb_bob"))
        D: NDArray[np.float64]
        if "D" in d:
            D = np.asarray(_floats(d["D"], None, f"{key}.D"), dtype=np.float64)
        elif base is not None and model == base.distortion_model:
            D = base.D
        else:
            D = np.zeros(0)
        camera = CameraModel((w, h), np.reshape(K, (3, 3)), D, model)
    except (TypeError, ValueError) as err:
        raise InputError(f"'{key}' has a malformed value: {err}") from None
    except InputError as err:
        raise InputError(f"'{key}': {err}") from None
    return camera, str(d.get("frame_id", base_frame_id))


def _corners_to_mapping(c: CornerTruth) -> dict[str, Any]:
    return {"ids": [int(i) for i in c.ids], "uv": [[float(u), float(v)] for u, v in c.uv]}


def truth_to_mapping(truth: Truth) -> dict[str, Any]:
    """Plain-data form of a :class:`Truth` (what :func:`write_truth` dumps)."""
    return {
        "version": TRUTH_VERSION,
        "left": camera_to_mapping(truth.left, truth.left_frame_id),
        "right": camera_to_mapping(truth.right, truth.right_frame_id),
        "stereo": {"R": [float(v) for v in np.asarray(truth.R).ravel()],
                   "T": [float(v) for v in np.asarray(truth.T).ravel()],
                   "baseline": truth.baseline},
        "board": dict(truth.board),
        "rate_hz": float(truth.rate_hz),
        "seed": int(truth.seed),
        "sequence": truth.sequence,
        "encoding": truth.encoding,
        "topics": dict(truth.topics),
        "render": dict(truth.render),
        "frames": [{
            "index": int(f.index), "stamp_ns": int(f.stamp_ns),
            "right_stamp_ns": int(f.right_stamp_ns),
            "rvec_left_target": [float(v) for v in f.rvec_left_target],
            "t_left_target": [float(v) for v in f.t_left_target],
            "left": _corners_to_mapping(f.left), "right": _corners_to_mapping(f.right),
        } for f in truth.frames],
    }


def write_truth(truth: Truth) -> str:
    """The YAML text of a truth file (floats written with repr: exact round trip)."""
    return yaml.dump(truth_to_mapping(truth), Dumper=_Dumper, default_flow_style=None,
                     sort_keys=False, width=100)


def _need(d: Mapping[str, Any], key: str, where: str) -> Any:
    if key not in d:
        raise InputError(f"{where} lacks the key {key!r}; regenerate it with "
                         "`calib-ros synth calibration`")
    return d[key]


def _corners(d: object, where: str) -> CornerTruth:
    if not isinstance(d, Mapping):
        raise InputError(f"{where} must be a mapping with ids and uv, got {d!r}")
    ids = _need(d, "ids", where) or []
    uv = _need(d, "uv", where) or []
    try:
        return CornerTruth(np.asarray(ids, dtype=np.int64), np.asarray(uv, dtype=float))
    except (TypeError, ValueError) as err:
        raise InputError(f"{where} has malformed ids/uv: {err}") from None


def truth_from_mapping(data: object, *, source: str = "truth") -> Truth:
    """Inverse of :func:`truth_to_mapping`.

    Raises:
        InputError: a missing key or malformed value, naming it and ``source``.
    """
    if not isinstance(data, Mapping):
        raise InputError(f"{source} is not a YAML mapping of truth keys")
    left, left_id = camera_from_mapping(_need(data, "left", source), key=f"{source}: left")
    right, right_id = camera_from_mapping(_need(data, "right", source), key=f"{source}: right")
    stereo = _need(data, "stereo", source)
    if not isinstance(stereo, Mapping):
        raise InputError(f"{source}: 'stereo' must be a mapping with R and T")
    R = np.reshape(_floats(_need(stereo, "R", f"{source}: stereo"), 9, "stereo.R"), (3, 3))
    T = np.array(_floats(_need(stereo, "T", f"{source}: stereo"), 3, "stereo.T"))
    board = _need(data, "board", source)
    if not isinstance(board, Mapping):
        raise InputError(f"{source}: 'board' must be a mapping (type, cols, rows, square)")
    target_from_description(dict(board))  # validates
    frames_raw = _need(data, "frames", source)
    if not isinstance(frames_raw, list):
        raise InputError(f"{source}: 'frames' must be a list")
    frames = []
    for k, f in enumerate(frames_raw):
        where = f"{source}: frames[{k}]"
        if not isinstance(f, Mapping):
            raise InputError(f"{where} must be a mapping")
        try:
            frames.append(
                FrameTruth(
                    index=int(_need(f, "index", where)),
                    stamp_ns=int(_need(f, "stamp_ns", where)),
                    right_stamp_ns=int(f.get("right_stamp_ns", f["stamp_ns"])),
                    rvec_left_target=np.array(
                        _floats(_need(f, "rvec_left_target", where), 3, f"{where}.rvec_left_target")
                    ),
                    t_left_target=np.array(
                        _floats(_need(f, "t_left_target", where), 3, f"{where}.t_left_target")
                    ),
                    left=_corners(_need(f, "left", where), f"{where}.left"),
                    right=_corners(_need(f, "right", where), f"{where}.right"),
                )
            )
        except (TypeError, ValueError) as err:
            raise InputError(f"{where} has a malformed value: {err}") from None
    try:
        topics = dict(data.get("topics") or {})
        render = dict(data.get("render") or {})
        return Truth(
            left=left,
            right=right,
            R=R,
            T=T,
            board=dict(board),
            rate_hz=float(_need(data, "rate_hz", source)),
            seed=int(_need(data, "seed", source)),
            sequence=str(_need(data, "sequence", source)),
            frames=tuple(frames),
            left_frame_id=left_id,
            right_frame_id=right_id,
            encoding=str(data.get("encoding", "mono8")),
            topics={
                "left": str(topics.get("left", "/stereo/left/image_raw")),
                "right": str(topics.get("right", "/stereo/right/image_raw")),
            },
            render=render,
        )
    except (TypeError, ValueError) as err:
        raise InputError(f"{source} has a malformed value: {err}") from None


def load_yaml_mapping(path: Path | str) -> dict[str, Any]:
    """Read a YAML file that must hold a mapping (safe loader).

    Raises:
        InputError: missing/unreadable file, invalid YAML, or not a mapping.
    """
    p = Path(path)
    data = load_yaml_file(p)  # the one safe loader: no aliases, no duplicates, size bound
    if not isinstance(data, dict):
        raise InputError(f"{p} must hold a YAML mapping, got {type(data).__name__}")
    return data


#: A top-level key at the start of a line (not an item, an indented line or a comment).
_TOP_KEY = re.compile(r"^[^\s#\-][^\n]*:", re.MULTILINE)


def load_truth_header(path: Path | str) -> dict[str, Any]:
    """A truth.yaml's mapping without its ``frames`` list: cameras, stereo, board, render.

    A long render's truth.yaml holds every frame's corners (3.4 MB for 20 s at 30 Hz, 3 s
    to parse); calibration reads only the keys before ``frames``. When ``frames`` is the
    last top-level key (as :func:`write_truth` writes it), only the text before it is
    parsed; otherwise the whole file is. ``frames`` is then absent from the result.

    Raises:
        InputError: missing/unreadable file, invalid YAML, or not a mapping.
    """
    p = Path(path)
    text = read_yaml_text(p)
    start = re.search(r"^frames:", text, re.MULTILINE)
    if start is not None:
        line_end = text.find("\n", start.start())
        if line_end >= 0 and _TOP_KEY.search(text, line_end + 1) is None:
            text = text[:start.start()]
    data = load_yaml_text(text, source=str(p))
    if not isinstance(data, dict):
        raise InputError(f"{p} must hold a YAML mapping, got {type(data).__name__}")
    data.pop("frames", None)
    return data


def read_truth(path: Path | str) -> Truth:
    """Read a truth.yaml (a file, or a bag folder holding one).

    Raises:
        InputError: missing file, invalid YAML, missing keys or malformed values.
    """
    p = Path(path)
    if p.is_dir():
        p = p / "truth.yaml"
    return truth_from_mapping(load_yaml_mapping(p), source=str(p))


# ----------------------------------------------------------------------------- tracking truth

#: ``kind`` of a tracking scene's truth.yaml (``calib-ros synth tracking``).
TRACKING_TRUTH_KIND = "tracking"


@dataclass(frozen=True, slots=True, eq=False)
class TrackingTruth:
    """Per-body exact trajectories of a tracking truth.yaml (world = left optical frame).

    Attributes:
        stamps_ns: (N,) left stamps.
        world_frame_id: frame of every quantity.
        states: body name -> dict of (N, 3) arrays ``position``, ``velocity``,
            ``acceleration``, ``angular_velocity``, ``angular_acceleration``, (N, 4)
            ``quaternion`` (x, y, z, w) and (N, 3, 3) ``R``.
    """

    stamps_ns: IntArray
    world_frame_id: str
    states: dict[str, dict[str, FloatArray]]


def tracking_truth_from_mapping(data: object, *, source: str = "truth.yaml") -> TrackingTruth:
    """Parse the ``frames`` of a tracking truth.yaml.

    Raises:
        InputError: not a tracking truth file, or malformed.
    """
    if not isinstance(data, dict) or data.get("kind") != TRACKING_TRUTH_KIND:
        raise InputError(f"{source} is not a tracking truth file (kind: {TRACKING_TRUTH_KIND})")
    try:
        frames = data["frames"]
        stamps = np.array([int(f["stamp_ns"]) for f in frames], np.int64)
        names = list(frames[0]["bodies"]) if frames else []
        keys = (
            "position",
            "velocity",
            "acceleration",
            "angular_velocity",
            "angular_acceleration",
            "quaternion",
        )
        states: dict[str, dict[str, FloatArray]] = {}
        for n in names:
            d = {k: np.array([f["bodies"][n][k] for f in frames], float) for k in keys}
            d["R"] = np.array([rotvec_to_matrix(f["bodies"][n]["rvec"]) for f in frames])
            states[n] = d
        return TrackingTruth(stamps, str(data.get("world_frame_id", "")), states)
    except (KeyError, TypeError, ValueError, IndexError) as err:
        raise InputError(
            f"{source}: malformed tracking truth ({err!r}); regenerate it with "
            "`calib-ros synth tracking`"
        ) from None


__all__ = [
    "TRACKING_TRUTH_KIND",
    "TRUTH_VERSION",
    "CornerTruth",
    "FrameTruth",
    "TrackingTruth",
    "Truth",
    "camera_from_mapping",
    "camera_to_mapping",
    "load_truth_header",
    "load_yaml_mapping",
    "read_truth",
    "tracking_truth_from_mapping",
    "truth_from_mapping",
    "truth_to_mapping",
    "write_truth",
]
