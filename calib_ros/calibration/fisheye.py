"""Closed-form-free initialization of an equidistant (fisheye) camera (METHODS.md 1f.2).

Zhang's closed form (METHODS.md 3) assumes straight lines stay straight; on a fisheye
image a board is strongly curved and its homographies mean nothing. Instead, for a
candidate focal f (principal point at the image centre, no distortion) every corner is
unprojected with the equidistant model (eq. 1f) onto the plane z = 1, where a planar
board IS a homography of its plane; the homography fitted there (normalized DLT,
METHODS.md 2) is projected back through the same model, and its pixel residual measures
how wrong f is (a wrong f bends the unprojected grid). The residual is minimized over f
by a log-spaced scan and a golden-section refinement; the board poses follow from the
homographies with K = I (METHODS.md 3, eq. of the extrinsics). The bundle adjustment
then estimates everything, distortion included, from this start.

Hand-written: OpenCV's ``cv2.fisheye.calibrate`` initializes from the pinhole closed form
and often fails on a >= 175 degree lens unless given ``CALIB_USE_INTRINSIC_GUESS``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import cv2
import numpy as np
from numpy.typing import NDArray

from calib_ros.calibration.detection import DetectorOptions
from calib_ros.calibration.homography import dlt_homography
from calib_ros.calibration.zhang import extrinsics_from_homography
from calib_ros.core.camera import EQUIDISTANT, CameraModel
from calib_ros.core.errors import CalibError, NotEnoughViewsError
from calib_ros.core.rotation import rotvec_to_matrix

FloatArray = NDArray[np.float64]

#: Corners farther than this from the optical axis do not enter the initial homographies
#: (their z = 1 images are far away and dominate the DLT); the bundle uses them all.
MAX_INIT_THETA_DEG = 75.0


def _camera(f: float, image_size: tuple[int, int]) -> CameraModel:
    """Return the undistorted equidistant camera of focal ``f``, principal point centred.

    Args:
        f: focal length, pixels (fx = fy).
        image_size: (width, height), pixels.
    """
    w, h = image_size
    K = np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
    return CameraModel(image_size, K, np.zeros(4), EQUIDISTANT)


def _view_homography(camera: CameraModel, plane_xy: FloatArray, uv: FloatArray,
                     rays: FloatArray | None = None) -> tuple[FloatArray, float, int] | None:
    """Fit the homography from the board plane to z = 1 of one view's near-axis corners.

    Args:
        camera: the fisheye camera the corners are unprojected with.
        plane_xy: (N, 2) corners on the board plane, metres.
        uv: (N, 2) their pixels.
        rays: the unit rays of ``uv`` when already computed (``camera.unproject(uv)``).

    Returns:
        (H plane -> z = 1, sum of squared pixel residuals, points used); None with fewer
        than 6 usable corners, a failed fit, or a board straddling the camera plane.
    """
    if rays is None:
        rays = camera.unproject(uv)
    use = np.isfinite(rays).all(axis=1) & (rays[:, 2] > np.cos(np.radians(MAX_INIT_THETA_DEG)))
    if use.sum() < 6:
        return None
    xy = rays[use, :2] / rays[use, 2:3]
    try:
        H = dlt_homography(plane_xy[use], xy)
    except (CalibError, np.linalg.LinAlgError):
        return None
    p = np.column_stack([plane_xy[use], np.ones(int(use.sum()))]) @ H.T
    if not (np.all(p[:, 2] > 0) or np.all(p[:, 2] < 0)):
        return None
    pred = camera.project(p * np.sign(p[:, 2:3]))
    r2 = np.sum((pred - uv[use]) ** 2, axis=1)
    if not np.isfinite(r2).all():
        return None
    return H, float(r2.sum()), int(use.sum())


def _cost(f: float, image_size: tuple[int, int], views: Sequence[tuple[FloatArray, FloatArray]]
          ) -> float:
    """Return the mean squared pixel residual of the per-view homographies for focal ``f``.

    Args:
        f: the focal length tried, pixels.
        image_size: (width, height), pixels.
        views: per view, (N, 2) plane corners (metres) and (N, 2) pixels.

    Returns:
        The mean over all corners used; inf when too few corners fit (fewer than 6 per
        two views on average).
    """
    camera = _camera(f, image_size)
    sq = 0.0
    n = 0
    # one unprojection of all corners of all views (cheaper than one call per view)
    all_rays = np.split(camera.unproject(np.concatenate([uv for _, uv in views])),
                        np.cumsum([len(uv) for _, uv in views])[:-1])
    for (plane_xy, uv), rays in zip(views, all_rays, strict=True):
        out = _view_homography(camera, plane_xy, uv, rays)
        if out is not None:
            sq += out[1]
            n += out[2]
    return sq / n if n >= 6 * max(1, len(views) // 2) else np.inf


def fisheye_detector(options: DetectorOptions) -> DetectorOptions:
    """Return detector options for fisheye images: sb, with the curvature correction.

    OpenCV's sector-based detector (sb): on rendered 150 and 190 degree lenses
    (``bench/bench_fisheye.py``, detection section) the classic detector loses boards
    near the edge of the field and mis-refines some strongly curved grids; sb finds them
    with truth-level accuracy. ``subpix_curvature``: the grid lines of a fisheye image
    are curved, and ``cornerSubPix`` alone pulls every corner outwards by ~0.012 px on
    average, which biases the focal length (:mod:`calib_ros.calibration.subpix_curvature`).

    Args:
        options: the options to start from (every other setting is kept).
    """
    return replace(options, method="sb", subpix_curvature=True)


def initial_fisheye(image_size: tuple[int, int],
                    views: Sequence[tuple[FloatArray, FloatArray]]
                    ) -> tuple[FloatArray, list[tuple[FloatArray, FloatArray]]]:
    """Initial K and board poses of an equidistant camera without a user guess.

    Args:
        image_size: (width, height) px.
        views: per view, (plane points (N, 2) of the board in its own plane (m),
            image points (N, 2) px).

    Returns:
        (K (3, 3), per view (R_cam_target (3, 3), t_cam_target (3,))).

    Raises:
        NotEnoughViewsError: no focal length lets the views be fitted (too few corners
            within MAX_INIT_THETA_DEG of the axis).
    """
    w, h = image_size
    scale = float(max(w, h))
    grid = np.geomspace(0.08 * scale, 2.0 * scale, 17)
    costs = np.array([_cost(f, image_size, views) for f in grid])
    if not np.isfinite(costs).any():
        raise NotEnoughViewsError(
            "no fisheye focal length fits the corners: each view needs 6 or more corners "
            f"within {MAX_INIT_THETA_DEG:.0f} deg of the optical axis")
    i = int(np.argmin(costs))
    lo, hi = np.log(grid[max(i - 1, 0)]), np.log(grid[min(i + 1, len(grid) - 1)])
    g = (np.sqrt(5.0) - 1.0) / 2.0  # golden-section search on log f
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    ca, cb = _cost(np.exp(a), image_size, views), _cost(np.exp(b), image_size, views)
    for _ in range(12):
        if ca < cb:
            hi, b, cb = b, a, ca
            a = hi - g * (hi - lo)
            ca = _cost(np.exp(a), image_size, views)
        else:
            lo, a, ca = a, b, cb
            b = lo + g * (hi - lo)
            cb = _cost(np.exp(b), image_size, views)
    f = float(np.exp(0.5 * (lo + hi)))
    camera = _camera(f, image_size)
    return camera.K.copy(), [_view_pose(camera, plane_xy, uv) for plane_xy, uv in views]


def _view_pose(camera: CameraModel, plane_xy: FloatArray, uv: FloatArray
               ) -> tuple[FloatArray, FloatArray]:
    """Return the board pose of one view: the candidate whose reprojection is best.

    The candidates are the homography's pose and IPPE's two (a small or distant board
    has two nearly equally good poses); the one whose fisheye reprojection of all corners
    has the least mean squared error wins.

    Args:
        camera: the initial fisheye camera.
        plane_xy: the board corners on the board plane, N x 2 (metres).
        uv: their pixels, N x 2.

    Returns:
        (R, t): the board-to-camera rotation (3 x 3) and translation (3, metres).

    Raises:
        NotEnoughViewsError: fewer than 6 corners lie close enough to the optical axis
            to initialize the pose.
    """
    out = _view_homography(camera, plane_xy, uv)
    if out is None:
        raise NotEnoughViewsError(
            f"a view has fewer than 6 corners within {MAX_INIT_THETA_DEG:.0f} deg of the "
            "optical axis: its board pose cannot be initialized; drop it or add corners")
    candidates = [extrinsics_from_homography(np.eye(3), out[0])]
    rays = camera.unproject(uv)
    use = np.isfinite(rays).all(axis=1) & (rays[:, 2] > np.cos(np.radians(MAX_INIT_THETA_DEG)))
    obj = np.column_stack([plane_xy[use], np.zeros(int(use.sum()))])
    try:
        _, rvecs, tvecs, _ = cv2.solvePnPGeneric(
            obj, np.ascontiguousarray(rays[use, :2] / rays[use, 2:3]), np.eye(3), None,
            flags=cv2.SOLVEPNP_IPPE)
        candidates += [(rotvec_to_matrix(np.ravel(r)), np.ravel(t).astype(float))
                       for r, t in zip(rvecs, tvecs, strict=True)]
    except cv2.error:
        pass
    obj_all = np.column_stack([plane_xy, np.zeros(len(plane_xy))])

    def cost(pose: tuple[FloatArray, FloatArray]) -> float:
        pred = camera.project(obj_all @ pose[0].T + pose[1])
        r2 = np.sum((pred - uv) ** 2, axis=1)
        return float(np.mean(r2)) if np.isfinite(r2).all() else np.inf

    return min(candidates, key=cost)


__all__ = ["MAX_INIT_THETA_DEG", "fisheye_detector", "initial_fisheye"]
