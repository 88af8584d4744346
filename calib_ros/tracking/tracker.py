"""The ROS-free tracking pipeline: stereo images to body poses, covariances and kinematics.

One :class:`Tracker` per stereo rig; :meth:`Tracker.process` takes one synchronized
pair and returns a :class:`FrameResult`. The tracker node and ``calib-ros track`` both
call it, so live and offline results are the same. Per frame (METHODS.md section 7):

1. detection: fiducials of every dictionary in use (``core.markers.detect_fiducials``),
   dots of every polarity in use (``detect_dots``), in both images;
2. matching: fiducials by id (a marker seen in one camera only is counted and named
   in the body's reason); dots by the epipolar constraint (every candidate pair);
3. triangulation: all points at once (``core.triangulate.stereo_triangulator``: eq. 3 then
   the ML refinement, per-point covariance from the pixel noise); points whose
   reprojection error exceeds k sigma are rejected; dot candidates are then labelled to
   bodies by their inter-marker distances (``core.markers.label_dots``). Done when a pose
   needs the points (dot bodies, a fiducial body seen anew, the per-body path), else
   when :attr:`FrameResult.points` is first read: on pinhole rigs the noise estimate and
   the point screen come from the first-order epipolar errors (METHODS.md eq. 3b);
4. fitting: fiducial bodies (``pose_fit='reprojection'``, the default) all at once by
   the batched ML pose on every image point of either camera, corners with their inset
   (:mod:`calib_ros.tracking.fiducial_batch`, :mod:`calib_ros.tracking.batch_pose`,
   METHODS.md eq. 20); a body that path leaves in doubt (too few points, outliers it
   cannot isolate, an implausible chi-square), and dot bodies, go through the per-body
   path: the ML rigid fit with outlier rejection (``tracking.rigid.fit_rigid_robust``)
   and its 6x6 covariance, then for fiducials the per-body reprojection fit
   (``tracking.reprojection``); then a consistency gate (the fit's chi-square must be
   plausible and the position sigma bounded): an inconsistent or undetermined pose is
   reported as *lost* with the reason, never published with a small covariance;
5. kinematics: per body a ``tracking.kinematics.KinematicsEstimator`` (causal or
   centered), the bodies with the same window stamps fitted together
   (:mod:`calib_ros.tracking.stage`). A lost body gets no kinematics (never
   extrapolated); it is reacquired as soon as it is seen again.

Pixel noise: ``TrackerOptions.sigma_px`` fixes it; by default (None) it is estimated
online from the triangulation residuals. With two cameras the ML point leaves one degree of
freedom per point (the distance to the epipolar line): 2 rms^2 / sigma^2 ~ chi2(1), so
sigma^2 ~ median(2 rms^2) / 0.455 over the last 400 points, ghost pairs trimmed (METHODS.md
eq. 3c; 2 rms^2 from eq. 3b on pinhole rigs, without triangulating). The point covariances (and so
the pose covariances) use the current estimate. The batched fit's corner noise has its
own online estimate, from its residuals (``BatchedFiducials._update_corner_noise``).

The data classes live in :mod:`calib_ros.tracking.frames`, the file loaders in
:mod:`calib_ros.tracking.loaders` (both re-exported here); the batched fiducial path in
:mod:`calib_ros.tracking.fiducial_batch`, the per-body path in
:mod:`calib_ros.tracking.per_body` (the tracker's base classes).

Frames: points and poses are in the world frame: the left optical frame, or a world
frame given by its pose in the left camera (:class:`WorldFrame`, e.g. the trihedral
vertex found by calibration). Every result states its ``frame_id``.
"""

from __future__ import annotations

import operator
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import NDArray

from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import InputError
from calib_ros.core.triangulate import stereo_triangulator
from calib_ros.tracking.batch_pose import BatchReprojection
from calib_ros.tracking.bodies import (
    Body,
    check_bodies,
    dot_distance_separation,
    marker_corners,
)
from calib_ros.tracking.fiducial_batch import (
    BatchedFiducials,
    FramePoints,
    PixelNoise,
    per_pattern,
)
from calib_ros.tracking.frames import (
    DEFAULT_FRAME_ID,
    FIDUCIAL_OBSERVATIONS,
    LOST,
    POSE_FITS,
    TRACKED,
    BodyResult,
    Cloud,
    FrameCounters,
    FrameResult,
    Lazy,
    StageTimings,
    TrackerOptions,
    WorldFrame,
    left_to_world,
)
from calib_ros.tracking.loaders import load_bodies, load_stereo_calibration, load_world_frame
from calib_ros.tracking.markers import (
    DotDetections,
    EpipolarMatcher,
    FiducialDetections,
    _gray,
    detect_dots,
    detect_fiducials,
    label_dots,
)
from calib_ros.tracking.per_body import _CORNER_BIAS_PX, PerBodyFits
from calib_ros.tracking.reprojection import StereoReprojection
from calib_ros.tracking.stage import KinematicsStage

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


@njit("Tuple((float64[:, ::1], float64[:, ::1], float64[:, ::1], float64[:, :, ::1]))("
      "float64[:, ::1], float64[:, ::1], float64[:, :, ::1], int64[::1], int64[::1], int64, "
      "int64)", cache=True, nogil=True, error_model="numpy")
def _gather_kernel(uv: FloatArray, n: FloatArray, A: FloatArray, rows_left: IntArray,
                   rows_right: IntArray, first_left: int, first_right: int
                   ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """The matched points' rows of a frame's :class:`FramePoints` (``Tracker._match_fiducials``).

    Args:
        uv: (P, 2) the frame's pixels.
        n: (P, 2) their undistorted normalized points.
        A: (P, 2, 2) their lens Jacobians.
        rows_left: (N,) the matched points' rows in the left block.
        rows_right: (N,) in the right block.
        first_left: the left block's first row.
        first_right: the right block's.

    Returns:
        ``(uv_l, uv_r, n, A)``: (N, 2) left and right pixels, (2N, 2) n and (2N, 2, 2) A
        of the left rows then the right ones.

    Hand-written loops: numpy's per-call cost on a frame's few rows exceeds the copying.
    """
    N = len(rows_left)
    uv_l = np.empty((N, 2))
    uv_r = np.empty((N, 2))
    n_out = np.empty((2 * N, 2))
    A_out = np.empty((2 * N, 2, 2))
    for i in range(N):
        rl, rr = rows_left[i] + first_left, rows_right[i] + first_right
        uv_l[i] = uv[rl]
        uv_r[i] = uv[rr]
        n_out[i] = n[rl]
        n_out[N + i] = n[rr]
        A_out[i] = A[rl]
        A_out[N + i] = A[rr]
    return uv_l, uv_r, n_out, A_out


@njit("int64(float64[::1], int64[::1], float64[::1], float64, float64, boolean[::1])",
      cache=True, nogil=True, error_model="numpy")
def _screen_kernel(sse: FloatArray, body_of: IntArray, b2: FloatArray, sigma2: float,
                   k2: float, ok: BoolArray) -> int:
    """The point screen (METHODS.md eq. 3d): the points with 2 rms^2 <= k^2 (sigma^2 + b^2).

    Args:
        sse: (N,) the points' errors 2 rms^2 (px^2; NaN: rejected).
        body_of: (N,) their body indices (-1: a dot candidate, the last floor).
        b2: (B + 1,) the floors b^2 per body, the dot candidates' last (px^2).
        sigma2: the pixel noise variance (px^2).
        k2: k_sigma^2.
        ok: (N,) out: the points kept.

    Returns:
        The number rejected.

    Hand-written loops: numpy's per-call cost on a frame's few points exceeds the
    arithmetic (and the out array: a returned one costs more to hand back than the loop).
    """
    last = len(b2) - 1
    rejected = 0
    for i in range(len(sse)):
        k = body_of[i]
        ok[i] = sse[i] <= k2 * (sigma2 + b2[k if k >= 0 else last])
        rejected += not ok[i]
    return rejected


class _CloudTally:
    """What a frame's triangulation counted (set when the lazy cloud is computed)."""

    __slots__ = ("rejected", "unlabelled")

    def __init__(self) -> None:
        self.rejected = 0
        self.unlabelled = 0


@dataclass(frozen=True, slots=True, eq=False)
class _Matches:
    """One dictionary's markers matched by id between the images (``Tracker._match_ids``).

    The same for every frame with the same marker ids in each image (kept per pattern).

    Attributes:
        rows_left: (N,) rows of the matched points in the left image's block of corners
            then centres (corner j of marker i at 4 i + j, its centre at 4 M + i).
        rows_right: (N,) the same in the right image's block.
        body: (N,) body index of each point.
        pid: (N,) model point id (4 id + j for a corner, the marker id for a centre).
        only_left: markers of a body seen in the left image only.
        only_right: in the right image only.
        unknown: markers of no body.
        one_camera: (body index, "id (side)") of each marker seen in one image only.
    """

    rows_left: IntArray
    rows_right: IntArray
    body: IntArray
    pid: IntArray
    only_left: int
    only_right: int
    unknown: int
    one_camera: tuple[tuple[int, str], ...]


class _Points:
    """Per-frame accumulator of matched 2-D points before triangulation."""

    def __init__(self) -> None:
        self.uv_l: list[FloatArray] = []
        self.uv_r: list[FloatArray] = []
        self.body: list[IntArray] = []
        self.pid: list[IntArray] = []
        self.dot_l: list[IntArray] = []  # dot candidates: global left/right dot keys
        self.dot_r: list[IntArray] = []
        # undistorted points and lens Jacobians of each block (left rows, then right), if
        # known
        self.und: list[tuple[FloatArray, FloatArray] | None] = []

    def add(self, uv_l: FloatArray, uv_r: FloatArray, body: IntArray, pid: IntArray,
            dot_l: IntArray | None = None, dot_r: IntArray | None = None,
            und: tuple[FloatArray, FloatArray] | None = None) -> None:
        """Append N matched points.

        Args:
            uv_l: (N, 2) left pixels.
            uv_r: (N, 2) right pixels.
            body: (N,) body index of each point (-1: a dot candidate).
            pid: (N,) model point id within the body (-1: unlabelled).
            dot_l: (N,) left dot keys of dot candidates (default: -1, none).
            dot_r: (N,) right dot keys of dot candidates (default: -1, none).
            und: the points undistorted, (2N, 2) n and (2N, 2, 2) A of the left rows
                then the right ones (``BatchReprojection.observations``), or None.
        """
        n = len(uv_l)
        # (np.asarray(...).reshape: np.reshape's wrapper costs as much again)
        self.uv_l.append(np.asarray(uv_l).reshape(-1, 2))
        self.uv_r.append(np.asarray(uv_r).reshape(-1, 2))
        self.body.append(np.asarray(body, np.int64).reshape(n))
        self.pid.append(np.asarray(pid, np.int64).reshape(n))
        self.dot_l.append(np.full(n, -1, np.int64) if dot_l is None else dot_l)
        self.dot_r.append(np.full(n, -1, np.int64) if dot_r is None else dot_r)
        self.und.append(und)

    def undistorted(self) -> tuple[FloatArray, FloatArray] | None:
        """The stacked points undistorted, left rows then right, or None.

        ``BatchReprojection.observations`` of them; None unless every block came with them.
        """
        if not self.und or any(u is None for u in self.und):
            return None
        blocks = [(u, len(uv)) for u, uv in zip(self.und, self.uv_l, strict=True)
                  if u is not None]
        if len(blocks) == 1:  # (one block: its arrays themselves)
            return blocks[0][0]
        return (np.concatenate([u[0][:N] for u, N in blocks] + [u[0][N:] for u, N in blocks]),
                np.concatenate([u[1][:N] for u, N in blocks] + [u[1][N:] for u, N in blocks]))

    def stacked(self) -> tuple[FloatArray, FloatArray, IntArray, IntArray, IntArray, IntArray]:
        """All points added so far, concatenated.

        Returns:
            ``(uv_l, uv_r, body, pid, dot_l, dot_r)``: (N, 2) left and right pixels, (N,)
            body index (-1: dot candidate), point id (-1: unlabelled) and the left and
            right dot keys (-1: not a dot candidate).
        """
        if not self.uv_l:
            z = np.zeros(0, np.int64)
            return np.zeros((0, 2)), np.zeros((0, 2)), z, z, z, z
        if len(self.uv_l) == 1:  # one block (one dictionary, no dots): the arrays themselves
            return (self.uv_l[0], self.uv_r[0], self.body[0], self.pid[0], self.dot_l[0],
                    self.dot_r[0])
        return (np.concatenate(self.uv_l), np.concatenate(self.uv_r), np.concatenate(self.body),
                np.concatenate(self.pid), np.concatenate(self.dot_l), np.concatenate(self.dot_r))


class Tracker(BatchedFiducials, PerBodyFits):
    """Stereo rigid-body tracker (see the module docstring).

    Args:
        left: left camera model (raw, distorted images).
        right: right camera model (raw, distorted images).
        R: (3, 3) stereo rotation, x_right = R x_left + T.
        T: (3,) stereo translation (m).
        bodies: the bodies to track (unique names and fiducial ids).
        options: :class:`TrackerOptions`.

    Raises:
        InputError: invalid bodies or options (e.g. a dot body whose inter-marker distances
            are too alike to be labelled).
    """

    def __init__(self, left: CameraModel, right: CameraModel, R: FloatArray, T: FloatArray,
                 bodies: Sequence[Body], *, options: TrackerOptions | None = None) -> None:
        self.options = options or TrackerOptions()
        self.left, self.right = left, right
        self.R = np.asarray(R, float).reshape(3, 3)
        self.T = np.asarray(T, float).reshape(3)
        if left.image_size != right.image_size:
            raise InputError(f"left and right calibrations are for different image sizes "
                             f"{left.image_size} and {right.image_size}")
        self.bodies = tuple(bodies)
        check_bodies(self.bodies)
        o = self.options
        for b in self.bodies:
            if b.kind == "dots":
                sep = dot_distance_separation(b)
                if sep < 2 * o.dot_distance_tol_m:
                    raise InputError(
                        f"body {b.name!r}: two of its inter-marker distances differ by only "
                        f"{sep * 1e3:.1f} mm (< 2 x dot_distance_tol_m = "
                        f"{2e3 * o.dot_distance_tol_m:.1f} mm): its dots cannot be told apart; "
                        "move a dot so that all distances differ")
        self._dictionaries = sorted({b.dictionary for b in self.bodies if b.kind == "aruco"})
        self._polarities = sorted({b.polarity for b in self.bodies if b.kind == "dots"})
        self._dot_bodies = [k for k, b in enumerate(self.bodies) if b.kind == "dots"]
        # fiducial id -> (body index, model row(s)) per dictionary
        self._fid_owner: dict[tuple[str, int], int] = {}
        for k, b in enumerate(self.bodies):
            for mid in b.marker_ids:
                self._fid_owner[(b.dictionary, mid)] = k
        self._row_of = [{int(p): i for i, p in enumerate(b.point_ids)} for b in self.bodies]
        self._matches: dict[tuple[str, bytes, bytes], _Matches] = {}  # (_match_fiducials)
        # The rig's constant matrices once, not per frame (triangulate_stereo's bits).
        self._triangulator = stereo_triangulator(left, right, self.R, self.T)
        baseline = float(np.linalg.norm(self.T))
        self._matcher = EpipolarMatcher(
            left, right, self.R, self.T, tol_px=o.epipolar_tol_px,
            max_disparity_px=1.5 * left.fx * baseline / o.min_depth_m) \
            if self._dot_bodies else None
        self._R_wl, self._t_wl = left_to_world(o.world)
        self._corner_model = [{m.marker_id: marker_corners(b.marker_size_m) @ m.R_body_marker.T
                               + m.position - b.origin_offset_m for m in b.markers}
                              for b in self.bodies]
        self._reprojection = StereoReprojection(left, right, self.R, self.T) \
            if o.pose_fit == "reprojection" and any(b.kind == "aruco" for b in self.bodies) \
            else None
        # The batched fit projects with cv2.projectPoints (pinhole models only): fisheye rigs
        # take the per-body path, which projects through CameraModel.
        pinhole = not (left.is_fisheye or right.is_fisheye)
        self._batch = BatchReprojection(left, right, self.R, self.T) \
            if self._reprojection is not None and pinhole else None
        self._init_fiducial_tables()
        self._sigma2 = (o.sigma_px if o.sigma_px is not None else o.initial_sigma_px) ** 2
        self._reproj_pool = {}  # the per-body fits' residuals per body (PerBodyFits)
        self._tau_pool = {}  # their marker-level shared variance per body (eq. 20h)
        self._var_pool = {}  # their points' own pixel variances per body (eq. 20i)
        self._k2 = o.k_sigma**2
        self._noise = PixelNoise(self._sigma2, self._k2)
        # the point screen's floor b^2 per body (METHODS.md eq. 3d), indexed by a point's
        # body; the last entry, which body index -1 picks, the dot candidates' (unlabelled
        # when screened): a body's points are screened with its own floor, not the
        # largest (a corner body's 0.2 px would screen the 0.0025 px dots several times
        # looser), raised as its per-body fits raise it (eq. 20e: _pool_reprojection)
        self._screen_b2 = np.array([self._floor_px(b) ** 2 for b in self.bodies] + [
            max((self._floor_px(self.bodies[k]) ** 2 for k in self._dot_bodies), default=0.0)])
        # corner noise of the batched reprojection fit (its own online estimate)
        self._corner_s2 = self._corner_prior = self._sigma2 + _CORNER_BIAS_PX**2
        self._corner_mean = self._corner_weight = 0.0
        self._kin = KinematicsStage(len(self.bodies), o)
        self._chi2_limit: dict[int, float] = {}
        #: Clock of the stage timings (s): wall time by default; a bench on a shared
        #: machine may set ``time.thread_time`` (CPU time of the calling thread).
        self.clock: Callable[[], float] = time.perf_counter
        self._gate_s = 0.0

    # ------------------------------------------------------------------ public

    @property
    def frame_id(self) -> str:
        """World frame id of every result."""
        return self.options.frame_id

    @property
    def sigma_px(self) -> float:
        """The pixel noise currently used (px)."""
        return float(np.sqrt(self._sigma2))

    def reset(self) -> None:
        """Forget the pose histories (e.g. when a bag loops or time jumps back)."""
        self._kin.reset()
        self._forget_poses()

    def process(self, stamp_ns: int, left_gray: NDArray[np.generic],
                right_gray: NDArray[np.generic]) -> FrameResult:
        """Track the bodies in one synchronized stereo pair.

        Args:
            stamp_ns: the pair's stamp (left image header stamp, ns).
            left_gray: (H, W) left grey image (uint8; BGR and uint16 are converted).
            right_gray: (H, W) right grey image, the same size and formats.

        Returns:
            FrameResult; bodies that cannot be posed are ``lost`` with a reason.

        Raises:
            InputError: an image whose size differs from the calibration's.
            ImageFormatError: an image that is not (H, W) / (H, W, 3) uint8/uint16.
        """
        o = self.options
        clock = self.clock
        t0 = clock()
        gl, gr = _gray(left_gray), _gray(right_gray)
        for side, g, cam in (("left", gl, self.left), ("right", gr, self.right)):
            if (g.shape[1], g.shape[0]) != cam.image_size:
                raise InputError(
                    f"{side} image is {g.shape[1]}x{g.shape[0]} but the calibration is for "
                    f"{cam.image_size[0]}x{cam.image_size[1]}; use the calibration of this "
                    "camera at this resolution")
        fid = {d: (detect_fiducials(gl, d, refine_win_px=o.refine_win_px, camera=self.left),
                   detect_fiducials(gr, d, refine_win_px=o.refine_win_px, camera=self.right))
               for d in self._dictionaries}
        disc = o.dot_disc_offset
        dots = {p: (detect_dots(gl, polarity=p, min_area_px=o.dot_min_area_px,
                                max_area_px=o.dot_max_area_px,
                                camera=self.left if disc else None),
                    detect_dots(gr, polarity=p, min_area_px=o.dot_min_area_px,
                                max_area_px=o.dot_max_area_px,
                                camera=self.right if disc else None))
                for p in self._polarities}
        t1 = clock()
        acc = _Points()
        one_camera: dict[int, list[str]] = {}
        # every fiducial point, marker centres included, undistorted once (the epipolar
        # screen and the batched fit); else the marker centres once per frame, through
        # each camera's lens model
        und = self._undistorted(fid) if self._batch is not None else None
        if und is not None:
            centers = und.centers
        else:
            cams = (self.left, self.right)
            centers = {(d, side): det.centers_for(cams[side]) for d, dets in fid.items()
                       for side, det in enumerate(dets)}
        counts = self._match_fiducials(fid, centers, und, acc, one_camera)
        n_cand = self._match_dots(dots, acc)
        t2 = clock()
        stamp = int(stamp_ns)
        uv_l, uv_r, body_of, pid, dot_l, dot_r = acc.stacked()
        pred = self._predicted_starts(stamp) if self._batch is not None else None
        # The points are triangulated now where a pose needs them (dot bodies, a Kabsch
        # start), else when first read (FrameResult.cloud) or a body needs the per-body path.
        sse = self._screen(uv_l, uv_r, acc.undistorted())
        s2 = self._sigma2
        tally = _CloudTally()
        cloud = Lazy(lambda: self._points(uv_l, uv_r, body_of, pid, dot_l, dot_r, sse, s2,
                                          tally))
        n_rejected = 0 if sse is None else \
            _screen_kernel(sse, body_of, self._screen_b2, s2, self._k2, np.empty(len(sse), bool))
        # (a body without a predicted start and without 3 matched points, e.g. out of
        # view, gets no Kabsch start from the cloud either: nothing to triangulate for it)
        kabsch = None if pred is None else self._kabsch_bodies(pred[2], body_of)
        if pred is None or self._dot_bodies or kabsch is not None:
            cloud.get()
            n_rejected = tally.rejected
        t3 = clock()
        unlabelled = tally.unlabelled if self._dot_bodies else 0
        t3b = clock()
        fits: list[tuple[int, BodyResult]] = []
        self._gate_s = 0.0
        fast = {} if pred is None or und is None else self._fit_batch(
            fid, und, None if kabsch is None else
            (kabsch, lambda: operator.itemgetter(0, 2, 3)(cloud.get())), pred)
        for k, b in enumerate(self.bodies):
            r_fast = fast.get(k)
            if r_fast is not None:  # the batched ML pose: consistent, nothing to reject
                self._remember(k, stamp, r_fast)
                fits.append((k, r_fast))
                continue
            if b.kind == "dots" or np.any(body_of == k):  # (dots: labelled in the cloud)
                X, C, bk, pk = cloud.get()
                sel = np.flatnonzero(bk == k)
                Xk, Ck, pid_k = X[sel], C[sel], pk[sel]
            else:  # (nothing of it seen in both cameras: nothing to triangulate)
                Xk, Ck, pid_k = np.zeros((0, 3)), np.zeros((0, 3, 3)), pid[:0]
            r = self._fit_body(k, b, Xk, Ck, pid_k, one_camera.get(k, []))
            # The reprojection fit where it adds information: markers seen by one camera
            # only, or too few in both for the rigid fit. With every seen marker in both
            # images the rigid fit of the ML-triangulated points is the same estimate.
            if self._reprojection is not None and b.kind == "aruco" and \
                    (not r.tracked or k in one_camera):
                r = self._fit_reprojection(k, b, centers, fid[b.dictionary], r, stamp)
            elif self._reprojection is not None and r.tracked:
                self._remember(k, stamp, r)
            n_rejected += len(r.rejected_ids)
            fits.append((k, r))
        t4 = clock()
        results = self._kin.step(stamp, [r for _, r in fits])
        t5 = clock()
        counters = FrameCounters(
            counts[0], counts[1], counts[2], counts[3], counts[4],
            sum(len(d[0]) for d in dots.values()), sum(len(d[1]) for d in dots.values()),
            n_cand, len(uv_l), n_rejected, unlabelled)
        gate = self._gate_s
        timings = StageTimings(1e3 * (t1 - t0), 1e3 * ((t2 - t1) + (t3b - t3)),
                               1e3 * (t3 - t2), 1e3 * (t4 - t3b - gate), 1e3 * (t5 - t4),
                               1e3 * gate)
        return FrameResult(stamp, self.frame_id, tuple(results), cloud, self.sigma_px,
                           timings, counters)

    # ------------------------------------------------------------------ stages

    def _remember(self, k: int, stamp_ns: int, r: BodyResult) -> None:
        """Keep body ``k``'s tracked pose (left camera frame) as a start for later frames.

        Args:
            k: body index.
            stamp_ns: the frame's stamp (ns).
            r: the body's tracked result (world frame).
        """
        R, t = r.pose()
        if self.options.world is None:  # (the identity transform would change no bit)
            self._keep_pose(k, stamp_ns, R, t)
            return
        self._keep_pose(k, stamp_ns, self._R_wl.T @ R, self._R_wl.T @ (t - self._t_wl))

    def _match_fiducials(self, fid: dict[str, tuple[FiducialDetections, FiducialDetections]],
                         centers: dict[tuple[str, int], FloatArray], und: FramePoints | None,
                         acc: _Points, one_camera: dict[int, list[str]]) -> tuple[int, ...]:
        """Match the fiducials of both images by id and add their points to ``acc``.

        Args:
            fid: per dictionary, the (left, right) fiducial detections.
            centers: per (dictionary, side 0/1), the marker centres of those detections (px).
            und: their corners and centres undistorted (``BatchedFiducials._undistorted``),
                or None.
            acc: the frame's point accumulator (appended to).
            one_camera: body index -> markers seen in one camera only (filled in).

        Returns:
            ``(n_left, n_right, only_left, only_right, unknown)``: markers detected in each
            image, of a body but seen in one image only, and of no body.
        """
        n_l = n_r = only_l = only_r = unknown = 0
        for d, (L, R) in fid.items():
            key = (d, L.ids.tobytes(), R.ids.tobytes())
            # (the same markers frame after frame: matched once)
            m = per_pattern(self._matches, key, self._match_ids, d, L, R)
            n_l += len(L)
            n_r += len(R)
            only_l += m.only_left
            only_r += m.only_right
            unknown += m.unknown
            for k, label in m.one_camera:
                one_camera.setdefault(k, []).append(label)
            if not len(m.pid):
                continue
            if und is None:
                uv_l = np.concatenate([L.corners.reshape(-1, 2), centers[(d, 0)]])[m.rows_left]
                uv_r = np.concatenate([R.corners.reshape(-1, 2), centers[(d, 1)]])[m.rows_right]
                acc.add(uv_l, uv_r, m.body, m.pid)
                continue
            uv_l, uv_r, n, A = _gather_kernel(und.uv, und.n, und.A, m.rows_left, m.rows_right,
                                              und.first[(d, 0)], und.first[(d, 1)])
            acc.add(uv_l, uv_r, m.body, m.pid, und=(n, A))
        return n_l, n_r, only_l, only_r, unknown

    def _match_ids(self, d: str, L: FiducialDetections, R: FiducialDetections) -> _Matches:
        """Dictionary ``d``'s markers of both images matched by id (:class:`_Matches`).

        Args:
            d: the dictionary.
            L: its left detections.
            R: its right detections.

        Returns:
            The matched points' rows, bodies and ids, and the markers seen in one image.
        """
        only = {"left": 0, "right": 0}
        unknown = 0
        one: list[tuple[int, str]] = []
        ids_l, ids_r = set(L.ids.tolist()), set(R.ids.tolist())
        for side, ids in (("left", ids_l - ids_r), ("right", ids_r - ids_l)):
            for mid in sorted(ids):
                k = self._fid_owner.get((d, mid))
                if k is None:
                    unknown += 1
                    continue
                one.append((k, f"{mid} ({side})"))
                only[side] += 1
        unknown += sum(1 for mid in ids_l & ids_r if (d, mid) not in self._fid_owner)
        both = np.array(sorted(mid for mid in ids_l & ids_r if (d, mid) in self._fid_owner),
                        np.int64)
        if not len(both):
            return _Matches(both, both, both, both, only["left"], only["right"], unknown,
                            tuple(one))
        il = np.searchsorted(L.ids, both)
        ir = np.searchsorted(R.ids, both)
        owner = self._fid_tab[d][0][both]
        corner = self._point_corners[owner]
        # corners (4 points) or the centre (1 point) per marker, in id order: the rows of
        # the block of corners (4 i + j) then centres (4 M + i)
        n = np.where(corner, 4, 1)
        first = np.concatenate([[0], np.cumsum(n)[:-1]]).astype(np.int64)
        size = int(n.sum())
        src_l = np.empty(size, np.int64)
        src_r = np.empty(size, np.int64)
        pid = np.empty(size, np.int64)
        c_rows = (first[corner, None] + np.arange(4)).reshape(-1)
        src_l[c_rows] = (4 * il[corner, None] + np.arange(4)).reshape(-1)
        src_r[c_rows] = (4 * ir[corner, None] + np.arange(4)).reshape(-1)
        pid[c_rows] = (4 * both[corner, None] + np.arange(4)).reshape(-1)
        m_rows = first[~corner]
        src_l[m_rows] = 4 * len(L) + il[~corner]
        src_r[m_rows] = 4 * len(R) + ir[~corner]
        pid[m_rows] = both[~corner]
        # (kept per pattern and never modified; writeable: the kernels take them so)
        return _Matches(src_l, src_r, np.repeat(owner, n), pid, only["left"], only["right"],
                        unknown, tuple(one))

    def _match_dots(self, dots: dict[str, tuple[DotDetections, DotDetections]],
                    acc: _Points) -> int:
        """Add every epipolar candidate pair of dots to ``acc`` (labelled later).

        Args:
            dots: per polarity, the (left, right) dot detections.
            acc: the frame's point accumulator (appended to).

        Returns:
            The number of candidate pairs.
        """
        if self._matcher is None:
            return 0
        n = 0
        offset = 0
        for _, (L, R) in dots.items():
            cand = self._matcher.candidates(L.centers, R.centers)
            if len(cand):
                acc.add(L.centers[cand.left], R.centers[cand.right], np.full(len(cand), -1),
                        np.full(len(cand), -1), cand.left + offset, cand.right + offset)
            offset += max(len(L), len(R)) + 1
            n += len(cand)
        return n

    def _screen(self, uv_l: FloatArray, uv_r: FloatArray,
                und: tuple[FloatArray, FloatArray] | None) -> FloatArray | None:
        """The matched points' epipolar errors and the pixel noise estimate they give.

        Pinhole rigs (the batched fit's): the first-order ML error of each pair
        (``BatchReprojection.epipolar_sse``, 2 rms^2 of its triangulation), without
        triangulating; the noise estimate is updated from it (module docstring). Other
        rigs: None (:meth:`_triangulate` estimates from the triangulation's residuals).

        Args:
            uv_l: (N, 2) left pixels.
            uv_r: (N, 2) right pixels of the same points.
            und: those points undistorted (left rows, then right), or None.

        Returns:
            (N,) squared errors (px^2), or None.
        """
        if self._batch is None:
            return None
        sse = self._batch.epipolar_sse(uv_l, uv_r, undistorted=und) if len(uv_l) \
            else np.zeros(0)
        if self.options.sigma_px is None and len(sse):
            self._update_sigma(sse)
        return sse

    def _update_sigma(self, sse: FloatArray) -> None:
        """The online pixel noise estimate from a frame's (N,) errors 2 rms^2 (px^2)."""
        # One degree of freedom per point: 2 rms^2 / sigma^2 ~ chi2(1), pooled over frames
        # (fiducial_batch.PixelNoise, METHODS.md eq. 3c).
        self._sigma2 = self._noise.update(sse)

    def _points(self, uv_l: FloatArray, uv_r: FloatArray, body_of: IntArray, pid: IntArray,
                dot_l: IntArray, dot_r: IntArray, sse: FloatArray | None, sigma2: float,
                tally: _CloudTally) -> Cloud:
        """The frame's triangulated points (step 3 of the module docstring).

        Args:
            uv_l: (N, 2) left pixels of the matched points.
            uv_r: (N, 2) right pixels.
            body_of: (N,) body index of each (-1: a dot candidate); not modified.
            pid: (N,) model point id (-1: unlabelled); not modified.
            dot_l: (N,) left dot keys (-1: not a dot candidate).
            dot_r: (N,) right dot keys.
            sse: (N,) epipolar errors (:meth:`_screen`) or None.
            sigma2: the pixel noise variance of the frame (px^2).
            tally: receives the points rejected and the dot candidates left unlabelled.

        Returns:
            ``(X, C, body_of, pid)``: the accepted points (world frame, m), their
            covariances (m^2), body indices and point ids (dot candidates labelled).
        """
        X, C, keep_rows, tally.rejected = self._triangulate(uv_l, uv_r, body_of, sse, sigma2)
        body_of, pid = body_of[keep_rows], pid[keep_rows]  # (copies: labelled in place)
        tally.unlabelled = self._label(X, C, body_of, pid, dot_l[keep_rows],
                                       dot_r[keep_rows])
        return X, C, body_of, pid

    def _triangulate(self, uv_l: FloatArray, uv_r: FloatArray, body_of: IntArray,
                     sse: FloatArray | None, sigma2: float
                     ) -> tuple[FloatArray, FloatArray, IntArray, int]:
        """ML points (world frame), covariances, kept input rows, number rejected.

        Points whose error 2 rms^2 (``sse``, else the triangulation's) exceeds
        k^2 (sigma^2 + b^2) are rejected (b the bias floor of the point's body, METHODS.md
        eq. 3d; of the dot bodies for a dot candidate, ``body_of`` -1); without ``sse``
        the noise estimate is updated from the triangulation's residuals first (then
        ``sigma2`` is ignored).
        """
        if not len(uv_l):
            return np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0, np.int64), 0
        tri = self._triangulator([uv_l, uv_r], sigma_px=1.0, drop_degenerate=True)
        if sse is None:
            sse = 2.0 * tri.reprojection_rms_px**2
            if self.options.sigma_px is None and len(sse):
                self._update_sigma(sse)
            sigma2 = self._sigma2
        else:
            sse = sse[tri.indices]
        ok = np.empty(len(sse), bool)
        screened_out = _screen_kernel(sse, body_of[tri.indices], self._screen_b2, sigma2,
                                      self._k2, ok)
        if not screened_out:  # (nothing rejected: the arrays as they are)
            rows, X, C = tri.indices, tri.points, sigma2 * tri.covariance
        else:
            rows = tri.indices[ok]
            X = tri.points[ok]
            C = sigma2 * tri.covariance[ok]
        if self.options.world is not None:  # (the identity transform would change no bit)
            X = X @ self._R_wl.T + self._t_wl
            C = self._R_wl @ C @ self._R_wl.T
        rejected = len(tri.dropped) + screened_out
        return X, C, rows, rejected

    def _label(self, X: FloatArray, C: FloatArray, body_of: IntArray, pid: IntArray,
               dot_l: IntArray, dot_r: IntArray) -> int:
        """Label dot candidates in place (body_of, pid); returns the unlabelled count."""
        cand = np.flatnonzero(body_of == -1)
        if not len(cand) or not self._dot_bodies:
            return len(cand)
        Xc, Cc = X[cand], C[cand]
        diff = Xc[:, None] - Xc[None]
        dist = np.linalg.norm(diff, axis=2)
        u = diff / np.maximum(dist, 1e-12)[..., None]
        var = np.einsum("ijk,ijkl,ijl->ij", u, Cc[:, None] + Cc[None], u)
        tol = np.maximum(self.options.dot_distance_tol_m,
                         self.options.k_sigma * np.sqrt(np.maximum(var, 0.0)))
        labs = label_dots(Xc, [self.bodies[k].points for k in self._dot_bodies],
                          left=dot_l[cand], right=dot_r[cand], tol_m=tol)
        for lab in labs:
            rows = cand[lab.point_index]
            body_of[rows] = self._dot_bodies[lab.body_index]
            pid[rows] = self.bodies[self._dot_bodies[lab.body_index]].point_ids[lab.model_index]
        return int((body_of[cand] == -1).sum())


__all__ = [
    "DEFAULT_FRAME_ID",
    "FIDUCIAL_OBSERVATIONS",
    "LOST",
    "POSE_FITS",
    "TRACKED",
    "BodyResult",
    "FrameCounters",
    "FrameResult",
    "KinematicsStage",
    "Lazy",
    "StageTimings",
    "Tracker",
    "TrackerOptions",
    "WorldFrame",
    "left_to_world",
    "load_bodies",
    "load_stereo_calibration",
    "load_world_frame",
]
