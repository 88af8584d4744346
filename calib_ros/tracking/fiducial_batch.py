"""The tracker's batched fiducial path: every fiducial body of a frame posed at once.

:class:`BatchedFiducials` is the part of :class:`~calib_ros.tracking.tracker.Tracker`
(its base class) that gathers each fiducial body's image points in both cameras (corners
by default, :attr:`TrackerOptions.fiducial_observations`), starts each body from its pose
of the frame before extrapolated at constant velocity (or, seen anew, the batched Kabsch
fit of its triangulated points: the only case that triangulates), runs the
batched reprojection fit (:mod:`calib_ros.tracking.batch_pose`, METHODS.md section 7,
eq. 20 with the corner inset, eq. 20b), estimates the corner noise online and gates the
results.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from calib_ros.core.camera import CameraModel
from calib_ros.core.rotation import matrix_to_rotvec, rotvec_to_matrix
from calib_ros.core.targets import aruco_dictionary
from calib_ros.tracking.batch_pose import BatchPoses, BatchReprojection, kabsch_batch
from calib_ros.tracking.bodies import Body
from calib_ros.tracking.frames import TRACKED, BodyResult, TrackerOptions
from calib_ros.tracking.markers import CHI2_1_MEDIAN, FiducialDetections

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


def _median(v: FloatArray) -> float:
    """np.median of a non-empty 1-D array, the same value (NaN if any is NaN)."""
    # (np.median's generality costs ten times the sort on a frame's few points)
    s = np.sort(v).tolist()
    n = len(s)
    if s[-1] != s[-1]:  # NaN sorts last
        return float("nan")
    return s[n // 2] if n % 2 else (s[n // 2 - 1] + s[n // 2]) / 2.0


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
    w = min(weight, max(_NOISE_MEMORY - dof, 0.0))
    return (w * mean + total) / (w + dof), w + dof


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
        v = sse[np.isfinite(sse)]  # (a degenerate point's NaN says nothing)
        frame = float(np.sort(v)[len(v) // 2]) / CHI2_1_MEDIAN if len(v) else self.s2
        # in the frame's order, not sorted: the ring buffer overwrites the oldest values
        # first, so a sorted frame would leave its largest ones in the pool (and a frame
        # of more than the pool its largest ``_NOISE_MEMORY``): the median biased up
        s = v[v <= self._k2 * max(self.s2, frame)]
        cap = len(self._pool)
        if len(s) >= cap:
            self._pool[:] = s[-cap:]
        elif len(s):
            at = (self._n + np.arange(len(s))) % cap
            self._pool[at] = s
        self._n += len(s)
        kept = self._pool[: min(self._n, cap)]
        if len(kept) < _NOISE_PRIOR:
            kept = np.concatenate([kept, np.full(int(_NOISE_PRIOR) - len(kept),
                                                 self._initial)])
        s2 = _median(kept) / CHI2_1_MEDIAN
        self.s2 = min(max(s2, _S2_BOUNDS[0]), _S2_BOUNDS[1])  # (NaN passes, as np.clip)
        return self.s2


def _corner_centre_rows(n: FloatArray, A: FloatArray, M: int
                        ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """The corners and centres of :meth:`BatchedFiducials._undistorted`'s rows (views).

    Returns:
        (M, 4, 2) corners, (M, 4, 2, 2) their lens Jacobians, (M, 2) centres, (M, 2, 2)
        theirs.
    """
    return (n[:4 * M].reshape(M, 4, 2), A[:4 * M].reshape(M, 4, 2, 2), n[4 * M:],
            A[4 * M:])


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
    _last_pose: list[tuple[int, FloatArray, FloatArray] | None]
    _prev_pose: list[tuple[int, FloatArray, FloatArray] | None]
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
        self._prev_pose = [None] * len(self.bodies)

    def _fit_batch(self, fid: dict[str, tuple[FiducialDetections, FiducialDetections]],
                   centers: dict[tuple[str, int], FloatArray],
                   und: dict[tuple[str, int], tuple[FloatArray, FloatArray]],
                   kabsch: _KabschStarts | None,
                   pred: tuple[FloatArray, FloatArray, BoolArray]) -> dict[int, BodyResult]:
        """The reprojection ML pose of every fiducial body, all at once.

        Eq. 20 with the corner inset of :mod:`calib_ros.tracking.batch_pose`: each body is
        started from its pose of a moment ago extrapolated to this frame, else from the
        batched Kabsch fit of its triangulated points (3 or more). Only consistent poses
        are returned (the inlier set stable, the chi-square plausible, the position
        determined); the other bodies go through the robust per-body path.

        Args:
            fid: per dictionary, the (left, right) fiducial detections.
            centers: per (dictionary, side 0/1), the marker centres of those detections (px).
            und: per (dictionary, side), their corners and centres undistorted
                (:meth:`_undistorted`).
            kabsch: the bodies that get a Kabsch start and the frame's triangulated points
                on demand (:meth:`_batch_starts`); None when no body can have one.
            pred: the predicted starts (:meth:`_predicted_starts`).

        Returns:
            Body index -> tracked BodyResult (world frame), for the consistent bodies only.
        """
        o = self.options
        nb = len(self.bodies)
        R0, t0, has_start = self._batch_starts(kabsch, pred)
        if not has_start.any():
            return {}
        models, uvs, inward, sides, owners, pids, ns, As = self._batch_observations(
            fid, centers, has_start, und)
        if not owners:
            return {}
        obs_owner = np.concatenate(owners)
        n_obs = np.bincount(obs_owner, minlength=nb)
        ks = np.flatnonzero(has_start & (n_obs >= 4))
        if not len(ks):
            return {}
        slot = np.full(nb, -1, np.int64)
        slot[ks] = np.arange(len(ks))
        obs_body = slot[obs_owner]
        right = np.concatenate(sides)
        model_p, uv_p = np.concatenate(models), np.concatenate(uvs)
        inward_p, out_pid = np.concatenate(inward), np.concatenate(pids)
        n_p, A_p = np.concatenate(ns), np.concatenate(As)
        n_left = int(np.count_nonzero(right == 0))
        # left rows, then right; every observation's body fitted and the blocks already in
        # that order (one dictionary): the arrays as they are (the same rows)
        if not (obs_body.min() >= 0 and right[:n_left].max(initial=0) == 0):
            order = np.flatnonzero(obs_body >= 0)
            order = order[np.argsort(right[order], kind="stable")]
            obs_body, model_p, uv_p = obs_body[order], model_p[order], uv_p[order]
            n_p, A_p = n_p[order], A_p[order]
            inward_p, out_pid = inward_p[order], out_pid[order]
            n_left = int(np.count_nonzero(right[order] == 0))
        s2 = self._corner_s2 if self._obs_corners.any() else self._sigma2
        s2_b = np.where(self._obs_corners[ks], s2, self._sigma2) + self._bias2[ks]
        assert self._batch is not None
        fit = self._batch.fit(model_p, uv_p, inward_p, obs_body, n_left, R0[ks], t0[ks],
                              s2=s2_b, r2_unit=self._r2_unit, undistorted=(n_p, A_p))
        t_gate = self.clock()
        self._update_corner_noise(fit, s2_b, self._obs_corners[ks])
        seen_left = np.bincount(obs_body[:n_left][fit.inliers[:n_left]], minlength=len(ks))
        seen_right = np.bincount(obs_body[n_left:][fit.inliers[n_left:]], minlength=len(ks))
        out: dict[int, BodyResult] = {}
        dof = fit.dof
        chi_max = np.array([self._chi2_max(int(d)) if d > 0 else np.inf for d in dof.tolist()])
        # the largest position sigma bounded (rotation-invariant: the left frame's will do):
        # the largest eigenvalue is at most the trace (a covariance: positive definite),
        # so a trace inside the bound (less a margin for rounding) decides without the
        # eigenvalues; the others are decided by them
        ok = fit.consistent & (fit.chi2 <= chi_max)
        pos = fit.covariance[:, :3, :3]
        sure = np.einsum("bii->b", pos) <= (1.0 - 1e-9) * o.max_position_sigma_m**2
        if (sure != fit.consistent).any():
            sig = np.sqrt(np.linalg.eigvalsh(np.where(fit.consistent[:, None, None], pos,
                                                      1.0))[:, 2])
            ok &= np.isfinite(sig) & (sig <= o.max_position_sigma_m)
        R_w, t_w, cov = fit.R, fit.t, fit.covariance
        if o.world is not None:
            Bw = np.zeros((6, 6))
            Bw[:3, :3] = Bw[3:, 3:] = self._R_wl
            R_w, t_w, cov = self._R_wl @ R_w, t_w @ self._R_wl.T + self._t_wl, Bw @ cov @ Bw.T
        # RMS of the fit's residuals in metres: the reprojection RMS at the body's depth
        rms = fit.rms_px * fit.t[:, 2] / self._focal_px
        bad = np.flatnonzero(~fit.inliers)
        rejected_of: dict[int, set[int]] = {}  # fitted body -> its rejected point ids
        for j, p in zip(obs_body[bad].tolist(), out_pid[bad].tolist(), strict=True):
            rejected_of.setdefault(j, set()).add(p)
        # (Python lists of the per-body values: one conversion each, not one per body)
        n_in, rms_l, chi2_l = fit.n_obs.tolist(), rms.tolist(), fit.chi2.tolist()
        both = (seen_left.astype(bool) & seen_right.astype(bool)).tolist()
        ks_l = ks.tolist()
        for j in np.flatnonzero(ok).tolist():
            k = ks_l[j]
            rejected = tuple(sorted(rejected_of.get(j, ())))
            out[k] = BodyResult(self.bodies[k].name, TRACKED, "", R_w[j], t_w[j], cov[j],
                                n_in[j], rejected, rms_l[j], chi2_l[j],
                                single_camera=not both[j])
        self._gate_s = self.clock() - t_gate
        return out

    def _undistorted(self, fid: dict[str, tuple[FiducialDetections, FiducialDetections]],
                     centers: dict[tuple[str, int], FloatArray]
                     ) -> dict[tuple[str, int], tuple[FloatArray, FloatArray]]:
        """Every fiducial point of the frame undistorted once (both uses read it).

        The epipolar screen (marker centres or corners matched in both cameras) and the
        batched fit (every corner or centre of a started body) take their rows from it.

        Args:
            fid: per dictionary, the (left, right) fiducial detections.
            centers: per (dictionary, side 0/1), the marker centres of those detections (px).

        Returns:
            Per (dictionary, side), :meth:`BatchReprojection.observations` of the 4M
            corners (marker i's corner j at row 4 i + j) then the M centres.
        """
        assert self._batch is not None
        keys = [(d, side) for side in (0, 1) for d in fid]  # left blocks, then right
        blocks = [(fid[d][side].corners.reshape(-1, 2), centers[(d, side)]) for d, side in keys]
        sizes = [len(c) + len(m) for c, m in blocks]
        n_left = sum(sizes[:len(fid)])
        n, A = self._batch.observations(np.concatenate([x for b in blocks for x in b]), n_left)
        out = {}
        first = 0
        for key, size in zip(keys, sizes, strict=True):
            out[key] = (n[first:first + size], A[first:first + size])
            first += size
        return out

    def _keep_pose(self, k: int, stamp_ns: int, R: FloatArray, t: FloatArray) -> None:
        """Keep body ``k``'s tracked pose (left camera frame) as a start for later frames.

        The previous one is kept too: the next start extrapolates both (constant velocity).

        Args:
            k: body index.
            stamp_ns: the frame's stamp (ns).
            R: (3, 3) rotation, x_left = R x_body + t.
            t: (3,) translation (m).
        """
        self._prev_pose[k] = self._last_pose[k]
        self._last_pose[k] = (stamp_ns, R, t)

    def _predicted_starts(self, stamp_ns: int) -> tuple[FloatArray, FloatArray, BoolArray]:
        """Each fiducial body's pose at ``stamp_ns`` from its last two (left camera frame).

        Constant velocity (rotation rate and velocity) from the two latest poses when both
        are recent (``_RESTART_NS``), else the latest pose; none when that is older.

        Args:
            stamp_ns: the frame's stamp (ns).

        Returns:
            ``(R, t, has)``: (B, 3, 3), (B, 3) and which bodies have a prediction.
        """
        nb = len(self.bodies)
        R = np.zeros((nb, 3, 3))
        t = np.zeros((nb, 3))
        has = np.zeros(nb, bool)
        moving: list[tuple[int, float, FloatArray, FloatArray]] = []  # k, ratio, R, t before
        for k, last in enumerate(self._last_pose):
            if last is None or not self._is_fiducial[k] or \
                    not 0 <= stamp_ns - last[0] <= _RESTART_NS:
                continue
            R[k], t[k] = last[1], last[2]
            has[k] = True
            prev = self._prev_pose[k]
            if prev is not None and 0 < last[0] - prev[0] <= _RESTART_NS:
                r = (stamp_ns - last[0]) / (last[0] - prev[0])
                if r <= _MAX_EXTRAPOLATION:
                    moving.append((k, r, prev[1], prev[2]))
        if moving:
            ks = np.array([m[0] for m in moving])
            ratio = np.array([m[1] for m in moving])
            R_prev = np.array([m[2] for m in moving])
            t_prev = np.array([m[3] for m in moving])
            # R_last = exp(phi) R_prev: phi scaled by the time ratio beyond R_last
            phi = matrix_to_rotvec(R[ks] @ R_prev.transpose(0, 2, 1))
            R[ks] = rotvec_to_matrix(phi * ratio[:, None]) @ R[ks]
            t[ks] = t[ks] + (t[ks] - t_prev) * ratio[:, None]
        return R, t, has

    def _kabsch_bodies(self, has: BoolArray, body_of: IntArray) -> BoolArray | None:
        """The fiducial bodies without a predicted start that have 3 points in both cameras.

        The one decision of a Kabsch start (:meth:`_batch_starts` triangulates for them).

        Args:
            has: (B,) which bodies have a predicted start (:meth:`_predicted_starts`).
            body_of: (K,) body index of each matched point (-1: unlabelled).

        Returns:
            (B,) those bodies, or None when there are none (nothing to triangulate).
        """
        need = self._is_fiducial[:-1] & ~has
        if not need.any():
            return None
        need &= np.bincount(body_of[body_of >= 0], minlength=len(self.bodies)) >= 3
        return need if need.any() else None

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
        R0, t0, has_start = (a.copy() for a in pred)
        if kabsch is None:
            return R0, t0, has_start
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

    def _batch_observations(
            self, fid: dict[str, tuple[FiducialDetections, FiducialDetections]],
            centers: dict[tuple[str, int], FloatArray], has_start: BoolArray,
            und: dict[tuple[str, int], tuple[FloatArray, FloatArray]]
    ) -> tuple[list[FloatArray], list[FloatArray], list[FloatArray], list[IntArray],
               list[IntArray], list[IntArray], list[FloatArray], list[FloatArray]]:
        """Every image point, in either camera, of the bodies that have a start.

        Args:
            fid: per dictionary, the (left, right) fiducial detections.
            centers: per (dictionary, side 0/1), the marker centres of those detections (px).
            has_start: (B,) which bodies have a start pose.
            und: per (dictionary, side), the detections' points undistorted once for the
                frame (:meth:`_undistorted`).

        Returns:
            ``(models, uvs, inward, sides, owners, pids, ns, As)``, lists of blocks: model
            points (body frame, m), pixels, unit inward directions of corners (zero for
            centres), camera (0 left, 1 right), owning body and point id of each
            observation, and its undistorted point and lens Jacobian.
        """
        models: list[FloatArray] = []
        ns: list[FloatArray] = []
        As: list[FloatArray] = []
        uvs: list[FloatArray] = []
        inward: list[FloatArray] = []
        sides: list[IntArray] = []
        owners: list[IntArray] = []
        pids: list[IntArray] = []
        started = np.append(has_start, False)  # owner -1 (no body) picks the False
        for d, dets in fid.items():
            owner, corner_tab, centre_tab = self._fid_tab[d]
            for side, det in enumerate(dets):
                if not len(det):
                    continue
                own = owner[det.ids]
                sel = started[own]
                every = bool(sel.all())  # (then the arrays as they are: the same rows)
                if not every and not sel.any():
                    continue
                if not every:
                    own = own[sel]
                ids = det.ids if every else det.ids[sel]
                centres = centers[(d, side)] if every else centers[(d, side)][sel]
                corners = det.corners if every else det.corners[sel]
                n_c, A_c, n_m, A_m = _corner_centre_rows(*und[(d, side)], len(det))
                if not every:
                    n_c, A_c, n_m, A_m = n_c[sel], A_c[sel], n_m[sel], A_m[sel]
                use_c = self._obs_corners[own]
                all_c = bool(use_c.all())
                if all_c or use_c.any():
                    c = corners if all_c else corners[use_c]  # (m, 4, 2)
                    ns.append((n_c if all_c else n_c[use_c]).reshape(-1, 2))
                    As.append((A_c if all_c else A_c[use_c]).reshape(-1, 2, 2))
                    idc = ids if all_c else ids[use_c]
                    dirs = (centres if all_c else centres[use_c])[:, None, :] - c
                    # np.linalg.norm's own arithmetic, without its dispatch
                    dirs /= np.maximum(np.sqrt(np.add.reduce(dirs * dirs, axis=2,
                                                             keepdims=True)), 1e-9)
                    models.append(corner_tab[idc].reshape(-1, 3))
                    uvs.append(c.reshape(-1, 2))
                    inward.append(dirs.reshape(-1, 2))
                    owners.append(np.repeat(own if all_c else own[use_c], 4))
                    pids.append((4 * idc[:, None] + _ARANGE4).reshape(-1))
                    sides.append(np.full(4 * len(idc), side))
                if not all_c:
                    ns.append(n_m[~use_c])
                    As.append(A_m[~use_c])
                    models.append(centre_tab[ids[~use_c]])
                    uvs.append(centres[~use_c])
                    inward.append(np.zeros((int((~use_c).sum()), 2)))
                    owners.append(own[~use_c])
                    pids.append(ids[~use_c])
                    sides.append(np.full(int((~use_c).sum()), side))
        return models, uvs, inward, sides, owners, pids, ns, As

    def _update_corner_noise(self, fit: BatchPoses, s2: FloatArray, corners: BoolArray
                             ) -> None:
        """Update the online estimate of the corner noise sigma_c from the batched fits.

        rss / dof over the frame's consistent corner bodies, a running mean over about
        ``_NOISE_MEMORY`` degrees of freedom: the corners' noise model s^2 = sigma_c^2
        (METHODS.md eq. 20d). The initial value (``_corner_prior``) stands in
        for missing data until ``_NOISE_PRIOR`` degrees of freedom are pooled, then counts
        no more. No-op when ``TrackerOptions.sigma_px`` fixes the noise.

        Args:
            fit: the frame's batched fit (one row per fitted body).
            s2: (J,) noise variance each body was fitted with (px^2).
            corners: (J,) which bodies are observed by their corners.
        """
        if self.options.sigma_px is not None:
            return
        use = fit.consistent & corners & (fit.dof > 0)
        if not use.any():
            return
        dof = float(fit.dof[use].sum())
        s2_hat = float(np.sum(fit.chi2[use] * s2[use]) / dof)  # chi2 = rss / s2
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


__all__ = ["BatchedFiducials", "PixelNoise", "forgetting_mean"]
