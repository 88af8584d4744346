"""Read 3-D/2-D correspondence files: ``plane,u,v,X,Y,Z`` per line (CSV).

Format (``calib-ros calibrate-points``):

- one correspondence per line: ``plane,u,v,X,Y,Z``; ``plane`` is ``XY``, ``XZ`` or ``YZ``
  for a trihedral target (case-insensitive), anything or nothing for a general target;
- ``u, v`` in pixels (origin top-left, u right, v down), ``X, Y, Z`` in world units;
- lines starting with ``#`` and blank lines are ignored; an optional header line names
  the columns (in any order, case-insensitive).

Every error names the file, the line and the column.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from calib_ros.core.errors import InputError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

COLUMNS = ("plane", "u", "v", "X", "Y", "Z")
TRIHEDRAL_PLANES = ("XY", "XZ", "YZ")
_ZERO_AXIS = {"XY": 2, "XZ": 1, "YZ": 0}


@dataclass(frozen=True, slots=True, eq=False)
class PointCorrespondences:
    """Correspondences read from a file.

    Attributes:
        planes: (N,) plane label per point (upper case; ``""`` when none).
        image_points: (N, 2) pixels.
        object_points: (N, 3) world points (world units).
        line_numbers: (N,) 1-based line of each point in the file.
        source: the file name (for messages).
    """

    planes: tuple[str, ...]
    image_points: FloatArray
    object_points: FloatArray
    line_numbers: IntArray
    source: str

    def __len__(self) -> int:
        return len(self.planes)


def _header_order(fields: list[str]) -> list[int] | None:
    """Column order if ``fields`` is a header line, else None."""
    names = [f.strip().lower() for f in fields]
    wanted = [c.lower() for c in COLUMNS]
    if sorted(names) == sorted(wanted):
        return [names.index(c) for c in wanted]
    return None


def parse_points_csv(text: str, *, source: str = "<text>") -> PointCorrespondences:
    """Parse correspondence text (see the module docstring for the format).

    Raises:
        InputError: wrong number of fields, a non-numeric or non-finite number (the
            message names the line and the column), or no points at all.
    """
    order = list(range(6))
    planes: list[str] = []
    rows: list[list[float]] = []
    lines: list[int] = []
    seen_data = False
    # newline="": the csv module handles \r, \r\n and \n itself (a bare \r raised csv.Error).
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        records = list(reader)
    except csv.Error as err:
        raise InputError(f"{source} line {reader.line_num}: not valid CSV ({err}); save it "
                         "as plain comma-separated text") from None
    for lineno, fields in enumerate(records, start=1):
        if not fields or not "".join(fields).strip() or fields[0].lstrip().startswith("#"):
            continue
        if not seen_data:
            seen_data = True
            header = _header_order(fields)
            if header is not None:
                order = header
                continue
        if len(fields) != 6:
            raise InputError(f"{source} line {lineno}: expected 6 fields {','.join(COLUMNS)}, "
                             f"got {len(fields)}: {','.join(fields)!r}")
        fields = [fields[i].strip() for i in order]
        values = []
        for name, value in zip(COLUMNS[1:], fields[1:], strict=True):
            try:
                x = float(value)
            except ValueError:
                raise InputError(f"{source} line {lineno}, column {name}: {value!r} is not a "
                                 "number") from None
            if not np.isfinite(x):
                raise InputError(f"{source} line {lineno}, column {name}: {value!r} is not a "
                                 "finite number")
            values.append(x)
        planes.append(fields[0].upper())
        rows.append(values)
        lines.append(lineno)
    if not rows:
        raise InputError(f"{source} holds no correspondences; expected lines "
                         f"{','.join(COLUMNS)}")
    data = np.array(rows, float)
    return PointCorrespondences(tuple(planes), data[:, :2].copy(), data[:, 2:].copy(),
                                np.array(lines, np.int64), source)


def read_points_csv(path: Path | str) -> PointCorrespondences:
    """Read a correspondence file (see :func:`parse_points_csv`).

    Raises:
        InputError: the file cannot be read, or its content is malformed.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"cannot read correspondences from {path}: {err}") from err
    return parse_points_csv(text, source=str(path))


def check_trihedral_labels(points: PointCorrespondences) -> None:
    """Every point labelled XY, XZ or YZ and lying on its plane (vertex = origin).

    Raises:
        InputError: naming the first offending line.
    """
    scale = max(float(np.abs(points.object_points).max()), 1e-12)
    for k, plane in enumerate(points.planes):
        line = int(points.line_numbers[k])
        if plane not in TRIHEDRAL_PLANES:
            shown = repr(plane) if plane else "an empty label"
            raise InputError(f"{points.source} line {line}: unknown plane label {shown}; the "
                             "trihedral method needs XY, XZ or YZ (use `method` dlt for a "
                             "general 3-D target)")
        axis = _ZERO_AXIS[plane]
        value = points.object_points[k, axis]
        if abs(value) > 1e-9 * scale:
            raise InputError(f"{points.source} line {line}: a point on plane {plane} must have "
                             f"{'XYZ'[axis]} = 0, got {value:g}")


__all__ = [
    "COLUMNS",
    "TRIHEDRAL_PLANES",
    "PointCorrespondences",
    "check_trihedral_labels",
    "parse_points_csv",
    "read_points_csv",
]
