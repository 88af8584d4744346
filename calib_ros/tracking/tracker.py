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
   bodies by their inter-marker distances (``core.markers.label_dots``);
4. fitting: per body the ML rigid fit with outlier rejection
   (``core.rigid.fit_rigid_robust``) and its 6x6 covariance, then a consistency gate (the
   fit's chi-square must be plausible and the position sigma bounded): an inconsistent or
   undetermined pose is reported as *lost* with the reason, never published with a small
   covariance;
5. kinematics: per body a ``core.kinematics.KinematicsEstimator`` (causal or centered).
   A lost body gets no kinematics (never extrapolated); it is reacquired as soon as it is
   seen again.

Pixel noise: ``TrackerOptions.sigma_px`` fixes it; by default (None) it is estimated
online from the triangulation residuals. With two cameras the ML point leaves one degree of
freedom per point (the distance to the epipolar line): 2 rms^2 / sigma^2 ~ chi2(1), so
sigma^2 ~ median(2 rms^2) / 0.455, smoothed over frames. The point covariances (and so
the pose covariances) use the current estimate.

Frames: points and poses are in the world frame: the left optical frame, or a world
frame given by its pose in the left camera (:class:`WorldFrame`, e.g. the trihedral
vertex found by calibration). Every result states its ``frame_id``.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import (
    CalibError,
    CalibrationFileError,
    DegenerateGeometryError,
    InputError,
    NotEnoughPointsError,
    NotEnoughSamplesError,
)
from calib_ros.core.rotation import matrix_to_quaternion, rotvec_to_matrix
from calib_ros.core.targets import aruco_dictionary
from calib_ros.core.triangulate import stereo_triangulator
from calib_ros.tracking.batch_pose import BatchPoses, BatchReprojection, kabsch_batch
from calib_ros.tracking.bodies import (
    Body,
    bodies_from_mapping,
    check_bodies,
    dot_distance_separation,
    marker_corners,
)
from calib_ros.tracking.kinematics import (
    MODES,
    BodyKinematics,
    KinematicsEstimator,
    estimate_many,
)
from calib_ros.tracking.markers import (
    CHI2_1_MEDIAN,
    DotDetections,
    EpipolarMatcher,
    FiducialDetections,
    _gray,
    detect_dots,
    detect_fiducials,
    label_dots,
)
from calib_ros.tracking.pnp import pose_from_points
from calib_ros.tracking.reprojection import StereoObservations, StereoReprojection
from calib_ros.tracking.rigid import fit_rigid_robust

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

TRACKED = "tracked"
LOST = "lost"
POSE_FITS = ("reprojection", "triangulation")
FIDUCIAL_OBSERVATIONS = ("corners", "model")
DEFAULT_FRAME_ID = "left_camera_optical_frame"
#: Online pixel-noise estimate: weight of the initial value and memory, in points.
_NOISE_PRIOR = 4.0
_NOISE_MEMORY = 400.0
#: Frame stamps kept for the centered-mode query (covers window_s / 2 at up to 2 kHz x 1 s).
_STAMP_MEMORY = 1024
#: Bias floor of refined fiducial corners (px): the inward bias measured on rendered
#: 28-px markers (tracking.bodies module docstring).
_CORNER_BIAS_PX = 0.2
#: The reprojection fit may start from a body's pose this recent (ns) when nothing else
#: gives a start (fewer than 3 markers in both cameras and 4 points in one).
_RESTART_NS = 200_000_000


@dataclass(frozen=True, slots=True, eq=False)
class WorldFrame:
    """The world frame given as its pose in the left camera: x_left = R x_world + t.

    Attributes:
        frame_id: name of the world frame in messages.
        R_left_world: (3, 3). t_left_world: (3,) m.
        gravity: (3,) unit direction of gravity in the world frame, or None (unknown).
    """

    frame_id: str
    R_left_world: FloatArray = field(default_factory=lambda: np.eye(3))
    t_left_world: FloatArray = field(default_factory=lambda: np.zeros(3))
    gravity: FloatArray | None = None

    def __post_init__(self) -> None:
        R = np.asarray(self.R_left_world, float).reshape(3, 3)
        t = np.asarray(self.t_left_world, float).reshape(3)
        if not (np.isfinite(R).all() and np.isfinite(t).all()) or \
                np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
            raise InputError(f"world frame {self.frame_id!r}: R must be a rotation matrix and "
                             "t 3 finite numbers")
        if not self.frame_id:
            raise InputError("world frame needs a non-empty frame_id")
        if self.gravity is not None:
            g = np.asarray(self.gravity, float).reshape(-1)
            if g.shape != (3,) or not np.isfinite(g).all() or not np.linalg.norm(g) > 0:
                raise InputError(f"world frame {self.frame_id!r}: gravity must be 3 finite "
                                 "numbers, not all zero (its direction in the world frame)")
            object.__setattr__(self, "gravity", g / np.linalg.norm(g))
        object.__setattr__(self, "R_left_world", R)
        object.__setattr__(self, "t_left_world", t)


@dataclass(frozen=True, slots=True)
class TrackerOptions:
    """Options of :class:`Tracker` (all keyword, with defaults for a 640x480 lab rig).

    Attributes:
        sigma_px: pixel noise of detected points (px); None: estimated online.
        initial_sigma_px: starting value of the online estimate (px).
        k_sigma: outlier threshold (1-D equivalent sigmas) for points and fit residuals.
        consistency_p: a fit whose chi-square has a tail probability below this is
            inconsistent: the body is reported lost.
        max_position_sigma_m: a pose whose largest position sigma exceeds this is
            undetermined: reported lost.
        window_s, degree, mode: kinematics estimator (``causal`` live, ``centered``
            delayed by window_s / 2).
        epipolar_tol_px: dot matching tolerance on rectified rows (px).
        min_depth_m: nearest working depth (bounds the dot disparity search).
        dot_distance_tol_m: floor of the distance tolerance when labelling dots (m); the
            tolerance is the larger of this and k_sigma sigmas of each distance.
        refine_win_px: fiducial corner refinement half window (px).
        dot_min_area_px, dot_max_area_px: accepted dot blob areas (px).
        world: world frame (None: the left optical frame).
        left_frame_id: name of the left optical frame (the default world frame).
        pose_fit: fiducial bodies: ``reprojection`` (default: the ML pose on every image
            point of either camera, :mod:`calib_ros.tracking.reprojection`, where a marker
            is seen by one camera only or the rigid fit fails; started from the rigid fit,
            the pose of a moment ago or a one-camera PnP; the noise model has the bias
            floor) or ``triangulation`` (the rigid fit of the points seen by both cameras
            only, pixel noise only). Dot bodies always triangulate.
        bias_floor_px: the detector's bias floor b (px) in the reprojection noise model
            s^2 = sigma_px^2 + b^2 (covariance and chi-square gate).
        fiducial_observations: image points of the reprojection fit: ``corners`` (default:
            the four corners of every fiducial, whatever the body's ``points``; they
            constrain the orientation better than the centres) or ``model`` (the body's
            model points: centres or corners).
    """

    sigma_px: float | None = None
    initial_sigma_px: float = 0.3
    k_sigma: float = 3.0
    consistency_p: float = 1e-4
    max_position_sigma_m: float = 0.05
    window_s: float = 0.25
    degree: int = 2
    mode: str = "causal"
    epipolar_tol_px: float = 2.0
    min_depth_m: float = 0.2
    dot_distance_tol_m: float = 0.002
    refine_win_px: int = 3
    dot_min_area_px: int = 6
    dot_max_area_px: int = 5000
    world: WorldFrame | None = None
    left_frame_id: str = DEFAULT_FRAME_ID
    pose_fit: str = "reprojection"
    bias_floor_px: float = 0.05
    fiducial_observations: str = "corners"

    def __post_init__(self) -> None:
        if self.sigma_px is not None and not (np.isfinite(self.sigma_px) and self.sigma_px > 0):
            raise InputError(f"sigma_px must be a positive number of pixels, got {self.sigma_px}")
        if not self.k_sigma > 0:
            raise InputError(f"k_sigma must be > 0, got {self.k_sigma}")
        if self.mode not in MODES:
            raise InputError(f"mode must be one of {MODES}, got {self.mode!r}")
        if not 0 < self.consistency_p < 1:
            raise InputError(f"consistency_p must be in (0, 1), got {self.consistency_p}")
        if self.pose_fit not in POSE_FITS:
            raise InputError(f"pose_fit must be one of {POSE_FITS}, got {self.pose_fit!r}")
        if self.fiducial_observations not in FIDUCIAL_OBSERVATIONS:
            raise InputError(f"fiducial_observations must be one of {FIDUCIAL_OBSERVATIONS}, "
                             f"got {self.fiducial_observations!r}")
        if not (np.isfinite(self.bias_floor_px) and self.bias_floor_px >= 0):
            raise InputError(f"bias_floor_px must be >= 0 px, got {self.bias_floor_px}")

    @property
    def frame_id(self) -> str:
        """The world frame id of every result."""
        return self.world.frame_id if self.world is not None else self.left_frame_id


@dataclass(frozen=True, slots=True)
class StageTimings:
    """Time of each stage of one frame (ms; wall time unless :attr:`Tracker.clock` says
    otherwise): ``fitting_ms`` the pose estimation, ``gate_ms`` the consistency gate of the
    batched poses (chi-square, position sigma, the results built)."""

    detection_ms: float = 0.0
    matching_ms: float = 0.0
    triangulation_ms: float = 0.0
    fitting_ms: float = 0.0
    kinematics_ms: float = 0.0
    gate_ms: float = 0.0

    @property
    def total_ms(self) -> float:
        """The sum of the stages (ms)."""
        return (self.detection_ms + self.matching_ms + self.triangulation_ms + self.fitting_ms
                + self.kinematics_ms + self.gate_ms)


@dataclass(frozen=True, slots=True)
class FrameCounters:
    """What one frame saw.

    Attributes:
        fiducials_left, fiducials_right: fiducials detected per image (all dictionaries).
        fiducials_left_only, fiducials_right_only: body markers seen in one camera only.
        fiducials_unknown: detected ids that belong to no body.
        dots_left, dots_right: dots detected per image.
        dot_candidates: epipolar-compatible left/right dot pairs.
        points_triangulated: points triangulated (fiducial points + dot candidates).
        points_rejected: points rejected (degenerate rays, reprojection error above k
            sigma, rigid-fit outliers).
        dots_unlabelled: dot candidates assigned to no body (ghost pairs, stray blobs).
    """

    fiducials_left: int = 0
    fiducials_right: int = 0
    fiducials_left_only: int = 0
    fiducials_right_only: int = 0
    fiducials_unknown: int = 0
    dots_left: int = 0
    dots_right: int = 0
    dot_candidates: int = 0
    points_triangulated: int = 0
    points_rejected: int = 0
    dots_unlabelled: int = 0


@dataclass(frozen=True, slots=True, eq=False)
class BodyResult:
    """One body in one frame.

    Attributes:
        name: body name.
        status: ``tracked`` or ``lost``.
        reason: why the body is lost ("" when tracked).
        R_world_body: (3, 3) orientation, body to world (None when lost).
        t_world_body: (3,) body origin in the world frame (m) (None when lost).
        covariance: (6, 6) pose covariance, order (x, y, z, rot_x, rot_y, rot_z) as
            geometry_msgs/PoseWithCovariance (m, rad; rotation about the fixed world axes).
        n_points: model points used in the fit.
        rejected_ids: model point ids rejected as outliers by the fit.
        rms_m: RMS of the fit residuals (m), 0 when lost.
        chi2: the fit's chi-square (Mahalanobis, over the inliers), 0 when lost.
        kinematics: velocities and accelerations (world frame) or None; in centered mode
            they are for ``kinematics.stamp_ns``: the newest earlier frame at least
            window_s / 2 before this one (an image stamp, not an interpolated time).
        kinematics_reason: why ``kinematics`` is None ("" otherwise).
        single_camera: the pose comes from one camera (PnP), not from triangulation.
    """

    name: str
    status: str
    reason: str = ""
    R_world_body: FloatArray | None = None
    t_world_body: FloatArray | None = None
    covariance: FloatArray | None = None
    n_points: int = 0
    rejected_ids: tuple[int, ...] = ()
    rms_m: float = 0.0
    chi2: float = 0.0
    kinematics: BodyKinematics | None = None
    kinematics_reason: str = ""
    single_camera: bool = False

    @property
    def tracked(self) -> bool:
        return self.status == TRACKED

    @property
    def quaternion(self) -> FloatArray | None:
        """(4,) orientation (x, y, z, w), w >= 0, or None when lost."""
        return None if self.R_world_body is None else matrix_to_quaternion(self.R_world_body)

    @property
    def position_sigma_m(self) -> FloatArray | None:
        """(3,) standard deviations of x, y, z (m), or None when lost."""
        return None if self.covariance is None else np.sqrt(np.diag(self.covariance)[:3])


@dataclass(frozen=True, slots=True, eq=False)
class FrameResult:
    """Everything one stereo frame gave.

    Attributes:
        stamp_ns: the left image stamp (exposure time), ns.
        frame_id: world frame of every pose, point and kinematic quantity.
        bodies: one BodyResult per body, in the tracker's body order.
        points: (K, 3) accepted triangulated points, world frame (m).
        point_covariances: (K, 3, 3) their covariances (m^2).
        point_body: (K,) body index of each point (-1: an unlabelled dot candidate).
        point_ids: (K,) model point id within its body (-1 when unlabelled).
        sigma_px: pixel noise used for the covariances (px).
        timings: per-stage wall times.
        counters: detections, rejections.
    """

    stamp_ns: int
    frame_id: str
    bodies: tuple[BodyResult, ...]
    points: FloatArray
    point_covariances: FloatArray
    point_body: IntArray
    point_ids: IntArray
    sigma_px: float
    timings: StageTimings
    counters: FrameCounters

    def body(self, name: str) -> BodyResult:
        """The result of the body called ``name``.

        Raises:
            InputError: no such body.
        """
        for b in self.bodies:
            if b.name == name:
                return b
        raise InputError(f"no body {name!r}; bodies are {[b.name for b in self.bodies]}")

    @property
    def n_tracked(self) -> int:
        return sum(b.tracked for b in self.bodies)


class _Points:
    """Per-frame accumulator of matched 2-D points before triangulation."""

    def __init__(self) -> None:
        self.uv_l: list[FloatArray] = []
        self.uv_r: list[FloatArray] = []
        self.body: list[IntArray] = []
        self.pid: list[IntArray] = []
        self.dot_l: list[IntArray] = []  # dot candidates: global left/right dot keys
        self.dot_r: list[IntArray] = []

    def add(self, uv_l: FloatArray, uv_r: FloatArray, body: IntArray, pid: IntArray,
            dot_l: IntArray | None = None, dot_r: IntArray | None = None) -> None:
        n = len(uv_l)
        self.uv_l.append(np.reshape(uv_l, (-1, 2)))
        self.uv_r.append(np.reshape(uv_r, (-1, 2)))
        self.body.append(np.asarray(body, np.int64).reshape(n))
        self.pid.append(np.asarray(pid, np.int64).reshape(n))
        self.dot_l.append(np.full(n, -1, np.int64) if dot_l is None else dot_l)
        self.dot_r.append(np.full(n, -1, np.int64) if dot_r is None else dot_r)

    def stacked(self) -> tuple[FloatArray, ...]:
        if not self.uv_l:
            z = np.zeros(0, np.int64)
            return np.zeros((0, 2)), np.zeros((0, 2)), z, z, z, z
        return (np.concatenate(self.uv_l), np.concatenate(self.uv_r), np.concatenate(self.body),
                np.concatenate(self.pid), np.concatenate(self.dot_l), np.concatenate(self.dot_r))


class Tracker:
    """Stereo rigid-body tracker (see the module docstring).

    Args:
        left, right: camera models (raw, distorted images).
        R, T: stereo extrinsics, x_right = R x_left + T (m).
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
        self._last_pose: list[tuple[int, FloatArray, FloatArray] | None] = \
            [None] * len(self.bodies)
        self._reprojection = StereoReprojection(left, right, self.R, self.T) \
            if o.pose_fit == "reprojection" and any(b.kind == "aruco" for b in self.bodies) \
            else None
        self._batch = BatchReprojection(left, right, self.R, self.T) \
            if self._reprojection is not None else None
        self._init_fiducial_tables()
        self._sigma2 = (o.sigma_px if o.sigma_px is not None else o.initial_sigma_px) ** 2
        self._sigma2_weight = _NOISE_PRIOR
        # corner noise of the batched reprojection fit (its own online estimate)
        self._corner_s2 = self._sigma2 + _CORNER_BIAS_PX**2
        self._corner_weight = _NOISE_PRIOR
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
        self._last_pose = [None] * len(self.bodies)

    def process(self, stamp_ns: int, left_gray: NDArray[np.generic],
                right_gray: NDArray[np.generic]) -> FrameResult:
        """Track the bodies in one synchronized stereo pair.

        Args:
            stamp_ns: the pair's stamp (left image header stamp, ns).
            left_gray, right_gray: (H, W) grey images (uint8; BGR and uint16 are converted).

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
        fid = {d: (detect_fiducials(gl, d, refine_win_px=o.refine_win_px),
                   detect_fiducials(gr, d, refine_win_px=o.refine_win_px))
               for d in self._dictionaries}
        dots = {p: (detect_dots(gl, polarity=p, min_area_px=o.dot_min_area_px,
                                max_area_px=o.dot_max_area_px),
                    detect_dots(gr, polarity=p, min_area_px=o.dot_min_area_px,
                                max_area_px=o.dot_max_area_px))
                for p in self._polarities}
        t1 = clock()
        acc = _Points()
        one_camera: dict[int, list[str]] = {}
        # marker centres once per frame (FiducialDetections.centers computes them)
        centers = {(d, side): det.centers for d, dets in fid.items()
                   for side, det in enumerate(dets)}
        counts = self._match_fiducials(fid, centers, acc, one_camera)
        n_cand = self._match_dots(dots, acc)
        t2 = clock()
        uv_l, uv_r, body_of, pid, dot_l, dot_r = acc.stacked()
        X, C, keep_rows, n_rejected = self._triangulate(uv_l, uv_r)
        t3 = clock()
        body_of, pid = body_of[keep_rows], pid[keep_rows]
        dot_l, dot_r = dot_l[keep_rows], dot_r[keep_rows]
        unlabelled = self._label(X, C, body_of, pid, dot_l, dot_r)
        t3b = clock()
        results: list[BodyResult] = []
        fits: list[tuple[int, BodyResult]] = []
        self._gate_s = 0.0
        fast = self._fit_batch(fid, centers, X, body_of, pid, int(stamp_ns)) \
            if self._batch is not None else {}
        for k, b in enumerate(self.bodies):
            r = fast.get(k)  # type: ignore[assignment]
            if r is not None:  # the batched ML pose: consistent, nothing to reject
                self._last_pose[k] = (int(stamp_ns), self._R_wl.T @ r.R_world_body,
                                      self._R_wl.T @ (r.t_world_body - self._t_wl))
                fits.append((k, r))
                continue
            sel = np.flatnonzero(body_of == k)
            r = self._fit_body(k, b, X[sel], C[sel], pid[sel], one_camera.get(k, []))
            # The reprojection fit where it adds information: markers seen by one camera
            # only, or too few in both for the rigid fit. With every seen marker in both
            # images the rigid fit of the ML-triangulated points is the same estimate.
            if self._reprojection is not None and b.kind == "aruco" and \
                    (not r.tracked or k in one_camera):
                r = self._fit_reprojection(k, b, centers, fid[b.dictionary], r,
                                           int(stamp_ns))
            elif self._reprojection is not None and r.tracked:
                self._last_pose[k] = (int(stamp_ns), self._R_wl.T @ r.R_world_body,
                                      self._R_wl.T @ (r.t_world_body - self._t_wl))
            n_rejected += len(r.rejected_ids)
            fits.append((k, r))
        t4 = clock()
        results.extend(self._kin.step(int(stamp_ns), [r for _, r in fits]))
        t5 = clock()
        counters = FrameCounters(
            counts[0], counts[1], counts[2], counts[3], counts[4],
            sum(len(d[0]) for d in dots.values()), sum(len(d[1]) for d in dots.values()),
            n_cand, len(uv_l), n_rejected, unlabelled)
        gate = self._gate_s
        timings = StageTimings(1e3 * (t1 - t0), 1e3 * ((t2 - t1) + (t3b - t3)),
                               1e3 * (t3 - t2), 1e3 * (t4 - t3b - gate), 1e3 * (t5 - t4),
                               1e3 * gate)
        return FrameResult(int(stamp_ns), self.frame_id, tuple(results), X, C, body_of, pid,
                           self.sigma_px, timings, counters)

    # ------------------------------------------------------------------ stages

    def _match_fiducials(self, fid: dict[str, tuple[FiducialDetections, FiducialDetections]],
                         centers: dict[tuple[str, int], FloatArray], acc: _Points,
                         one_camera: dict[int, list[str]]) -> tuple[int, ...]:
        n_l = n_r = only_l = only_r = unknown = 0
        for d, (L, R) in fid.items():
            n_l += len(L)
            n_r += len(R)
            ids_l, ids_r = set(L.ids.tolist()), set(R.ids.tolist())
            for side, only in (("left", ids_l - ids_r), ("right", ids_r - ids_l)):
                for mid in sorted(only):
                    k = self._fid_owner.get((d, mid))
                    if k is None:
                        unknown += 1
                        continue
                    one_camera.setdefault(k, []).append(f"{mid} ({side})")
                    if side == "left":
                        only_l += 1
                    else:
                        only_r += 1
            unknown += sum(1 for mid in ids_l & ids_r if (d, mid) not in self._fid_owner)
            both = np.array(sorted(mid for mid in ids_l & ids_r if (d, mid) in self._fid_owner),
                            np.int64)
            if not len(both):
                continue
            il = np.searchsorted(L.ids, both)
            ir = np.searchsorted(R.ids, both)
            k = self._fid_tab[d][0][both]
            corner = self._point_corners[k]
            if not corner.any():  # every marker at its centre: one point each
                acc.add(centers[(d, 0)][il], centers[(d, 1)][ir], k, both)
                continue
            # corners (4 points) or the centre (1 point) per marker, in id order
            n = np.where(corner, 4, 1)
            first = np.concatenate([[0], np.cumsum(n)[:-1]])
            uv_l = np.empty((int(n.sum()), 2))
            uv_r = np.empty_like(uv_l)
            pid = np.empty(len(uv_l), np.int64)
            c_rows = (first[corner, None] + np.arange(4)).reshape(-1)
            uv_l[c_rows] = L.corners[il[corner]].reshape(-1, 2)
            uv_r[c_rows] = R.corners[ir[corner]].reshape(-1, 2)
            pid[c_rows] = (4 * both[corner, None] + np.arange(4)).reshape(-1)
            m_rows = first[~corner]
            uv_l[m_rows] = centers[(d, 0)][il[~corner]]
            uv_r[m_rows] = centers[(d, 1)][ir[~corner]]
            pid[m_rows] = both[~corner]
            acc.add(uv_l, uv_r, np.repeat(k, n), pid)
        return n_l, n_r, only_l, only_r, unknown

    def _match_dots(self, dots: dict[str, tuple[DotDetections, DotDetections]],
                    acc: _Points) -> int:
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

    def _triangulate(self, uv_l: FloatArray, uv_r: FloatArray
                     ) -> tuple[FloatArray, FloatArray, IntArray, int]:
        """ML points (world frame), covariances, kept input rows, number rejected."""
        o = self.options
        if not len(uv_l):
            return np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0, np.int64), 0
        tri = self._triangulator([uv_l, uv_r], sigma_px=1.0, drop_degenerate=True)
        rms = tri.reprojection_rms_px
        if o.sigma_px is None and len(rms):
            # One degree of freedom per point: 2 rms^2 / sigma^2 ~ chi2(1) (module docstring).
            s2 = float(np.median(2.0 * rms**2) / CHI2_1_MEDIAN)
            s2 = float(np.clip(s2, 0.02**2, 5.0**2))
            # Running mean weighted by points, forgetting beyond ~_NOISE_MEMORY points.
            n = float(len(rms))
            w = min(self._sigma2_weight, max(_NOISE_MEMORY - n, 0.0))
            self._sigma2 = (w * self._sigma2 + n * s2) / (w + n)
            self._sigma2_weight = w + n
        sigma = np.sqrt(self._sigma2)
        ok = np.sqrt(2.0) * rms <= o.k_sigma * sigma
        rows = tri.indices[ok]
        X = tri.points[ok]
        C = self._sigma2 * tri.covariance[ok]
        if self.options.world is not None:  # (the identity transform would change no bit)
            X = X @ self._R_wl.T + self._t_wl
            C = self._R_wl @ C @ self._R_wl.T
        rejected = len(tri.dropped) + int((~ok).sum())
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

    def _init_fiducial_tables(self) -> None:
        """Per dictionary, arrays indexed by marker id: owning body (-1: none), model
        corners (4, 3) and centre (3,) in the body frame; per body, model row by point id."""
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
        self._r2_unit = float(chi2.isf(2.0 * chi2.sf(o.k_sigma**2, 1), 2))
        # The batched fit's floor: the corner inset is a parameter there and the corner
        # noise sigma_c is estimated from the same residuals, any floor included (adding
        # b^2 would count it twice); marker centres keep the pixel noise and b^2.
        self._bias2 = np.where(np.append(self._obs_corners, False), 0.0, o.bias_floor_px**2)

    def _fit_batch(self, fid: dict[str, tuple[FiducialDetections, FiducialDetections]],
                   centers: dict[tuple[str, int], FloatArray], X: FloatArray,
                   body_of: IntArray, pid: IntArray, stamp_ns: int) -> dict[int, BodyResult]:
        """The reprojection ML pose (eq. 20, with the corner inset of
        :mod:`calib_ros.tracking.batch_pose`) of every fiducial body, all at once: started
        from the batched Kabsch fit of its triangulated points (3 or more), else from its
        pose of a moment ago. Only consistent poses are returned (the inlier set stable,
        the chi-square plausible, the position determined); the other bodies go through
        the robust per-body path."""
        o = self.options
        nb = len(self.bodies)
        R0 = np.zeros((nb, 3, 3))
        t0 = np.zeros((nb, 3))
        has_start = np.zeros(nb, bool)
        rows = np.flatnonzero(self._is_fiducial[body_of])  # body_of -1 picks the False
        rows = rows[np.argsort(body_of[rows], kind="stable")]
        kb = body_of[rows]
        model_tri = np.empty((len(rows), 3))
        if len(rows):
            ks, first, n_tri = np.unique(kb, return_index=True, return_counts=True)
            for k, a0, n in zip(ks.tolist(), first.tolist(), n_tri.tolist(), strict=True):
                model_tri[a0:a0 + n] = self.bodies[k].points[
                    self._pid_row[k][pid[rows[a0:a0 + n]]]]
            good = n_tri >= 3
            if good.any():
                keep_rows = np.repeat(good, n_tri)
                starts = np.concatenate([[0], np.cumsum(n_tri[good])[:-1]])
                Rk, tk, spread_ok = kabsch_batch(model_tri[keep_rows], X[rows[keep_rows]],
                                                 starts)
                if o.world is not None:  # the fit is in the left camera frame
                    Rk = self._R_wl.T @ Rk
                    tk = (tk - self._t_wl) @ self._R_wl
                kg = ks[good][spread_ok]
                R0[kg], t0[kg] = Rk[spread_ok], tk[spread_ok]
                has_start[kg] = True
        for k, last in enumerate(self._last_pose):
            if not has_start[k] and last is not None and self._is_fiducial[k] and \
                    0 <= stamp_ns - last[0] <= _RESTART_NS:
                R0[k], t0[k] = last[1], last[2]
                has_start[k] = True
        if not has_start.any():
            return {}
        # every image point of those bodies in either camera
        models, uvs, inward, sides, owners, pids = [], [], [], [], [], []
        for d, dets in fid.items():
            owner, corner_tab, centre_tab = self._fid_tab[d]
            for side, det in enumerate(dets):
                if not len(det):
                    continue
                own = owner[det.ids]
                sel = own >= 0
                sel[sel] = has_start[own[sel]]
                if not sel.any():
                    continue
                use_c = self._obs_corners[own[sel]]
                ids = det.ids[sel]
                centres = centers[(d, side)][sel]
                if use_c.any():
                    c = det.corners[sel][use_c]  # (m, 4, 2)
                    dirs = centres[use_c][:, None, :] - c
                    dirs /= np.maximum(np.linalg.norm(dirs, axis=2, keepdims=True), 1e-9)
                    models.append(corner_tab[ids[use_c]].reshape(-1, 3))
                    uvs.append(c.reshape(-1, 2))
                    inward.append(dirs.reshape(-1, 2))
                    owners.append(np.repeat(own[sel][use_c], 4))
                    pids.append((4 * ids[use_c, None] + np.arange(4)).reshape(-1))
                    sides.append(np.full(4 * int(use_c.sum()), side))
                if not use_c.all():
                    models.append(centre_tab[ids[~use_c]])
                    uvs.append(centres[~use_c])
                    inward.append(np.zeros((int((~use_c).sum()), 2)))
                    owners.append(own[sel][~use_c])
                    pids.append(ids[~use_c])
                    sides.append(np.full(int((~use_c).sum()), side))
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
        slot_of = np.append(slot, -1)  # body_of -1 (unlabelled) maps to -1
        right = np.concatenate(sides)
        order = np.flatnonzero(obs_body >= 0)
        order = order[np.argsort(right[order], kind="stable")]  # left rows, then right
        obs_body = obs_body[order]
        s2 = self._corner_s2 if self._obs_corners.any() else self._sigma2
        s2_b = np.where(self._obs_corners[ks], s2, self._sigma2) + self._bias2[ks]
        assert self._batch is not None
        fit = self._batch.fit(np.concatenate(models)[order], np.concatenate(uvs)[order],
                              np.concatenate(inward)[order], obs_body,
                              int(np.count_nonzero(right[order] == 0)), R0[ks], t0[ks],
                              s2=s2_b, r2_unit=self._r2_unit)
        out_pid = np.concatenate(pids)[order]
        t_gate = self.clock()
        self._update_corner_noise(fit, s2_b, self._obs_corners[ks])
        n_left = int(np.count_nonzero(right[order] == 0))
        seen_left = np.bincount(obs_body[:n_left][fit.inliers[:n_left]], minlength=len(ks))
        seen_right = np.bincount(obs_body[n_left:][fit.inliers[n_left:]], minlength=len(ks))
        out: dict[int, BodyResult] = {}
        dof = fit.dof
        chi_max = np.array([self._chi2_max(int(d)) if d > 0 else np.inf for d in dof.tolist()])
        # the largest position sigma (rotation-invariant: the left frame's will do)
        sig = np.sqrt(np.linalg.eigvalsh(np.where(fit.consistent[:, None, None],
                                                  fit.covariance[:, :3, :3], 1.0))[:, 2])
        ok = fit.consistent & (fit.chi2 <= chi_max) & np.isfinite(sig) & \
            (sig <= o.max_position_sigma_m)
        R_w, t_w, cov = fit.R, fit.t, fit.covariance
        if o.world is not None:
            Bw = np.zeros((6, 6))
            Bw[:3, :3] = Bw[3:, 3:] = self._R_wl
            R_w, t_w, cov = self._R_wl @ R_w, t_w @ self._R_wl.T + self._t_wl, Bw @ cov @ Bw.T
        # RMS of the triangulated points about the fitted model (m), per body
        rms = np.zeros(len(ks))
        if len(rows):
            j_row = slot_of[kb]
            there = j_row >= 0
            e = X[rows[there]] - np.einsum("nij,nj->ni", R_w[j_row[there]],
                                           model_tri[there]) - t_w[j_row[there]]
            rms = np.sqrt(np.bincount(j_row[there], weights=np.sum(e**2, axis=1),
                                      minlength=len(ks))
                          / np.maximum(np.bincount(j_row[there], minlength=len(ks)), 1))
        bad = np.flatnonzero(~fit.inliers)
        for j in np.flatnonzero(ok).tolist():
            k = int(ks[j])
            rejected = tuple(sorted({int(p) for p in out_pid[bad[obs_body[bad] == j]]})) \
                if len(bad) else ()
            out[k] = BodyResult(self.bodies[k].name, TRACKED, "", R_w[j], t_w[j], cov[j],
                                int(fit.n_obs[j]), rejected, float(rms[j]),
                                float(fit.chi2[j]),
                                single_camera=not (seen_left[j] and seen_right[j]))
        self._gate_s = self.clock() - t_gate
        return out

    def _update_corner_noise(self, fit: BatchPoses, s2: FloatArray, corners: BoolArray
                             ) -> None:
        """Online estimate of the corner noise sigma_c from the batched fits' residuals
        (rss / dof over the frame's consistent corner bodies), pooled over frames like the
        pixel noise (module docstring): the corners' noise model s^2 = sigma_c^2."""
        if self.options.sigma_px is not None:
            return
        use = fit.consistent & corners & (fit.dof > 0)
        if not use.any():
            return
        dof = float(fit.dof[use].sum())
        s2_hat = float(np.sum(fit.chi2[use] * s2[use]) / dof)  # chi2 = rss / s2
        s2_hat = float(np.clip(s2_hat, 0.02**2, 5.0**2))
        w = min(self._corner_weight, max(_NOISE_MEMORY - dof, 0.0))
        self._corner_s2 = (w * self._corner_s2 + dof * s2_hat) / (w + dof)
        self._corner_weight = w + dof

    def _chi2_max(self, dof: int) -> float:
        v = self._chi2_limit.get(dof)
        if v is None:
            v = float(chi2.ppf(1.0 - self.options.consistency_p, dof))
            self._chi2_limit[dof] = v
        return v

    def _observations(self, k: int, body: Body, det: FiducialDetections, centers: FloatArray
                      ) -> tuple[FloatArray, FloatArray, IntArray]:
        """Model points, pixels and point ids of body ``k``'s fiducials in one image
        (``centers``: ``det.centers``, computed once per frame)."""
        seen = set(det.ids.tolist())
        ids = [m for m in body.marker_ids if m in seen]
        if not ids:
            return np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0, np.int64)
        idx = np.searchsorted(det.ids, ids)
        if body.point_mode == "corners":
            pids = (4 * np.asarray(ids)[:, None] + np.arange(4)).reshape(-1)
            uv = det.corners[idx].reshape(-1, 2)
        else:
            pids = np.asarray(ids, np.int64)
            uv = centers[idx]
        rows = [self._row_of[k][int(p)] for p in pids]
        return body.points[rows], uv, pids

    def _corner_observations(self, k: int, body: Body, det: FiducialDetections
                             ) -> tuple[FloatArray, FloatArray, IntArray]:
        """Model corners, their pixels and ids 4 m + c of body ``k``'s markers in one image."""
        seen = set(det.ids.tolist())
        ids = [m for m in body.marker_ids if m in seen]
        if not ids:
            return np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0, np.int64)
        model = np.concatenate([self._corner_model[k][m] for m in ids])
        uv = det.corners[np.searchsorted(det.ids, ids)].reshape(-1, 2)
        return model, uv, (4 * np.asarray(ids)[:, None] + np.arange(4)).reshape(-1)

    def _fit_reprojection(self, k: int, body: Body,
                          centers: dict[tuple[str, int], FloatArray],
                          fid: tuple[FiducialDetections, FiducialDetections],
                          tri: BodyResult, stamp_ns: int) -> BodyResult:
        """The ML pose on every image point (``pose_fit='reprojection'``), started from
        the triangulated fit ``tri`` when it succeeded, else from a one-camera PnP (4
        points in one image), else from the body's pose of a moment ago."""
        o = self.options
        assert self._reprojection is not None
        Xl, uvl, pl = self._observations(k, body, fid[0], centers[(body.dictionary, 0)])
        Xr, uvr, pr = self._observations(k, body, fid[1], centers[(body.dictionary, 1)])
        obs = StereoObservations(Xl, uvl, Xr, uvr)
        bias = o.bias_floor_px
        if body.point_mode == "center" and obs.n < 6:
            # Few markers in view: their corners (4 per marker) constrain the pose where
            # the centres cannot; corners carry the refined-corner bias (module docstring
            # of tracking.bodies), so the noise model's floor rises to _CORNER_BIAS_PX.
            cl, cr = (self._corner_observations(k, body, fid[s]) for s in (0, 1))
            obs = StereoObservations(cl[0], cl[1], cr[0], cr[1])
            pl, pr = cl[2], cr[2]
            bias = max(bias, _CORNER_BIAS_PX)
        if obs.n < 4:
            return tri if not tri.tracked else BodyResult(
                body.name, LOST, f"{obs.n} image points of {body.name} (4 needed)")
        sigma = self.sigma_px
        starts: list[tuple[FloatArray, FloatArray, float | None]] = []
        last = self._last_pose[k]
        if tri.tracked:
            starts.append((self._R_wl.T @ tri.R_world_body,
                           self._R_wl.T @ (tri.t_world_body - self._t_wl),
                           max(5.0 * np.hypot(sigma, bias), 1.0)))
        else:
            # Without a triangulated fit, several starts, the best fit kept: the pose of a
            # moment ago (Gauss-Newton's basin is wide) and a PnP on the corners of the
            # body's markers in each image (one marker's corners are planar-ambiguous).
            if last is not None and 0 <= stamp_ns - last[0] <= _RESTART_NS:
                starts.append((last[1], last[2], None))
            for side in (0, 1):
                model, uv, _ = self._corner_observations(k, body, fid[side])
                if not len(model):
                    continue
                try:
                    pnp = pose_from_points(self.left if side == 0 else self.right, model, uv,
                                           sigma_px=sigma)
                except CalibError:
                    continue
                R0, t0 = pnp.R_cam_body, pnp.t_cam_body
                if side == 1:
                    R0, t0 = self.R.T @ R0, self.R.T @ (t0 - self.T)
                starts.append((R0, t0, None))
        if not starts:
            return tri
        fit = None
        error = ""
        for R0, t0, screen in starts:
            try:
                f = self._reprojection.fit(obs, R0, t0, sigma_px=sigma, bias_px=bias,
                                           k_sigma=o.k_sigma, screen_px=screen)
            except CalibError as err:
                error = str(err)
                continue
            # fewer rejected points first, then the smaller chi-square
            if fit is None or (f.n_inliers, -f.chi2) > (fit.n_inliers, -fit.chi2):
                fit = f
        if fit is None:
            return BodyResult(body.name, LOST, f"inconsistent fit: {error}")
        if fit.dof > 0 and fit.chi2 > self._chi2_max(fit.dof):
            return BodyResult(body.name, LOST,
                              f"inconsistent fit: reprojection chi-square {fit.chi2:.1f} for "
                              f"{fit.dof} degrees of freedom (p < {o.consistency_p:g}); wrong "
                              "calibration or marker matching?")
        B = np.zeros((6, 6))
        B[:3, :3] = B[3:, 3:] = self._R_wl
        cov = B @ fit.covariance @ B.T
        sig = np.sqrt(np.max(np.linalg.eigvalsh(cov[:3, :3])))
        if not np.isfinite(sig) or sig > o.max_position_sigma_m:
            return BodyResult(body.name, LOST, f"pose undetermined: position sigma "
                              f"{sig:.3g} m > {o.max_position_sigma_m} m")
        rejected = tuple(sorted({int(p) for p in np.concatenate(
            [pl[~fit.inliers_left], pr[~fit.inliers_right]])}))
        self._last_pose[k] = (stamp_ns, fit.R, fit.t)
        return BodyResult(body.name, TRACKED, "", self._R_wl @ fit.R,
                          self._R_wl @ fit.t + self._t_wl, cov, fit.n_inliers, rejected,
                          tri.rms_m, fit.chi2)

    def _fit_body(self, k: int, body: Body, X: FloatArray, C: FloatArray, pid: IntArray,
                  one_camera: list[str]) -> BodyResult:
        o = self.options
        n_min = 3
        if len(X) < n_min:
            parts = [f"{len(X)} of {len(body)} points seen in both cameras ({n_min} needed)"]
            if one_camera:
                parts.append(f"markers seen in one camera only: {', '.join(one_camera)}")
            return BodyResult(body.name, LOST, "; ".join(parts))
        rows = np.array([self._row_of[k][int(p)] for p in pid])
        model = body.points[rows]
        try:
            fit = fit_rigid_robust(model, X, covariances=C, k_sigma=o.k_sigma)
        except (NotEnoughPointsError, DegenerateGeometryError) as err:
            return BodyResult(body.name, LOST, f"inconsistent fit: {err}")
        except CalibError as err:  # solver failure: never a pose
            return BodyResult(body.name, LOST, f"fit failed: {err}")
        d = np.asarray(fit.normalized_residuals)  # always set by fit_rigid_robust
        # The noise model with the detector's bias floor (reprojection mode, fiducials):
        # s^2 = sigma^2 + b^2 instead of sigma^2, for the gate and the covariance alike.
        inflate = self._bias_factor(body)
        chi = float(np.sum(d[fit.inliers] ** 2)) / inflate
        dof = 3 * fit.n_inliers - 6
        if dof > 0 and chi > self._chi2_max(dof):
            return BodyResult(body.name, LOST,
                              f"inconsistent fit: chi-square {chi:.1f} for {dof} degrees of "
                              f"freedom (p < {o.consistency_p:g}); wrong calibration or "
                              "marker matching?")
        sig = np.sqrt(np.max(np.linalg.eigvalsh(fit.covariance[:3, :3])))
        if not np.isfinite(sig) or sig > o.max_position_sigma_m:
            return BodyResult(body.name, LOST, f"pose undetermined: position sigma "
                              f"{sig:.3g} m > {o.max_position_sigma_m} m")
        rejected = tuple(int(pid[i]) for i in fit.dropped)
        return BodyResult(body.name, TRACKED, "", fit.R_world_body, fit.t_world_body,
                          fit.covariance * inflate, fit.n_inliers, rejected, fit.rms_m, chi)

    def _bias_factor(self, body: Body) -> float:
        """(sigma^2 + b^2) / sigma^2 of a fiducial body in reprojection mode, else 1."""
        if self._reprojection is None or body.kind != "aruco":
            return 1.0
        b = self.options.bias_floor_px
        if body.point_mode == "corners":
            b = max(b, _CORNER_BIAS_PX)
        return 1.0 + b**2 / self._sigma2

def left_to_world(world: WorldFrame | None) -> tuple[FloatArray, FloatArray]:
    """(R, t) with x_world = R x_left + t (the identity without a world frame)."""
    if world is None:
        return np.eye(3), np.zeros(3)
    R = world.R_left_world.T
    return R, -R @ world.t_left_world


class KinematicsStage:
    """The kinematics stage of a tracker: one estimator per body and the frame stamps.

    Shared by :class:`Tracker` and :class:`~calib_ros.tracking.monocular.MonocularTracker`
    (step 5 of the module docstring).

    Args:
        n_bodies: bodies tracked. options: the tracker's options (window_s, degree, mode).
    """

    def __init__(self, n_bodies: int, options: TrackerOptions) -> None:
        self.options = options
        self._estimators = [KinematicsEstimator(window_s=options.window_s,
                                                degree=options.degree, mode=options.mode)
                            for _ in range(n_bodies)]
        self._frame_stamps: deque[int] = deque(maxlen=_STAMP_MEMORY)

    def reset(self) -> None:
        """Forget the pose histories."""
        for e in self._estimators:
            e.clear()
        self._frame_stamps.clear()

    def step(self, stamp_ns: int, fits: Sequence[BodyResult]) -> list[BodyResult]:
        """The frame's body results (tracker order) with their kinematics attached (the
        bodies' fits done together where their windows agree: ``estimate_many``)."""
        if self._frame_stamps and stamp_ns < self._frame_stamps[-1]:
            self._frame_stamps.clear()  # time went backwards (bag loop, clock reset)
        self._frame_stamps.append(stamp_ns)
        query = self._query_stamp(stamp_ns)
        out = list(fits)
        todo: list[int] = []
        for k, r in enumerate(fits):
            est = self._estimators[k]
            if r.tracked:
                try:
                    est.add(stamp_ns, r.R_world_body, r.t_world_body)  # type: ignore[arg-type]
                except InputError:
                    est.clear()  # time went backwards (bag loop, clock reset): start over
                    est.add(stamp_ns, r.R_world_body, r.t_world_body)  # type: ignore[arg-type]
            elif self.options.mode == "causal":
                out[k] = _with_kinematics(r, None, "body lost: no kinematics (not extrapolated)")
                continue
            if query is None:
                out[k] = _with_kinematics(r, None, f"centered: no frame "
                                          f"{self.options.window_s / 2:g} s old yet")
                continue
            todo.append(k)
        if todo:
            kins = estimate_many([self._estimators[k] for k in todo], query)
            for k, kin in zip(todo, kins, strict=True):
                out[k] = _with_kinematics(fits[k], None, str(kin)) \
                    if isinstance(kin, NotEnoughSamplesError) else \
                    _with_kinematics(fits[k], kin, "")
        return out

    def _query_stamp(self, stamp_ns: int) -> int | None:
        """Time of this frame's kinematics: the frame itself (causal), or the newest frame at
        least window_s / 2 older (centered), so every estimate is stamped with an image time."""
        if self.options.mode == "causal":
            return stamp_ns
        limit = stamp_ns - int(5e8 * self.options.window_s)
        for s in reversed(self._frame_stamps):
            if s <= limit:
                return s
        return None


def _with_kinematics(r: BodyResult, kin: BodyKinematics | None, reason: str) -> BodyResult:
    return BodyResult(r.name, r.status, r.reason, r.R_world_body, r.t_world_body, r.covariance,
                      r.n_points, r.rejected_ids, r.rms_m, r.chi2, kin, reason, r.single_camera)


# ----------------------------------------------------------------------------- files


def load_bodies(path: Path | str) -> tuple[Body, ...]:
    """Bodies of a ``bodies.yaml`` (strict YAML: duplicate keys are errors).

    Raises:
        InputError: unreadable file or invalid bodies (the message names file and body).
    """
    from calib_ros.io.yaml_util import load_yaml_file

    p = Path(path)
    return bodies_from_mapping(load_yaml_file(p), source=str(p))


def load_stereo_calibration(folder: Path | str
                            ) -> tuple[CameraModel, CameraModel, FloatArray, FloatArray]:
    """(left, right, R, T) from ``left.yaml``, ``right.yaml``, ``stereo.yaml`` in ``folder``.

    Raises:
        CalibrationFileError: a missing or malformed file.
    """
    from calib_ros.io.camera_yaml import read_camera_yaml, read_stereo_yaml

    d = Path(folder)
    if not d.is_dir():
        raise CalibrationFileError(f"{d} is not a folder; `calibration` takes the folder "
                                   "holding left.yaml, right.yaml and stereo.yaml")
    left = read_camera_yaml(d / "left.yaml").camera
    right = read_camera_yaml(d / "right.yaml").camera
    R, T = read_stereo_yaml(d / "stereo.yaml")
    return left, right, R, T


def load_world_frame(path: Path | str) -> WorldFrame:
    """A world frame YAML: ``frame_id``, ``t`` (3, m) and ``R`` (9, row-major) or ``rvec`` (3):
    the pose of the world in the left camera, x_left = R x_world + t; optional ``gravity``
    (3 numbers: its direction in the world frame, any length).

    Raises:
        InputError: unreadable or malformed.
    """
    from calib_ros.io.yaml_util import load_yaml_file

    p = Path(path)
    d = load_yaml_file(p)
    if not isinstance(d, dict) or "t" not in d or ("R" not in d and "rvec" not in d):
        raise InputError(f"{p}: a world frame needs frame_id, t (3 numbers, m) and R (9 "
                         "numbers) or rvec (3 numbers): the pose of the world in the left camera")
    try:
        R = np.array(d["R"], float).reshape(3, 3) if "R" in d else \
            rotvec_to_matrix(np.array(d["rvec"], float).reshape(3))
        t = np.array(d["t"], float).reshape(3)
        g = None if d.get("gravity") is None else np.array(d["gravity"], float).reshape(3)
    except (TypeError, ValueError) as err:
        raise InputError(f"{p}: malformed world pose ({err})") from None
    try:
        return WorldFrame(str(d.get("frame_id", "world")), R, t, g)
    except InputError as err:
        raise InputError(f"{p}: {err}") from None


__all__ = [
    "DEFAULT_FRAME_ID",
    "LOST",
    "TRACKED",
    "BodyResult",
    "FrameCounters",
    "FrameResult",
    "KinematicsStage",
    "StageTimings",
    "Tracker",
    "TrackerOptions",
    "WorldFrame",
    "left_to_world",
    "load_bodies",
    "load_stereo_calibration",
    "load_world_frame",
]
