"""Calibration targets: their geometry (object points with ids) and their texture.

A target is one or more planar *faces*; each face carries a 2-D *pattern*
(chessboard or ChArUco) and its pose in the target frame. A planar board is one
face at the identity; the trihedral target of METHODS.md section 4 is three faces
on the planes X-Y, X-Z and Y-Z. Adding a target is adding a pattern or a
function that builds faces: detectors and the renderer only use this interface.

Conventions:
- ``cols`` x ``rows`` always count *inner corners* (as OpenCV's ``patternSize``);
  a board has ``(cols + 1) x (rows + 1)`` squares. ``square`` is in metres.
- Chessboard: corner id ``r * cols + c`` lies at ``(c * square, r * square, 0)``;
  the square just before corner 0 (at ``(-square/2, -square/2)``) is black. When
  ``cols + rows`` is odd the colours break the 180-degree symmetry, which is how
  detection makes the corner order canonical.
- ChArUco: ids and positions are OpenCV's (``CharucoBoard.getChessboardCorners``),
  the board origin is its outer top-left corner.
- Pattern texture is sampled by :meth:`sample` at face coordinates (a, b) in
  metres, returning reflectance in [0, 1] (0 black, 1 white; a white margin of one
  square surrounds the pattern).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from calib_ros.core.errors import InputError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

BOARD_TYPES = ("chessboard", "charuco", "trihedral")


class Pattern(Protocol):
    """A 2-D pattern printed on a face."""

    cols: int
    rows: int
    square: float

    @property
    def points_2d(self) -> FloatArray:
        """(N, 2) corner positions on the face (m), indexed by local id."""

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(a_min, a_max, b_min, b_max) of the printed area incl. margin (m)."""

    def sample(self, a: FloatArray, b: FloatArray) -> FloatArray:
        """Reflectance in [0, 1] at face coordinates (a, b) in metres."""


def _check_board(cols: int, rows: int, square: float) -> None:
    if cols < 2 or rows < 2:
        raise InputError(f"a board needs at least 2 x 2 inner corners, got {cols} x {rows}")
    if not (np.isfinite(square) and square > 0):
        raise InputError(f"square size must be a positive length in metres, got {square}")


@dataclass(frozen=True)
class ChessboardPattern:
    """Chessboard with ``cols`` x ``rows`` inner corners of pitch ``square`` (m)."""

    cols: int
    rows: int
    square: float

    def __post_init__(self) -> None:
        _check_board(self.cols, self.rows, self.square)

    @cached_property
    def points_2d(self) -> FloatArray:
        """(N, 2) inner-corner positions on the face (m), row-major from the first corner."""
        c, r = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        return np.stack([c.ravel(), r.ravel()], axis=1, dtype=np.float64) * float(self.square)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(a_min, a_max, b_min, b_max) of the printed area incl. margin (m)."""
        s = self.square
        return (-2 * s, (self.cols + 1) * s, -2 * s, (self.rows + 1) * s)

    def sample(self, a: FloatArray, b: FloatArray) -> FloatArray:
        """Reflectance in {0, 1} at face coordinates (a, b) in metres (1 = white)."""
        s = self.square
        i = np.floor(a / s)
        j = np.floor(b / s)
        inside = (i >= -1) & (i <= self.cols - 1) & (j >= -1) & (j <= self.rows - 1)
        black = ((i + j) % 2 == 0) & inside
        return np.where(black, 0.0, 1.0)


ARUCO_DICTIONARIES = {
    name: getattr(cv2.aruco, name)
    for name in dir(cv2.aruco)
    if name.startswith("DICT_")
}


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """OpenCV predefined dictionary by name (``DICT_4X4_50``, ``DICT_APRILTAG_36h11``...)."""
    key = name if name.startswith("DICT_") else f"DICT_{name}"
    if key not in ARUCO_DICTIONARIES:
        raise InputError(
            f"unknown ArUco dictionary {name!r}; use one of e.g. DICT_4X4_50, DICT_5X5_100, "
            "DICT_6X6_250, DICT_APRILTAG_36h11"
        )
    return cv2.aruco.getPredefinedDictionary(ARUCO_DICTIONARIES[key])


@dataclass(frozen=True)
class CharucoPattern:
    """ChArUco board with ``cols`` x ``rows`` inner chessboard corners.

    Attributes:
        marker: ArUco marker side (m), smaller than ``square``.
        dictionary: OpenCV dictionary name.
        first_marker_id: ids start here (disjoint ids let several boards share a view).
    """

    cols: int
    rows: int
    square: float
    marker: float = 0.0
    dictionary: str = "DICT_5X5_100"
    first_marker_id: int = 0
    texture_px_per_square: int = field(default=64, compare=False)

    def __post_init__(self) -> None:
        _check_board(self.cols, self.rows, self.square)
        if self.marker == 0.0:
            object.__setattr__(self, "marker", 0.75 * self.square)
        if not 0 < self.marker < self.square:
            raise InputError(
                f"ChArUco marker size {self.marker} must be between 0 and the square size "
                f"{self.square}"
            )
        needed = self.first_marker_id + self.n_markers
        size = aruco_dictionary(self.dictionary).bytesList.shape[0]
        if needed > size:
            raise InputError(
                f"a {self.cols} x {self.rows} ChArUco board needs marker ids up to {needed - 1} "
                f"but {self.dictionary} has {size}; use a larger dictionary"
            )

    @property
    def n_markers(self) -> int:
        """Number of ArUco markers on the board."""
        return ((self.cols + 1) * (self.rows + 1)) // 2

    @cached_property
    def cv_board(self) -> cv2.aruco.CharucoBoard:
        """OpenCV's CharucoBoard of this pattern (marker ids from ``first_marker_id``)."""
        ids = np.arange(self.first_marker_id, self.first_marker_id + self.n_markers, dtype=np.int32)
        return cv2.aruco.CharucoBoard(
            (self.cols + 1, self.rows + 1), float(self.square), float(self.marker),
            aruco_dictionary(self.dictionary), ids,
        )

    @cached_property
    def points_2d(self) -> FloatArray:
        """(N, 2) ChArUco corner positions on the face (m), in OpenCV's id order."""
        return np.asarray(self.cv_board.getChessboardCorners(), float).reshape(-1, 3)[:, :2]

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(a_min, a_max, b_min, b_max) of the printed area incl. margin (m)."""
        s = self.square
        return (-s, (self.cols + 2) * s, -s, (self.rows + 2) * s)

    @cached_property
    def _texture(self) -> NDArray[np.uint8]:
        n = self.texture_px_per_square
        size = ((self.cols + 1) * n, (self.rows + 1) * n)
        return np.asarray(self.cv_board.generateImage(size, marginSize=0, borderBits=1),
                          dtype=np.uint8)

    def sample(self, a: FloatArray, b: FloatArray) -> FloatArray:
        """Reflectance in [0, 1] at face coordinates (a, b) in metres, from the board image."""
        tex = self._texture
        n = self.texture_px_per_square / self.square
        col = np.floor(a * n).astype(np.int64)
        row = np.floor(b * n).astype(np.int64)
        inside = (col >= 0) & (col < tex.shape[1]) & (row >= 0) & (row < tex.shape[0])
        out = np.ones(np.shape(a))
        out[inside] = tex[row[inside], col[inside]] / 255.0
        return out


@dataclass(frozen=True)
class Face:
    """A pattern placed in the target frame: X_target = R_target_face [a, b, 0] + t_target_face."""

    pattern: ChessboardPattern | CharucoPattern
    R_target_face: FloatArray = field(default_factory=lambda: np.eye(3))
    t_target_face: FloatArray = field(default_factory=lambda: np.zeros(3))
    name: str = "board"
    id_offset: int = 0

    @property
    def object_points(self) -> FloatArray:
        """(N, 3) corners of the face in the target frame (m), by local id."""
        p = self.pattern.points_2d
        local = np.column_stack([p, np.zeros(len(p))])
        return local @ np.asarray(self.R_target_face).T + np.asarray(self.t_target_face)


@dataclass(frozen=True)
class Target:
    """A calibration target: one or more faces; ids are ``face.id_offset + local id``."""

    name: str
    faces: tuple[Face, ...]

    @cached_property
    def object_points(self) -> FloatArray:
        """(N, 3) corners in the target frame (m), row ``i`` has id ``point_ids[i]``."""
        return np.concatenate([f.object_points for f in self.faces])

    @cached_property
    def point_ids(self) -> IntArray:
        """(N,) id of each object point (``face.id_offset + local id``)."""
        return np.concatenate(
            [f.id_offset + np.arange(len(f.pattern.points_2d)) for f in self.faces]
        ).astype(np.int64)

    @cached_property
    def face_of_point(self) -> IntArray:
        """(N,) index of the face each point lies on."""
        return np.concatenate(
            [np.full(len(f.pattern.points_2d), i) for i, f in enumerate(self.faces)]
        ).astype(np.int64)

    @property
    def is_planar(self) -> bool:
        """True for a single-face (planar) target."""
        return len(self.faces) == 1

    def points_for_ids(self, ids: IntArray) -> FloatArray:
        """(M, 3) object points of the given ids (raises for unknown ids)."""
        lookup = {int(i): k for k, i in enumerate(self.point_ids)}
        try:
            idx = [lookup[int(i)] for i in ids]
        except KeyError as err:
            raise InputError(f"point id {err.args[0]} is not on target {self.name!r}") from None
        return self.object_points[idx]

    def describe(self) -> dict[str, object]:
        """The board keys of truth/session files (type, cols, rows, square, ...).

        A trihedral target adds ``board`` (the pattern type of its three faces).
        """
        p = self.faces[0].pattern
        d: dict[str, object] = {"type": self.name, "cols": p.cols, "rows": p.rows,
                                "square": float(p.square)}
        if self.name == "trihedral":
            d["board"] = "charuco" if isinstance(p, CharucoPattern) else "chessboard"
        if isinstance(p, CharucoPattern):
            d["marker"] = float(p.marker)
            d["dictionary"] = p.dictionary
        return d

    def face_labels(self, ids: IntArray) -> list[str]:
        """Upper-case face name of each point id (``XY``, ``XZ``, ``YZ`` for a trihedral)."""
        names = [f.name.upper() for f in self.faces]
        lookup = {int(i): names[f] for i, f in zip(self.point_ids, self.face_of_point,
                                                   strict=True)}
        return [lookup[int(i)] for i in ids]


def chessboard(cols: int, rows: int, square: float) -> Target:
    """A planar chessboard target."""
    return Target("chessboard", (Face(ChessboardPattern(cols, rows, square)),))


def charuco(cols: int, rows: int, square: float, *, marker: float = 0.0,
            dictionary: str = "DICT_5X5_100") -> Target:
    """A planar ChArUco target (cols x rows inner corners)."""
    return Target("charuco", (Face(CharucoPattern(cols, rows, square, marker, dictionary)),))


def trihedral(cols: int = 5, rows: int = 4, square: float = 0.03, *, board: str = "charuco",
              marker: float = 0.0, dictionary: str = "DICT_5X5_100") -> Target:
    """Three boards on the inside of a rectangular corner (METHODS.md section 4).

    The vertex is the target origin; the faces lie on the planes X-Y (Z = 0),
    X-Z (Y = 0) and Y-Z (X = 0), each board's printed area (incl. its white margin)
    starting at the vertex and extending along the positive axes. The printed
    sides face the inside of the corner (the octant X, Y, Z > 0, where the camera
    must be). Point ids are disjoint (``Face.id_offset``), and so are ChArUco
    marker ids (``first_marker_id``): a detector tells the faces apart.

    Args:
        cols: inner corners of each board along its width.
        rows: inner corners of each board along its height.
        square: square size (m).
        board: ``charuco`` (detectable) or ``chessboard`` (rendering only: three identical
            chessboards cannot be told apart by a detector).
        marker: ChArUco marker side (m; default 0.75 square).
        dictionary: ArUco dictionary for ChArUco faces (must hold 3 boards' markers).

    Returns:
        A Target named "trihedral" with faces "xy", "xz", "yz".
    """
    # Face axes (a, b) and normal a x b; the printed side faces -z of the face frame
    # (the renderer's convention), so a x b points out of the inside octant: -Z, -Y, -X.
    axes = {"xy": (np.array([0.0, 1, 0]), np.array([1.0, 0, 0])),
            "xz": (np.array([1.0, 0, 0]), np.array([0.0, 0, 1])),
            "yz": (np.array([0.0, 0, 1]), np.array([0.0, 1, 0]))}
    faces = []
    n_points = cols * rows
    for k, (name, (a, b)) in enumerate(axes.items()):
        if board == "charuco":
            probe = CharucoPattern(cols, rows, square, marker, dictionary=dictionary)
            pattern: ChessboardPattern | CharucoPattern = CharucoPattern(
                cols, rows, square, marker, dictionary=dictionary,
                first_marker_id=k * probe.n_markers)
        elif board == "chessboard":
            pattern = ChessboardPattern(cols, rows, square)
        else:
            raise InputError(f"unknown trihedral board {board!r}; use charuco or chessboard")
        R = np.column_stack([a, b, np.cross(a, b)])
        a0, _, b0, _ = pattern.bounds
        faces.append(Face(pattern, R, -a0 * a - b0 * b, name, k * n_points))
    return Target("trihedral", tuple(faces))


def make_target(board: str, cols: int, rows: int, square: float, *, marker: float = 0.0,
                dictionary: str = "DICT_5X5_100", face_board: str = "charuco") -> Target:
    """Target from the CLI/parameter names; raises for an unknown board type."""
    if board == "chessboard":
        return chessboard(cols, rows, square)
    if board == "charuco":
        return charuco(cols, rows, square, marker=marker, dictionary=dictionary)
    if board == "trihedral":
        return trihedral(cols, rows, square, board=face_board, marker=marker,
                         dictionary=dictionary)
    raise InputError(f"unknown board type {board!r}; use one of {', '.join(BOARD_TYPES)}")


def target_from_description(d: Mapping[str, Any]) -> Target:
    """Inverse of :meth:`Target.describe`."""
    try:
        return make_target(str(d["type"]), int(d["cols"]), int(d["rows"]),
                           float(d["square"]), marker=float(d.get("marker", 0.0)),
                           dictionary=str(d.get("dictionary", "DICT_5X5_100")),
                           face_board=str(d.get("board", "charuco")))
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(f"board description {d!r} is incomplete: {err}") from None


__all__ = [
    "BOARD_TYPES",
    "CharucoPattern",
    "ChessboardPattern",
    "Face",
    "Pattern",
    "Target",
    "aruco_dictionary",
    "charuco",
    "chessboard",
    "make_target",
    "target_from_description",
    "trihedral",
]
