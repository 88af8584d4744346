"""How well a set of views covers the image and the poses: ROS camera_calibration's measures.

Per view (:func:`view_measures`), as ROS ``calibrator.py`` (``get_parameters``, ``_get_skew``,
``_get_area``) computes them from the board's four outer corners ``ul, ur, dr, dl``:

- ``area`` = |(dr - ur + dl - dr) x (ur - ul + dr - ur)| / 2 (the quadrilateral's area), px^2;
  ``border = sqrt(area)``;
- ``x = clip((mean u of all corners - border / 2) / (width - border), 0, 1)``, ``y`` likewise
  with v and the height (the image is shrunk by half a board so that large boards can
  still reach 0 and 1);
- ``size = sqrt(area / (width * height))``;
- ``skew = min(1, 2 |pi/2 - angle(ul, ur, dr)|)`` (the angle at ``ur``, radians), so 1 at
  a corner angle 29 degrees off square.

For a partial ChArUco view the outer corners are those of the largest grid-aligned
rectangle of detected ids (ROS ``_get_largest_rectangle_corners``); for a multi-face target
the face with the most detected corners is measured.

Over a set of views (:func:`coverage`): the progress of x and y is their range
(max - min) over the views, that of size and skew their maximum ("don't reward small
size or skew", ROS ``compute_goodenough``, which sets their minimum to 0), each divided
by a target span (ROS ``param_ranges``: 0.7, 0.7, 0.4, 0.5) and clipped to 1; plus an
image grid (default 8 x 6 cells) of cells that hold at least one detected corner.
Coverage is advice (what to show the camera next), not a verdict: the quality gate
judges the calibration by its propagated uncertainty (METHODS.md section 11).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from calib_ros.core.errors import InputError
from calib_ros.core.observations import Detection
from calib_ros.core.targets import Target

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: ROS camera_calibration's target spans of x, y, size, skew.
ROS_SPANS = (0.7, 0.7, 0.4, 0.5)
AXES = ("x", "y", "size", "skew")


@dataclass(frozen=True, slots=True)
class ViewMeasures:
    """ROS's four coverage measures of one view, each in [0, 1].

    Attributes:
        x: horizontal board position (0 left edge, 1 right edge).
        y: vertical board position (0 top, 1 bottom).
        size: sqrt(board area / image area).
        skew: tilt of the board as seen in its corner angle (0 square, 1 >= 29 deg off).
    """

    x: float
    y: float
    size: float
    skew: float

    def as_array(self) -> FloatArray:
        """Return the measures as a (4,) array (x, y, size, skew)."""
        return np.array([self.x, self.y, self.size, self.skew])


def _largest_rectangle(cr: NDArray[np.int64]) -> tuple[int, int, int, int] | None:
    """Largest grid rectangle whose four corners are all in ``cr`` (M, 2) (column, row).

    Returns:
        The rows of ``cr`` at its corners (c0, r0), (c1, r0), (c1, r1), (c0, r1) (ul, ur,
        dr, dl), or None when no rectangle has all four.
    """
    at = np.full((int(cr[:, 1].max()) + 1, int(cr[:, 0].max()) + 1), -1, np.int64)
    at[cr[:, 1], cr[:, 0]] = np.arange(len(cr))  # the row of cr at each grid node, or -1
    c0, c1 = cr[:, 0][:, None], cr[:, 0][None, :]
    r0, r1 = cr[:, 1][:, None], cr[:, 1][None, :]
    ok = (c1 > c0) & (r1 > r0)
    ok &= (at[r1 * ok, c0 * ok] >= 0) & (at[r0 * ok, c1 * ok] >= 0)  # other two corners
    if not ok.any():
        return None
    area = np.where(ok, (c1 - c0) * (r1 - r0), -1)
    i, j = np.unravel_index(int(np.argmax(area)), area.shape)
    return (int(i), int(at[cr[i, 1], cr[j, 0]]), int(j), int(at[cr[j, 1], cr[i, 0]]))


def outer_corners(detection: Detection, target: Target) -> FloatArray:
    """Find the outer corners of the largest measurable part of the board in one view.

    The face with the most detected corners is used: the largest grid rectangle whose four
    corners were detected, else (collinear ids) the rotated bounding box of its points.

    Args:
        detection: the corners of one image.
        target: the target they belong to.

    Returns:
        (4, 2) corners ul, ur, dr, dl, px.

    Raises:
        InputError: fewer than 3 detected corners, or an id not on ``target``.
    """
    if len(detection) < 3:
        raise InputError(
            f"a view with {len(detection)} corners cannot be measured; need at least 3"
        )
    ids = detection.point_ids
    order = np.argsort(target.point_ids)
    sorted_ids = target.point_ids[order]
    k = np.clip(np.searchsorted(sorted_ids, ids), 0, len(sorted_ids) - 1)
    if not np.array_equal(sorted_ids[k], ids):
        bad = ids[sorted_ids[k] != ids][0]
        raise InputError(f"point id {bad} is not on target {target.name!r}")
    face_of = target.face_of_point[order][k]
    best = int(np.bincount(face_of).argmax())
    face = target.faces[best]
    mask = face_of == best
    local = ids[mask] - face.id_offset
    pts = detection.image_points[mask]
    cols = face.pattern.cols
    cr = np.column_stack([local % cols, local // cols]).astype(np.int64)
    rect = _largest_rectangle(cr) if len(cr) >= 4 else None
    if rect is None:  # collinear ids: the rotated bounding box of the points
        box = cv2.boxPoints(cv2.minAreaRect(pts.astype(np.float32))).astype(float)
        return box
    return pts[list(rect)]


def _quad_area(q: FloatArray) -> float:
    """Area of the quadrilateral (4, 2) ul, ur, dr, dl (px^2), ROS's formula."""
    ul, ur, dr, dl = q
    a = ur - ul
    b = dr - ur
    c = dl - dr
    p = b + c
    s = a + b
    return float(abs(p[0] * s[1] - p[1] * s[0]) / 2.0)


def _quad_skew(q: FloatArray) -> float:
    """ROS's skew of the quadrilateral (4, 2) ul, ur, dr, dl: 2 |pi/2 - angle at ur|, <= 1."""
    ul, ur, dr, _ = q
    ab = ul - ur
    cb = dr - ur
    cosang = float(np.dot(ab, cb) / (np.linalg.norm(ab) * np.linalg.norm(cb)))
    angle = float(np.arccos(np.clip(cosang, -1.0, 1.0)))
    return min(1.0, 2.0 * abs(np.pi / 2.0 - angle))


def view_measures(detection: Detection, target: Target) -> ViewMeasures:
    """Measure ROS's (x, y, size, skew) of one view (see the module docstring).

    Args:
        detection: the corners of one image.
        target: the target they belong to.

    Returns:
        The four measures, each in [0, 1].

    Raises:
        InputError: fewer than 3 detected corners, or an id not on ``target``.
    """
    w, h = detection.image_size
    q = outer_corners(detection, target)
    area = _quad_area(q)
    border = float(np.sqrt(area))
    mean = detection.image_points.mean(axis=0)
    x = float(np.clip((mean[0] - border / 2.0) / max(w - border, 1e-9), 0.0, 1.0))
    y = float(np.clip((mean[1] - border / 2.0) / max(h - border, 1e-9), 0.0, 1.0))
    size = float(np.sqrt(area / (w * h)))
    return ViewMeasures(x=x, y=y, size=min(size, 1.0), skew=_quad_skew(q))


def grid_cells(detection: Detection, *, grid: tuple[int, int] = (8, 6)) -> BoolArray:
    """Mark the cells of an image grid that hold a detected corner.

    Args:
        detection: the corners of one image, px.
        grid: (cols, rows) of the grid over the image.

    Returns:
        (rows, cols) True where a cell holds a corner.
    """
    gc, gr = grid
    w, h = detection.image_size
    p = detection.image_points
    c = np.clip(((p[:, 0] + 0.5) * gc / w).astype(int), 0, gc - 1)
    r = np.clip(((p[:, 1] + 0.5) * gr / h).astype(int), 0, gr - 1)
    out = np.zeros((gr, gc), bool)
    out[r, c] = True
    return out


@dataclass(frozen=True, slots=True, eq=False)
class Coverage:
    """Coverage of a set of views.

    Attributes:
        n_views: number of views.
        progress: (x, y, size, skew) progress, each in [0, 1], clipped: range / span
            for x and y, max / span for size and skew (ROS's scoring).
        low, high: (4,) minimum and maximum of each measure over the views.
        spans: target span of each measure.
        cells: (rows, cols) image grid cells that hold a detected corner.
    """

    n_views: int
    progress: tuple[float, float, float, float]
    low: FloatArray
    high: FloatArray
    spans: tuple[float, float, float, float]
    cells: BoolArray

    @classmethod
    def from_parts(cls, measures: FloatArray, cells: BoolArray, *,
                   spans: Sequence[float] = ROS_SPANS) -> Coverage:
        """Build the coverage of a set of views from their measures and grid cells.

        Args:
            measures: (V, 4) view measures (x, y, size, skew).
            cells: (rows, cols) union of the views' grid cells holding a corner.
            spans: target span of (x, y, size, skew).

        Returns:
            The coverage, with ROS's progress scoring.

        Raises:
            InputError: ``spans`` is not 4 positive numbers.
        """
        m = np.asarray(measures, float).reshape(-1, 4)
        sp = tuple(float(s) for s in spans)
        if len(sp) != 4 or min(sp) <= 0:
            raise InputError(f"spans {spans!r} must be 4 positive numbers (x, y, size, skew)")
        sp4 = (sp[0], sp[1], sp[2], sp[3])
        if len(m) == 0:
            low = high = np.zeros(4)
        else:
            low, high = m.min(axis=0), m.max(axis=0)
        scored_low = np.array([low[0], low[1], 0.0, 0.0])  # ROS: don't reward small size/skew
        prog = np.minimum((high - scored_low) / np.array(sp), 1.0) if len(m) else np.zeros(4)
        progress = (float(prog[0]), float(prog[1]), float(prog[2]), float(prog[3]))
        return cls(len(m), progress, low, high, sp4, np.asarray(cells, bool))

    @property
    def cell_fraction(self) -> float:
        """Fraction of image grid cells that hold a corner of some view."""
        return float(self.cells.mean())

    @property
    def complete(self) -> bool:
        """Every measure has reached its span."""
        return min(self.progress) >= 1.0

    def _edge_hint(self) -> tuple[float, str] | None:
        """(empty fraction, hint) of the image edge with the most empty cells."""
        c = self.cells
        edges = {"left": c[:, 0], "right": c[:, -1], "top": c[0, :], "bottom": c[-1, :]}
        name, cells = max(edges.items(), key=lambda kv: (~kv[1]).mean())
        empty = float((~cells).mean())
        return (empty, f"cover the {name} edge of the image") if empty > 0 else None

    def hints(self, *, max_hints: int = 3, min_cell_fraction: float = 0.8) -> tuple[str, ...]:
        """Give human hints for the weakest axes, weakest first.

        Args:
            max_hints: at most this many hints.
            min_cell_fraction: below this grid coverage the emptiest edge is named.

        Returns:
            Up to ``max_hints`` hints; one asking for the board when there are no views.
        """
        out: list[tuple[float, str]] = []
        if self.n_views == 0:
            return ("show the board to the camera",)
        lo, hi = self.low, self.high
        px, py, psize, pskew = self.progress
        if px < 1.0:
            side = "left" if lo[0] > 1.0 - hi[0] else "right"
            out.append((px, f"move the board towards the {side} edge of the image"))
        if py < 1.0:
            side = "top" if lo[1] > 1.0 - hi[1] else "bottom"
            out.append((py, f"move the board towards the {side} edge of the image"))
        if psize < 1.0:
            if hi[2] < 0.5:
                out.append((psize, "move the board closer to the camera"))
            else:
                out.append((psize, "move the board farther from the camera"))
        if pskew < 1.0:
            out.append((pskew, "tilt the board more (left/right and up/down, up to 45 deg)"))
        if self.cell_fraction < min_cell_fraction:
            edge = self._edge_hint()
            if edge is not None:
                out.append((self.cell_fraction, edge[1]))
        out.sort(key=lambda t: t[0])
        return tuple(h for _, h in out[:max_hints])


def coverage(views: Sequence[Detection], target: Target, *,
             spans: Sequence[float] = ROS_SPANS,
             grid: tuple[int, int] = (8, 6)) -> Coverage:
    """Measure the coverage of a set of views of one camera.

    Args:
        views: detections of one camera (views with fewer than 3 corners are skipped).
        target: the target seen.
        spans: target span of (x, y, size, skew); default ROS's.
        grid: (cols, rows) of the image coverage grid.

    Returns:
        The coverage of the views.

    Raises:
        InputError: a grid smaller than 1 x 1, bad ``spans``, or an id not on ``target``.
    """
    gc, gr = grid
    if gc < 1 or gr < 1:
        raise InputError(f"coverage grid {grid} must have at least 1 x 1 cells")
    measures = []
    cells = np.zeros((gr, gc), bool)
    for v in views:
        if len(v) < 3:
            continue
        measures.append(view_measures(v, target).as_array())
        cells |= grid_cells(v, grid=grid)
    return Coverage.from_parts(np.array(measures).reshape(-1, 4), cells, spans=spans)


__all__ = [
    "AXES",
    "ROS_SPANS",
    "Coverage",
    "ViewMeasures",
    "coverage",
    "grid_cells",
    "outer_corners",
    "view_measures",
]
