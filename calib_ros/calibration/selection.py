"""Which frames of a 30 Hz stream to keep for calibration, and which subset to solve with.

:class:`ViewSelector` is offered every detected frame (mono, or a stereo pair) and keeps
the ones that can add information: it drops frames where the board was not found, seen by
one camera only, has too few corners, is blurred (``Detection.sharpness``, see
``detection.sharpness``), moved fast since the neighbouring frame (mean corner
displacement; motion blur and stereo de-synchronization), or duplicates a kept view (close
in ROS's (x, y, size, skew) measures *and* in corner positions). It stores corners only,
at most ``max_pool`` views, and costs O(pool size) per frame.

:meth:`ViewSelector.select` then picks the final subset by greedy farthest-point sampling
in the measure space, each measure normalized by its ROS span, plus a bonus for image grid
cells not yet covered: a spread of positions, sizes and tilts rather than the first N.

:func:`similar_to_previous` is a cheaper test still, on thumbnails, to skip the detector on
near-identical consecutive frames of a bag, and :func:`apparent_motion_px` estimates, from
two consecutive thumbnails and before any detection, whether the board is moving too fast
to be kept (so the detector is not run on frames the motion test would drop).
"""

from __future__ import annotations

import enum
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import cv2
import numpy as np
from numpy.typing import NDArray

from calib_ros.calibration.coverage import (
    ROS_SPANS,
    Coverage,
    ViewMeasures,
    grid_cells,
    view_measures,
)
from calib_ros.calibration.detection import as_gray
from calib_ros.core.errors import InputError
from calib_ros.core.observations import Detection
from calib_ros.core.targets import Target

FloatArray = NDArray[np.float64]

#: Motion is expressed per frame at this rate when both stamps are known.
REFERENCE_RATE_HZ = 30.0

#: Motion limits are given for images this wide (px); wider ones scale them.
REFERENCE_WIDTH_PX = 640


def motion_limit_px(max_motion_px: float, image_width: int) -> float:
    """The motion limit for an image ``image_width`` pixels wide (px per frame at 30 Hz).

    ``max_motion_px`` is given for a 640-px-wide image; a wider one (whose pixels are
    smaller for the same field of view: the same board motion moves its corners over
    more pixels) allows proportionally more, a narrower one the same.

    Args:
        max_motion_px: the limit for a 640-px-wide image.
        image_width: the image's width (px).

    Returns:
        The limit for this image (px per frame at 30 Hz).
    """
    return float(max_motion_px) * max(1.0, image_width / REFERENCE_WIDTH_PX)

#: Corner displacement between neighbouring frames above this fraction of the image
#: diagonal is treated as a cut in the stream, not as motion.
CUT_FRACTION = 0.15


class DropReason(enum.Enum):
    """Why a frame was not kept."""

    NOT_FOUND = "board not found"
    ONE_CAMERA_ONLY = "board seen by one camera only"
    TOO_FEW_CORNERS = "too few corners"
    BLURRED = "image blurred"
    MOVING = "board moving fast"
    DUPLICATE = "too similar to a kept view"


@dataclass(frozen=True, slots=True)
class Verdict:
    """The selector's answer for one offered frame.

    Attributes:
        index: running number of the offer (0-based), the id :meth:`ViewSelector.select`
            returns.
        kept: whether the frame is now in the pool.
        reason: why it was dropped (None when kept).
        measures: (x, y, size, skew) of the left/mono view, None when not measured.
        motion_px: mean corner displacement from the neighbouring frame, px per frame at
            30 Hz; NaN when unknown.
    """

    index: int
    kept: bool
    reason: DropReason | None
    measures: ViewMeasures | None = None
    motion_px: float = float("nan")


@dataclass(slots=True)
class _View:
    index: int
    left: Detection
    right: Detection | None
    features: FloatArray  # (4,) or (8,) measures
    cells: NDArray[np.bool_]  # flattened grid cells of left (and right)


def _mean_displacement(a: Detection, b: Detection) -> tuple[float, int]:
    """(mean distance of common ids in px, number of common ids)."""
    common, ia, ib = np.intersect1d(a.point_ids, b.point_ids, assume_unique=True,
                                    return_indices=True)
    if len(common) == 0:
        return float("inf"), 0
    d = np.linalg.norm(a.image_points[ia] - b.image_points[ib], axis=1)
    return float(d.mean()), len(common)


def corner_motion_px(det: Detection, previous: Detection | None, *,
                     max_gap_ns: int = 500_000_000) -> float:
    """Mean displacement of the common corners of two neighbouring frames, px per frame.

    Scaled to :data:`REFERENCE_RATE_HZ` when both stamps are known. NaN when it cannot
    be judged: no neighbour, no common corner, stamps out of order or more than
    ``max_gap_ns`` apart, or a jump beyond :data:`CUT_FRACTION` of the image diagonal
    (a cut in the stream, not motion). The selector drops views above its
    ``max_motion_px``.
    """
    if previous is None:
        return float("nan")
    dt = det.stamp_ns - previous.stamp_ns
    if det.stamp_ns and previous.stamp_ns and (dt <= 0 or dt > max_gap_ns):
        return float("nan")
    disp, n = _mean_displacement(det, previous)
    if n == 0:
        return float("nan")
    w, h = det.image_size
    if disp > CUT_FRACTION * float(np.hypot(w, h)):
        # A jump this large between neighbouring frames is a cut (a dropped stretch of
        # the stream, a synthetic key-frame sequence), not motion: nothing to judge.
        return float("nan")
    if det.stamp_ns and previous.stamp_ns:
        disp *= 1e9 / (REFERENCE_RATE_HZ * dt)
    return disp


class ViewSelector:
    """Keeps informative views of a stream and selects a well-spread subset.

    Args:
        target: the target seen.
        stereo: frames are stereo pairs (a missing right detection is ONE_CAMERA_ONLY).
        max_views: default size of :meth:`select`'s subset.
        min_sharpness: drop views whose ``sharpness`` (1/px) is lower; 0.1 is a Gaussian
            blur of about 4 px (NaN sharpness is not judged).
        max_motion_px: drop views whose corners moved more than this (px per frame at 30
            Hz, for a 640-px-wide image: :func:`motion_limit_px`) since the neighbouring
            frame.
        novelty: L1 distance in (x, y, size, skew) below which a view may be a duplicate
            (ROS uses 0.2 as its only test; here the corners must also be close).
        novelty_px: mean corner distance (px) below which a view close in measures is a
            duplicate; default 2 % of the image diagonal.
        min_corners: fewest corners per view (common to both cameras in stereo).
        max_pool: most views stored; beyond, the most redundant view is evicted.
        spans: ROS spans of (x, y, size, skew) that normalize the measures.
        grid: (cols, rows) image grid for cell coverage.
        max_gap_ns: a neighbouring frame older than this is not used for motion.
        stills: the frames are stills without real stamps (image files, a session): no
            motion test (``max_motion_px`` is not used; ``Verdict.motion_px`` is NaN).
            Their order says nothing about time, so two files' corner displacement is
            not motion. Nor are near-duplicate stills dropped (only the pool size and
            :meth:`select` thin them).
    """

    def __init__(self, target: Target, *, stereo: bool = False, max_views: int = 60,
                 min_sharpness: float = 0.1, max_motion_px: float = 2.0,
                 novelty: float = 0.1, novelty_px: float | None = None,
                 min_corners: int = 6, max_pool: int = 500,
                 spans: Sequence[float] = ROS_SPANS, grid: tuple[int, int] = (8, 6),
                 max_gap_ns: int = 500_000_000, stills: bool = False) -> None:
        if max_views < 1 or max_pool < max_views:
            raise InputError(
                f"max_views {max_views} must be >= 1 and max_pool {max_pool} >= max_views"
            )
        if min_corners < 4:
            raise InputError(f"min_corners {min_corners} must be at least 4")
        if not max_motion_px > 0 or not novelty >= 0:
            raise InputError(
                f"max_motion_px {max_motion_px} must be > 0 and novelty {novelty} >= 0"
            )
        if len(spans) != 4 or min(spans) <= 0:
            raise InputError(f"spans {spans!r} must be 4 positive numbers (x, y, size, skew)")
        self.target = target
        self.stereo = stereo
        self.max_views = max_views
        self.min_sharpness = float(min_sharpness)
        self.max_motion_px = float(max_motion_px)
        self.novelty = float(novelty)
        self.novelty_px = novelty_px
        self.min_corners = min_corners
        self.max_pool = max_pool
        self.grid = grid
        self.spans = tuple(float(x) for x in spans)
        self.max_gap_ns = max_gap_ns
        self.stills = bool(stills)
        self._scale = np.tile(1.0 / np.asarray(spans, float), 2 if stereo else 1)
        self._pool: list[_View] = []
        self._features = np.zeros((0, 8 if stereo else 4))
        self._counts: dict[DropReason, int] = dict.fromkeys(DropReason, 0)
        self._n_offered = 0
        self._last: Detection | None = None

    # ----------------------------------------------------------------- bookkeeping

    @property
    def n_offered(self) -> int:
        """Frames offered to the selector so far."""
        return self._n_offered

    @property
    def n_kept(self) -> int:
        """Frames held in the pool."""
        return len(self._pool)

    def counts(self) -> Mapping[DropReason, int]:
        """Number of dropped frames per reason (read-only view)."""
        return MappingProxyType(self._counts)

    def coverage(self) -> Coverage:
        """ROS's four coverage measures (x, y, size, skew) of the left views kept so far."""
        cells = np.zeros((self.grid[1], self.grid[0]), bool)
        for v in self._pool:
            cells |= v.cells[:cells.size].reshape(cells.shape)
        return Coverage.from_parts(self._features[:, :4], cells, spans=self.spans)

    def kept_indices(self) -> list[int]:
        """Offer indices of the views in the pool, in offer order."""
        return [v.index for v in self._pool]

    def views(self, indices: Sequence[int]) -> list[tuple[Detection, Detection | None]]:
        """(left, right) detections of pooled views by offer index."""
        by_index = {v.index: v for v in self._pool}
        try:
            return [(by_index[i].left, by_index[i].right) for i in indices]
        except KeyError as err:
            raise InputError(f"offer {err.args[0]} is not a kept view") from None

    def _drop(self, index: int, reason: DropReason, measures: ViewMeasures | None = None,
              motion: float = float("nan")) -> Verdict:
        self._counts[reason] += 1
        return Verdict(index, False, reason, measures, motion)

    # ----------------------------------------------------------------- offer

    def _motion(self, det: Detection, previous: Detection | None) -> float:
        return corner_motion_px(det, previous, max_gap_ns=self.max_gap_ns)

    def offer(self, detection_left: Detection | None, detection_right: Detection | None = None,
              *, previous: Detection | None = None) -> Verdict:
        """Judge one frame (mono: ``detection_right`` None) and keep it if it adds information.

        Args:
            detection_left: the left (or only) camera's detection, None when not found.
            detection_right: the right camera's detection (stereo only).
            previous: the left detection of the neighbouring frame for the motion test;
                default the last offered left detection.
        """
        index = self._n_offered
        self._n_offered += 1
        left, right = detection_left, detection_right
        prev = previous if previous is not None else self._last
        self._last = left
        if left is None and right is None:
            return self._drop(index, DropReason.NOT_FOUND)
        if self.stereo and (left is None or right is None):
            return self._drop(index, DropReason.ONE_CAMERA_ONLY)
        if left is None:
            raise InputError("a mono selector got only a right detection; pass it as the left")
        if not self.stereo and right is not None:
            raise InputError("a mono selector got two detections; construct it with stereo=True")
        n = len(left)
        if right is not None:
            n = min(n, len(np.intersect1d(left.point_ids, right.point_ids)))
        if n < self.min_corners:
            return self._drop(index, DropReason.TOO_FEW_CORNERS)
        m_left = view_measures(left, self.target)
        sharp = [d.sharpness for d in (left, right) if d is not None]
        if any(np.isfinite(s) and s < self.min_sharpness for s in sharp):
            return self._drop(index, DropReason.BLURRED, m_left)
        motion = float("nan") if self.stills else self._motion(left, prev)
        if np.isfinite(motion) and motion > motion_limit_px(self.max_motion_px,
                                                             left.image_size[0]):
            return self._drop(index, DropReason.MOVING, m_left, motion)
        feats = [m_left.as_array()]
        cells = [grid_cells(left, grid=self.grid).ravel()]
        if right is not None:
            feats.append(view_measures(right, self.target).as_array())
            cells.append(grid_cells(right, grid=self.grid).ravel())
        f = np.concatenate(feats)
        # Stills are photographs the user chose, each with its own corner noise: a near
        # duplicate is kept (select() still spreads the views when there are more than
        # max_views). On streams, consecutive frames repeat one another.
        if not self.stills and self._is_duplicate(left, f):
            return self._drop(index, DropReason.DUPLICATE, m_left, motion)
        view = _View(index, left, right, f, np.concatenate(cells))
        if len(self._pool) >= self.max_pool and not self._evict_for(f):
            return self._drop(index, DropReason.DUPLICATE, m_left, motion)
        self._pool.append(view)
        self._features = np.vstack([self._features, f])
        return Verdict(index, True, None, m_left, motion)

    def _is_duplicate(self, left: Detection, f: FloatArray) -> bool:
        if not len(self._pool):
            return False
        d = np.abs(self._features[:, :4] - f[:4]).sum(axis=1)
        close = np.flatnonzero(d < self.novelty)
        if not len(close):
            return False
        w, h = left.image_size
        tol = self.novelty_px if self.novelty_px is not None else 0.02 * float(np.hypot(w, h))
        for k in close[np.argsort(d[close])]:
            disp, n = _mean_displacement(left, self._pool[k].left)
            if n >= self.min_corners and disp < tol:
                return True
        return False

    def _evict_for(self, f: FloatArray) -> bool:
        """Pool full: replace its most redundant view by ``f``'s unless ``f`` is the one."""
        F = np.vstack([self._features, f]) * self._scale
        D = np.abs(F[:, None, :] - F[None, :, :]).sum(axis=2)
        np.fill_diagonal(D, np.inf)
        worst = int(np.argmin(D.min(axis=1)))
        if worst == len(F) - 1:
            return False
        del self._pool[worst]
        self._features = np.delete(self._features, worst, axis=0)
        return True

    # ----------------------------------------------------------------- select

    def select(self, max_views: int | None = None, *, cell_weight: float = 2.0) -> list[int]:
        """Offer indices (sorted) of a well-spread subset of the kept views.

        Greedy farthest-point selection: start from the view farthest from the pool's mean
        in normalized (x, y, size, skew) (each measure divided by its span; both cameras in
        stereo), then repeatedly add the view maximizing (Euclidean distance to the nearest
        chosen view) + ``cell_weight`` x (fraction of image grid cells it newly covers).

        Args:
            max_views: subset size (default the selector's ``max_views``).
            cell_weight: weight of new grid cells relative to measure distance.
        """
        k = self.max_views if max_views is None else int(max_views)
        if k < 1:
            raise InputError(f"max_views {k} must be at least 1")
        n = len(self._pool)
        if n <= k:
            return self.kept_indices()
        F = self._features * self._scale
        C = np.array([v.cells for v in self._pool])
        first = int(np.argmax(np.linalg.norm(F - F.mean(axis=0), axis=1)))
        chosen = [first]
        dmin = np.linalg.norm(F - F[first], axis=1)
        covered = C[first].copy()
        n_cells = C.shape[1]
        for _ in range(k - 1):
            gain = (C & ~covered).sum(axis=1) / n_cells
            score = dmin + cell_weight * gain
            score[chosen] = -np.inf
            j = int(np.argmax(score))
            chosen.append(j)
            dmin = np.minimum(dmin, np.linalg.norm(F - F[j], axis=1))
            covered |= C[j]
        return sorted(self._pool[j].index for j in chosen)


def thumbnail(image: np.ndarray, *, size: tuple[int, int] = (80, 60)) -> NDArray[np.float32]:
    """Downscaled (area average) grayscale copy, (size[1], size[0]) float32 grey levels."""
    return cv2.resize(as_gray(image), size, interpolation=cv2.INTER_AREA).astype(np.float32)


def similar_to_previous(gray_small_a: np.ndarray, gray_small_b: np.ndarray, *,
                        max_mean_abs_diff: float = 1.5) -> bool:
    """True when two thumbnails (:func:`thumbnail`) differ by less than a mean abs difference.

    Compare a frame with the last frame that was *processed* (not merely the previous
    one), so a slow drift is not skipped forever. Sensor noise of sigma grey levels adds
    about 0.8 sigma / sqrt(pixels averaged per thumbnail pixel) to the difference.

    Args:
        gray_small_a: a thumbnail, grey levels.
        gray_small_b: a thumbnail of the same shape, grey levels.
        max_mean_abs_diff: threshold in grey levels.

    Returns:
        Whether the mean absolute difference is below ``max_mean_abs_diff``.
    """
    a = np.asarray(gray_small_a, np.float32)
    b = np.asarray(gray_small_b, np.float32)
    if a.shape != b.shape:
        raise InputError(f"thumbnails of shapes {a.shape} and {b.shape} cannot be compared")
    return float(np.mean(np.abs(a - b))) < max_mean_abs_diff


#: Width of the thumbnails of :func:`motion_thumbnail`, px.
MOTION_THUMB_WIDTH = 160


def motion_thumbnail(image: np.ndarray, *,
                     width: int = MOTION_THUMB_WIDTH) -> NDArray[np.float32]:
    """Area-averaged grayscale copy about ``width`` px wide for :func:`apparent_motion_px`.

    The factor is an integer (640 -> 160, 1280 -> 160, 752 -> 150), so one thumbnail
    pixel is a whole block of image pixels and the estimate stays in image pixels.
    """
    gray = as_gray(image)
    f = max(1, round(gray.shape[1] / width))
    size = (max(1, gray.shape[1] // f), max(1, gray.shape[0] // f))
    return cv2.resize(gray, size, interpolation=cv2.INTER_AREA).astype(np.float32)


def apparent_motion_px(thumb: np.ndarray, previous: np.ndarray, image_width: int, *,
                       edge_quantile: float = 0.9,
                       region: tuple[float, float, float, float] | None = None) -> float:
    """How far the strongest edges moved between two frames, full-resolution px.

    Written here because OpenCV has no global "how much moved" measure this cheap (a few
    thumbnail operations; dense optical flow is far costlier). Brightness constancy gives,
    at each pixel, the *normal* flow ``|I_t - I_{t-1}| / |grad I|`` (the motion across the
    local edge).
    Over the strongest edges of the thumbnail (gradient above its ``edge_quantile``:
    the board's square edges when a board is in view) the ratio of summed absolute
    differences to summed gradient magnitudes is a gradient-weighted mean normal flow;
    times the thumbnail's block size it is in image px. For a translation of ``v`` px it
    reads about ``(2 / pi) |v|`` (edges of all orientations) and less when static edges
    share the quantile, so it underestimates: ``bench/bench_fast_paths.py`` (the 20 s
    stream of ``bench/bench_offline.py``) prints the median of estimate / corner motion
    (detection + Lucas-Kanade), 0.75, and at a threshold equal to the selector's
    ``max_motion_px`` the gate skipped 68 % of the frames and 1 of the 168 the selector keeps.
    Sensor noise adds about ``noise / edge slope`` (0.05 px at 2 grey levels). The
    linearization holds up to about one thumbnail block: larger shifts read less than
    they are, which errs on the side of running the detector; the selector's
    corner-based test then decides.

    A global change of brightness (auto exposure) is taken out first: ``previous`` is
    scaled to the mean of ``thumb``. Anything else that moves in view (people, a robot
    arm) counts as motion; ``region`` limits the measure to where the board is expected.

    Args:
        thumb: the current frame's :func:`motion_thumbnail`.
        previous: the earlier frame's :func:`motion_thumbnail`, of the same shape.
        image_width: width of the full-resolution images, px.
        edge_quantile: share of the thumbnail's pixels below the edge threshold.
        region: (x0, y0, x1, y1) in full-resolution px (e.g. the last detection's corners,
            grown): only edges there count. None: the whole image.

    Returns:
        The estimate (px per frame pair); 0 when the thumbnail has no edges.
    """
    a = np.asarray(thumb, np.float32)
    b = np.asarray(previous, np.float32)
    if a.shape != b.shape:
        raise InputError(f"thumbnails of shapes {a.shape} and {b.shape} cannot be compared")
    block = image_width / a.shape[1]
    if region is not None:
        x0, y0 = max(int(np.floor(region[0] / block)), 0), max(int(np.floor(region[1] / block)), 0)
        x1 = min(int(np.ceil(region[2] / block)), a.shape[1])
        y1 = min(int(np.ceil(region[3] / block)), a.shape[0])
        if x1 - x0 >= 8 and y1 - y0 >= 8:  # else (off the image, tiny): the whole image
            a, b = a[y0:y1, x0:x1], b[y0:y1, x0:x1]
    mean_b = float(b.mean())
    if mean_b > 1.0:
        b = b * (float(a.mean()) / mean_b)
    gx = cv2.Sobel(a, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(a, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    grad = cv2.magnitude(gx, gy)
    sample = grad.ravel()[::4]  # the quantile of every 4th pixel: as good, 4x cheaper
    k = min(int(edge_quantile * len(sample)), len(sample) - 1)
    edges = grad > np.partition(sample, k)[k]
    total = float(grad[edges].sum())
    if total <= 0.0:
        return 0.0
    diff = cv2.absdiff(a, b)
    return float(diff[edges].sum()) / total * block


__all__ = [
    "MOTION_THUMB_WIDTH",
    "REFERENCE_RATE_HZ",
    "REFERENCE_WIDTH_PX",
    "DropReason",
    "Verdict",
    "ViewSelector",
    "apparent_motion_px",
    "corner_motion_px",
    "motion_limit_px",
    "motion_thumbnail",
    "similar_to_previous",
    "thumbnail",
]
