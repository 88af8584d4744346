"""What a detector hands to the solvers: image points with the ids of target points."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calib_ros.core.errors import InputError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True, slots=True, eq=False)
class Detection:
    """Target corners found in one image.

    Attributes:
        image_points: (N, 2) pixel coordinates (u right, v down; (0, 0) = centre
            of the top-left pixel).
        point_ids: (N,) ids of the target points (``Target.point_ids``), unique.
        image_size: (width, height) of the image, px.
        sharpness: a focus measure of the board region (larger = sharper; see
            ``calib_ros.calibration.detection``); NaN when not measured.
        stamp_ns: header stamp of the image (ns since epoch), 0 when unknown.
    """

    image_points: FloatArray
    point_ids: IntArray
    image_size: tuple[int, int]
    sharpness: float = float("nan")
    stamp_ns: int = 0

    def __post_init__(self) -> None:
        pts = np.asarray(self.image_points, dtype=float).reshape(-1, 2)
        ids = np.asarray(self.point_ids, dtype=np.int64).ravel()
        if len(pts) != len(ids):
            raise InputError(f"{len(pts)} image points but {len(ids)} ids")
        if len(np.unique(ids)) != len(ids):
            raise InputError("a detection lists the same point id twice")
        if not np.isfinite(pts).all():
            raise InputError("a detection holds NaN or Inf image points")
        pts.setflags(write=False)
        ids.setflags(write=False)
        object.__setattr__(self, "image_points", pts)
        object.__setattr__(self, "point_ids", ids)
        object.__setattr__(self, "image_size", (int(self.image_size[0]), int(self.image_size[1])))

    def __len__(self) -> int:
        return len(self.point_ids)

    def subset(self, mask: NDArray[np.bool_]) -> Detection:
        """The detection restricted to the points where ``mask`` is true."""
        return Detection(self.image_points[mask], self.point_ids[mask], self.image_size,
                         self.sharpness, self.stamp_ns)


__all__ = ["Detection"]
