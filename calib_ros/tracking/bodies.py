"""Rigid bodies carrying markers: the model the tracker fits (METHODS.md section 7).

A body is a set of *model points* in its own frame: the corners (or centres) of the
ArUco/AprilTag markers glued on it, or the centres of its dot markers. Each model point
has an id the detector can recover:

- fiducials (``kind: aruco``, any cv2.aruco dictionary incl. ``DICT_APRILTAG_*``): the
  marker id gives the left/right correspondence and the body. With ``points: corners``
  marker ``m`` contributes the ids ``4 m + k`` for its corners k = 0..3 in OpenCV's
  order (top-left, top-right, bottom-right, bottom-left of the printed marker);
  with ``points: center`` (default) the one id ``m`` at the marker centre. Centres are
  the default because refined corners of small markers are biased inwards (about 0.2 px
  measured on rendered 28-px markers, the same in both cameras, so the triangulated body
  looks smaller than its model), while the centre (intersection of the diagonals) is not.
- dots (``kind: dots``): bright or dark discs/spheres, ids 0..N-1 in file order; they are
  told apart only by the body's inter-marker distances, so those must be distinct.

Marker frame of a fiducial: origin at the marker centre, x to the right and y down the
printed marker, z into the surface (the printed side faces -z, as in OpenCV and the
renderer); corners at (-s/2, -s/2, 0), (s/2, -s/2, 0), (s/2, s/2, 0), (-s/2, s/2, 0).
A marker is placed in the body by ``position`` (m) and ``rotvec`` (rad, R_body_marker).

``origin_offset`` (m, optional): the body frame origin given in the coordinates the
markers are written in; model points are ``p - origin_offset`` (the frame axes are kept).

The mapping form (``bodies_from_mapping``) is what ``config/bodies.yaml`` holds::

    bodies:
      - name: pendulum
        kind: aruco
        dictionary: DICT_4X4_50
        marker_size: 0.045        # side of the black square (m)
        points: center            # or corners
        markers:
          - {id: 0, position: [-0.03, -0.03, 0.0], rotvec: [0.0, 0.0, 0.0]}
      - name: wand
        kind: dots
        diameter: 0.012           # m
        polarity: bright          # or dark
        markers: [[0.0, 0.0, 0.0], [0.08, 0.0, 0.0], [0.0, 0.05, 0.0], [0.02, 0.03, -0.04]]
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib_ros.core.errors import InputError
from calib_ros.core.rotation import matrix_to_rotvec, rotvec_to_matrix
from calib_ros.core.targets import aruco_dictionary

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

BODY_KINDS = ("aruco", "dots")
POINT_MODES = ("corners", "center")
POLARITIES = ("bright", "dark")
#: Smallest ratio of the 2nd to the 1st singular value of a body's centred model points.
MIN_SPREAD_RATIO = 1e-3
#: Allowed body names (file name and ROS topic token).
_BODY_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


#: Most markers one body may carry (its N x N inter-marker distances are held in memory).
MAX_MARKERS_PER_BODY = 256


def marker_corners(size_m: float) -> FloatArray:
    """(4, 3) corners of a square marker of side ``size_m`` in its own frame (OpenCV order).

    Args:
        size_m: marker side (m).

    Returns:
        (4, 3) corners (m), z = 0, centred on the marker.
    """
    h = 0.5 * float(size_m)
    return np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])


@dataclass(frozen=True, slots=True, eq=False)
class FiducialMarker:
    """One ArUco/AprilTag marker on a body.

    Attributes:
        marker_id: id in the body's dictionary.
        position: (3,) marker centre in the body's marker coordinates (m).
        R_body_marker: (3, 3) marker frame to body frame.
    """

    marker_id: int
    position: FloatArray
    R_body_marker: FloatArray = field(default_factory=lambda: np.eye(3))


@dataclass(frozen=True, slots=True, eq=False)
class Body:
    """A rigid body and its markers.

    Attributes:
        name: unique name (used in topics ``/tracker/<name>/...`` and file names).
        kind: ``aruco`` (fiducials of any cv2.aruco dictionary) or ``dots``.
        points: (N, 3) model points in the body frame (m), origin offset applied.
        point_ids: (N,) id of each model point (see the module docstring).
        dictionary: cv2.aruco dictionary name (``""`` for dots).
        marker_size_m: fiducial side (m), 0 for dots.
        point_mode: ``corners`` or ``center`` (fiducials).
        markers: the fiducials (empty for dots).
        dot_diameter_m: dot diameter (m), 0 for fiducials.
        polarity: ``bright`` or ``dark`` dots.
        origin_offset_m: (3,) the body origin in the marker coordinates (m).
        center_of_mass_m: (3,) the centre of mass in the body frame (m), or None.
    """

    name: str
    kind: str
    points: FloatArray
    point_ids: IntArray
    dictionary: str = ""
    marker_size_m: float = 0.0
    point_mode: str = "center"
    markers: tuple[FiducialMarker, ...] = ()
    dot_diameter_m: float = 0.0
    polarity: str = "bright"
    origin_offset_m: FloatArray = field(default_factory=lambda: np.zeros(3))
    center_of_mass_m: FloatArray | None = None

    @property
    def marker_ids(self) -> tuple[int, ...]:
        """Fiducial ids of the body (empty for dots)."""
        return tuple(m.marker_id for m in self.markers)

    def __len__(self) -> int:
        return len(self.points)

    def to_mapping(self) -> dict[str, Any]:
        """The ``bodies.yaml`` entry of this body (inverse of :func:`body_from_mapping`)."""
        d: dict[str, Any] = {"name": self.name, "kind": self.kind}
        if self.kind == "aruco":
            d.update({"dictionary": self.dictionary, "marker_size": float(self.marker_size_m),
                      "points": self.point_mode,
                      "markers": [{"id": int(m.marker_id),
                                   "position": [float(v) for v in m.position],
                                   "rotvec": [float(v) for v in matrix_to_rotvec(m.R_body_marker)]}
                                  for m in self.markers]})
        else:
            d.update({"diameter": float(self.dot_diameter_m), "polarity": self.polarity,
                      "markers": [[float(v) for v in p + self.origin_offset_m]
                                  for p in self.points]})
        if np.any(self.origin_offset_m):
            d["origin_offset"] = [float(v) for v in self.origin_offset_m]
        if self.center_of_mass_m is not None:
            d["center_of_mass"] = [float(v) for v in self.center_of_mass_m + self.origin_offset_m]
        return d


def _check_spread(name: str, points: FloatArray) -> None:
    if len(points) < 3:
        raise InputError(f"body {name!r} has {len(points)} model points; a full pose needs at "
                         "least 3 non-collinear markers")
    s = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    if not s[0] > 0 or s[1] < MIN_SPREAD_RATIO * s[0]:
        raise InputError(f"the markers of body {name!r} are collinear (spread singular values "
                         f"{np.round(s, 6).tolist()} m): the rotation about their line is "
                         "undetermined; add a marker off that line")


def _vector(value: object, what: str) -> FloatArray:
    try:
        v = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be 3 numbers, got {value!r}") from None
    if v.shape != (3,) or not np.isfinite(v).all():
        raise InputError(f"{what} must be 3 finite numbers, got {value!r}")
    return v


def make_fiducial_body(name: str, markers: Sequence[FiducialMarker], *, dictionary: str,
                       marker_size_m: float, point_mode: str = "center",
                       origin_offset_m: FloatArray | None = None) -> Body:
    """A body carrying ArUco/AprilTag markers.

    Args:
        name: body name.
        markers: the markers (unique ids of ``dictionary``).
        dictionary: cv2.aruco dictionary name (``DICT_4X4_50``, ``4X4_50``...).
        marker_size_m: side of the black square of every marker (m).
        point_mode: ``center`` (one model point per marker, id = marker id) or ``corners``
            (four per marker, id = 4 marker id + k in OpenCV corner order).
        origin_offset_m: (3,) the body origin in the marker coordinates (m); None: zero.

    Returns:
        The body (model points relative to its origin).

    Raises:
        InputError: unknown dictionary, an id outside it, duplicate ids, a bad size or
            point mode, fewer than 3 non-collinear model points.
    """
    dict_size = aruco_dictionary(dictionary).bytesList.shape[0]  # raises for unknown names
    if not (np.isfinite(marker_size_m) and marker_size_m > 0):
        raise InputError(f"body {name!r}: marker_size must be a positive length in m, got "
                         f"{marker_size_m!r}")
    if point_mode not in POINT_MODES:
        raise InputError(f"body {name!r}: points must be one of {POINT_MODES}, got "
                         f"{point_mode!r}")
    ids = [m.marker_id for m in markers]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise InputError(f"body {name!r}: duplicate marker ids {dup}; each marker needs its "
                         "own id")
    bad = [i for i in ids if not 0 <= i < dict_size]
    if bad:
        raise InputError(f"body {name!r}: marker ids {bad} are not in {dictionary} (ids 0 to "
                         f"{dict_size - 1})")
    offset = np.zeros(3) if origin_offset_m is None else _vector(origin_offset_m,
                                                                 f"body {name!r} origin_offset")
    pts: list[FloatArray] = []
    pids: list[int] = []
    corners = marker_corners(marker_size_m)
    for m in markers:
        if point_mode == "corners":
            pts.append(corners @ m.R_body_marker.T + m.position)
            pids.extend(4 * m.marker_id + k for k in range(4))
        else:
            pts.append(m.position[None, :])
            pids.append(m.marker_id)
    points = (np.concatenate(pts) if pts else np.zeros((0, 3))) - offset
    _check_spread(name, points)
    return Body(name, "aruco", points, np.asarray(pids, np.int64),
                aruco_dictionary_name(dictionary), float(marker_size_m), point_mode,
                tuple(markers), 0.0, "bright", offset)


def aruco_dictionary_name(name: str) -> str:
    """Canonical ``DICT_...`` spelling of a dictionary name (validated).

    Args:
        name: dictionary name, with or without the ``DICT_`` prefix.

    Returns:
        The name with the ``DICT_`` prefix.

    Raises:
        InputError: not a cv2.aruco dictionary.
    """
    aruco_dictionary(name)
    return name if name.startswith("DICT_") else f"DICT_{name}"


def make_dot_body(name: str, positions: FloatArray, *, diameter_m: float = 0.012,
                  polarity: str = "bright", origin_offset_m: FloatArray | None = None) -> Body:
    """A body carrying dot markers (ids 0..N-1 in order).

    Args:
        name: body name.
        positions: (N, 3) dot centres in the marker coordinates (m).
        diameter_m: dot diameter (m).
        polarity: ``bright`` (light dots on a darker surround) or ``dark``.
        origin_offset_m: (3,) the body origin in the marker coordinates (m); None: zero.

    Returns:
        The body (model points relative to its origin).

    Raises:
        InputError: fewer than 3 non-collinear dots, coincident dots, bad diameter/polarity.
    """
    pts = np.asarray(positions, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.isfinite(pts).all():
        raise InputError(f"body {name!r}: dot markers must be a list of [x, y, z] (m)")
    if not (np.isfinite(diameter_m) and diameter_m > 0):
        raise InputError(f"body {name!r}: diameter must be a positive length in m")
    if polarity not in POLARITIES:
        raise InputError(f"body {name!r}: polarity must be one of {POLARITIES}, got "
                         f"{polarity!r}")
    offset = np.zeros(3) if origin_offset_m is None else _vector(origin_offset_m,
                                                                 f"body {name!r} origin_offset")
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    close = np.argwhere(np.triu(d < diameter_m, 1))
    if len(close):
        i, j = close[0]
        raise InputError(f"body {name!r}: dots {i} and {j} are {d[i, j]:.4f} m apart, less "
                         f"than their diameter {diameter_m} m (duplicate marker?)")
    points = pts - offset
    _check_spread(name, points)
    return Body(name, "dots", points, np.arange(len(pts), dtype=np.int64), "", 0.0, "center",
                (), float(diameter_m), polarity, offset)


def dot_distance_separation(body: Body) -> float:
    """Smallest difference between two inter-marker distances of a body (m).

    Dots are labelled by their distances; two nearly equal distances make the labelling
    ambiguous (a symmetric body: the tracker refuses it when this is below its tolerance).

    Args:
        body: the body (any kind; its model points).

    Returns:
        The smallest difference (m); inf with fewer than two distances.
    """
    p = body.points
    d = np.sort(np.linalg.norm(p[:, None] - p[None], axis=2)[np.triu_indices(len(p), 1)])
    return float(np.min(np.diff(d))) if len(d) > 1 else float("inf")


def _need(d: Mapping[str, Any], key: str, where: str) -> Any:
    if key not in d:
        raise InputError(f"{where} lacks the key {key!r}")
    return d[key]


def body_from_mapping(d: object, *, where: str = "body") -> Body:
    """One body from its mapping (see the module docstring).

    Args:
        d: the body's mapping, as read from YAML.
        where: where it comes from, for the error messages.

    Returns:
        The validated body.

    Raises:
        InputError: missing keys, malformed values, or an invalid body (naming ``where``).
    """
    body = _body_from_mapping(d, where=where)
    com = d.get("center_of_mass") if isinstance(d, Mapping) else None
    if com is None:
        return body
    c = _vector(com, f"{where} ({body.name}): center_of_mass")
    return replace(body, center_of_mass_m=c - body.origin_offset_m)


def _body_from_mapping(d: object, *, where: str) -> Body:
    if not isinstance(d, Mapping):
        raise InputError(f"{where} must be a mapping with name, kind and markers, got {d!r}")
    name = str(_need(d, "name", where))
    # The name becomes a file name (track --csv DIR/<name>.csv) and a ROS topic token
    # (/tracker/<name>/pose): letters, digits and '_' only, so it can never leave DIR.
    if not _BODY_NAME.fullmatch(name):
        raise InputError(f"{where}: body name {name!r} is not allowed; use letters, digits and "
                         "'_' (starting with a letter or '_'), e.g. 'pendulum_1'")
    where = f"{where} ({name})"
    kind = str(_need(d, "kind", where))
    known = {"name", "kind", "markers", "origin_offset", "dictionary", "marker_size", "points",
             "diameter", "polarity", "center_of_mass"}
    unknown = sorted(set(d) - known)
    if unknown:
        raise InputError(f"{where}: unknown keys {unknown}; known: {sorted(known)}")
    markers = _need(d, "markers", where)
    if not isinstance(markers, list):
        raise InputError(f"{where}: markers must be a list")
    if len(markers) > MAX_MARKERS_PER_BODY:  # N x N distances are computed per body
        raise InputError(f"{where}: {len(markers)} markers exceed the limit of "
                         f"{MAX_MARKERS_PER_BODY} per body; a rigid body needs a few")
    offset = d.get("origin_offset")
    try:
        if kind == "aruco":
            fids = []
            for k, m in enumerate(markers):
                if not isinstance(m, Mapping):
                    raise InputError(f"{where}: markers[{k}] must be a mapping with id, position "
                                     "and optional rotvec")
                mid = _need(m, "id", f"{where}: markers[{k}]")
                if isinstance(mid, bool) or not isinstance(mid, int):
                    raise InputError(f"{where}: markers[{k}].id must be an integer, got {mid!r}")
                pos = _vector(_need(m, "position", f"{where}: markers[{k}]"),
                              f"{where}: markers[{k}].position")
                rv = _vector(m.get("rotvec", [0.0, 0.0, 0.0]), f"{where}: markers[{k}].rotvec")
                fids.append(FiducialMarker(int(mid), pos, rotvec_to_matrix(rv)))
            return make_fiducial_body(
                name, fids, dictionary=str(_need(d, "dictionary", where)),
                marker_size_m=float(_need(d, "marker_size", where)),
                point_mode=str(d.get("points", "center")), origin_offset_m=offset)
        if kind == "dots":
            pts = [(_vector(m.get("position") if isinstance(m, Mapping) else m,
                            f"{where}: markers[{k}]")) for k, m in enumerate(markers)]
            return make_dot_body(name, np.array(pts).reshape(-1, 3),
                                 diameter_m=float(d.get("diameter", 0.012)),
                                 polarity=str(d.get("polarity", "bright")),
                                 origin_offset_m=offset)
    except (TypeError, ValueError) as err:
        raise InputError(f"{where}: malformed value ({err})") from None
    except InputError as err:
        msg = str(err)
        raise InputError(msg if msg.startswith(where) or name in msg else f"{where}: {msg}") \
            from None
    raise InputError(f"{where}: unknown kind {kind!r}; use one of {BODY_KINDS}")


def check_bodies(bodies: Sequence[Body]) -> None:
    """Checks across bodies: unique names, no fiducial id on two bodies of one dictionary.

    Args:
        bodies: the bodies tracked together.

    Raises:
        InputError: naming the clash.
    """
    if not bodies:
        raise InputError("no bodies given; define at least one body")
    names = [b.name for b in bodies]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(f"duplicate body names {dup}; names must be unique")
    owner: dict[tuple[str, int], str] = {}
    for b in bodies:
        for mid in b.marker_ids:
            key = (b.dictionary, mid)
            if key in owner:
                raise InputError(f"duplicate marker id {mid} ({b.dictionary}) on bodies "
                                 f"{owner[key]!r} and {b.name!r}; give each marker its own id")
            owner[key] = b.name


def bodies_from_mapping(data: object, *, source: str = "bodies") -> tuple[Body, ...]:
    """All bodies of a ``bodies.yaml`` mapping (``{bodies: [...]}``), validated.

    Args:
        data: the whole mapping, as read from YAML.
        source: where it comes from (e.g. the file), for the error messages.

    Returns:
        The bodies, in file order.

    Raises:
        InputError: anything wrong, naming ``source`` and the body.
    """
    if not isinstance(data, Mapping) or not isinstance(data.get("bodies"), list):
        raise InputError(f"{source} must be a mapping with a list 'bodies' (see "
                         "config/bodies.yaml)")
    bodies = tuple(body_from_mapping(b, where=f"{source}: bodies[{k}]")
                   for k, b in enumerate(data["bodies"]))
    try:
        check_bodies(bodies)
    except InputError as err:
        raise InputError(f"{source}: {err}") from None
    return bodies


def bodies_to_mapping(bodies: Sequence[Body]) -> dict[str, Any]:
    """Inverse of :func:`bodies_from_mapping`.

    Args:
        bodies: the bodies.

    Returns:
        ``{"version": 1, "bodies": [...]}``, ready for YAML.
    """
    return {"version": 1, "bodies": [b.to_mapping() for b in bodies]}


__all__ = [
    "BODY_KINDS",
    "POINT_MODES",
    "POLARITIES",
    "Body",
    "FiducialMarker",
    "aruco_dictionary_name",
    "bodies_from_mapping",
    "bodies_to_mapping",
    "body_from_mapping",
    "check_bodies",
    "dot_distance_separation",
    "make_dot_body",
    "make_fiducial_body",
    "marker_corners",
]
