"""Library API of the tracking pipeline: track a stereo bag, get one frozen record.

``track_bag`` runs :class:`calib_ros.tracking.tracker.Tracker` (the pipeline the tracker
node uses) over every synchronized stereo pair of a bag (or
:class:`~calib_ros.tracking.monocular.MonocularTracker` over the left images), then
estimates each body's kinematics over its whole pose history
(:func:`~calib_ros.tracking.kinematics.estimate_trajectory`, ``centered`` by default: the
best offline estimate; ``causal`` reproduces the live node) at every frame stamp within
``window_s / 4`` of a tracked pose (so a short occlusion still gets velocities, flagged
``lost`` with the fit's variances), and derives the inverse-dynamics export
(:mod:`calib_ros.tracking.export`). With a tracking ``truth.yaml`` beside the bag, the
record carries the errors against it. Writers of the record: :mod:`calib_ros.tracking.poses`.

No argparse and no ROS here: a notebook or a lab pipeline calls ``track_bag`` directly::

    from calib_ros.tracking import track_bag
    run = track_bag("bags/tracking", calibration="bags/tracking",
                    bodies="bags/tracking/bodies.yaml")
    print(run.summary())
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import BagError, InputError
from calib_ros.tracking.bodies import Body
from calib_ros.tracking.export import DynamicsExport, dynamics_export
from calib_ros.tracking.kinematics import MODES, KinematicsTrajectory, estimate_trajectory
from calib_ros.tracking.monocular import MonocularTracker
from calib_ros.tracking.tracker import (
    FrameResult,
    Tracker,
    TrackerOptions,
    WorldFrame,
    load_bodies,
    load_stereo_calibration,
    load_world_frame,
)

FloatArray = NDArray[np.float64]

DEFAULT_LEFT_TOPIC = "/stereo/left/image_raw"
DEFAULT_RIGHT_TOPIC = "/stereo/right/image_raw"
POINTS = ("origin", "center_of_mass")
STAGES = ("detection", "matching", "triangulation", "fitting", "kinematics")
#: 95 % quantile of chi-square with 3 degrees of freedom (the position error ellipsoid).
_CHI2_3_95 = float(chi2.ppf(0.95, 3))

Calibration = tuple[CameraModel, CameraModel, FloatArray, FloatArray]


@dataclass(frozen=True, slots=True, eq=False)
class BodyTrack:
    """One body over a whole bag.

    Attributes:
        name: body name.
        body: its model.
        n_frames: stereo frames processed.
        n_tracked: frames where the body was posed.
        lost: (stamp_ns, reason) of every frame where it was lost.
        trajectory: smoothed kinematics (None: too few poses for a fit).
        export: the inverse-dynamics export of ``trajectory`` (None likewise).
        errors: errors against a tracking truth.yaml ({} without one); keys as
            :func:`truth_errors`.
    """

    name: str
    body: Body
    n_frames: int
    n_tracked: int
    lost: tuple[tuple[int, str], ...]
    trajectory: KinematicsTrajectory | None
    export: DynamicsExport | None
    errors: dict[str, Any] = field(default_factory=dict)

    @property
    def n_kinematics(self) -> int:
        """Frames with velocities and accelerations."""
        return 0 if self.trajectory is None else len(self.trajectory.stamps_ns)


@dataclass(frozen=True, slots=True, eq=False)
class TrackRun:
    """Everything one ``track_bag`` call gave.

    Attributes:
        bag: the bag tracked.
        frame_id: world frame of every quantity.
        cameras: ``stereo`` or ``single``.
        mode: kinematics fit, ``centered`` or ``causal``.
        window_s: kinematics window (s).
        degree: local polynomial degree of the kinematics fit.
        point: ``origin`` or ``center_of_mass`` (the point of the export's v_c, a_c).
        gravity: (3,) unit gravity direction in the world frame, or None.
        sigma_px: the pixel noise at the end of the run (px).
        frames: per-frame tracker results, in bag order.
        tracks: one :class:`BodyTrack` per body, in the bodies' order.
        median_ms: median wall time per stage and frame (ms), keys :data:`STAGES`.
        seconds: wall time of the whole run (s).
    """

    bag: Path
    frame_id: str
    cameras: str
    mode: str
    window_s: float
    degree: int
    point: str
    gravity: FloatArray | None
    sigma_px: float
    frames: tuple[FrameResult, ...]
    tracks: tuple[BodyTrack, ...]
    median_ms: dict[str, float]
    seconds: float

    @property
    def bodies(self) -> tuple[Body, ...]:
        """The bodies tracked."""
        return tuple(t.body for t in self.tracks)

    def track(self, name: str) -> BodyTrack:
        """The track of the body called ``name``.

        Args:
            name: the body name.

        Returns:
            Its track.

        Raises:
            InputError: no such body.
        """
        for t in self.tracks:
            if t.name == name:
                return t
        raise InputError(f"no body {name!r}; bodies are {[t.name for t in self.tracks]}")

    def summary(self) -> dict[str, Any]:
        """A JSON-ready summary (what ``calib-ros track --json`` prints)."""
        out: dict[str, Any] = {
            "bag": str(self.bag), "frames": len(self.frames), "frame_id": self.frame_id,
            "cameras": self.cameras, "mode": self.mode, "window_s": self.window_s,
            "degree": self.degree, "point": self.point,
            "gravity": None if self.gravity is None else self.gravity.tolist(),
            "sigma_px": self.sigma_px, "median_ms": dict(self.median_ms),
            "seconds": self.seconds, "bodies": {}}
        for k, t in enumerate(self.tracks):
            d: dict[str, Any] = {
                "frames": t.n_frames, "tracked": t.n_tracked,
                "with_kinematics": t.n_kinematics,
                "points_rejected": sum(len(r.bodies[k].rejected_ids) for r in self.frames)}
            if t.lost:
                d["first_lost_reason"] = t.lost[0][1]
            d.update(t.errors)
            out["bodies"][t.name] = d
        return out


def _resolve_calibration(calibration: Path | str | Calibration) -> Calibration:
    if isinstance(calibration, (str, Path)):
        return load_stereo_calibration(calibration)
    try:
        left, right, R, T = calibration
    except (TypeError, ValueError):
        raise InputError("calibration must be a folder (left.yaml, right.yaml, stereo.yaml) "
                         "or a tuple (left, right, R, T)") from None
    return left, right, np.asarray(R, float), np.asarray(T, float)


def _resolve_bodies(bodies: Path | str | Sequence[Body]) -> tuple[Body, ...]:
    if isinstance(bodies, (str, Path)):
        return load_bodies(bodies)
    out = tuple(bodies)
    if not all(isinstance(b, Body) for b in out):
        raise InputError("bodies must be a bodies.yaml path or a sequence of Body")
    return out


def _resolve_world(world: Path | str | WorldFrame | None) -> WorldFrame | None:
    if world is None or isinstance(world, WorldFrame):
        return world
    return load_world_frame(world)


def track_bag(bag: Path | str, *, calibration: Path | str | Calibration,
              bodies: Path | str | Sequence[Body], world: Path | str | WorldFrame | None = None,
              mode: str = "centered", window_s: float = 0.35, degree: int = 3,
              sigma_px: float | None = None, single_camera: bool = False,
              left_topic: str = DEFAULT_LEFT_TOPIC, right_topic: str = DEFAULT_RIGHT_TOPIC,
              slop_ms: float | None = None, point: str = "origin",
              gravity: Sequence[float] | FloatArray | None = None,
              truth: Path | str | bool = True,
              progress: Callable[[int, int], None] | None = None) -> TrackRun:
    """Track rigid bodies through a stereo bag (module docstring).

    Args:
        bag: rosbag2 folder or bare ``.mcap``.
        calibration: folder with left.yaml, right.yaml, stereo.yaml, or (left, right, R, T).
        bodies: a bodies.yaml path or the bodies.
        world: world frame (a world.yaml path or a WorldFrame); None: the left optical frame.
        mode: kinematics fit, ``centered`` (offline) or ``causal`` (as live).
        window_s: kinematics window (s). The defaults (0.35 s, cubic) suit the centered
            offline fit at 30 Hz: on a symmetric window the cubic's acceleration equals the
            quadratic's and its rates lose the quadratic's truncation bias
            (``bench/bench_tracker_baseline.py`` prints both); the live node's causal fit
            keeps 0.25 s, quadratic.
        degree: local polynomial degree of the kinematics fit (2 or 3).
        sigma_px: pixel noise (px); None: estimated online (stereo).
        single_camera: left camera only (fiducial bodies by PnP).
        left_topic: left image topic.
        right_topic: right image topic.
        slop_ms: stereo pairing tolerance (ms); None: half a frame.
        point: ``origin`` or ``center_of_mass`` (from the bodies file): the body point
            whose velocity and acceleration the export gives.
        gravity: (3,) gravity direction in the world frame; default the world file's.
        truth: compare with the tracking truth.yaml beside the bag (True), a given truth
            file (path), or not at all (False).
        progress: called with (pairs done, pairs expected) after every pair.

    Raises:
        InputError: bad options, a calibration not matching the images, invalid bodies.
        BagError: missing topics or no synchronized pair.
    """
    t_start = time.perf_counter()
    if mode not in MODES:
        raise InputError(f"mode must be one of {MODES}, got {mode!r}")
    if point not in POINTS:
        raise InputError(f"point must be one of {POINTS}, got {point!r}")
    bag = Path(bag)
    left, right, R, T = _resolve_calibration(calibration)
    body_list = _resolve_bodies(bodies)
    if point == "center_of_mass":
        missing = [b.name for b in body_list if b.center_of_mass_m is None]
        if missing:
            raise InputError(f"point='center_of_mass' but bodies {missing} have no "
                             "center_of_mass in the bodies file; add it or use point='origin'")
    wf = _resolve_world(world)
    g = None
    if gravity is not None:
        g = np.asarray(gravity, float).reshape(-1)
        if g.shape != (3,) or not np.isfinite(g).all() or not np.linalg.norm(g) > 0:
            raise InputError(f"gravity must be 3 finite numbers, not all zero, got {gravity!r}")
        g = g / np.linalg.norm(g)
    elif wf is not None and wf.gravity is not None:
        g = wf.gravity
    options = TrackerOptions(sigma_px=sigma_px, window_s=window_s, degree=degree,
                             mode="causal", world=wf)
    tracker: Tracker | MonocularTracker
    if single_camera:
        if sigma_px is None:  # no stereo residuals to estimate it from
            options = replace(options, sigma_px=options.initial_sigma_px)
        tracker = MonocularTracker(left, body_list, options=options)
    else:
        tracker = Tracker(left, right, R, T, body_list, options=options)
    frames = _run_frames(bag, tracker, left_topic, right_topic, slop_ms, progress)
    trajectories = _trajectories(frames, body_list, mode=mode, window_s=window_s,
                                 degree=degree)
    truth_data = _load_truth(bag, truth)
    tracks = []
    for k, b in enumerate(body_list):
        tr = trajectories[k]
        c = b.center_of_mass_m if point == "center_of_mass" else None
        ex = None if tr is None else dynamics_export(tr, point_body=c, gravity=g)
        lost = tuple((r.stamp_ns, r.bodies[k].reason) for r in frames if not r.bodies[k].tracked)
        track = BodyTrack(b.name, b, len(frames), len(frames) - len(lost), lost, tr, ex)
        if truth_data is not None:
            track = replace(track, errors=truth_errors(truth_data, frames, k, track))
        tracks.append(track)
    timing = np.array([[r.timings.detection_ms, r.timings.matching_ms,
                        r.timings.triangulation_ms, r.timings.fitting_ms,
                        r.timings.kinematics_ms] for r in frames])
    median = dict(zip(STAGES, np.median(timing, axis=0).tolist(), strict=True))
    return TrackRun(bag, tracker.frame_id, "single" if single_camera else "stereo", mode,
                    float(window_s), int(degree), point, g, tracker.sigma_px, tuple(frames),
                    tuple(tracks), median, time.perf_counter() - t_start)


def _run_frames(bag: Path, tracker: Tracker | MonocularTracker, left_topic: str,
                right_topic: str, slop_ms: float | None,
                progress: Callable[[int, int], None] | None) -> list[FrameResult]:
    from calib_ros.io.bags import open_bag, read_stereo

    info = open_bag(bag)
    missing = [t for t in (left_topic, right_topic) if t not in info.topics]
    if missing:
        raise BagError(f"{bag} has no topic {', '.join(missing)}; its image topics are "
                       f"{info.image_topics}; set left_topic / right_topic")
    slop = None if slop_ms is None else int(slop_ms * 1e6)
    stream = read_stereo(bag, left_topic=left_topic, right_topic=right_topic, slop_ns=slop)
    total = info.topics[left_topic].count
    frames: list[FrameResult] = []
    for frame in stream:
        frames.append(tracker.process(frame.stamp_ns, frame.left.grey(), frame.right.grey()))
        if progress is not None:
            progress(len(frames), total)
    if not frames:
        raise BagError(f"no stereo pair in {bag}: no left and right stamps within the "
                       f"pairing tolerance of {stream.slop_ns / 1e6:.1f} ms ({stream.stats}); "
                       "check that the cameras are synchronized or raise slop_ms")
    return frames


def _trajectories(frames: Sequence[FrameResult], bodies: Sequence[Body], *, mode: str,
                  window_s: float, degree: int) -> list[KinematicsTrajectory | None]:
    """Per body the kinematics from its tracked poses, queried at every frame stamp."""
    out: list[KinematicsTrajectory | None] = []
    all_stamps = np.array([r.stamp_ns for r in frames], np.int64)
    queries = all_stamps[np.concatenate([[True], np.diff(all_stamps) > 0])] \
        if np.all(np.diff(all_stamps) >= 0) else None
    for k in range(len(bodies)):
        tracked = [r for r in frames if r.bodies[k].tracked]
        if len(tracked) < degree + 2:
            out.append(None)
            continue
        stamps = np.array([r.stamp_ns for r in tracked], np.int64)
        if np.any(np.diff(stamps) <= 0):  # a looping bag: kinematics of the tracked frames
            out.append(None)
            continue
        Rs = np.array([r.bodies[k].R_world_body for r in tracked])
        ts = np.array([r.bodies[k].t_world_body for r in tracked])
        covs = [r.bodies[k].covariance for r in tracked]
        # the derivatives' noise from the poses' covariances (METHODS.md eq. 21c)
        C = None if any(c is None for c in covs) else np.array(covs)
        tr = estimate_trajectory(stamps, Rs, ts, window_s=window_s, degree=degree, mode=mode,
                                 query_stamps_ns=queries, covariances=C)
        out.append(tr if len(tr.stamps_ns) else None)
    return out


# ----------------------------------------------------------------------------- truth


def _load_truth(bag: Path, truth: Path | str | bool) -> Any:
    from calib_ros.io.truth import TRACKING_TRUTH_KIND as TRUTH_KIND
    from calib_ros.io.truth import tracking_truth_from_mapping
    from calib_ros.io.yaml_util import load_yaml_file

    if truth is False:
        return None
    if truth is True:
        folder = bag if bag.is_dir() else bag.parent
        path = folder / "truth.yaml"
        if not path.is_file():
            return None
        data = load_yaml_file(path)
        if not isinstance(data, dict) or data.get("kind") != TRUTH_KIND:
            return None  # a calibration truth beside the bag: nothing to compare
    else:
        path = Path(truth)
        data = load_yaml_file(path)
    return tracking_truth_from_mapping(data, source=str(path))


def _rmse(e: FloatArray) -> float | None:
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1)))) if len(e) else None


def truth_errors(truth: Any, frames: Sequence[FrameResult], k: int,
                 track: BodyTrack) -> dict[str, Any]:
    """Errors of body ``k`` against a :class:`~calib_ros.io.truth.TrackingTruth`.

    Keys: ``position_rmse_m``, ``rotation_rmse_deg`` (the per-frame poses);
    ``position_nees`` (mean e^T C^-1 e of the per-frame position over its covariance, 3
    when honest) and ``position_inside_95`` (fraction inside the 95 % ellipsoid);
    ``velocity_rmse_mps``, ``angular_velocity_rmse_radps``, ``accel_rmse_mps2``,
    ``angular_accel_rmse_radps2`` (the smoothed kinematics) and, for each of these four,
    ``<key>_within_2_sigma``: the fraction of per-axis errors within 2 of the estimate's
    standard deviations (about 0.95 when the sigmas are honest). None where nothing to
    compare.

    Args:
        truth: the :class:`~calib_ros.io.truth.TrackingTruth` of the bag.
        frames: the tracker's per-frame results.
        k: index of the body in the frames' results.
        track: the body's track (its name and smoothed kinematics).

    Returns:
        The errors by key; {} when the truth has no state for the body.

    Raises:
        InputError: a tracked frame result without a pose.
    """
    from calib_ros.core.rotation import rotation_angle

    st = truth.states.get(track.name)
    if st is None:
        return {}
    index = {int(s): i for i, s in enumerate(truth.stamps_ns)}
    pos, rot, nees = [], [], []
    for r in frames:
        br, i = r.bodies[k], index.get(r.stamp_ns)
        if not br.tracked or i is None:
            continue
        R, t, C = br.R_world_body, br.t_world_body, br.covariance
        if R is None or t is None or C is None:
            raise InputError(f"frame {r.stamp_ns}: body {br.name!r} is tracked but has no pose")
        e = t - st["position"][i]
        pos.append(e)
        nees.append(float(e @ np.linalg.solve(C[:3, :3], e)))
        rot.append(rotation_angle(R @ st["R"][i].T))
    d: dict[str, Any] = {
        "position_rmse_m": _rmse(np.array(pos).reshape(-1, 3)),
        "rotation_rmse_deg": float(np.degrees(np.sqrt(np.mean(np.square(rot))))) if rot
        else None,
        "position_nees": float(np.mean(nees)) if nees else None,
        "position_inside_95": float(np.mean(np.array(nees) <= _CHI2_3_95)) if nees else None}
    tr = track.trajectory
    rows = ([(j, index.get(int(s))) for j, s in enumerate(tr.stamps_ns)]
            if tr is not None else [])
    rows = [(j, i) for j, i in rows if i is not None]
    sig = tr.sigmas if tr is not None else None
    for key, est, true, srow in (("velocity_rmse_mps", "velocities", "velocity", 2),
                                 ("angular_velocity_rmse_radps", "angular_velocities",
                                  "angular_velocity", 4),
                                 ("accel_rmse_mps2", "accelerations", "acceleration", 3),
                                 ("angular_accel_rmse_radps2", "angular_accelerations",
                                  "angular_acceleration", 5)):
        if tr is None or sig is None or not rows:
            d[key] = d[f"{key}_within_2_sigma"] = None
            continue
        jj = np.array([j for j, _ in rows])
        e = np.array([getattr(tr, est)[j] - st[true][i] for j, i in rows])
        d[key] = _rmse(e)
        s = sig[jj, srow]
        ok = np.isfinite(s)
        d[f"{key}_within_2_sigma"] = float(np.mean(np.abs(e[ok]) <= 2.0 * s[ok])) \
            if ok.any() else None
    return d


__all__ = ["DEFAULT_LEFT_TOPIC", "DEFAULT_RIGHT_TOPIC", "POINTS", "STAGES", "BodyTrack",
           "TrackRun", "track_bag", "truth_errors"]
