"""Body pose by maximum likelihood on every 2-D observation of a calibrated stereo pair.

The triangulate-then-fit path (``core.triangulate`` + ``tracking.rigid``) needs each model
point in both images. Here the pose minimizes the reprojection error of every observed
model point in either camera (METHODS.md section 7, eq. 20):

    min_{R, t}  sum_c sum_i |pi_c(R X_i + t) - u_ci|^2 / s^2,   s^2 = sigma_px^2 + b^2

with pi_left the left camera's projection (distortion included), pi_right(x) =
pi(R_rl x + T), X_i the model points (body frame) and b the detector's bias floor (px): a
systematic error of refined corners (about 0.2 px inwards on small rendered markers) that
the online noise estimate cannot see; without it a clean fit would fail the chi-square gate
and the covariance would be too small. A marker seen by one camera still contributes its
points. Gauss-Newton on a left-multiplicative update x = exp(dtheta^) R X + t + dt (a
hand-written solver: a few 6x6 normal-equation steps per body and frame, where
scipy.optimize.least_squares' per-call overhead would exceed the whole frame budget),
with ``cv2.projectPoints`` for the projection and its Jacobian d u / d x_cam; then points
beyond the k-sigma circle (chi-square 2 dof) are rejected and the fit repeated (a
mislabelled marker, a reflection).

Covariance: s^2 (J^T J)^-1 in (dt, dtheta) order, i.e. (x, y, z, rot_x, rot_y, rot_z)
of geometry_msgs/PoseWithCovariance about the left camera's axes; given each observation's
marker, plus the sandwich term of a marker-level error shared by that marker's image points
in both images (METHODS.md eq. 20h: fisheye rigs' fiducial centres). Given each
observation's own variances per image axis (eq. 20i), they replace s^2: the residuals and
Jacobian rows are whitened.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import DegenerateGeometryError, NotEnoughPointsError
from calib_ros.core.information import covariance_from_information
from calib_ros.tracking.rigid import shift_variance

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True, slots=True, eq=False)
class StereoObservations:
    """The 2-D observations of one body in one frame.

    Attributes:
        model_left: (N_l, 3) model points seen in the left image (body frame, m).
        uv_left: (N_l, 2) their left pixels.
        model_right: (N_r, 3) model points seen in the right image (body frame, m).
        uv_right: (N_r, 2) their right pixels.
    """

    model_left: FloatArray
    uv_left: FloatArray
    model_right: FloatArray
    uv_right: FloatArray

    @property
    def n(self) -> int:
        """Observations (image points) in both images."""
        return len(self.uv_left) + len(self.uv_right)


@dataclass(frozen=True, slots=True, eq=False)
class ReprojectionPose:
    """The ML pose of a body in the left camera frame.

    Attributes:
        R: (3, 3) orientation, x_left = R x_body + t.
        t: (3,) body origin in the left camera frame (m).
        covariance: (6, 6), order (x, y, z, rot_x, rot_y, rot_z) about the left axes.
        chi2: sum of squared normalized residuals over the inliers.
        dof: 2 x inliers - 6.
        inliers_left: (N_l,) True for the kept left observations.
        inliers_right: (N_r,) True for the kept right observations.
        rms_px: RMS reprojection error of the inliers (px).
    """

    R: FloatArray
    t: FloatArray
    covariance: FloatArray
    chi2: float
    dof: int
    inliers_left: BoolArray
    inliers_right: BoolArray
    rms_px: float

    @property
    def n_inliers(self) -> int:
        """Image points kept."""
        return int(self.inliers_left.sum() + self.inliers_right.sum())


def _cross_rows(p: FloatArray, J: FloatArray) -> FloatArray:
    """(N, 2, 3) rows p_i x J_ir: the product -J (p^) row by row.

    a (p^) = -(p x a)^T, so -a (p^) = p x a.
    """
    # Written out on components: np.cross costs more at this size.
    px, py, pz = p[:, 0:1], p[:, 1:2], p[:, 2:3]
    ax, ay, az = J[:, :, 0], J[:, :, 1], J[:, :, 2]
    return np.stack([py * az - pz * ay, pz * ax - px * az, px * ay - py * ax], axis=2)


def rig_constants(left: CameraModel, right: CameraModel, R: FloatArray, T: FloatArray
                  ) -> tuple[tuple[FloatArray, FloatArray], tuple[FloatArray, FloatArray],
                             FloatArray, FloatArray]:
    """((K_left, K_right), (D_left, D_right), R, T) as ``cv2.projectPoints`` takes them.

    Args:
        left: left camera model.
        right: right camera model.
        R: stereo rotation, x_right = R x_left + T (reshaped to (3, 3)).
        T: stereo translation (m, reshaped to (3,)).

    Returns:
        The float64 intrinsics, distortion vectors and extrinsics.

    Raises:
        DegenerateGeometryError: a camera model with skew (projectPoints has none).
    """
    if left.skew != 0.0 or right.skew != 0.0:
        raise DegenerateGeometryError("the reprojection fit needs zero-skew camera models")
    return ((np.asarray(left.K, float), np.asarray(right.K, float)),
            (np.asarray(left.D, float), np.asarray(right.D, float)),
            np.asarray(R, float).reshape(3, 3), np.asarray(T, float).reshape(3))


class StereoReprojection:
    """The rig's constant parts for :meth:`fit` (built once per tracker).

    Args:
        left: left camera model (raw, distorted pixels; zero skew).
        right: right camera model (raw, distorted pixels; zero skew).
        R: (3, 3) stereo rotation, x_right = R x_left + T.
        T: (3,) stereo translation (m).
    """

    def __init__(self, left: CameraModel, right: CameraModel, R: FloatArray,
                 T: FloatArray) -> None:
        self._K, self._D, self._R, self._T = rig_constants(left, right, R, T)
        # fisheye cameras project through CameraModel (cv2.projectPoints is pinhole-only)
        self._fisheye = tuple(c if c.is_fisheye else None for c in (left, right))
        self._zero = np.zeros(3)
        self._r2_unit: dict[float, float] = {}

    def _camera_terms(self, cam: int, X: FloatArray, uv: FloatArray, R: FloatArray,
                      t: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(N, 2) residuals and (N, 2, 6) Jacobians w.r.t. (dt, dtheta) for one camera."""
        RX = X @ R.T
        xl = RX + t
        if cam == 0:
            xc, A = xl, None
        else:
            xc, A = xl @ self._R.T + self._T, self._R
        fisheye = self._fisheye[cam]
        if fisheye is not None:
            proj, Jx = fisheye.project_jacobian(xc)
            res = proj - uv
        else:
            proj_cv, jac = cv2.projectPoints(xc, self._zero, self._zero, self._K[cam],
                                             self._D[cam])
            res = np.asarray(proj_cv, dtype=float).reshape(-1, 2) - uv
            Jx = np.asarray(jac, dtype=float)[:, 3:6].reshape(-1, 2, 3)  # d u / d x_cam
        if A is not None:
            Jx = Jx @ A  # d u / d x_left
        J = np.empty((len(X), 2, 6))
        J[:, :, :3] = Jx
        J[:, :, 3:] = _cross_rows(RX, Jx)  # d u / d dtheta = -Jx (R X)^
        return res, J

    def fit(self, obs: StereoObservations, R0: FloatArray, t0: FloatArray, *,
            sigma_px: float, bias_px: float = 0.0, k_sigma: float = 3.0,
            iterations: int = 8, screen_px: float | None = None,
            marker_var_m2: float = 0.0,
            markers: tuple[NDArray[np.int64], NDArray[np.int64]] | None = None,
            variances: tuple[FloatArray, FloatArray] | None = None
            ) -> ReprojectionPose:
        """ML pose from ``obs`` starting at (R0, t0) (module docstring).

        Args:
            obs: the body's observations.
            R0: (3, 3) initial orientation, x_left = R0 x_body + t0.
            t0: (3,) initial translation (m).
            sigma_px: pixel noise (px).
            bias_px: detector bias floor (px), added in quadrature to ``sigma_px``.
            k_sigma: rejection threshold (1-D equivalent sigmas; the 2-D circle is the
                chi-square(2) quantile of the same tail probability).
            iterations: Gauss-Newton steps per pass (stops earlier on convergence).
            screen_px: with a start known to be close (e.g. the rigid fit of the points
                triangulated in both cameras, robust to outliers), image points farther
                than this from their projection at the start are left out from the first
                pass (an outlier can otherwise pull a pose of few points onto itself).
            marker_var_m2: tau^2 (m^2 per axis) of a marker-level error shared by its
                image points in both images (METHODS.md eq. 20h; the body's pooled
                estimate), with ``markers`` only.
            markers: the (N_l,) and (N_r,) marker of each observation; with it, the shared
                error's term is added to the covariance (a sandwich: the pose is the same),
                with tau^2 the larger of ``marker_var_m2`` and the fit's own estimate.
            variances: the (N_l, 2) and (N_r, 2) pixel variances of each observation per
                image axis (px^2, METHODS.md eq. 20i) instead of sigma_px^2 + bias_px^2 for
                all: the weights, the rejection test (on the whitened residual), the
                chi-square and the covariance use them.

        Raises:
            NotEnoughPointsError: fewer than 4 image points (8 equations for 6 unknowns).
            DegenerateGeometryError: the points do not determine the pose.
        """
        if obs.n < 4:
            raise NotEnoughPointsError(f"{obs.n} image points; a pose needs at least 4")
        s2 = sigma_px**2 + bias_px**2
        unit = self._r2_unit.get(k_sigma)
        if unit is None:  # the chi-square(2) quantile of the k-sigma tail, once per k
            unit = float(chi2.isf(2.0 * chi2.sf(k_sigma**2, 1), 2))
            self._r2_unit[k_sigma] = unit
        r2_max = unit * s2
        # each observation's weight relative to s^2 (eq. 20i), as a factor on its residual
        root_w = None if variances is None else \
            [np.sqrt(s2 / np.asarray(v, float)).reshape(-1, 2) for v in variances]
        keep = [np.ones(len(obs.uv_left), bool), np.ones(len(obs.uv_right), bool)]
        data = [(obs.model_left, obs.uv_left), (obs.model_right, obs.uv_right)]
        R, t = np.array(R0, float), np.array(t0, float)
        if screen_px is not None:
            near = [np.sum(self._camera_terms(c, X, uv, R, t)[0] ** 2, axis=1) <= screen_px**2
                    if len(X) else np.zeros(0, bool) for c, (X, uv) in enumerate(data)]
            if sum(int(k.sum()) for k in near) >= 4:
                keep = near
        for _ in range(3):  # fit, reject, refit (until the inlier set is stable)
            R, t, H, res, jac = self._gauss_newton(data, keep, R, t, iterations, root_w)
            new = [np.sum(r**2, axis=1) <= r2_max for r in res]
            if all(np.array_equal(a, b) for a, b in zip(new, keep, strict=True)):
                break
            if sum(int(k.sum()) for k in new) < 4:
                break
            keep = new
        n_in = sum(int(k.sum()) for k in keep)
        if n_in < 4:
            raise NotEnoughPointsError(f"{n_in} image points left after outlier rejection")
        cov = covariance_from_information(H, s2, what="the pose")
        rr = np.concatenate([r[k] for r, k in zip(res, keep, strict=True)])
        chi = float(np.sum(rr**2) / s2)
        if markers is not None:
            # the marker-level shared error (eq. 20h): tau^2 the larger of the given one and
            # this fit's own moment estimate, (chi^2 - dof) / tr(W M G G^T)
            term, trace = self._shared_marker_term(jac, keep, markers, cov / s2)
            dof = 2 * n_in - 6
            tau2 = shift_variance(marker_var_m2, chi, dof, trace, s2)
            cov = cov + tau2 * term
        if root_w is not None:  # the rms in pixels, not whitened
            rr = rr / np.concatenate([w[k] for w, k in zip(root_w, keep, strict=True)])
        return ReprojectionPose(R, t, cov, chi, 2 * n_in - 6, keep[0], keep[1],
                                float(np.sqrt(np.mean(np.sum(rr**2, axis=1)))))

    @staticmethod
    def _shared_marker_term(jac: Sequence[FloatArray], keep: Sequence[BoolArray],
                            markers: tuple[NDArray[np.int64], NDArray[np.int64]],
                            H_inv: FloatArray) -> tuple[FloatArray, float]:
        """The shared marker error's covariance per unit tau^2, and tr(M G G^T) (eq. 20h).

        G_m: the kept observations' Jacobian with respect to a shift of marker m's centre
        (the left camera frame: the translation block of J), J_m their pose Jacobian,
        A_m = J_m^T G_m: the pose's covariance grows by tau^2 H^-1 (sum_m A_m A_m^T) H^-1,
        and the residuals' sum of squares by tau^2 tr(M G G^T) in expectation,
        tr(M G G^T) = sum_m (|G_m|_F^2 - tr(H^-1 A_m A_m^T)), M = I - J H^-1 J^T.

        Returns:
            The (6, 6) term H^-1 (sum_m A_m A_m^T) H^-1 and tr(M G G^T) (px^2 / m^2; 0
            when it is at rounding level: one marker).
        """
        A: dict[int, FloatArray] = {}
        gg = 0.0
        for J_all, k, ids in zip(jac, keep, markers, strict=True):
            if not k.any():
                continue
            J = J_all[k]  # (the fit's last Jacobian, (n, 2, 6), at the solution)
            gg += float(np.sum(J[:, :, :3] ** 2))
            per_obs = J.transpose(0, 2, 1) @ J[:, :, :3]  # (n, 6, 3) J_i^T G_i
            for m, a in zip(ids[k].tolist(), per_obs, strict=True):
                A[m] = A[m] + a if m in A else a
        if not A:
            return np.zeros((6, 6)), 0.0
        Am = np.stack(list(A.values()))  # (M, 6, 3)
        Q = np.add.reduce(Am @ Am.transpose(0, 2, 1), axis=0)
        trace = gg - float(np.sum(H_inv * Q))
        # one marker: the pose absorbs its whole shift, tr = 0 but for rounding (1e-16 gg),
        # whose sign and size would otherwise make the fit's own tau^2 any number
        return H_inv @ Q @ H_inv, trace if trace > 1e-9 * gg else 0.0

    def _gauss_newton(self, data: Sequence[tuple[FloatArray, FloatArray]],
                      keep: Sequence[BoolArray], R: FloatArray, t: FloatArray,
                      iterations: int, root_w: Sequence[FloatArray] | None = None
                      ) -> tuple[FloatArray, FloatArray, FloatArray,
                                 list[FloatArray], list[FloatArray]]:
        """Steps on the kept points; returns R, t, J^T J there, all residuals and Jacobians.

        ``root_w``: per camera, (n, 2) each observation's factors on its residual and
        Jacobian rows (the square roots of their relative weights; None: all 1). H and
        the residuals and Jacobians returned are of the weighted (whitened) terms.
        """
        for it in range(iterations + 1):
            H = np.zeros((6, 6))
            g = np.zeros(6)
            res_all, jac_all = [], []
            for cam, ((X, uv), k) in enumerate(zip(data, keep, strict=True)):
                if not len(X):
                    res_all.append(np.zeros((0, 2)))
                    jac_all.append(np.zeros((0, 2, 6)))
                    continue
                res, J = self._camera_terms(cam, X, uv, R, t)
                if root_w is not None:  # whitened once: the steps, the test and the term
                    res, J = res * root_w[cam], J * root_w[cam][:, :, None]
                res_all.append(res)
                jac_all.append(J)
                Jk = J[k].reshape(-1, 6)
                H += Jk.T @ Jk
                g += Jk.T @ res[k].reshape(-1)
            if it == iterations:
                break
            try:
                step = -np.linalg.solve(H, g)
            except np.linalg.LinAlgError as err:
                raise DegenerateGeometryError("the observations do not determine the pose") \
                    from err
            t = t + step[:3]
            R = cv2.Rodrigues(np.ascontiguousarray(step[3:]))[0] @ R
            if np.abs(step).max() < 1e-8:  # m and rad: far below any sigma
                iterations = it + 1  # one more pass for H and residuals at the solution
        return R, t, H, res_all, jac_all


__all__ = ["ReprojectionPose", "StereoObservations", "StereoReprojection"]
