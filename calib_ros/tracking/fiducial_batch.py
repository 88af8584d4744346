"""The tracker's batched fiducial path: every fiducial body of a frame posed at once.

:class:`BatchedFiducials` is the part of :class:`~calib_ros.tracking.tracker.Tracker`
(its base class) that gathers each fiducial body's image points in both cameras (corners
by default, :attr:`TrackerOptions.fiducial_observations`), starts each body from its pose
of the frame before extrapolated at constant velocity (or, seen anew, the batched Kabsch
fit of its triangulated points: the only case that triangulates), runs the
batched reprojection fit (:mod:`calib_ros.tracking.batch_pose`, METHODS.md section 7,
eq. 20 with the corner inset, eq. 20b), estimates the corner noise online and gates the
results (the gathering of the fit's rows and the gate: compiled kernels, as the fit).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from numba import njit
from numpy.typing import NDArray
from scipy.stats import chi2

from calib_ros.core.camera import CameraModel
from calib_ros.core.rotation_kernels import _exp_times_kernel, _log_of_product_kernel
from calib_ros.core.targets import aruco_dictionary
from calib_ros.tracking.batch_pose import (
    BatchReprojection,
    _undistort_kernel,
    kabsch_batch,
)
from calib_ros.tracking.bodies import Body
from calib_ros.tracking.frames import TRACKED, BodyResult, TrackerOptions
from calib_ros.tracking.markers import CHI2_1_MEDIAN, FiducialDetections, _crossing_kernel

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

#: Online noise estimates: weight of the initial value and memory, in points (METHODS.md
#: section 7a: the initial value stands in for missing data only, never beside data).
_NOISE_PRIOR = 4.0
_NOISE_MEMORY = 400.0
#: Bounds of an online pixel-noise variance (px^2).
_S2_BOUNDS = (0.005**2, 5.0**2)
#: A body's pose this recent (ns) starts its fit (extrapolated, :meth:`_predicted_starts`).
_RESTART_NS = 200_000_000
#: Extrapolate a start at most this many times the interval of the last two poses.
_MAX_EXTRAPOLATION = 2.0


_ARANGE4 = np.arange(4)
#: The bodies of a Kabsch start and the frame's triangulated points on demand: (K, 3)
#: points (world frame, m), their (K,) body indices and model point ids.
_KabschStarts = tuple[BoolArray, Callable[[], tuple[FloatArray, IntArray, IntArray]]]


def _runs(sorted_ids: IntArray) -> tuple[IntArray, IntArray]:
    """np.unique(sorted_ids, return_counts=True) of a sorted array."""
    # (np.unique's generality costs more than this on a frame's few bodies)
    values: list[int] = []
    first: list[int] = []
    for i, v in enumerate(sorted_ids.tolist()):
        if not values or v != values[-1]:
            values.append(v)
            first.append(i)
    return (np.array(values, np.int64),
            np.diff(np.append(np.array(first, np.int64), len(sorted_ids))))


@njit("float64(float64[::1])", cache=True, nogil=True, error_model="numpy")
def _median_kernel(v: FloatArray) -> float:
    """np.median of a non-empty 1-D array, the same value (NaN if any is NaN).

    Numba's np.median (a selection, not a sort: a fifth of the sort's cost on the 400
    pooled errors), for :func:`_pixel_noise_kernel`.
    """
    for x in v:
        if x != x:
            return np.nan
    return np.median(v)


@njit("Tuple((float64, int64))(float64[::1], float64[::1], int64, float64, float64, float64, "
      "float64, float64, float64)", cache=True, nogil=True, error_model="numpy")
def _pixel_noise_kernel(sse: FloatArray, pool: FloatArray, count: int, s2: float,
                        initial: float, k2: float, prior: float, lo: float, hi: float
                        ) -> tuple[float, int]:
    """:meth:`PixelNoise.update`: a frame's errors pooled, the new variance (METHODS.md eq. 3c).

    Args:
        sse: (N,) the frame's errors 2 rms^2 (px^2).
        pool: the ring buffer of the last errors (written in place).
        count: errors pooled so far (the ring buffer's write count).
        s2: the variance so far (px^2).
        initial: the initial value's error (its variance times median(chi2(1))).
        k2: the trim's k^2.
        prior: how many errors the initial value stands in for at most.
        lo: smallest variance (px^2).
        hi: largest variance (px^2).

    Returns:
        ``(s2, count)``: the new variance and write count.

    Hand-written loops: numpy's per-call cost on a frame's few points exceeds the
    arithmetic. The Python rules kept: max(s2, frame) and the clip let NaN through.
    """
    finite = np.empty(len(sse))
    m = 0
    for e in sse:  # (a degenerate point's NaN says nothing)
        if np.isfinite(e):
            finite[m] = e
            m += 1
    v = finite[:m]
    frame = np.sort(v)[m // 2] / CHI2_1_MEDIAN if m else s2
    # in the frame's order, not sorted: the ring buffer overwrites the oldest values
    # first, so a sorted frame would leave its largest ones in the pool (and a frame
    # of more than the pool its largest ones): the median biased up
    limit = k2 * (frame if frame > s2 else s2)
    kept = v[v <= limit]
    cap = len(pool)
    if len(kept) >= cap:
        pool[:] = kept[len(kept) - cap:]
    else:
        for j in range(len(kept)):
            pool[(count + j) % cap] = kept[j]
    count += len(kept)
    full = min(count, cap)
    n_prior = int(prior) - full if full < prior else 0
    values = np.empty(full + n_prior)
    values[:full] = pool[:full]
    values[full:] = initial
    out = _median_kernel(values) / CHI2_1_MEDIAN
    out = lo if lo > out else out  # (Python's max and min: NaN passes, as np.clip)
    out = hi if hi < out else out
    return out, count


def forgetting_mean(mean: float, weight: float, total: float, dof: float
                    ) -> tuple[float, float]:
    """A running mean of per-degree-of-freedom values over about ``_NOISE_MEMORY`` of them.

    Args:
        mean: the mean so far (0 with none).
        weight: the degrees of freedom it holds (0: none).
        total: the new data's sum (e.g. a fit's residual sum of squares).
        dof: its degrees of freedom (> 0).

    Returns:
        The new (mean, weight): older data weigh at most ``_NOISE_MEMORY - dof``.
    """
    w = forgotten_weight(weight, dof)
    return (w * mean + total) / (w + dof), w + dof


def forgotten_weight(weight: float, dof: float) -> float:
    """What ``weight`` degrees of freedom of older data keep beside ``dof`` new ones.

    The forgetting of :func:`forgetting_mean` (older data weigh at most
    ``_NOISE_MEMORY - dof``), for pools of sums rather than means.
    """
    return min(weight, max(_NOISE_MEMORY - dof, 0.0))


class PixelNoise:
    """The online pixel-noise variance from epipolar errors (METHODS.md eq. 3c).

    A pool of the last ``_NOISE_MEMORY`` errors 2 rms^2 (px^2, one degree of freedom each:
    2 rms^2 / sigma^2 ~ chi2(1)); the estimate is median(pool) / median(chi2(1)). A frame's
    errors above k^2 times the larger of the pooled and the frame's own estimate are left
    out (dot candidates that pair two different dots, gross outliers: the point screen's
    rule, without its bias floor, which the epipolar errors do not see). The initial
    value stands in for the missing points until the pool holds ``_NOISE_PRIOR`` of them,
    then counts no more (a mean of variances would carry a 0.3 px start over hundreds of
    0.03 px points).

    Args:
        initial_s2: the initial variance (px^2).
        k2: the screen's k_sigma^2.
    """

    def __init__(self, initial_s2: float, k2: float) -> None:
        self.s2 = float(initial_s2)
        self._initial = float(initial_s2) * CHI2_1_MEDIAN
        self._k2 = float(k2)
        self._pool = np.empty(int(_NOISE_MEMORY))
        self._n = 0  # errors pooled so far (the ring buffer's write count)

    def update(self, sse: FloatArray) -> float:
        """Pool a frame's (N,) errors 2 rms^2 (px^2); returns the new variance (px^2)."""
        self.s2, n = _pixel_noise_kernel(
            np.ascontiguousarray(sse, np.float64), self._pool, self._n, self.s2,
            self._initial, self._k2, _NOISE_PRIOR, _S2_BOUNDS[0], _S2_BOUNDS[1])
        self._n = n
        return self.s2


@dataclass(frozen=True, slots=True, eq=False)
class FramePoints:
    """Every fiducial point of a frame, undistorted once (:meth:`BatchedFiducials._undistorted`).

    Rows: per (dictionary, side) block (left blocks first), the 4M corners of its M
    markers (marker i's corner j at row 4 i + j of the block) then their M centres.

    Attributes:
        uv: (P, 2) the pixels (corners as detected, centres for the camera's lens).
        n: (P, 2) undistorted normalized points (:meth:`BatchReprojection.observations`).
        A: (P, 2, 2) their lens Jacobians (px).
        first: (dictionary, side 0/1) -> the block's first row.
        centers: (dictionary, side 0/1) -> the block's (M, 2) marker centres (views of
            ``uv``).
    """

    uv: FloatArray
    n: FloatArray
    A: FloatArray
    first: dict[tuple[str, int], int]
    centers: dict[tuple[str, int], FloatArray]


@dataclass(frozen=True, slots=True, eq=False)
class _Observations:
    """Which rows of a frame's :class:`FramePoints` the batched fit observes, and whose.

    The same for every frame with the same markers seen and the same bodies started
    (:meth:`BatchedFiducials._observation_pattern`, kept per pattern): left rows first,
    only the bodies fitted.

    Attributes:
        rows: (P,) rows of the observations.
        centre_rows: (P,) per corner its marker's centre row (the inward direction), per
            centre its own row (no direction).
        model: (P, 3) model points (body frame, m).
        body: (P,) index of the observation's body among ``ks``.
        pid: (P,) its point id (4 id + j for corner j, the id for a centre).
        n_left: observations of the left camera.
        ks: (J,) the bodies fitted (4 observations or more and a start).
        corners: (J,) which of them are observed by their corners.
        bias2: (J,) their bias floor b^2 in the fit's noise (px^2).
    """

    rows: IntArray
    centre_rows: IntArray
    model: FloatArray
    body: IntArray
    pid: IntArray
    n_left: int
    ks: IntArray
    corners: BoolArray
    bias2: FloatArray


#: Observation patterns kept at most per cache (:func:`per_pattern`).
_PATTERNS = 64

_K = TypeVar("_K")
_V = TypeVar("_V")


def per_pattern(cache: dict[_K, _V], key: _K, make: Callable[..., _V], *args: Any) -> _V:
    """The value ``cache`` keeps for ``key``, else ``make(*args)``, kept.

    The tracker's per-frame caches of what depends on the markers seen only (the same
    frame after frame): at most :data:`_PATTERNS` kept, all dropped when full.

    Args:
        cache: the cache (a tracker's own: its values depend on its bodies).
        key: the pattern (bytes of the markers' ids, the bodies started).
        make: the value, computed once per pattern.
        *args: the arguments of ``make``.

    Returns:
        The kept value.
    """
    value = cache.get(key)
    if value is None:
        if len(cache) >= _PATTERNS:
            cache.clear()
        value = cache[key] = make(*args)
    return value


@njit("Tuple((float64[:, ::1], float64[:, ::1], float64[:, :, ::1]))(float64[:, :, ::1], "
      "int64[::1], int64, float64[:, ::1], float64[:, ::1])", cache=True, nogil=True,
      error_model="numpy")
def _frame_points_kernel(corners: FloatArray, counts: IntArray, n_left_blocks: int,
                         lens: FloatArray, D: FloatArray
                         ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """:meth:`BatchedFiducials._undistorted`'s rows: the pixels, n and A (METHODS.md eq. 20c).

    Per block (the left camera's first) its markers' 4 M corners then their M centres
    (the diagonals' crossings, ``markers._crossing_kernel``), each undistorted with its
    lens Jacobian (``batch_pose._undistort_kernel``). Hand-written loops: numpy's and
    OpenCV's per-call cost on a frame's few markers exceeds the arithmetic.

    Args:
        corners: (M_all, 4, 2) every block's marker corners, block after block (px).
        counts: (blocks,) markers per block.
        n_left_blocks: the first blocks, of the left camera.
        lens: (2, 4) fx, fy, cx, cy per camera.
        D: (2, 8) distortion coefficients per camera.

    Returns:
        (P, 2) pixels, (P, 2) undistorted normalized points and (P, 2, 2) lens Jacobians
        (px), P = 5 M_all.
    """
    P = 5 * corners.shape[0]
    uv = np.empty((P, 2))
    n = np.empty((P, 2))
    A = np.empty((P, 2, 2))
    row = 0
    marker = 0
    for b in range(len(counts)):
        M = counts[b]
        for i in range(marker, marker + M):  # corner j of marker i: row 4 i + j
            for j in range(4):
                uv[row, 0], uv[row, 1] = corners[i, j, 0], corners[i, j, 1]
                row += 1
        for i in range(marker, marker + M):  # then the centres
            uv[row, 0], uv[row, 1] = _crossing_kernel(corners, i)
            row += 1
        c = 0 if b < n_left_blocks else 1
        _undistort_kernel(uv, row - 5 * M, row, lens[c], D[c], n, A)
        marker += M
    return uv, n, A


@njit("void(boolean[:, ::1], int64[:, ::1], float64[:, :, :, ::1], float64[:, :, ::1], int64, "
      "int64, float64[:, ::1], float64[::1])", cache=True, nogil=True, error_model="numpy")
def _keep_pose_kernel(kept: BoolArray, ns: IntArray, R: FloatArray, t: FloatArray, k: int,
                      stamp: int, R_k: FloatArray, t_k: FloatArray) -> None:
    """:meth:`BatchedFiducials._keep_pose`: body ``k``'s last pose becomes its previous one.

    (The arrays of :func:`_predicted_starts_kernel`, written in place; one call instead of
    eight numpy item assignments.)
    """
    kept[k, 1] = kept[k, 0]
    ns[k, 1] = ns[k, 0]
    R[k, 1] = R[k, 0]
    t[k, 1] = t[k, 0]
    kept[k, 0] = True
    ns[k, 0] = stamp
    R[k, 0] = R_k
    t[k, 0] = t_k


@njit("Tuple((float64[:, :, ::1], float64[:, ::1], boolean[::1]))(int64, boolean[:, ::1], "
      "int64[:, ::1], float64[:, :, :, ::1], float64[:, :, ::1], boolean[::1], int64, float64)",
      cache=True, nogil=True, error_model="numpy")
def _predicted_starts_kernel(stamp: int, kept: BoolArray, ns: IntArray, R: FloatArray,
                             t: FloatArray, fiducial: BoolArray, restart_ns: int,
                             max_ratio: float) -> tuple[FloatArray, FloatArray, BoolArray]:
    """:meth:`BatchedFiducials._predicted_starts` from the kept poses (METHODS.md eq. 20c's start).

    Args:
        stamp: the frame's stamp (ns).
        kept: (B, 2) whether each body's last (0) and previous (1) poses are kept.
        ns: (B, 2) their stamps (ns).
        R: (B, 2, 3, 3) their rotations (left camera frame).
        t: (B, 2, 3) their translations (m).
        fiducial: (B,) which bodies are fiducial bodies.
        restart_ns: a pose this recent starts a fit.
        max_ratio: extrapolate at most this many times the interval of the last two.

    Returns:
        ``(R, t, has)``: (B, 3, 3), (B, 3) and which bodies have a prediction.

    Hand-written loops: numpy's per-call cost on a frame's few bodies exceeds the
    arithmetic.
    """
    B = len(fiducial)
    R0 = np.zeros((B, 3, 3))
    t0 = np.zeros((B, 3))
    has = np.zeros(B, np.bool_)
    for k in range(B):
        age = stamp - ns[k, 0]
        if not kept[k, 0] or not fiducial[k] or not 0 <= age <= restart_ns:
            continue
        has[k] = True
        interval = ns[k, 0] - ns[k, 1]
        ratio = age / interval if kept[k, 1] and 0 < interval <= restart_ns else np.inf
        if ratio > max_ratio:  # the latest pose itself
            R0[k] = R[k, 0]
            t0[k] = t[k, 0]
            continue
        # R_last = exp(phi) R_prev: phi scaled by the time ratio beyond R_last
        x, y, z = _log_of_product_kernel(R[k, 0], R[k, 1])
        _exp_times_kernel(x * ratio, y * ratio, z * ratio, R[k, 0], R0[k])
        for i in range(3):
            t0[k, i] = t[k, 0, i] + (t[k, 0, i] - t[k, 1, i]) * ratio
    return R0, t0, has


@njit("boolean(boolean[::1], boolean[::1], int64[::1], boolean[::1])", cache=True, nogil=True,
      error_model="numpy")
def _kabsch_bodies_kernel(fiducial: BoolArray, has: BoolArray, body_of: IntArray,
                          need: BoolArray) -> bool:
    """:meth:`BatchedFiducials._kabsch_bodies`: the (B,) bodies into ``need``; is there one.

    Hand-written loops: numpy's per-call cost on a frame's few bodies exceeds the counting
    (and the out array: a returned one costs more to hand back than the loops).
    """
    B = len(has)
    seen = np.zeros(B, np.int64)
    for k in body_of:
        if k >= 0:
            seen[k] += 1
    some = False
    for k in range(B):
        need[k] = fiducial[k] and not has[k] and seen[k] >= 3
        some = some or need[k]
    return some


class BatchedFiducials:
    """The batched fiducial path (module docstring), a base class of the tracker.

    The tracker's ``__init__`` sets the attributes declared here and then calls
    :meth:`_init_fiducial_tables`.
    """

    bodies: tuple[Body, ...]
    options: TrackerOptions
    left: CameraModel
    clock: Callable[[], float]
    _dictionaries: list[str]
    _corner_model: list[dict[int, FloatArray]]
    _R_wl: FloatArray
    _t_wl: FloatArray
    _batch: BatchReprojection | None
    _sigma2: float
    _corner_s2: float
    _corner_prior: float
    _corner_mean: float
    _corner_weight: float
    _gate_s: float
    _chi2_limit: dict[int, float]

    def _init_fiducial_tables(self) -> None:
        """Build the lookup tables of the batched path.

        Per dictionary, arrays indexed by marker id: owning body (-1: none), model corners
        (4, 3) and centre (3,) in the body frame; per body, model row by point id.
        """
        o = self.options
        self._fid_tab: dict[str, tuple[IntArray, FloatArray, FloatArray]] = {}
        for d in self._dictionaries:
            size = int(aruco_dictionary(d).bytesList.shape[0])
            owner = np.full(size, -1, np.int64)
            corners = np.zeros((size, 4, 3))
            centres = np.zeros((size, 3))
            for k, b in enumerate(self.bodies):
                if b.kind != "aruco" or b.dictionary != d:
                    continue
                for m in b.markers:
                    owner[m.marker_id] = k
                    corners[m.marker_id] = self._corner_model[k][m.marker_id]
                    centres[m.marker_id] = m.position - b.origin_offset_m
            self._fid_tab[d] = (owner, corners, centres)
        self._point_corners = np.array([b.point_mode == "corners" for b in self.bodies]
                                       + [False], bool)
        self._obs_corners = np.array([o.fiducial_observations == "corners"
                                      or b.point_mode == "corners" for b in self.bodies], bool)
        self._is_fiducial = np.array([b.kind == "aruco" for b in self.bodies] + [False], bool)
        self._pid_row = []
        for b in self.bodies:
            table = np.full(int(b.point_ids.max()) + 1 if len(b.point_ids) else 1, -1, np.int64)
            table[b.point_ids] = np.arange(len(b.point_ids))
            self._pid_row.append(table)
        # model point (body frame) by (body, point id): one lookup for a frame's points
        self._model_of = np.zeros((len(self.bodies), max(len(t) for t in self._pid_row), 3))
        for k, b in enumerate(self.bodies):
            self._model_of[k, b.point_ids] = b.points
        self._r2_unit = float(chi2.isf(2.0 * chi2.sf(o.k_sigma**2, 1), 2))
        # The batched fit's floor: the corner inset is a parameter there and the corner
        # noise sigma_c is estimated from the same residuals, any floor included (adding
        # b^2 would count it twice); marker centres keep the pixel noise and b^2.
        self._bias2 = np.where(np.append(self._obs_corners, False), 0.0, o.bias_floor_px**2)
        self._focal_px = 0.5 * (self.left.fx + self.left.fy)
        self._forget_poses()
        self._patterns: dict[tuple[bytes, ...], _Observations] = {}

    def _fit_batch(self, fid: dict[str, tuple[FiducialDetections, FiducialDetections]],
                   und: FramePoints, kabsch: _KabschStarts | None,
                   pred: tuple[FloatArray, FloatArray, BoolArray]) -> dict[int, BodyResult]:
        """The reprojection ML pose of every fiducial body, all at once.

        Eq. 20 with the corner inset of :mod:`calib_ros.tracking.batch_pose`: each body is
        started from its pose of a moment ago extrapolated to this frame, else from the
        batched Kabsch fit of its triangulated points (3 or more). Only consistent poses
        are returned (the inlier set stable, the chi-square plausible, the position
        determined); the other bodies go through the robust per-body path.

        Args:
            fid: per dictionary, the (left, right) fiducial detections.
            und: their corners and centres undistorted (:meth:`_undistorted`).
            kabsch: the bodies that get a Kabsch start and the frame's triangulated points
                on demand (:meth:`_batch_starts`); None when no body can have one.
            pred: the predicted starts (:meth:`_predicted_starts`).

        Returns:
            Body index -> tracked BodyResult (world frame), for the consistent bodies only.
        """
        o = self.options
        R0, t0, has_start = self._batch_starts(kabsch, pred)
        if not has_start.any():
            return {}
        # which rows are observed, and whose: the same frame after frame (kept per pattern)
        key = (has_start.tobytes(), *(det.ids.tobytes() for dets in fid.values()
                                      for det in dets))
        pattern = per_pattern(self._patterns, key, self._observation_pattern, fid, has_start,
                              und)
        ks = pattern.ks
        if not len(ks):
            return {}
        obs_body, out_pid, n_left = pattern.body, pattern.pid, pattern.n_left
        # the observed rows, with each corner's unit image direction towards its marker's
        # centre (zero for centres: their own row)
        uv_p, n_p, A_p, inward_p = _gather_kernel(und.uv, und.n, und.A, pattern.rows,
                                                  pattern.centre_rows)
        s2 = self._corner_s2 if self._obs_corners.any() else self._sigma2
        corners_k = pattern.corners
        s2_b = np.where(corners_k, s2, self._sigma2) + pattern.bias2
        if len(ks) < len(self.bodies):  # (every body fitted: the arrays as they are)
            R0, t0 = R0[ks], t0[ks]
        assert self._batch is not None
        fit = self._batch.fit(pattern.model, uv_p, inward_p, obs_body, n_left, R0, t0,
                              s2=s2_b, r2_unit=self._r2_unit, undistorted=(n_p, A_p))
        t_gate = self.clock()
        chi_max = np.array([self._chi2_max(d) if d > 0 else np.inf for d in fit.dof.tolist()])
        ok, single, unsure, rms, dof_sum, rss_sum = _gate_kernel(
            fit.consistent, fit.chi2, fit.dof, fit.covariance, fit.t, fit.rms_px, fit.inliers,
            obs_body, n_left, chi_max, o.max_position_sigma_m**2, self._focal_px, corners_k,
            s2_b)
        if dof_sum > 0:
            self._update_corner_noise(dof_sum, rss_sum)
        if unsure.any():  # (the trace did not decide: the largest eigenvalue does)
            idx = np.flatnonzero(unsure)
            sig = np.sqrt(np.linalg.eigvalsh(fit.covariance[idx, :3, :3])[:, 2])
            ok[idx] = np.isfinite(sig) & (sig <= o.max_position_sigma_m)
        R_w, t_w, cov = fit.R, fit.t, fit.covariance
        if o.world is not None:
            Bw = np.zeros((6, 6))
            Bw[:3, :3] = Bw[3:, 3:] = self._R_wl
            R_w, t_w, cov = self._R_wl @ R_w, t_w @ self._R_wl.T + self._t_wl, Bw @ cov @ Bw.T
        rejected_of: dict[int, set[int]] = {}  # fitted body -> its rejected point ids
        if not fit.inliers.all():
            bad = np.flatnonzero(~fit.inliers)
            for j, p in zip(obs_body[bad].tolist(), out_pid[bad].tolist(), strict=True):
                rejected_of.setdefault(j, set()).add(p)
        # (Python lists of the per-body values: one conversion each, not one per body)
        n_in, rms_l, chi2_l = fit.n_obs.tolist(), rms.tolist(), fit.chi2.tolist()
        single_l, ks_l = single.tolist(), ks.tolist()
        out: dict[int, BodyResult] = {}
        for j in np.flatnonzero(ok).tolist():
            k = ks_l[j]
            rejected = tuple(sorted(rejected_of.get(j, ())))
            out[k] = BodyResult(self.bodies[k].name, TRACKED, "", R_w[j], t_w[j], cov[j],
                                n_in[j], rejected, rms_l[j], chi2_l[j],
                                single_camera=single_l[j])
        self._gate_s = self.clock() - t_gate
        return out

    def _undistorted(self, fid: dict[str, tuple[FiducialDetections, FiducialDetections]]
                     ) -> FramePoints:
        """Every fiducial point of the frame, marker centres included, undistorted once.

        The epipolar screen (marker centres or corners matched in both cameras) and the
        batched fit (every corner or centre of a started body) take their rows from it.
        Pinhole rigs only (the batched fit's): the centres are the diagonals' crossings
        (``FiducialDetections.centers``, what ``centers_for`` gives a pinhole camera).

        Args:
            fid: per dictionary, the (left, right) fiducial detections.

        Returns:
            The points, :meth:`BatchReprojection.observations` of them, the first row of
            each (dictionary, side) block and its centres (:class:`FramePoints`).
        """
        assert self._batch is not None
        keys = [(d, side) for side in (0, 1) for d in fid]  # left blocks, then right
        dets = [fid[d][side] for d, side in keys]
        counts = [len(det) for det in dets]
        corners = [np.asarray(det.corners, np.float64).reshape(-1, 4, 2) for det in dets]
        uv, n, A = _frame_points_kernel(
            np.concatenate(corners) if len(corners) > 1 else np.ascontiguousarray(corners[0]),
            np.array(counts, np.int64), len(fid), self._batch.lens, self._batch.distortion)
        first = {}
        centers = {}
        at = 0
        for key, m in zip(keys, counts, strict=True):
            first[key] = at
            centers[key] = uv[at + 4 * m:at + 5 * m]
            at += 5 * m
        return FramePoints(uv, n, A, first, centers)

    def _keep_pose(self, k: int, stamp_ns: int, R: FloatArray, t: FloatArray) -> None:
        """Keep body ``k``'s tracked pose (left camera frame) as a start for later frames.

        The previous one is kept too: the next start extrapolates both (constant velocity).

        Args:
            k: body index.
            stamp_ns: the frame's stamp (ns).
            R: (3, 3) rotation, x_left = R x_body + t.
            t: (3,) translation (m).
        """
        _keep_pose_kernel(self._pose_kept, self._pose_ns, self._pose_R, self._pose_t, k,
                          int(stamp_ns), np.ascontiguousarray(R, np.float64),
                          np.ascontiguousarray(t, np.float64))

    def _last_pose(self, k: int) -> tuple[int, FloatArray, FloatArray] | None:
        """Body ``k``'s last kept pose ``(stamp_ns, R, t)`` (left camera frame), or None."""
        if not self._pose_kept[k, 0]:
            return None
        return int(self._pose_ns[k, 0]), self._pose_R[k, 0].copy(), self._pose_t[k, 0].copy()

    def _forget_poses(self) -> None:
        """Forget every kept pose (:meth:`_keep_pose`; a tracker's reset)."""
        nb = len(self.bodies)
        self._pose_kept = np.zeros((nb, 2), bool)  # last (0) and previous (1) pose kept
        self._pose_ns = np.zeros((nb, 2), np.int64)  # their stamps (ns)
        self._pose_R = np.zeros((nb, 2, 3, 3))  # their rotations, left camera
        self._pose_t = np.zeros((nb, 2, 3))  # their translations (m)

    def _predicted_starts(self, stamp_ns: int) -> tuple[FloatArray, FloatArray, BoolArray]:
        """Each fiducial body's pose at ``stamp_ns`` from its last two (left camera frame).

        Constant velocity (rotation rate and velocity) from the two latest poses when both
        are recent (``_RESTART_NS``), else the latest pose; none when that is older.

        Args:
            stamp_ns: the frame's stamp (ns).

        Returns:
            ``(R, t, has)``: (B, 3, 3), (B, 3) and which bodies have a prediction.
        """
        return _predicted_starts_kernel(int(stamp_ns), self._pose_kept, self._pose_ns,
                                        self._pose_R, self._pose_t, self._is_fiducial[:-1],
                                        _RESTART_NS, _MAX_EXTRAPOLATION)

    def _kabsch_bodies(self, has: BoolArray, body_of: IntArray) -> BoolArray | None:
        """The fiducial bodies without a predicted start that have 3 points in both cameras.

        The one decision of a Kabsch start (:meth:`_batch_starts` triangulates for them).

        Args:
            has: (B,) which bodies have a predicted start (:meth:`_predicted_starts`).
            body_of: (K,) body index of each matched point (-1: unlabelled).

        Returns:
            (B,) those bodies, or None when there are none (nothing to triangulate).
        """
        need = np.empty(len(has), bool)
        return need if _kabsch_bodies_kernel(self._is_fiducial, has, body_of, need) else None

    def _batch_starts(self, kabsch: _KabschStarts | None,
                      pred: tuple[FloatArray, FloatArray, BoolArray]
                      ) -> tuple[FloatArray, FloatArray, BoolArray]:
        """Start poses of the batched fit, one per body (left camera frame).

        A fiducial body tracked a moment ago starts from its pose extrapolated to this
        frame (:meth:`_predicted_starts`: Gauss-Newton then converges in two or three
        steps); another with 3 or more triangulated points (and enough spread) from their
        batched Kabsch fit (the points triangulated only then).

        Args:
            kabsch: the bodies that get a Kabsch start (:meth:`_kabsch_bodies`) and the
                frame's triangulated points on demand: (K, 3) points, world frame (m),
                their (K,) body indices (-1: unlabelled) and model point ids; None: no
                Kabsch start is possible, nothing is triangulated.
            pred: the predicted starts (:meth:`_predicted_starts`).

        Returns:
            ``(R0, t0, has_start)``: (B, 3, 3) rotations and (B, 3) translations (m) of
            the starts, (B,) which bodies have one.
        """
        o = self.options
        if kabsch is None:  # (the predictions themselves: made for this frame, not kept)
            return pred
        R0, t0, has_start = (a.copy() for a in pred)
        need, tri = kabsch
        X, body_of, pid = tri()
        rows = np.flatnonzero(np.append(need, False)[body_of])  # body_of -1 picks False
        if not len(rows):
            return R0, t0, has_start
        rows = rows[np.argsort(body_of[rows], kind="stable")]
        kb = body_of[rows]
        model_tri = self._model_of[kb, pid[rows]]
        ks, n_tri = _runs(kb)
        good = n_tri >= 3
        if not good.any():
            return R0, t0, has_start
        keep_rows = np.repeat(good, n_tri)
        starts = np.concatenate([[0], np.cumsum(n_tri[good])[:-1]])
        Rk, tk, spread_ok = kabsch_batch(model_tri[keep_rows], X[rows[keep_rows]], starts)
        if o.world is not None:  # the fit is in the left camera frame
            Rk = self._R_wl.T @ Rk
            tk = (tk - self._t_wl) @ self._R_wl
        kg = ks[good][spread_ok]
        R0[kg], t0[kg] = Rk[spread_ok], tk[spread_ok]
        has_start[kg] = True
        return R0, t0, has_start

    def _observation_pattern(
            self, fid: dict[str, tuple[FiducialDetections, FiducialDetections]],
            has_start: BoolArray, und: FramePoints) -> _Observations:
        """Every image point, in either camera, of the bodies that are fitted.

        A body is fitted when it has a start and 4 observations or more; its corners are
        observed, or its marker centres (:attr:`TrackerOptions.fiducial_observations`).
        Depends on the markers seen and the bodies started only (kept per pattern by
        :meth:`_fit_batch`).

        Args:
            fid: per dictionary, the (left, right) fiducial detections.
            has_start: (B,) which bodies have a start pose.
            und: the frame's points (:meth:`_undistorted`; only its block rows are read).

        Returns:
            The observed rows, left camera first, with their bodies and model points.
        """
        rows: list[IntArray] = []
        centre_rows: list[IntArray] = []
        models: list[FloatArray] = []
        sides: list[IntArray] = []
        owners: list[IntArray] = []
        pids: list[IntArray] = []
        started = np.append(has_start, False)  # owner -1 (no body) picks the False
        for d, dets in fid.items():
            owner, corner_tab, centre_tab = self._fid_tab[d]
            for side, det in enumerate(dets):
                M = len(det)
                idx = np.flatnonzero(started[owner[det.ids]]) if M else np.zeros(0, np.int64)
                if not len(idx):
                    continue
                ids, own = det.ids[idx], owner[det.ids[idx]]
                at = und.first[(d, side)]
                use_c = self._obs_corners[own]
                ic, im = idx[use_c], idx[~use_c]
                if len(ic):  # corner j of marker i: row 4 i + j; its centre: row 4 M + i
                    rows.append((at + 4 * ic[:, None] + _ARANGE4).reshape(-1))
                    centre_rows.append(np.repeat(at + 4 * M + ic, 4))
                    models.append(corner_tab[ids[use_c]].reshape(-1, 3))
                    owners.append(np.repeat(own[use_c], 4))
                    pids.append((4 * ids[use_c][:, None] + _ARANGE4).reshape(-1))
                    sides.append(np.full(4 * len(ic), side))
                if len(im):
                    rows.append(at + 4 * M + im)
                    centre_rows.append(at + 4 * M + im)
                    models.append(centre_tab[ids[~use_c]])
                    owners.append(own[~use_c])
                    pids.append(ids[~use_c])
                    sides.append(np.full(len(im), side))
        if not owners:
            return _Observations(*(np.zeros(0, np.int64),) * 2, np.zeros((0, 3)),
                                 *(np.zeros(0, np.int64),) * 2, 0, np.zeros(0, np.int64),
                                 np.zeros(0, bool), np.zeros(0))
        obs_owner = np.concatenate(owners)
        nb = len(self.bodies)
        ks = np.flatnonzero(has_start & (np.bincount(obs_owner, minlength=nb) >= 4))
        slot = np.full(nb, -1, np.int64)
        slot[ks] = np.arange(len(ks))
        obs_body = slot[obs_owner]
        right = np.concatenate(sides)
        # the fitted bodies' observations, left rows then right (stable)
        order = np.flatnonzero(obs_body >= 0)
        order = order[np.argsort(right[order], kind="stable")]
        out = _Observations(np.concatenate(rows)[order], np.concatenate(centre_rows)[order],
                            np.concatenate(models)[order], obs_body[order],
                            np.concatenate(pids)[order],
                            int(np.count_nonzero(right[order] == 0)), ks,
                            self._obs_corners[ks], self._bias2[ks])
        for a in (out.rows, out.centre_rows, out.model, out.body, out.pid, out.ks,
                  out.corners, out.bias2):
            a.setflags(write=False)
        return out

    def _update_corner_noise(self, dof: float, rss: float) -> None:
        """Update the online estimate of the corner noise sigma_c from the batched fits.

        rss / dof over the frame's consistent corner bodies (:func:`_gate_kernel`), a
        running mean over about ``_NOISE_MEMORY`` degrees of freedom: the corners' noise
        model s^2 = sigma_c^2 (METHODS.md eq. 20d). The initial value (``_corner_prior``)
        stands in for missing data until ``_NOISE_PRIOR`` degrees of freedom are pooled,
        then counts no more. No-op when ``TrackerOptions.sigma_px`` fixes the noise.

        Args:
            dof: the frame's degrees of freedom of those bodies (> 0).
            rss: their residual sum of squares (px^2).
        """
        if self.options.sigma_px is not None:
            return
        s2_hat = rss / dof
        s2_hat = min(max(s2_hat, _S2_BOUNDS[0]), _S2_BOUNDS[1])  # (np.clip's, NaN passing)
        self._corner_mean, self._corner_weight = forgetting_mean(  # data only
            self._corner_mean, self._corner_weight, dof * s2_hat, dof)
        if self._corner_weight >= _NOISE_PRIOR:
            self._corner_s2 = self._corner_mean
        else:  # (the initial value fills in for the missing degrees of freedom)
            self._corner_s2 = (self._corner_weight * self._corner_mean + (
                _NOISE_PRIOR - self._corner_weight) * self._corner_prior) / _NOISE_PRIOR

    def _chi2_max(self, dof: int) -> float:
        """Chi-square limit of the consistency gate, cached per ``dof``.

        Args:
            dof: degrees of freedom (> 0).

        Returns:
            The (1 - consistency_p) quantile of chi2(dof).
        """
        v = self._chi2_limit.get(dof)
        if v is None:
            v = float(chi2.ppf(1.0 - self.options.consistency_p, dof))
            self._chi2_limit[dof] = v
        return v


# ------------------------------------------------------------- compiled kernels
#
# Hand-written loops compiled by numba: the gathering before the batched fit and the gate
# after it, a few dozen rows a frame, where numpy's cost per call (some microseconds, a
# few dozen calls) was many times the arithmetic. Explicit signatures (compiled at import,
# cached in __pycache__), no fastmath, one core; the frame's points in any layout.

_ANY2F = "Array(float64, 2, 'A', readonly=True)"
_ANY3F = "Array(float64, 3, 'A', readonly=True)"
_IN1I = "Array(int64, 1, 'C', readonly=True)"
_IN1B = "Array(boolean, 1, 'C', readonly=True)"
_IN1F = "Array(float64, 1, 'C', readonly=True)"


@njit("Tuple((float64[:, ::1], float64[:, ::1], float64[:, :, ::1], float64[:, ::1]))("
      + ", ".join([_ANY2F, _ANY2F, _ANY3F, _IN1I, _IN1I]) + ")", cache=True, nogil=True,
      error_model="numpy")
def _gather_kernel(uv: FloatArray, n: FloatArray, A: FloatArray, rows: IntArray,
                   centre_rows: IntArray
                   ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """The batched fit's observations from a frame's points (:class:`FramePoints`).

    Args:
        uv: (N, 2) the frame's pixels.
        n: (N, 2) their undistorted normalized points.
        A: (N, 2, 2) their lens Jacobians (px).
        rows: (P,) the rows observed.
        centre_rows: (P,) each one's marker centre row (its own for a centre).

    Returns:
        (P, 2) pixels, (P, 2) undistorted points, (P, 2, 2) Jacobians of ``rows``, and
        (P, 2) unit image directions from each corner towards its marker's centre (zero
        for centres: METHODS.md eq. 20b's d).
    """
    P = rows.shape[0]
    uv_p = np.empty((P, 2))
    n_p = np.empty((P, 2))
    A_p = np.empty((P, 2, 2))
    inward = np.empty((P, 2))
    for i in range(P):
        r, c = rows[i], centre_rows[i]
        for a in range(2):
            uv_p[i, a] = uv[r, a]
            n_p[i, a] = n[r, a]
            A_p[i, a, 0] = A[r, a, 0]
            A_p[i, a, 1] = A[r, a, 1]
        d0, d1 = uv[c, 0] - uv[r, 0], uv[c, 1] - uv[r, 1]
        norm = max(math.sqrt(d0 * d0 + d1 * d1), 1e-9)
        inward[i, 0], inward[i, 1] = d0 / norm, d1 / norm
    return uv_p, n_p, A_p, inward


@njit("Tuple((boolean[::1], boolean[::1], boolean[::1], float64[::1], float64, float64))("
      + ", ".join([_IN1B, _IN1F, _IN1I, "Array(float64, 3, 'C', readonly=True)",
                   "Array(float64, 2, 'A', readonly=True)", _IN1F, _IN1B, _IN1I, "int64",
                   _IN1F, "float64", "float64", _IN1B, _IN1F]) + ")", cache=True, nogil=True,
      error_model="numpy")
def _gate_kernel(consistent: BoolArray, chi_square: FloatArray, dof: IntArray, cov: FloatArray,
                 t: FloatArray, rms_px: FloatArray, inliers: BoolArray, body: IntArray,
                 n_left: int, chi_max: FloatArray, max_var: float, focal_px: float,
                 corners: BoolArray, s2: FloatArray
                 ) -> tuple[BoolArray, BoolArray, BoolArray, FloatArray, float, float]:
    """The consistency gate of the batched poses and the corner noise's data (eq. 20d).

    A pose passes when consistent, its chi-square within ``chi_max`` and its largest
    position sigma within the bound: the largest eigenvalue is at most the trace (a
    covariance: positive definite), so a trace inside the bound (less a margin for
    rounding) decides without the eigenvalues; the others are ``unsure`` (the caller's
    eigenvalues decide).

    Args:
        consistent: (B,) the fit's consistency (:class:`~calib_ros.tracking.batch_pose.BatchPoses`).
        chi_square: (B,) its chi-square.
        dof: (B,) its degrees of freedom.
        cov: (B, 6, 6) its covariance (left camera frame; NaN where inconsistent).
        t: (B, 3) its translations (left camera frame, m).
        rms_px: (B,) its RMS reprojection error (px).
        inliers: (P,) its inlier observations.
        body: (P,) each observation's body.
        n_left: observations of the left camera (the first ones).
        chi_max: (B,) chi-square limit per body (inf: none).
        max_var: the largest position variance allowed (m^2).
        focal_px: the left camera's focal length (px).
        corners: (B,) bodies observed by their corners.
        s2: (B,) the noise variance each body was fitted with (px^2).

    Returns:
        ``(ok, single_camera, unsure, rms_m, dof, rss)``: passed, inliers in one camera
        only, the trace not deciding, the RMS residual at the body's depth (rms_px z / f,
        m); the degrees of freedom and residual sum of squares (px^2) of the consistent
        corner bodies (the corner noise estimate's data).
    """
    B = chi_square.shape[0]
    seen = np.zeros((B, 2), np.bool_)
    for i in range(body.shape[0]):
        if inliers[i]:
            seen[body[i], 1 if i >= n_left else 0] = True
    ok = np.empty(B, np.bool_)
    single = np.empty(B, np.bool_)
    unsure = np.zeros(B, np.bool_)
    rms_m = np.empty(B)
    n_dof = 0
    rss = 0.0
    for b in range(B):
        ok[b] = consistent[b] and chi_square[b] <= chi_max[b]
        trace = cov[b, 0, 0] + cov[b, 1, 1] + cov[b, 2, 2]
        unsure[b] = ok[b] and not trace <= (1.0 - 1e-9) * max_var
        single[b] = not (seen[b, 0] and seen[b, 1])
        rms_m[b] = rms_px[b] * t[b, 2] / focal_px
        if consistent[b] and corners[b] and dof[b] > 0:
            n_dof += dof[b]
            rss += chi_square[b] * s2[b]  # (chi2 = rss / s2)
    return ok, single, unsure, rms_m, float(n_dof), rss


__all__ = ["BatchedFiducials", "FramePoints", "PixelNoise", "forgetting_mean", "forgotten_weight",
           "per_pattern"]
