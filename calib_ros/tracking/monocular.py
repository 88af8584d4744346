"""Single-camera tracking (METHODS.md section 7): a lab with one camera still gets poses.

:class:`MonocularTracker` poses fiducial bodies by PnP (:mod:`calib_ros.tracking.pnp`:
SQPnP then the ML refinement, with the covariance that says how uncertain depth is with
one camera); results are flagged as single-camera wherever they are published.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import CalibError, InputError
from calib_ros.tracking.bodies import Body, check_bodies
from calib_ros.tracking.markers import FiducialDetections, _gray, detect_fiducials
from calib_ros.tracking.pnp import MonocularPose, points_on_plane, pose_from_points
from calib_ros.tracking.tracker import (
    LOST,
    TRACKED,
    BodyResult,
    FrameCounters,
    FrameResult,
    KinematicsStage,
    Lazy,
    StageTimings,
    TrackerOptions,
    left_to_world,
)

FloatArray = NDArray[np.float64]


class MonocularTracker:
    """Single-camera mode (METHODS.md 7): fiducial bodies posed by PnP from one camera.

    For a lab with one camera: each body needs at least 4 visible model points (one
    fiducial in ``corners`` mode, or 4 fiducials in ``center`` mode). Results carry
    ``single_camera=True``; depth is much less certain than with a stereo pair, and the
    covariance says so. Kinematics (:class:`~calib_ros.tracking.tracker.KinematicsStage`),
    world frame and lost/reacquired logic are the stereo tracker's. Dot bodies need a
    second camera (they are labelled by 3-D distances).

    Args:
        camera: the camera (raw, distorted images).
        bodies: the fiducial bodies.
        options: :class:`~calib_ros.tracking.tracker.TrackerOptions` (``sigma_px`` None:
            ``initial_sigma_px``; one camera has no residual to estimate it from).

    Raises:
        InputError: dot bodies, or invalid bodies.
    """

    def __init__(self, camera: CameraModel, bodies: Sequence[Body], *,
                 options: TrackerOptions | None = None) -> None:
        self.options = options or TrackerOptions()
        self.camera = camera
        self.bodies = tuple(bodies)
        dots = [b.name for b in self.bodies if b.kind != "aruco"]
        if dots:
            raise InputError(f"bodies {dots} use dot markers, which need two cameras (they are "
                             "labelled by 3-D distances); use fiducials for one camera")
        check_bodies(self.bodies)
        self._dictionaries = sorted({b.dictionary for b in self.bodies})
        self._row_of = [{int(p): i for i, p in enumerate(b.point_ids)} for b in self.bodies]
        self._R_wl, self._t_wl = left_to_world(self.options.world)
        self._kin = KinematicsStage(len(self.bodies), self.options)

    @property
    def frame_id(self) -> str:
        """World frame id of every result."""
        return self.options.frame_id

    @property
    def sigma_px(self) -> float:
        """The pixel noise used (px)."""
        o = self.options
        return float(o.sigma_px if o.sigma_px is not None else o.initial_sigma_px)

    def reset(self) -> None:
        """Forget the pose histories."""
        self._kin.reset()

    def process(self, stamp_ns: int, left_gray: NDArray[np.generic],
                right_gray: NDArray[np.generic] | None = None) -> FrameResult:
        """Track the bodies in one image (``right_gray`` is ignored).

        Args:
            stamp_ns: the image stamp (ns).
            left_gray: the camera's image (grey or BGR, uint8).
            right_gray: ignored (the stereo tracker's signature).

        Returns:
            The frame's result (poses with ``single_camera=True``; no triangulated points).

        Raises:
            InputError: an image whose size differs from the calibration's.
        """
        o = self.options
        t0 = time.perf_counter()
        g = _gray(left_gray)
        if (g.shape[1], g.shape[0]) != self.camera.image_size:
            raise InputError(
                f"image is {g.shape[1]}x{g.shape[0]} but the calibration is for "
                f"{self.camera.image_size[0]}x{self.camera.image_size[1]}; use the calibration "
                "of this camera at this resolution")
        fid = {d: detect_fiducials(g, d, refine_win_px=o.refine_win_px, camera=self.camera)
               for d in self._dictionaries}
        t1 = time.perf_counter()
        sigma = self.sigma_px
        # (the centres once per frame: on a fisheye each is a fitted square, eq. 20g)
        centers = {d: fid[d].centers_for(self.camera)
                   for d in {b.dictionary for b in self.bodies if b.point_mode != "corners"}}
        fits = [self._fit(k, body, fid, centers, sigma) for k, body in enumerate(self.bodies)]
        t2 = time.perf_counter()
        results = tuple(self._kin.step(int(stamp_ns), fits))
        t3 = time.perf_counter()
        n = sum(len(d) for d in fid.values())
        counters = FrameCounters(fiducials_left=n, fiducials_left_only=n)
        timings = StageTimings(detection_ms=1e3 * (t1 - t0), fitting_ms=1e3 * (t2 - t1),
                               kinematics_ms=1e3 * (t3 - t2))
        cloud = Lazy(lambda: (np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0, np.int64),
                              np.zeros(0, np.int64)))
        return FrameResult(int(stamp_ns), self.frame_id, results, cloud, sigma, timings,
                           counters)

    def _fit(self, k: int, body: Body, fid: dict[str, FiducialDetections],
             centers: dict[str, FloatArray], sigma: float) -> BodyResult:
        o = self.options
        det = fid[body.dictionary]
        seen = set(det.ids.tolist())
        ids = [m for m in body.marker_ids if m in seen]
        idx = np.searchsorted(det.ids, ids)
        if body.point_mode == "corners":
            pids = (np.concatenate([4 * m + np.arange(4, dtype=np.int64) for m in ids])
                    if ids else np.zeros(0, np.int64))
            uv = det.corners[idx].reshape(-1, 2)
        else:
            pids = np.array(ids, dtype=np.int64)
            uv = centers[body.dictionary][idx]
        rows = [self._row_of[k][int(p)] for p in pids]
        if len(rows) < 4:
            return BodyResult(body.name, LOST, f"single camera: {len(rows)} of {len(body)} "
                              "points seen (4 needed)", single_camera=True)
        try:
            pose = pose_from_points(self.camera, body.points[rows], uv, sigma_px=sigma)
        except CalibError as err:
            return BodyResult(body.name, LOST, f"single camera: {err}", single_camera=True)
        if pose.rms_px > max(o.k_sigma * sigma, 1.0):
            return BodyResult(body.name, LOST, f"single camera: inconsistent fit "
                              f"(reprojection RMS {pose.rms_px:.2f} px)", single_camera=True)
        Rw, tw = self._R_wl, self._t_wl
        B = np.zeros((6, 6))
        B[:3, :3] = B[3:, 3:] = Rw
        cov = B @ pose.covariance @ B.T
        sig = np.sqrt(np.max(np.linalg.eigvalsh(cov[:3, :3])))
        if not np.isfinite(sig) or sig > o.max_position_sigma_m:
            return BodyResult(body.name, LOST, f"single camera: position sigma {sig:.3g} m > "
                              f"{o.max_position_sigma_m} m", single_camera=True)
        return BodyResult(body.name, TRACKED, "", Rw @ pose.R_cam_body,
                          Rw @ pose.t_cam_body + tw, cov, pose.n_points, (), 0.0, 0.0,
                          single_camera=True)


__all__ = ["MonocularPose", "MonocularTracker", "points_on_plane", "pose_from_points"]
