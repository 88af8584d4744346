"""The maximum-likelihood pose of known points seen by one camera, through its own model.

OpenCV's ``solvePnP`` / ``solvePnPRefineLM`` know only its pinhole distortion models (they
would read an equidistant camera's k1..k4 as k1, k2, p1, p2), so for other models the pose
is refined here: ``scipy.optimize.least_squares`` (Levenberg-Marquardt) on the pixel
residuals of :meth:`CameraModel.project` (METHODS.md eq. 1f for the fisheye model) with the
analytic Jacobian d(R(p) x + t) = -[R x]^ J_l(p) dp + dt through the model's point
Jacobian. The start comes from the caller (SQPnP on unit rays, a board homography).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calib_ros.core.camera import CameraModel
from calib_ros.core.rotation import left_jacobian, orthonormalize, rotvec_to_matrix, skew_rows

FloatArray = NDArray[np.float64]

#: Residual (px) that stands in for a point the model cannot image at a trial pose.
INVALID_RESIDUAL_PX = 1e3


@dataclass(frozen=True, slots=True, eq=False)
class PoseFit:
    """A refined pose, x_cam = R(rvec) x + tvec.

    Attributes:
        rvec, tvec: (3,) rotation vector and translation.
        residuals: (N, 2) projection - observation, px (:data:`INVALID_RESIDUAL_PX` for a
            point the model cannot image).
        jacobian: (2N, 6) d(u, v)/d(rvec, tvec) at the solution.
        converged: whether the solver reported success with a finite pose.
        message: the solver's message.
    """

    rvec: FloatArray
    tvec: FloatArray
    residuals: FloatArray
    jacobian: FloatArray
    converged: bool
    message: str


def refine_pose(camera: CameraModel, object_points: FloatArray, image_points: FloatArray,
                rvec0: FloatArray, tvec0: FloatArray) -> PoseFit:
    """Refine a pose by least squares on the reprojection error (camera fixed).

    Args:
        camera: the camera (raw, distorted pixels), any model.
        object_points: (N, 3) points in the object frame.
        image_points: (N, 2) their pixels.
        rvec0: (3,) the start's rotation vector.
        tvec0: (3,) the start's translation.

    Returns:
        The refined pose (check ``converged``).
    """
    from scipy.optimize import least_squares  # imported when a pose is refined

    obj = np.asarray(object_points, float).reshape(-1, 3)
    img = np.asarray(image_points, float).reshape(-1, 2)

    def fun(p: FloatArray) -> FloatArray:
        r = (camera.project(obj @ rotvec_to_matrix(p[:3]).T + p[3:]) - img).ravel()
        return np.where(np.isfinite(r), r, INVALID_RESIDUAL_PX)

    def jac(p: FloatArray) -> FloatArray:
        Rx = obj @ rotvec_to_matrix(p[:3]).T
        _, Jp = camera.project_jacobian(Rx + p[3:])
        J = np.concatenate([-np.einsum("nij,njk->nik", Jp, skew_rows(Rx)) @ left_jacobian(p[:3]),
                            Jp], axis=2).reshape(-1, 6)
        return np.where(np.isfinite(J), J, 0.0)

    sol = least_squares(fun, np.r_[np.ravel(rvec0), np.ravel(tvec0)], method="lm",
                        jac=jac, xtol=1e-12, ftol=1e-12)
    ok = bool(sol.success) and bool(np.isfinite(sol.x).all())
    return PoseFit(sol.x[:3].copy(), sol.x[3:].copy(), sol.fun.reshape(-1, 2), sol.jac, ok,
                   str(sol.message))


def extrinsics_from_homographies(K: FloatArray, Hs: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Poses of the target plane in each view: r1 = e K^-1 h1, r2 = e K^-1 h2, r3 = r1 x r2.

    Zhang's closed form (METHODS.md section 3; ``calibration.zhang`` re-exports it, and the
    trackers' fitted squares of eq. 20g start from it with K = I).

    e is the mean of 1/||K^-1 h1|| and 1/||K^-1 h2||, t = e K^-1 h3; the sign of H is chosen
    so the target is in front of the camera (t_z > 0); R is orthonormalized by SVD (all views
    in one batched call).

    Args:
        K: (3, 3) camera matrix.
        Hs: (V, 3, 3) plane-to-pixel homographies.

    Returns:
        (R_cam_target (V, 3, 3), t_cam_target (V, 3)) with x_cam = R x_target + t.
    """
    M = np.linalg.inv(K) @ np.asarray(Hs, float).reshape(-1, 3, 3)  # columns k1, k2, k3
    k1, k2, k3 = M[:, :, 0], M[:, :, 1], M[:, :, 2]
    e = 0.5 * (1.0 / np.linalg.norm(k1, axis=1) + 1.0 / np.linalg.norm(k2, axis=1))
    e = np.where(e * k3[:, 2] < 0, -e, e)[:, None]
    r1 = e * k1
    r2 = e * k2
    R = orthonormalize(np.stack([r1, r2, np.cross(r1, r2)], axis=2))
    return R, e * k3


__all__ = ["INVALID_RESIDUAL_PX", "PoseFit", "extrinsics_from_homographies", "refine_pose"]
