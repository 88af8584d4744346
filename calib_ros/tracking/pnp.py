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
from calib_ros.core.rotation import rotvec_to_matrix
from calib_ros.core.triangulate import intersect_plane, projection_matrix
from calib_ros.tracking.kinematics import left_jacobian

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True, eq=False)
class MonocularPose:
    """Pose of a body seen by one camera.

    Attributes:
        R_cam_body, t_cam_body: x_cam = R x_body + t (m).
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
    K, D = _opencv_camera(camera)
    try:
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, D, flags=cv2.SOLVEPNP_SQPNP)
        if not ok:
            raise SolverError("PnP found no pose for these points")
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, D, rvec, tvec, criteria=crit)
        proj, jac = cv2.projectPoints(obj, rvec, tvec, K, D)
    except cv2.error as err:
        raise SolverError(f"PnP failed: {err}") from err
    res = proj.reshape(-1, 2) - img
    J = jac[:, :6]  # d(u, v) / d(rvec, tvec)
    try:
        cov_rt = np.linalg.inv(J.T @ J) * sigma_px**2
    except np.linalg.LinAlgError as err:
        raise DegenerateGeometryError("the points do not determine the pose") from err
    R = rotvec_to_matrix(rvec.ravel())
    # (rvec, tvec) -> (t, small rotation about the camera axes): the rotation part maps by
    # the left Jacobian of SO(3); near the solution d(rot) ~ J_l(rvec) d(rvec).
    Jl = left_jacobian(rvec.ravel())
    A = np.zeros((6, 6))
    A[:3, 3:] = np.eye(3)
    A[3:, :3] = Jl
    cov = A @ cov_rt @ A.T
    return MonocularPose(R, tvec.ravel().astype(float), cov,
                         float(np.sqrt(np.mean(np.sum(res**2, axis=1)))), len(obj))


def points_on_plane(camera: CameraModel, R_cam_world: FloatArray, t_cam_world: FloatArray,
                    uv: FloatArray, plane: FloatArray) -> FloatArray:
    """World points of pixels known to lie on the plane A x + B y + C z + D = 0 (eq. 18-19).

    Args:
        camera: the camera (raw, distorted pixels).
        R_cam_world, t_cam_world: the camera pose, x_cam = R x_world + t.
        uv: (N, 2) pixels.
        plane: (4,) plane coefficients (A, B, C, D) in the world frame.
    """
    xy = camera.undistort_points(np.asarray(uv, float))
    P = projection_matrix(np.eye(3), R_cam_world, t_cam_world)  # normalized camera
    return intersect_plane(P, xy, np.asarray(plane, float))


__all__ = ["MonocularPose", "points_on_plane", "pose_from_points"]
