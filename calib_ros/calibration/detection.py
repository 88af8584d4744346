"""Target detection: chessboard and ChArUco corners with ids in a canonical order.

:func:`detect` turns one grayscale image into a :class:`~calib_ros.core.observations.Detection`
whose ``point_ids`` are the target's ids (``Target.point_ids``), so that the left and the
right image of a stereo pair, and every view of a sequence, name the same physical corner
by the same id.

Canonical order (chessboard). OpenCV returns the ``cols x rows`` grid in any of the
orderings compatible with its shape (in practice the identity or a 180-degree turn).
Two rules fix it:

1. Handedness: a printed board seen from its front side maps its axes (``c`` right, ``r``
   down) to image directions with a positive cross product (u right, v down); a mirrored
   labelling is un-mirrored.
2. Colour: in ``targets.py``'s convention square ``(i, j)`` (the one spanning corners
   ``(i, j) .. (i + 1, j + 1)``) is black iff ``i + j`` is even, and the square before
   corner 0 is black. When ``cols + rows`` is odd, a 180-degree turn swaps the colour of
   *every* square, so the image intensity at all inner square centres (the mean of their
   four corners; always inside the image) votes for the order. This generalizes "sample the
   square before corner 0 against the one after the last corner" and never needs to look
   outside the detected grid.
   When ``cols + rows`` is even the board is colour-symmetric and the order falls back to
   a geometric rule: corner 0 is the end nearer the image top-left (smaller ``u + v``),
   which agrees between two roughly parallel cameras but not under an in-plane turn of
   about 135 degrees. Prefer boards with ``cols + rows`` odd (e.g. 9 x 6).
   Square boards (``cols == rows``) are also ambiguous by 90 degrees and are rejected.

Sub-pixel refinement. ``cv2.cornerSubPix`` is run with a half-window that follows the
board's apparent square size at each corner (``d``, the distance to its nearest detected
grid neighbour): ``half = clip(ceil(ADAPTIVE_K * d), 2, 11)`` px with ``ADAPTIVE_K = 0.4``.
ROS camera_calibration uses ``ceil(d_min / 2)`` for the whole board, without a cap.
Measured by ``bench/bench_subpix_window.py --seeds 3 --k 0.4 --cap 11`` (supersampled
renders of a 9 x 6 board, tilted 0..60 deg about random axes, 5 distances, 640 x 480,
f = 600 px, noise sigma 2 grey levels, 75 images per condition; the same initial corners
for every rule; RMS error against the true projections, px; square size in px)::

    PSF 1.5 px   sq 7     11     17     27     45  | all    median  >0.25px
    fixed 2      0.586  0.659  0.782  0.755  0.859 | 0.742  0.540  85.9%
    fixed 3      0.134  0.111  0.123  0.127  0.392 | 0.212  0.091   3.7%
    fixed 5      1.375  0.712  0.065  0.062  0.321 | 0.665  0.049   6.3%
    fixed 8      5.892  2.359  1.085  0.045  0.318 | 2.694  0.040  25.8%
    fixed 11     5.198  5.838  3.123  1.045  0.041 | 3.645  0.057  37.8%
    ROS d/2      0.120  0.073  0.054  0.290  0.439 | 0.252  0.031   1.0%
    adaptive     0.144  0.081  0.054  0.038  0.041 | 0.078  0.034   1.1%

    PSF 0.8 px: ROS 0.073, adaptive 0.050 (fixed 3: 0.167, fixed 11: 3.58) RMS px;
    barrel k1 = -0.3: ROS 0.057, adaptive 0.053; all conditions: ROS 0.154, adaptive 0.062.

Fixed windows fail at one end: small ones cannot pull in the coarse corners of large
squares, large ones reach the neighbouring corners of small squares. ROS's rule is good up
to ~20 px squares and breaks on large blurred squares (its window grows without bound);
k = 0.3..0.45 were tried (0.4 best overall, k = 0.5 already shows ROS's outliers).

ChArUco. ``cv2.aruco.CharucoDetector.detectBoard`` (OpenCV 5.1) returns
``(charuco_corners (N,1,2), charuco_ids (N,1), marker_corners, marker_ids)``; ids are
OpenCV's ``CharucoBoard`` chessboard-corner ids (``targets.py``), partial views are
allowed (at least ``DetectorOptions.min_charuco_corners``), and each face of a
multi-face target is its own board (disjoint marker ids); face ids are offset by
``Face.id_offset``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

from calib_ros.core.errors import InputError
from calib_ros.core.observations import Detection
from calib_ros.core.targets import CharucoPattern, ChessboardPattern, Target

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_log = logging.getLogger(__name__)

METHODS = ("auto", "classic", "sb")

#: Adaptive sub-pixel half-window = ADAPTIVE_K * local corner spacing (chosen by the bench).
ADAPTIVE_K = 0.4
#: Bounds of the sub-pixel half-window, px.
MIN_HALF_WINDOW = 2
MAX_HALF_WINDOW = 11

#: Fewest px between neighbouring corners, at the coarse scale, at which the coarse search
#: is tried when the caller knows the board's apparent size. ``bench/bench_fast_paths.py``
#: (the classic detector at half resolution, by full-resolution spacing): found 6 % of
#: the boards below 16 px, 30 % at 16-20, 71 % at 20-24 and all from 24 px on; a coarse try
#: costs about 1 ms and a full-resolution search 2.2 ms, so it pays from 20 px (10 px at
#: half resolution) on.
MIN_COARSE_SPACING_PX = 10.0


#: In a stream, after a look without the board whose fast searches failed and the
#: sector-based detector ran on the whole image too, the next such looks skip the latter for
#: this long (ns of stamps) and end after the fast searches: on a frame without a board it is
#: most of the look's cost (``bench/bench_fast_paths.py`` part 6, 640 x 480 frames of the
#: bench bag with the board blurred away: 37.9 ms a look with it, 6.7 ms without; 9.3 ms a
#: look at the frames with the board), while a board that the fast searches miss (their
#: FAST_CHECK rejects some boards) is still looked for once a second, and at once after any
#: look that had the board (the thorough steps).
SB_PROBE_INTERVAL_NS = 1_000_000_000

#: The sector-based detector's second opinion on a classic grid the cross-ratio test
#: refused searches first a crop around that grid's corners (they lie on the board), grown
#: by this many of its largest corner spacings on every side (the board's outer squares),
#: then the whole image when the crop has no board. Its cost grows with the area searched:
#: ``bench/bench_fast_paths.py`` (part 5, the refused grids of bench_offline's 20 s bag)
#: 21.6 instead of 41.8 ms mean, and after ``cornerSubPix`` the same corners within
#: 0.026 px. (A crop around a stream's last board was tried too, in a probe no bench
#: keeps: most of its crops missed on bench_offline's bags, the board having moved between
#: the looks.)
SB_CROP_MARGIN_SPACINGS = 2.5
#: A crop larger than this fraction of the image is not worth it: the whole image is searched.
SB_CROP_MAX_AREA = 0.5
#: In a stream, after a look that had a board with corners closer than this (px, full
#: resolution), the full-resolution search keeps the fast steps (the classic detector with
#: FAST_CHECK, then the sector-based one) instead of the thorough classic search (no
#: FAST_CHECK) that follows a look with the board: on small boards the latter grinds
#: through its thresholds and dilations, up to a second a frame, and still misses some
#: that the sector-based one finds in tens of ms (``bench/bench_fast_paths.py`` part 7, by
#: the board's corner spacing). On bench_offline's 20 s bag read with looks 0.1 s apart,
#: where such frames come up (``bench/bench_look_interval.py``): 3.1 -> 1.5 s of CPU, the
#: same views and errors; at the default 0.2 s unchanged.
THOROUGH_MIN_SPACING_PX = 10.0

#: Corner spacing, px, down to which ``DetectorOptions.max_cross_ratio_error`` applies as
#: is; closer corners scale it by this / spacing (noisy renders of far boards, corners 3.5-6
#: px apart, exceed 0.1 while within 1 px of the truth:
#: ``test_small_noisy_boards_pass_the_scaled_cross_ratio_limit``).
CROSS_RATIO_SPACING_PX = 12.0

#: Explicit termination criteria for every OpenCV refinement (never the library default).
SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 1e-3)


@dataclass(frozen=True, slots=True, kw_only=True)
class DetectorOptions:
    """How to look for the target.

    Attributes:
        method: ``"classic"`` (``findChessboardCorners`` with adaptive threshold, image
            normalization and fast check, then ``cornerSubPix``), ``"sb"``
            (``findChessboardCornersSB``, sub-pixel by itself), or ``"auto"`` (classic,
            then sb when classic finds nothing). Chessboards only; ChArUco ignores it.
        subpix_window: ``"adaptive"`` (half-window follows the local square size, see the
            module docstring) or a fixed half-window in px (>= 1).
        sb_subpix: also run ``cornerSubPix`` after the sb detector.
        subpix_curvature: after ``cornerSubPix``, remove its pull towards the convex side
            of curved grid lines (:mod:`calib_ros.calibration.subpix_curvature`; fisheye
            images, see :func:`~calib_ros.calibration.fisheye.fisheye_detector`); on
            straight lines only the corners' noise is left to correct. 30 to 45 ms per
            9 x 6 board.
        sb_accuracy: pass ``CALIB_CB_ACCURACY`` to the sb detector (slower, finer).
        coarse_scale: search on the image resized by this factor (0 < s <= 1, e.g. 0.5
            for 30 Hz bags), then refine at full resolution; when the coarse search finds
            nothing, search again at full resolution (small boards).
        max_cross_ratio_error: largest deviation from 4/3 of the cross ratio of four
            consecutive corners of a row or column (:func:`grid_cross_ratio_error`) of a
            refined chessboard; a grid beyond it is mis-assembled (OpenCV's classic
            detector sometimes takes border corners of the board for inner ones): the
            sector-based detector is tried instead, and the board is reported not found
            rather than with wrong corners. Scaled up for boards whose corners are closer
            than :data:`CROSS_RATIO_SPACING_PX`. 0 turns the check off.
        min_charuco_corners: fewest ChArUco corners per face for a detection (>= 4).
        charuco_min_markers: adjacent markers needed to interpolate a ChArUco corner
            (OpenCV ``CharucoParameters.minMarkers``, 1 or 2).
        charuco_subpix: re-refine ChArUco corners with the chessboard window rule. Off by
            default: the markers' edges (a gap of (square - marker) / 2 from the corner)
            enter that window and pulled corners 0.5 px off in tests; OpenCV's own
            per-corner refinement is kept.
        thorough: search with the fuller flag combinations of :data:`THOROUGH_STEPS`
            instead of the fast ones (the classic detector without FAST_CHECK; SB
            EXHAUSTIVE after it; for method ``sb``, SB with NORMALIZE_IMAGE, flags 0, then
            EXHAUSTIVE). For stills (image folders), where every board counts;
            streams keep it off: on a frame without a board the fuller searches cost tens
            of times the FAST_CHECK rejection (``bench/bench_real.py --flags`` prints the
            time of each step), and a stream has the neighbouring frames.
    """

    method: str = "auto"
    subpix_window: str | int = "adaptive"
    sb_subpix: bool = True
    subpix_curvature: bool = False
    sb_accuracy: bool = False
    coarse_scale: float = 1.0
    max_cross_ratio_error: float = 0.1
    min_charuco_corners: int = 6
    charuco_min_markers: int = 2
    charuco_subpix: bool = False
    thorough: bool = False

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise InputError(f"unknown detector method {self.method!r}; use one of {METHODS}")
        w = self.subpix_window
        if isinstance(w, str):
            if w != "adaptive":
                raise InputError(
                    f"subpix_window {w!r} must be 'adaptive' or a half-window size in px"
                )
        elif isinstance(w, bool) or not isinstance(w, (int, np.integer)) or w < 1:
            raise InputError(f"subpix_window {w!r} must be 'adaptive' or an integer >= 1 px")
        if not (np.isfinite(self.coarse_scale) and 0.05 <= self.coarse_scale <= 1.0):
            raise InputError(
                f"coarse_scale {self.coarse_scale} must be in [0.05, 1] (1 = full resolution)"
            )
        if not (np.isfinite(self.max_cross_ratio_error) and self.max_cross_ratio_error >= 0):
            raise InputError(f"max_cross_ratio_error {self.max_cross_ratio_error} must be >= 0 "
                             "(0: no check)")
        if self.min_charuco_corners < 4:
            raise InputError(
                f"min_charuco_corners {self.min_charuco_corners} must be at least 4 "
                "(a homography needs 4 points)"
            )
        if self.charuco_min_markers not in (1, 2):
            raise InputError(f"charuco_min_markers {self.charuco_min_markers} must be 1 or 2")


@dataclass(frozen=True, slots=True)
class _CvFlags:
    coarse: int
    classic: int
    sb: int
    classic_full: int
    sb_plain: int
    sb_exhaustive: int


def _cv_flags(options: DetectorOptions) -> _CvFlags:
    """Turn detector options into OpenCV bit flags, one set per search step.

    The one place where options become flags.

    Args:
        options: detector options (``sb_accuracy`` is used).
    """
    acc = cv2.CALIB_CB_ACCURACY if options.sb_accuracy else 0
    full = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    # The coarse (downscaled) search is a speed path only, and a failed one is followed by
    # the full-resolution search: FAST_CHECK alone, without the adaptive threshold and
    # normalization. On boards too small or tilted for the half-size image those grind
    # through every threshold and dilation before failing (about 300 ms a frame at 640 x
    # 360), and they found no board there that the plain search missed:
    # ``bench/bench_offline.py --durations 20 60 --resolution 1280x720``, detection of the
    # 60 s bag 6.7 -> 4.3 s with the same views and errors against the truth.
    return _CvFlags(coarse=cv2.CALIB_CB_FAST_CHECK,
                    classic=full | cv2.CALIB_CB_FAST_CHECK,
                    sb=cv2.CALIB_CB_NORMALIZE_IMAGE | acc,
                    classic_full=full,
                    sb_plain=acc,
                    sb_exhaustive=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_NORMALIZE_IMAGE | acc)


#: Search steps of each method, in order, when ``DetectorOptions.thorough`` (stills, and a
#: stream's look after one that had the board: :class:`DetectionHint`) and the method is the
#: first one tried; otherwise a stream's step of each method is the method itself
#: (``classic`` = ADAPTIVE_THRESH | NORMALIZE_IMAGE | FAST_CHECK, ``sb`` = SB with
#: NORMALIZE_IMAGE).
#: ``classic_full`` = the classic detector without FAST_CHECK, ``sb_plain`` = SB with flags
#: 0, ``sb_exhaustive`` = SB with EXHAUSTIVE | NORMALIZE_IMAGE (``CALIB_CB_ACCURACY`` added
#: to the SB steps with ``sb_accuracy``). Which flags find which real board, and their time
#: per image, is printed by ``bench/bench_real.py --flags`` (the shared real set: FAST_CHECK
#: loses a dark low-contrast board that the classic detector without it finds; SB with
#: NORMALIZE_IMAGE or flags 0 loses one that the classic detector and SB EXHAUSTIVE |
#: NORMALIZE find). A thorough classic search has no FAST_CHECK step: FAST_CHECK only
#: rejects an image early, so whenever it finds a board the search without it finds the
#: same corners (bit-identical on the 58 boards of the set both find), and it cost more per
#: image than the search it precedes (``--flags``: 26.0 vs 20.1 ms). A method tried after
#: the first one failed (SB after the classic detector, method ``auto``) runs only its last,
#: fullest step (:data:`FALLBACK_STEPS`): SB EXHAUSTIVE | NORMALIZE_IMAGE runs SB's
#: NORMALIZE_IMAGE search with more tests, found every board that SB with NORMALIZE_IMAGE or
#: flags 0 found on the set and one more at about their cost per image (224 vs 203 and 202
#: ms), so the two steps before it tripled the cost of an image without a findable board.
THOROUGH_STEPS: dict[str, tuple[str, ...]] = {
    "classic": ("classic_full",),
    "sb": ("sb", "sb_plain", "sb_exhaustive"),
}
#: The one step of each method when it is tried after another one failed (thorough search).
FALLBACK_STEPS: dict[str, str] = {method: steps[-1] for method, steps in THOROUGH_STEPS.items()}


def as_gray(image: np.ndarray) -> NDArray[np.uint8]:
    """Check an image and return it as contiguous grayscale uint8 (H, W).

    Args:
        image: (H, W) or (H, W, 1) grayscale, or (H, W, 3) BGR, dtype uint8.

    Raises:
        InputError: for anything else (wrong type, dtype, shape, or an empty image).
    """
    if not isinstance(image, np.ndarray):
        raise InputError(f"image must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise InputError(
            f"image dtype must be uint8, got {image.dtype}; convert (e.g. scale 16-bit "
            "images to 8 bit) before detection"
        )
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_BGR2GRAY)
    if image.ndim != 2:
        raise InputError(
            f"image shape {image.shape} is not (H, W) grayscale or (H, W, 3) BGR"
        )
    if image.shape[0] < 8 or image.shape[1] < 8:
        raise InputError(f"image of shape {image.shape} is too small (at least 8 x 8 px)")
    return np.ascontiguousarray(image)


# --------------------------------------------------------------------------- sub-pixel window


def _grid_spacing(grid: FloatArray) -> FloatArray:
    """Return each corner's distance to its nearest detected grid neighbour.

    Args:
        grid: (R, C, 2) corner pixels, NaN where a corner was not detected.

    Returns:
        (R, C) distances, pixels; NaN for a corner without a detected neighbour.
    """
    dh = np.linalg.norm(np.diff(grid, axis=1), axis=2)  # (R, C-1)
    dv = np.linalg.norm(np.diff(grid, axis=0), axis=2)  # (R-1, C)
    # The least of the (up to) four neighbour distances; fmin skips a NaN (a missing
    # neighbour), and a corner left at +inf has none.
    out = np.full(grid.shape[:2], np.inf)
    np.fmin(out[:, :-1], dh, out=out[:, :-1])
    np.fmin(out[:, 1:], dh, out=out[:, 1:])
    np.fmin(out[:-1], dv, out=out[:-1])
    np.fmin(out[1:], dv, out=out[1:])
    out[np.isinf(out)] = np.nan
    return out


def adaptive_half_window(spacing_px: FloatArray | float, *, k: float = ADAPTIVE_K) -> IntArray:
    """Return the sub-pixel half-window for a local corner spacing: clip(ceil(k d), 2, 11) px.

    Args:
        spacing_px: local corner spacing d, pixels (scalar or per corner).
        k: the window per spacing.

    Returns:
        Half-window sizes, pixels, of the shape of ``spacing_px``.
    """
    d = np.asarray(spacing_px, float)
    return np.clip(np.ceil(k * d), MIN_HALF_WINDOW, MAX_HALF_WINDOW).astype(np.int64)


def ros_half_window(grid: FloatArray) -> int:
    """Return ROS camera_calibration's half-window: ceil(min corner spacing / 2), whole board.

    Args:
        grid: the board's corners as a (rows, cols, 2) grid, pixels.
    """
    return int(np.ceil(0.5 * np.nanmin(_grid_spacing(grid))))


def refine_corners(gray: NDArray[np.uint8], points: FloatArray,
                   half_windows: IntArray | int) -> FloatArray:
    """Refine corners by ``cv2.cornerSubPix`` with a per-corner half-window.

    One call per distinct window size.

    Args:
        gray: (H, W) uint8 image.
        points: (N, 2) initial corners, px.
        half_windows: (N,) or scalar half-window sizes, px.

    Returns:
        (N, 2) refined corners, px (a new array).
    """
    pts = np.asarray(points, np.float32).reshape(-1, 2).copy()
    hw = np.broadcast_to(np.asarray(half_windows, np.int64), (len(pts),))
    sizes = np.unique(hw)
    if len(sizes) == 1:  # one window for all (each corner is refined on its own)
        block = pts.reshape(-1, 1, 2)
        w = int(sizes[0])
        cv2.cornerSubPix(gray, block, (w, w), (-1, -1), SUBPIX_CRITERIA)
        return pts.astype(np.float64)
    for w in sizes:
        sel = np.flatnonzero(hw == w)
        block = np.ascontiguousarray(pts[sel].reshape(-1, 1, 2))
        cv2.cornerSubPix(gray, block, (int(w), int(w)), (-1, -1), SUBPIX_CRITERIA)
        pts[sel] = block.reshape(-1, 2)
    return pts.astype(np.float64)


def _refine_grid(gray: NDArray[np.uint8], grid: FloatArray,
                 options: DetectorOptions) -> FloatArray:
    """Refine the detected corners of a grid, keeping their order.

    Args:
        gray: (H, W) uint8 image.
        grid: (R, C, 2) corners, pixels, NaN where missing (left NaN).
        options: detector options (``subpix_window``: a fixed half-window or adaptive;
            ``subpix_curvature``).

    Returns:
        (R, C, 2) refined corners (a new array).
    """
    flat = grid.reshape(-1, 2)
    ok = np.isfinite(flat).all(axis=1)
    if isinstance(options.subpix_window, str):
        spacing = _grid_spacing(grid).ravel()
        known = np.isfinite(spacing)
        if not known.all():  # corners without a detected neighbour: the median spacing
            med = np.nanmedian(spacing) if known.any() else 2.0 / ADAPTIVE_K
            spacing = np.where(known, spacing, med)
        hw = adaptive_half_window(spacing)
    else:
        hw = np.full(len(flat), int(options.subpix_window))
    if ok.all():  # a whole grid (chessboards): no selection
        refined = refine_corners(gray, flat, hw).reshape(grid.shape)
    else:
        out = flat.copy()
        out[ok] = refine_corners(gray, flat[ok], hw[ok])
        refined = out.reshape(grid.shape)
    if options.subpix_curvature:
        # (imported here: it needs scipy, which a bag's start-up does not load)
        from calib_ros.calibration.subpix_curvature import curvature_bias

        refined = refined - curvature_bias(refined, hw.reshape(grid.shape[:2]),
                                           SUBPIX_CRITERIA)
    return refined


# --------------------------------------------------------------------------- canonical order


def _bilinear(gray: NDArray[np.uint8], pts: FloatArray) -> FloatArray:
    """Sample image values at sub-pixel positions (bilinear, border replicated).

    Args:
        gray: (H, W) uint8 image.
        pts: (N, 2) positions, pixels.

    Returns:
        (N,) values, float64.
    """
    p = np.asarray(pts, np.float32).reshape(1, -1, 2)
    vals = cv2.remap(gray, p[..., 0], p[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)
    return vals.reshape(-1).astype(np.float64)


@lru_cache(maxsize=32)
def _square_colours(rows: int, cols: int) -> tuple[IntArray, IntArray]:
    """Flat indices of the white and of the black inner squares of a rows x cols corner grid.

    Square ``(i, j)`` (column i, row j; row-major over the (rows - 1) x (cols - 1)
    squares) is black iff ``i + j`` is even (``targets.py``).
    """
    i, j = np.meshgrid(np.arange(cols - 1), np.arange(rows - 1))
    black = ((i + j) % 2 == 0).ravel()
    return np.flatnonzero(~black), np.flatnonzero(black)


def _canonical_grid(gray: NDArray[np.uint8], grid: FloatArray) -> FloatArray:
    """Put a chessboard grid from OpenCV into the target's canonical order.

    Args:
        gray: (H, W) uint8 image (its squares' colours settle the 180 degree ambiguity
            when cols + rows is odd).
        grid: (R, C, 2) corners, pixels, in OpenCV's order.

    Returns:
        (R, C, 2) corners in canonical order.
    """
    rows, cols = grid.shape[:2]
    ax_c = (grid[:, -1] - grid[:, 0]).mean(axis=0)
    ax_r = (grid[-1] - grid[0]).mean(axis=0)
    if ax_c[0] * ax_r[1] - ax_c[1] * ax_r[0] < 0:  # mirrored labelling: un-mirror it
        grid = grid[:, ::-1]
    if (cols + rows) % 2 == 1:
        centres = 0.25 * (grid[:-1, :-1] + grid[1:, :-1] + grid[:-1, 1:] + grid[1:, 1:])
        white, black = _square_colours(rows, cols)
        vals = _bilinear(gray, centres.reshape(-1, 2))
        score = vals[white].mean() - vals[black].mean()
        if score < 0:
            grid = grid[::-1, ::-1]
        _log.debug("chessboard colour check: white - black = %.1f grey levels", abs(score))
    else:
        _log.debug(
            "a %d x %d chessboard (cols + rows even) is colour-symmetric: corner 0 is the end "
            "nearer the image top-left; prefer cols + rows odd (e.g. 9 x 6)", cols, rows)
        if grid[0, 0].sum() > grid[-1, -1].sum():
            grid = grid[::-1, ::-1]
    return np.ascontiguousarray(grid)


# --------------------------------------------------------------------------- chessboard


@dataclass(frozen=True, slots=True)
class DetectionHint:
    """What the last detection in a stream of one camera says about the next frame.

    A speed hint for :func:`detect_next`: a wrong one costs time, never the board (every
    search of the options still runs when the preferred ones fail), but for the
    whole-image sector-based search of a stream's look without the board, which runs at
    most once per :data:`SB_PROBE_INTERVAL_NS` of stamps (``sb_probe_ns``).

    Attributes:
        spacing_px: corner spacing of the last detection (:func:`corner_spacing_px`).
            Below :data:`MIN_COARSE_SPACING_PX` at the coarse scale, the coarse search
            is skipped (it would fail on squares that small).
        method: the OpenCV detector that last found the board at full resolution
            (``"classic"`` or ``"sb"``); informative only. The classic detector always
            runs first: trying the sector-based one first after it had found a board (an
            earlier rule) cost more than it saved in whole runs, since on
            the still frames a stream examines the classic search (no FAST_CHECK after a
            look with the board) finds those boards at a fraction of the sector-based
            search's cost (``bench/bench_fast_paths.py`` part 3 compares the two on the
            bench bag's small boards). With the crop of :data:`SB_CROP_MARGIN_SPACINGS`,
            ``bench/bench_bag_pairs.py --bag`` on bench_offline's 60 s 1280 x 720 bag:
            thread CPU 5.79 -> 5.22 s, on its 180 s 640 x 480 bag 4.45 -> 3.92 s, with as
            many pairs examined and views kept.
    """

    spacing_px: float | None = None
    method: str | None = None
    #: the previous frame of the stream had the board: the full-resolution search of this
    #: one runs the stills' thorough steps (:data:`THOROUGH_STEPS`: the classic detector
    #: without FAST_CHECK, then SB EXHAUSTIVE), since the board is most likely still
    #: there: FAST_CHECK finds no board the search without it misses and doubles the
    #: time of a search that finds one (2.6 vs 6.4 ms, 43 vs 150 ms on frames of
    #: bench_offline's 1280 x 720 bag), and it loses dark low-contrast boards; but after a
    #: board smaller than :data:`THOROUGH_MIN_SPACING_PX` the fast steps run (the thorough
    #: classic search grinds on small boards). After a miss it is False, so a stream
    #: without the board pays the fast rejection only.
    found: bool = False
    #: stamp of the last look without the board on which the sector-based detector ran on
    #: the whole image (:data:`SB_PROBE_INTERVAL_NS`); None: none yet.
    sb_probe_ns: int | None = None


def _find_sb_near(gray: NDArray[np.uint8], pattern: ChessboardPattern,
                  options: DetectorOptions, corners: FloatArray) -> FloatArray | None:
    """The sector-based detector on a crop of ``gray`` around a grid's ``corners``.

    See :data:`SB_CROP_MARGIN_SPACINGS`; None when the crop is too large or has no board.

    Args:
        gray: (H, W) uint8 image.
        pattern: the chessboard.
        options: detector options (``sb_accuracy``).
        corners: (cols * rows, 2) corners of a grid on the board (e.g. one the cross-ratio
            test refused), px.

    Returns:
        (N, 2) corners in full-image pixels, or None.
    """
    spacings = _grid_spacing(corners.reshape(pattern.rows, pattern.cols, 2))
    seen = corners[np.isfinite(corners).all(axis=1)]
    if not (len(seen) and np.isfinite(spacings).any()):  # no box to place (int(NaN) raises)
        return None
    (x0, y0), (x1, y1) = seen.min(axis=0), seen.max(axis=0)
    margin = SB_CROP_MARGIN_SPACINGS * float(np.nanmax(spacings))
    h, w = gray.shape
    c0, r0 = max(int(x0 - margin), 0), max(int(y0 - margin), 0)
    c1, r1 = min(int(np.ceil(x1 + margin)) + 1, w), min(int(np.ceil(y1 + margin)) + 1, h)
    if not (c1 > c0 and r1 > r0) or (c1 - c0) * (r1 - r0) > SB_CROP_MAX_AREA * w * h:
        return None
    found, sb = cv2.findChessboardCornersSB(
        np.ascontiguousarray(gray[r0:r1, c0:c1]), (pattern.cols, pattern.rows),
        flags=_cv_flags(options).sb)
    if not found or sb is None:
        return None
    return np.asarray(sb, float).reshape(-1, 2) + np.array([c0, r0], float)


def _find_chessboard(gray: NDArray[np.uint8], pattern: ChessboardPattern,
                     options: DetectorOptions, *, scale: float = 1.0,
                     methods: tuple[str, ...]) -> tuple[FloatArray, str] | None:
    """Run the OpenCV detector(s) in order on ``gray`` downscaled by ``scale``.

    Args:
        gray: (H, W) uint8 image.
        pattern: the chessboard.
        options: detector options (``thorough`` selects the search steps).
        scale: downscaling factor of the search, <= 1.
        methods: the detectors to run, in order (``classic``, ``sb``).

    Returns:
        ((N, 2) corners in full-resolution pixels, the detector that found them:
        ``coarse`` when ``scale`` < 1, else ``classic`` or ``sb``), or None.
    """
    size = (pattern.cols, pattern.rows)
    flags = _cv_flags(options)
    search = gray
    if scale < 1.0:
        search = np.asarray(cv2.resize(gray, None, fx=scale, fy=scale,
                                       interpolation=cv2.INTER_AREA), dtype=np.uint8)
    if options.thorough:
        steps = [*THOROUGH_STEPS[methods[0]], *(FALLBACK_STEPS[m] for m in methods[1:])]
    else:
        steps = list(methods)
    for step in steps:
        if step.startswith("classic"):
            found, corners = cv2.findChessboardCorners(
                search, size, flags=flags.coarse if scale < 1.0 else getattr(flags, step))
        else:
            found, corners = cv2.findChessboardCornersSB(search, size,
                                                         flags=getattr(flags, step))
        if found and corners is not None:
            pts = np.asarray(corners, float).reshape(-1, 2)
            if scale < 1.0:  # pixel centres: u_full + 0.5 = (u_small + 0.5) / s
                return (pts + 0.5) / scale - 0.5, "coarse"
            if step != steps[0]:
                _log.debug("chessboard found by the %s search step", step)
            return pts, "classic" if step.startswith("classic") else "sb"
    return None


def sb_probe_due(hint: DetectionHint, options: DetectorOptions, stamp_ns: int) -> bool:
    """Whether a look of a stream may end with the sector-based search on the whole image.

    Always for stills (``thorough``), after a look that had the board, for the first look
    and when the stamps did not advance (went back, or a caller without stamps: every
    look stamped 0, whose time cannot be told); otherwise when the last such search on a
    look without the board is :data:`SB_PROBE_INTERVAL_NS` old.
    """
    last = hint.sb_probe_ns
    return (options.thorough or hint.found or last is None or stamp_ns <= last
            or stamp_ns - last >= SB_PROBE_INTERVAL_NS)


def _small_board_hint(options: DetectorOptions, hint: DetectionHint) -> bool:
    """Whether a stream's look after one with the board keeps the fast steps.

    After a look that had a board smaller than :data:`THOROUGH_MIN_SPACING_PX` (method
    ``auto``; stills, whose looks have no predecessor, keep their thorough steps).
    """
    return (options.method == "auto" and not options.thorough and hint.found
            and hint.spacing_px is not None and hint.spacing_px < THOROUGH_MIN_SPACING_PX)


def _detect_chessboard(gray: NDArray[np.uint8], pattern: ChessboardPattern,
                       options: DetectorOptions, hint: DetectionHint, *,
                       sb_fallback: bool = True) -> tuple[FloatArray, str] | None:
    """Find and refine a chessboard, cheapest search first (see :class:`DetectionHint`).

    Args:
        gray: (H, W) uint8 image.
        pattern: the chessboard.
        options: detector options.
        hint: what the stream's last detection says.
        sb_fallback: with method ``auto``, end with the sector-based detector on the whole
            image when the classic one finds nothing (:func:`sb_probe_due`).

    Returns:
        ((cols * rows, 2) refined corners in canonical id order, detector used), or None.

    Raises:
        InputError: a square board (cols == rows), whose ids are ambiguous.
    """
    if pattern.cols == pattern.rows:
        raise InputError(
            f"a square {pattern.cols} x {pattern.rows} chessboard is ambiguous by 90 degrees, "
            "so its corner ids cannot be made consistent between views; use a board with "
            "cols != rows and cols + rows odd (e.g. 9 x 6)"
        )
    full = {"classic": ("classic",), "sb": ("sb",),
            "auto": ("classic", "sb") if sb_fallback else ("classic",)}[options.method]
    s = options.coarse_scale
    if hint.spacing_px is not None and hint.spacing_px * s < MIN_COARSE_SPACING_PX:
        s = 1.0  # a small board: the coarse search would fail, go straight to full size
    found = None
    if s < 1.0 and options.method in ("classic", "auto"):
        # Cheapest first: the classic detector on the downscaled image (about 1 ms at
        # 320 x 240), then at full resolution (small boards: squares of a few px after
        # downscaling), then the slower sector-based detector: the coarse search is a
        # speed-up, never a loss of views.
        found = _find_chessboard(gray, pattern, replace(options, thorough=False), scale=s,
                                 methods=("classic",))
    if found is None and _small_board_hint(options, hint):
        # A small board in the stream's last look: the fast classic search, then the
        # sector-based one (not the thorough classic search: THOROUGH_MIN_SPACING_PX).
        found = _find_chessboard(gray, pattern, options, methods=("classic", "sb"))
    elif found is None:
        # After a look that had the board this one most likely has it too: the stills'
        # thorough steps (see DetectionHint.found); otherwise the fast ones.
        found = _find_chessboard(gray, pattern,
                                 replace(options, thorough=options.thorough or hint.found),
                                 methods=full)
    if found is None:
        return None
    refined = _refined_grid(gray, pattern, options, *found)
    if refined is None and found[1] != "sb" and options.method == "auto":
        # A mis-assembled classic grid: the sector-based detector, which finds the
        # board by its squares' corners as a whole, is the second opinion.
        near = _find_sb_near(gray, pattern, options, found[0])
        again = (near, "sb") if near is not None else _find_chessboard(
            gray, pattern, options, methods=("sb",))
        refined = None if again is None else _refined_grid(gray, pattern, options, *again)
    return refined


def _refined_grid(gray: NDArray[np.uint8], pattern: ChessboardPattern,
                  options: DetectorOptions, corners: FloatArray,
                  method: str) -> tuple[FloatArray, str] | None:
    """Refine a found grid and put it in canonical order.

    Args:
        gray: (H, W) uint8 image.
        pattern: the chessboard.
        options: detector options (``sb_subpix``, ``max_cross_ratio_error``).
        corners: (cols * rows, 2) corners as found, pixels.
        method: the detector that found them (``sb`` grids are refined only with
            ``sb_subpix``).

    Returns:
        ((cols * rows, 2) corners, ``method``), or None when the grid fails the
        cross-ratio test.
    """
    grid = corners.reshape(pattern.rows, pattern.cols, 2)
    if method != "sb" or options.sb_subpix:
        grid = _refine_grid(gray, grid, options)
    if options.max_cross_ratio_error > 0:
        err = grid_cross_ratio_error(grid)
        # Corner noise moves a cross ratio in proportion to noise / spacing: on boards whose
        # corners are closer than CROSS_RATIO_SPACING_PX the limit grows accordingly.
        closest = float(np.nanmin(_grid_spacing(grid)))
        limit = options.max_cross_ratio_error * max(1.0, CROSS_RATIO_SPACING_PX / closest)
        if err > limit:
            _log.debug("%s chessboard grid refused: cross-ratio error %.3f > %.3f", method,
                       err, limit)
            return None
    return _canonical_grid(gray, grid).reshape(-1, 2), method


def grid_cross_ratio_error(grid: FloatArray) -> float:
    """Largest deviation from 4/3 of the cross ratio of 4 consecutive corners of a grid.

    Four equally spaced points of a line have the cross ratio (AC * BD) / (BC * AD) = 4/3,
    and a perspective projection preserves it: along every row and column of a correctly
    assembled chessboard grid it stays 4/3 however the board is tilted, up to lens
    distortion and noise (``bench/bench_fast_paths.py``: refined grids of the bench bag at
    most 0.028, the one mis-assembled classic grid among them 0.165). A grid shifted by a
    whole row or column of squares (border corners taken for inner ones) is still an exact
    projective grid and passes. Not in OpenCV, hence written here.

    Args:
        grid: (R, C, 2) corners (R or C below 4: no 4-point run, returns 0).
    """
    g = np.asarray(grid, float)

    def step(a: FloatArray, b: FloatArray) -> FloatArray:
        # |a - b| per point: np.linalg.norm's sqrt(x^2 + y^2), bit for bit, without its
        # overhead (this runs on every detection)
        d = a - b
        return np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])

    def err(g: FloatArray) -> float:
        # runs of 4 along axis 1: a, b, c, d = g[:, k], ..., g[:, k + 3]; the distances
        # one, two and three corners apart give AC = two[k], BD = two[k + 1], BC =
        # one[k + 1], AD = three[k]
        if g.shape[1] < 4 or g.shape[0] == 0:
            return 0.0
        one, two, three = step(g[:, 1:], g[:, :-1]), step(g[:, 2:], g[:, :-2]), step(
            g[:, 3:], g[:, :-3])
        with np.errstate(divide="ignore", invalid="ignore"):
            cr = two[:, :-1] * two[:, 1:] / (one[:, 1:-1] * three)
        dev = np.abs(cr - 4.0 / 3.0)
        return float(np.max(np.where(np.isfinite(dev), dev, np.inf)))

    return max(err(g), err(g.swapaxes(0, 1)))


# --------------------------------------------------------------------------- charuco


@lru_cache(maxsize=32)
def _charuco_detector(pattern: CharucoPattern, min_markers: int) -> cv2.aruco.CharucoDetector:
    """Return the (cached) OpenCV ChArUco detector of a board, sub-pixel marker corners.

    Args:
        pattern: the ChArUco board.
        min_markers: markers needed around a chessboard corner to interpolate it.
    """
    cparams = cv2.aruco.CharucoParameters()
    cparams.minMarkers = min_markers
    dparams = cv2.aruco.DetectorParameters()
    dparams.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    dparams.cornerRefinementMaxIterations = int(SUBPIX_CRITERIA[1])
    dparams.cornerRefinementMinAccuracy = float(SUBPIX_CRITERIA[2])
    return cv2.aruco.CharucoDetector(pattern.cv_board, cparams, dparams,
                                     cv2.aruco.RefineParameters())


def _detect_charuco(gray: NDArray[np.uint8], pattern: CharucoPattern,
                    options: DetectorOptions) -> tuple[FloatArray, IntArray] | None:
    """Detect one ChArUco board.

    Args:
        gray: (H, W) uint8 image.
        pattern: the ChArUco board.
        options: detector options (``charuco_min_markers``, ``min_charuco_corners``).

    Returns:
        ((N, 2) corners, pixels, (N,) ids local to the board), or None when fewer than
        ``min_charuco_corners`` are found.

    Raises:
        InputError: OpenCV rejects the image.
    """
    detector = _charuco_detector(pattern, options.charuco_min_markers)
    try:
        corners, ids, _, _ = detector.detectBoard(gray)
    except cv2.error as err:
        raise InputError(f"the ChArUco detector rejected the image: {err}") from err
    if ids is None or corners is None or len(ids) < options.min_charuco_corners:
        return None
    pts = np.asarray(corners, float).reshape(-1, 2)
    local = np.asarray(ids, np.int64).ravel()
    if options.charuco_subpix:
        grid = np.full((pattern.rows, pattern.cols, 2), np.nan)
        grid[local // pattern.cols, local % pattern.cols] = pts
        grid = _refine_grid(gray, grid, options)
        pts = grid[local // pattern.cols, local % pattern.cols]
    order = np.argsort(local)
    return pts[order], local[order]


# --------------------------------------------------------------------------- public


def detect(image: np.ndarray, target: Target, *,
           options: DetectorOptions = DetectorOptions(),
           stamp_ns: int = 0) -> Detection | None:
    """Find the target's corners in one image.

    Args:
        image: (H, W) grayscale or (H, W, 3) BGR uint8 image.
        target: the target; chessboard targets must have one face, ChArUco targets may
            have several (disjoint marker ids).
        options: detector options.
        stamp_ns: header stamp copied into the detection.

    Returns:
        The detection (image points in px, ids of ``target.point_ids``, sorted by id, with
        :func:`sharpness` filled in), or None when the target is not found.

    Raises:
        InputError: unusable image, a square chessboard, or a multi-face chessboard target.
    """
    return detect_next(image, target, DetectionHint(), options=options, stamp_ns=stamp_ns)[0]


def detect_next(image: np.ndarray, target: Target, hint: DetectionHint, *,
                options: DetectorOptions = DetectorOptions(),
                stamp_ns: int = 0) -> tuple[Detection | None, DetectionHint]:
    """Run :func:`detect` on the next frame of a stream, with the hint of the previous one.

    Args:
        image: the frame, grey or colour.
        target: the calibration target.
        hint: what the stream's last detection says (spacing, detector that worked).
        options: detector options.
        stamp_ns: the frame's stamp, carried by the detection; it also spaces the
            sector-based searches of looks without the board (:func:`sb_probe_due`: a
            stream left at 0 runs them at every such look).

    Returns:
        (the detection or None, the hint for the frame after: updated when the board
        was found, else unchanged but for ``found``, then False, and ``sb_probe_ns``,
        then ``stamp_ns`` if the whole-image sector-based search ran).

    Raises:
        InputError: a target with several chessboard faces (they cannot be told apart).
    """
    gray = as_gray(image)
    all_pts: list[FloatArray] = []
    all_ids: list[IntArray] = []
    nearest: IntArray | None = None
    for face in target.faces:
        pattern = face.pattern
        if isinstance(pattern, ChessboardPattern):
            if len(target.faces) > 1:
                raise InputError(
                    f"target {target.name!r} has {len(target.faces)} chessboard faces, which a "
                    "detector cannot tell apart; use ChArUco faces with disjoint marker ids"
                )
            probe = sb_probe_due(hint, options, stamp_ns)
            found = _detect_chessboard(gray, pattern, options, hint, sb_fallback=probe)
            if found is None:
                hint = replace(hint, found=False,
                               sb_probe_ns=stamp_ns if probe else hint.sb_probe_ns)
                continue
            pts, method = found
            # (a chessboard target has this one face: its corners' nearest neighbours serve
            # the hint's spacing and the sharpness below)
            nn_dist, nearest = _nearest_neighbours(pts)
            hint = DetectionHint(float(np.median(nn_dist)),
                                 hint.method if method == "coarse" else method, found=True,
                                 sb_probe_ns=hint.sb_probe_ns)
            ids = np.arange(len(pts), dtype=np.int64)
        else:
            charuco = _detect_charuco(gray, pattern, options)
            if charuco is None:
                continue
            pts, ids = charuco
        all_pts.append(pts)
        all_ids.append(ids + face.id_offset)
    if not all_pts:
        return None, hint
    pts = np.concatenate(all_pts)
    ids = np.concatenate(all_ids)
    h, w = gray.shape
    sharp = sharpness(gray, pts) if nearest is None else _sharpness(gray, pts, nearest)
    return Detection(pts, ids, (w, h), sharpness=sharp, stamp_ns=stamp_ns), hint


def _nearest_neighbours(pts: FloatArray) -> tuple[FloatArray, IntArray]:
    """Find each point's nearest other point.

    Brute force in blocks of rows: a board has tens to a few thousand corners, for which
    this beats building a k-d tree, and it keeps scipy.spatial (0.14 s to import by
    ``python -X importtime``) out of the detection workers' start-up.

    Args:
        pts: (N, 2) points, N >= 2.

    Returns:
        (N,) distances to, and (N,) indices of, the nearest other point.
    """
    n = len(pts)
    dist = np.empty(n)
    idx = np.empty(n, np.int64)
    u, v = pts[:, 0], pts[:, 1]
    for a in range(0, n, 512):
        b = min(a + 512, n)
        du = u[a:b, None] - u[None, :]
        dv = v[a:b, None] - v[None, :]
        d2 = du * du + dv * dv
        rows = np.arange(b - a)
        d2[rows, rows + a] = np.inf
        near = np.argmin(d2, axis=1)
        idx[a:b] = near
        dist[a:b] = np.sqrt(d2[rows, near])
    return dist, idx


def corner_spacing_px(points: FloatArray) -> float:
    """Return the median distance from each corner to its nearest neighbour, pixels.

    Args:
        points: (N, 2) corners, pixels.

    Returns:
        The median spacing; NaN for fewer than 2 corners.
    """
    pts = np.asarray(points, float).reshape(-1, 2)
    if len(pts) < 2:
        return float("nan")
    return float(np.median(_nearest_neighbours(pts)[0]))


def _percentiles_u8(roi: NDArray[np.uint8], q: tuple[float, ...]) -> FloatArray:
    """``np.percentile(roi.astype(np.float32), q)`` (linear method), bit for bit, from a histogram.

    On uint8 data the sorted values are the histogram's cumulative counts: the two order
    statistics around each virtual index ``(n - 1) q / 100`` come from ``cv2.calcHist``
    (exact counts below 2**24 pixels) instead of numpy's partition of a float copy, and
    the interpolation repeats numpy's ``_lerp`` (float32 neighbours, float64 weights,
    ``b - (b - a)(1 - t)`` from t = 0.5 on) so the figures do not change by one ulp.
    Hand-written because neither numpy nor OpenCV offers percentiles from a histogram.

    Args:
        roi: (H, W) uint8 values, at least one, fewer than 2**24 (any strides).
        q: percentiles, 0..100.

    Returns:
        (len(q),) percentiles, float64.
    """
    n = roi.size
    hist = cv2.calcHist([roi], [0], None, [256], [0, 256]).ravel().astype(np.int64)
    cum = np.cumsum(hist)
    virtual = (n - 1) * np.true_divide(np.asarray(q, float), 100)
    below = np.floor(virtual)
    above = np.minimum(below + 1, n - 1)
    a = np.searchsorted(cum, below.astype(np.int64), side="right").astype(np.float32)
    b = np.searchsorted(cum, above.astype(np.int64), side="right").astype(np.float32)
    t = virtual - below
    diff = b - a
    out = np.add(a, diff * t)
    np.subtract(b, diff * (1 - t), out=out, where=t >= 0.5)
    return out


def _sharpness(img: NDArray[np.uint8], pts: FloatArray, nearest: IntArray) -> float:
    """:func:`sharpness` of corners whose nearest neighbours are known.

    Args:
        img: (H, W) uint8 image.
        pts: (N, 2) corners, px, N >= 2.
        nearest: (N,) index of each corner's nearest other corner
            (:func:`_nearest_neighbours`).
    """
    h, w = img.shape
    lo = np.floor(pts.min(axis=0)).astype(int) - 2
    hi = np.ceil(pts.max(axis=0)).astype(int) + 3
    x0, y0 = max(lo[0], 0), max(lo[1], 0)
    x1, y1 = min(hi[0], w), min(hi[1], h)
    roi = img[y0:y1, x0:x1]
    if roi.shape[0] < 3 or roi.shape[1] < 3:
        return float("nan")
    p5, p95 = _percentiles_u8(roi, (5, 95))
    contrast = float(p95 - p5)
    if contrast <= 1.0:
        return float("nan")
    # (the Sobel sums of uint8 values are integers, exact in float32: the same gradients
    # as from a float32 copy of the region)
    gx = cv2.Sobel(roi, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(roi, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    mag = cv2.magnitude(gx, gy)
    mid = 0.5 * (pts + pts[nearest]) - np.array([x0, y0], float)
    p = mid.astype(np.float32).reshape(1, -1, 2)
    vals = cv2.remap(mag, p[..., 0], p[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return float(np.median(vals) / contrast)


def sharpness(gray: np.ndarray, points: FloatArray) -> float:
    """Focus measure of the board region: steepest edge slope over contrast, 1/px.

    The midpoint between a corner and its nearest neighbouring corner lies on a square
    edge; the gradient magnitude there (Sobel, intensity per px), divided by the board's
    contrast (95th - 5th percentile of the intensity in the corners' bounding box), is
    the edge slope in "contrast per px". Returns its median over all corners. An ideal
    pixel-sampled step gives about 0.5; a Gaussian blur of sigma px gives about
    ``1 / (sqrt(2 pi) sigma)`` (0.2 at sigma 2, 0.1 at sigma 4). Independent of the
    image contrast and of the board's size in the image.

    Args:
        gray: (H, W) uint8 image (or (H, W, 3) BGR).
        points: (N, 2) detected corners, px, N >= 2.

    Returns:
        The focus measure (1/px), NaN when fewer than 2 points or no contrast.
    """
    img = as_gray(gray)
    pts = np.asarray(points, float).reshape(-1, 2)
    if len(pts) < 2:
        return float("nan")
    return _sharpness(img, pts, _nearest_neighbours(pts)[1])


__all__ = [
    "ADAPTIVE_K",
    "CROSS_RATIO_SPACING_PX",
    "FALLBACK_STEPS",
    "MAX_HALF_WINDOW",
    "METHODS",
    "MIN_COARSE_SPACING_PX",
    "MIN_HALF_WINDOW",
    "SB_CROP_MARGIN_SPACINGS",
    "SB_CROP_MAX_AREA",
    "SB_PROBE_INTERVAL_NS",
    "SUBPIX_CRITERIA",
    "THOROUGH_MIN_SPACING_PX",
    "THOROUGH_STEPS",
    "DetectionHint",
    "DetectorOptions",
    "adaptive_half_window",
    "as_gray",
    "corner_spacing_px",
    "detect",
    "detect_next",
    "grid_cross_ratio_error",
    "refine_corners",
    "ros_half_window",
    "sb_probe_due",
    "sharpness",
]
