"""One-camera geometry (METHODS.md section 7): PnP poses and points on a known plane.

- Points known to lie on a plane A x + B y + C z + D = 0: one camera is enough; append
  the plane's row to c [n; 1] - P [r; 1] = 0 (4 equations, 4 unknowns, eq. 18-19), done
  by :func:`calib_ros.core.triangulate.intersect_plane` on undistorted pixels.
- A rigid body with at least 4 known model points (e.g. a fiducial's corners): its full
  pose by PnP. OpenCV's SQPnP gives the global minimum of the algebraic problem and
  ``solvePnPRefineLM`` the maximum-likelihood pose on the reprojection error (both well
  kept, used as they are); the covariance (J^T J)^-1 sigma^2 comes from the Jacobian
  ``cv2.projectPoints`` returns. Depth along the viewing ray is far less certain than the
  lateral position with one camera: the covariance says so.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import DegenerateGeometryError, NotEnoughPointsError, SolverError
from calib_ros.core.information import covariance_from_information
from calib_ros.core.pose import refine_pose
from calib_ros.core.rotation import left_jacobian, rotvec_to_matrix
from calib_ros.core.triangulate import intersect_plane, projection_matrix

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True, eq=False)
class MonocularPose:
    """Pose of a body seen by one camera.

    Attributes:
        R_cam_body: (3, 3) orientation, x_cam = R_cam_body x_body + t_cam_body.
        t_cam_body: (3,) body origin in the camera frame (m).
        covariance: (6, 6) in (x, y, z, rot_x, rot_y, rot_z) order of the camera frame
            (translation of the body origin, small rotation about the camera axes).
        rms_px: RMS reprojection error (px).
        n_points: points used.
    """

    R_cam_body: FloatArray
    t_cam_body: FloatArray
    covariance: FloatArray
    rms_px: float
    n_points: int


def _opencv_camera(camera: CameraModel) -> tuple[FloatArray, FloatArray]:
    if camera.skew != 0.0:
        raise DegenerateGeometryError("single-camera PnP needs a zero-skew camera model")
    return np.asarray(camera.K, float), np.asarray(camera.D, float)


def pose_from_points(camera: CameraModel, model_points: FloatArray, image_points: FloatArray,
                     *, sigma_px: float = 0.5) -> MonocularPose:
    """Body pose from >= 4 model points seen by one camera (PnP, then ML refinement).

    Args:
        camera: the camera (raw, distorted pixels).
        model_points: (N, 3) points in the body frame (m), N >= 4, not all collinear.
        image_points: (N, 2) their pixels.
        sigma_px: pixel noise for the covariance.

    Raises:
        NotEnoughPointsError: fewer than 4 points.
        DegenerateGeometryError: collinear points.
        SolverError: OpenCV found no pose.
    """
    obj = np.asarray(model_points, float).reshape(-1, 3)
    img = np.asarray(image_points, float).reshape(-1, 2)
    if len(obj) < 4 or len(img) != len(obj):
        raise NotEnoughPointsError(
            f"a single-camera pose needs at least 4 points, got {len(obj)}")
    centered = obj - obj.mean(axis=0)
    if np.linalg.svd(centered, compute_uv=False)[1] < 1e-9 * max(
            float(np.abs(centered).max()), 1e-12):
        raise DegenerateGeometryError("the model points are collinear: no pose from one camera")
    if camera.is_fisheye:
        rvec, tvec, res, J = _fisheye_pnp(camera, obj, img)
        return _monocular_pose(rvec, tvec, res, J, sigma_px, len(obj))
    K, D = _opencv_camera(camera)
    try:
        ok, rvec0, tvec0 = cv2.solvePnP(obj, img, K, D, flags=cv2.SOLVEPNP_SQPNP)
        if not ok:
            raise SolverError("PnP found no pose for these points")
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        rvec_lm, tvec_lm = cv2.solvePnPRefineLM(obj, img, K, D, rvec0, tvec0, criteria=crit)
        proj, jac = cv2.projectPoints(obj, rvec_lm, tvec_lm, K, D)
    except cv2.error as err:
        raise SolverError(f"PnP failed: {err}") from err
    res = np.asarray(proj, dtype=float).reshape(-1, 2) - img
    return _monocular_pose(np.asarray(rvec_lm, dtype=float), np.asarray(tvec_lm, dtype=float),
                           res, np.asarray(jac, dtype=float)[:, :6], sigma_px, len(obj))


def _fisheye_pnp(camera: CameraModel, obj: FloatArray, img: FloatArray
                 ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """(rvec, tvec, residuals (N, 2) px, d(u, v)/d(rvec, tvec) (2N, 6)) of a fisheye camera.

    OpenCV's PnP knows only its pinhole distortion models, so: SQPnP on the unit rays of
    the pixels (:meth:`CameraModel.unproject`, METHODS.md eq. 1f inverted) brought to the
    plane z = 1 (rays within 89 degrees of the axis; at least 4), then the maximum-
    likelihood pose by :func:`calib_ros.core.pose.refine_pose` over all points (beyond 90
    degrees too).
    """
    rays = camera.unproject(img)
    use = np.isfinite(rays).all(axis=1) & (rays[:, 2] > np.cos(np.radians(89.0)))
    if use.sum() < 4:
        raise NotEnoughPointsError(
            "a single-camera fisheye pose needs at least 4 points within 89 degrees of the "
            f"optical axis, got {int(use.sum())}")
    xy = np.ascontiguousarray(rays[use, :2] / rays[use, 2:3])
    try:
        ok, rvec0, tvec0 = cv2.solvePnP(obj[use], xy, np.eye(3), None, flags=cv2.SOLVEPNP_SQPNP)
    except cv2.error as err:
        raise SolverError(f"PnP failed: {err}") from err
    if not ok:
        raise SolverError("PnP found no pose for these points")

    fit = refine_pose(camera, obj, img, np.ravel(rvec0), np.ravel(tvec0))
    if not fit.converged:
        raise SolverError(f"fisheye PnP refinement failed: {fit.message}")
    return fit.rvec, fit.tvec, fit.residuals, fit.jacobian


def _monocular_pose(rvec: FloatArray, tvec: FloatArray, res: FloatArray, J: FloatArray,
                    sigma_px: float, n_points: int) -> MonocularPose:
    """The pose and its covariance from the residuals and d(u, v)/d(rvec, tvec) (2N, 6)."""
    rvec = np.asarray(rvec, float).reshape(3, 1)
    tvec = np.asarray(tvec, float).reshape(3, 1)
    cov_rt = covariance_from_information(J.T @ J, sigma_px**2, what="the pose")
    R = rotvec_to_matrix(rvec.ravel())
    # (rvec, tvec) -> (t, small rotation about the camera axes): the rotation part maps by
    # the left Jacobian of SO(3); near the solution d(rot) ~ J_l(rvec) d(rvec).
    Jl = left_jacobian(rvec.ravel())
    A = np.zeros((6, 6))
    A[:3, 3:] = np.eye(3)
    A[3:, :3] = Jl
    cov = A @ cov_rt @ A.T
    return MonocularPose(R, tvec.ravel().astype(float), cov,
                         float(np.sqrt(np.mean(np.sum(res**2, axis=1)))), n_points)


def points_on_plane(camera: CameraModel, R_cam_world: FloatArray, t_cam_world: FloatArray,
                    uv: FloatArray, plane: FloatArray) -> FloatArray:
    """World points of pixels known to lie on the plane A x + B y + C z + D = 0 (eq. 18-19).

    Args:
        camera: the camera (raw, distorted pixels).
        R_cam_world: (3, 3) camera orientation, x_cam = R_cam_world x_world + t_cam_world.
        t_cam_world: (3,) camera translation (m).
        uv: (N, 2) pixels.
        plane: (4,) plane coefficients (A, B, C, D) in the world frame.

    Returns:
        (N, 3) world points (m).
    """
    xy = camera.undistort_points(np.asarray(uv, float))
    P = projection_matrix(np.eye(3), R_cam_world, t_cam_world)  # normalized camera
    return intersect_plane(P, xy, np.asarray(plane, float))


__all__ = ["MonocularPose", "points_on_plane", "pose_from_points"]
