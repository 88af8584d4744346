"""What the tracker returns and takes: options, world frame, per-frame and per-body results.

The data classes of :mod:`calib_ros.tracking.tracker` (re-exported there): plain frozen
records over numpy arrays, no pipeline logic (METHODS.md section 7).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Generic, TypeVar

import numpy as np
from numpy.typing import NDArray

from calib_ros.core.errors import InputError
from calib_ros.core.rotation import matrix_to_quaternion
from calib_ros.tracking.kinematics import MODES, BodyKinematics

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
T = TypeVar("T")

TRACKED = "tracked"
LOST = "lost"
POSE_FITS = ("reprojection", "triangulation")
FIDUCIAL_OBSERVATIONS = ("corners", "model")
DEFAULT_FRAME_ID = "left_camera_optical_frame"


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
        window_s: kinematics window length (s).
        degree: degree of the kinematics window's polynomial fit.
        mode: kinematics mode: ``causal`` (live) or ``centered`` (delayed by window_s / 2).
        epipolar_tol_px: dot matching tolerance on rectified rows (px).
        min_depth_m: nearest working depth (bounds the dot disparity search).
        dot_distance_tol_m: floor of the distance tolerance when labelling dots (m); the
            tolerance is the larger of this and k_sigma sigmas of each distance.
        refine_win_px: fiducial corner refinement half window (px).
        dot_min_area_px: smallest accepted dot blob area (px).
        dot_max_area_px: largest accepted dot blob area (px).
        world: world frame (None: the left optical frame).
        left_frame_id: name of the left optical frame (the default world frame).
        pose_fit: fiducial bodies: ``reprojection`` (default: the ML pose on every image
            point of either camera, :mod:`calib_ros.tracking.reprojection`, where a marker
            is seen by one camera only or the rigid fit fails; started from the rigid fit,
            the pose of a moment ago or a one-camera PnP; the noise model has the bias
            floor) or ``triangulation`` (the rigid fit of the points seen by both cameras
            only; its points' covariances have the bias floor too). Dot bodies always
            triangulate.
        bias_floor_px: the detector's bias floor b (px) of fiducial centres in the noise
            model s^2 = sigma_px^2 + b^2 (covariance, outlier test and chi-square gate of
            the reprojection fit and of the triangulated rigid fit; at least 0.2 px for
            corners; METHODS.md eq. 3d); the per-body path raises it per body to what its
            fits' residuals say (METHODS.md eq. 20e).
        dot_bias_floor_px: the same floor of dot centroids in the noise model of their
            triangulated points: the part of their error the epipolar noise estimate cannot
            see (shared by the two images and by a body's dots; METHODS.md section 7a).
        dot_disc_offset: move each dot centroid to the image of the disc's centre
            (``detect_dots(camera=)``, METHODS.md eq. 3f: the perspective and lens offset of a
            round marker's image, 0.0014 / 0.0028 px rms on the 640x480 / 1280x720 bench
            scenes; a real camera's image has it). On by default (section 7a: without it the
            1280x720 bench scene's dot bodies are optimistic, NEES 3.2-4.4, one 84 % inside
            the 95 % ellipsoid); False: the plain centroids.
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
    dot_bias_floor_px: float = 0.0025
    dot_disc_offset: bool = True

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
        for name in ("bias_floor_px", "dot_bias_floor_px"):
            b = getattr(self, name)
            if not (np.isfinite(b) and b >= 0):
                raise InputError(f"{name} must be >= 0 px, got {b}")

    @property
    def frame_id(self) -> str:
        """The world frame id of every result."""
        return self.world.frame_id if self.world is not None else self.left_frame_id


@dataclass(frozen=True, slots=True)
class StageTimings:
    """Time of each stage of one frame (ms).

    Wall time unless :attr:`Tracker.clock` says otherwise: ``fitting_ms`` the pose
    estimation, ``gate_ms`` the consistency gate of the batched poses (chi-square, position
    sigma, the results built).
    """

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
        fiducials_left: fiducials detected in the left image (all dictionaries).
        fiducials_right: fiducials detected in the right image (all dictionaries).
        fiducials_left_only: body markers seen in the left camera only.
        fiducials_right_only: body markers seen in the right camera only.
        fiducials_unknown: detected ids that belong to no body.
        dots_left: dots detected in the left image.
        dots_right: dots detected in the right image.
        dot_candidates: epipolar-compatible left/right dot pairs.
        points_triangulated: points triangulated (fiducial points + dot candidates).
        points_rejected: points rejected (reprojection error above k sigma, rigid-fit
            outliers, and degenerate rays in the frames whose points a pose needed).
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
        rms_m: RMS of the fit residuals (m), 0 when lost (a reprojection fit: its RMS
            pixel residual at the body's depth, rms_px z / f).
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
        """Whether the body was posed in this frame (status ``tracked``)."""
        return self.status == TRACKED

    def pose(self) -> tuple[FloatArray, FloatArray]:
        """The pose of a tracked body, x_world = R x_body + t.

        Returns:
            ``(R_world_body, t_world_body)``: (3, 3) rotation and (3,) translation (m).

        Raises:
            InputError: the result has no pose (a lost body).
        """
        if self.R_world_body is None or self.t_world_body is None:
            raise InputError(f"body {self.name!r} has no pose (status {self.status!r})")
        return self.R_world_body, self.t_world_body

    @property
    def quaternion(self) -> FloatArray | None:
        """(4,) orientation (x, y, z, w), w >= 0, or None when lost."""
        return None if self.R_world_body is None else matrix_to_quaternion(self.R_world_body)

    @property
    def position_sigma_m(self) -> FloatArray | None:
        """(3,) standard deviations of x, y, z (m), or None when lost."""
        return None if self.covariance is None else np.sqrt(np.diag(self.covariance)[:3])


#: The arrays of a frame's point cloud: points (K, 3), covariances (K, 3, 3), body index
#: (K,) and point id (K,).
Cloud = tuple[FloatArray, FloatArray, IntArray, IntArray]


class Lazy(Generic[T]):
    """A value computed on the first :meth:`get`, then kept.

    A frame's triangulated points (:attr:`FrameResult.cloud`): the batched reprojection
    fit poses fiducial bodies from the image points directly, so their triangulated points
    are an output only (the node's point cloud, a viewer), triangulated by whoever reads
    them first, once.

    Args:
        make: computes the value (called once, on the first :meth:`get`).
    """

    __slots__ = ("_make", "_value")

    def __init__(self, make: Callable[[], T]) -> None:
        self._make: Callable[[], T] | None = make
        self._value: T | None = None

    @property
    def ready(self) -> bool:
        """Whether the value has been computed."""
        return self._make is None

    def get(self) -> T:
        """The value (computed on the first call)."""
        if self._make is not None:
            self._value, self._make = self._make(), None
        return self._value  # type: ignore[return-value]


@dataclass(frozen=True, slots=True, eq=False)
class FrameResult:
    """Everything one stereo frame gave.

    Attributes:
        stamp_ns: the left image stamp (exposure time), ns.
        frame_id: world frame of every pose, point and kinematic quantity.
        bodies: one BodyResult per body, in the tracker's body order.
        cloud: the accepted triangulated points (:attr:`points` and the following
            properties), triangulated when first read where the poses did not need them.
        sigma_px: pixel noise used for the covariances (px).
        timings: per-stage wall times.
        counters: detections, rejections.
    """

    stamp_ns: int
    frame_id: str
    bodies: tuple[BodyResult, ...]
    cloud: Lazy[Cloud]
    sigma_px: float
    timings: StageTimings
    counters: FrameCounters

    @property
    def points(self) -> FloatArray:
        """(K, 3) accepted triangulated points, world frame (m)."""
        return self.cloud.get()[0]

    @property
    def point_covariances(self) -> FloatArray:
        """(K, 3, 3) their covariances (m^2)."""
        return self.cloud.get()[1]

    @property
    def point_body(self) -> IntArray:
        """(K,) body index of each point (-1: an unlabelled dot candidate)."""
        return self.cloud.get()[2]

    @property
    def point_ids(self) -> IntArray:
        """(K,) model point id within its body (-1 when unlabelled)."""
        return self.cloud.get()[3]

    def body(self, name: str) -> BodyResult:
        """The result of the body called ``name``.

        Args:
            name: the body's name (as in the tracker's bodies).

        Returns:
            That body's BodyResult.

        Raises:
            InputError: no such body.
        """
        for b in self.bodies:
            if b.name == name:
                return b
        raise InputError(f"no body {name!r}; bodies are {[b.name for b in self.bodies]}")

    @property
    def n_tracked(self) -> int:
        """The number of bodies tracked in this frame."""
        return sum(b.tracked for b in self.bodies)


def left_to_world(world: WorldFrame | None) -> tuple[FloatArray, FloatArray]:
    """The transform from the left optical frame to the world frame.

    Args:
        world: the world frame's pose in the left camera, or None (the left optical frame).

    Returns:
        ``(R, t)``, (3, 3) and (3,) (m), with x_world = R x_left + t (the identity
        without a world frame).
    """
    if world is None:
        return np.eye(3), np.zeros(3)
    R = world.R_left_world.T
    return R, -R @ world.t_left_world


__all__ = [
    "DEFAULT_FRAME_ID",
    "FIDUCIAL_OBSERVATIONS",
    "LOST",
    "POSE_FITS",
    "TRACKED",
    "BodyResult",
    "FrameCounters",
    "FrameResult",
    "Lazy",
    "StageTimings",
    "TrackerOptions",
    "WorldFrame",
    "left_to_world",
]
