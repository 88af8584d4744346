"""The tracker's per-body path: a body the batched fit leaves in doubt, and dot bodies.

:class:`PerBodyFits` is the part of :class:`~calib_ros.tracking.tracker.Tracker` (a base
class) that poses one body at a time (step 4 of the tracker's module docstring): the ML
rigid fit of its triangulated points with outlier rejection
(``tracking.rigid.fit_rigid_robust``) and its 6x6 covariance, then for fiducials the
per-body reprojection fit (``tracking.reprojection``, METHODS.md eq. 20 without the corner
inset), each followed by the consistency gate (the chi-square plausible, the position sigma
bounded): an inconsistent or undetermined pose is reported as *lost* with the reason.
On fisheye rigs the covariances of fiducial centre bodies hold a marker-level error shared
by both images, estimated per body from the rigid fits' residuals (METHODS.md eq. 20h), and
each centre has its own pixel variance per image and axis, estimated from the same residuals
(eq. 20i), in both fits' weights.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import CalibError, DegenerateGeometryError, NotEnoughPointsError
from calib_ros.tracking.bodies import Body
from calib_ros.tracking.fiducial_batch import (
    _NOISE_PRIOR,
    _RESTART_NS,
    forgetting_mean,
    forgotten_weight,
)
from calib_ros.tracking.frames import LOST, TRACKED, BodyResult, TrackerOptions
from calib_ros.tracking.markers import FiducialDetections
from calib_ros.tracking.pnp import pose_from_points
from calib_ros.tracking.reprojection import (
    ReprojectionPose,
    StereoObservations,
    StereoReprojection,
)
from calib_ros.tracking.rigid import (
    fit_rigid_robust,
    point_shift_terms,
    point_variance_terms,
    shift_variance,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Bias floor of refined fiducial corners (px) in the per-body reprojection fit (which has
#: no inset parameter): the inward bias measured on rendered 28-px markers
#: (tracking.bodies module docstring).
_CORNER_BIAS_PX = 0.2


class PerBodyFits:
    """The per-body path (module docstring), a base class of the tracker.

    The tracker's ``__init__`` sets the attributes declared here.
    """

    bodies: tuple[Body, ...]
    options: TrackerOptions
    left: CameraModel
    right: CameraModel
    R: FloatArray
    T: FloatArray
    _R_wl: FloatArray
    _t_wl: FloatArray
    _row_of: list[dict[int, int]]
    _corner_model: list[dict[int, FloatArray]]
    _last_pose: Callable[[int], tuple[int, FloatArray, FloatArray] | None]
    _reprojection: StereoReprojection | None
    _sigma2: float
    _chi2_max: Callable[[int], float]
    _keep_pose: Callable[[int, int, FloatArray, FloatArray], None]
    #: Per body index, the pooled residual variance (px^2) of its consistent per-body fits
    #: (reprojection and rigid) and its degrees of freedom (METHODS.md eq. 20e; the
    #: tracker's ``__init__`` sets it empty: none yet).
    _reproj_pool: dict[int, tuple[float, float]]
    #: Per body index, the moment estimate of its marker-level shared variance (METHODS.md
    #: eq. 20h): running means of its numerator and denominator and their weight (dof).
    _tau_pool: dict[int, tuple[float, float, float]]
    #: Per body index, the pooled moments of its points' own pixel variances in each image
    #: (METHODS.md eq. 20i): sums of F (4n, 4n) and q (4n,) over its n model points x 2
    #: images x 2 axes, their weight (dof), and the (n, 2, 2) variances they give (px^2;
    #: NaN: not seen).
    _var_pool: dict[int, tuple[FloatArray, FloatArray, float, FloatArray]]
    #: The point screen's floor b^2 per body index (px^2; METHODS.md eq. 3d, the tracker's).
    _screen_b2: FloatArray

    def _observations(self, k: int, body: Body, det: FiducialDetections, centers: FloatArray
                      ) -> tuple[FloatArray, FloatArray, IntArray]:
        """Model points, pixels and point ids of body ``k``'s fiducials in one image.

        Args:
            k: body index.
            body: that body.
            det: the fiducial detections of one image.
            centers: ``det.centers`` (computed once per frame, px).

        Returns:
            (N, 3) model points (body frame, m), their (N, 2) pixels and (N,) point ids.
        """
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
        """Model corners, their pixels and ids 4 m + c of body ``k``'s markers in one image.

        Args:
            k: body index.
            body: that body.
            det: the fiducial detections of one image.

        Returns:
            (N, 3) model corners (body frame, m), their (N, 2) pixels and (N,) ids.
        """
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
        """The ML pose of body ``k`` on every image point (``pose_fit='reprojection'``).

        Started from the triangulated fit ``tri`` when it succeeded, else from a one-camera
        PnP (4 points in one image), else from the body's pose of a moment ago.

        Args:
            k: body index.
            body: that body (a fiducial body).
            centers: per (dictionary, side 0/1), the frame's marker centres (px).
            fid: the (left, right) detections of the body's dictionary.
            tri: the body's result of the per-body rigid fit (tracked or lost).
            stamp_ns: the frame's stamp (ns).

        Returns:
            The tracked pose (world frame) with its 6x6 covariance, ``tri`` when there is
            nothing to start from, or a lost result with the reason.
        """
        o = self.options
        assert self._reprojection is not None
        Xl, uvl, pl = self._observations(k, body, fid[0], centers[(body.dictionary, 0)])
        Xr, uvr, pr = self._observations(k, body, fid[1], centers[(body.dictionary, 1)])
        obs = StereoObservations(Xl, uvl, Xr, uvr)
        # the floor estimated online: at least what the fits' residuals say (eq. 20e)
        bias = self._raised_floor_px(o.bias_floor_px, k)
        corners = body.point_mode == "corners"
        if body.point_mode == "center" and obs.n < 6:
            # Few markers in view: their corners (4 per marker) constrain the pose where
            # the centres cannot; corners carry the refined-corner bias (module docstring
            # of tracking.bodies), which this fit has no parameter for (the batched one
            # has), so the noise model's floor rises to _CORNER_BIAS_PX.
            cl, cr = (self._corner_observations(k, body, fid[s]) for s in (0, 1))
            obs = StereoObservations(cl[0], cl[1], cr[0], cr[1])
            pl, pr = cl[2], cr[2]
            corners = True
            bias = max(bias, _CORNER_BIAS_PX)
        if obs.n < 4:
            return tri if not tri.tracked else BodyResult(
                body.name, LOST, f"{obs.n} image points of {body.name} (4 needed)")
        sigma = float(np.sqrt(self._sigma2))  # Tracker.sigma_px
        starts = self._reprojection_starts(k, body, fid, tri, stamp_ns, sigma, bias)
        if not starts:
            return tri
        # the marker-level shared error (eq. 20h): each point's marker (a corner's: 4 m + c)
        shared = self._shares_marker_error(body)
        groups = None if not shared else (pl // 4, pr // 4) if corners else (pl, pr)
        # each centre with its marker's own pixel variance (eq. 20i; not the corners)
        variances = None
        if shared and not corners:
            v_l, v_r = (self._point_variances(k, np.array([self._row_of[k][int(p)] for p in ids],
                                                          np.int64))[:, side]
                        for side, ids in enumerate((pl, pr)))
            variances = (v_l, v_r)
        fit, error = self._best_reprojection_fit(obs, starts, sigma, bias,
                                                 self._marker_var_m2(k), groups, variances)
        if variances is not None and (fit is None or (
                fit.dof > 0 and fit.chi2 > self._chi2_max(fit.dof))):
            # the points' variances are estimates of their past: where this frame's
            # observations refute them, the body's one floor (eq. 20e) decides, as before
            variances = None
            fit, error = self._best_reprojection_fit(obs, starts, sigma, bias,
                                                     self._marker_var_m2(k), groups)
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
        self._keep_pose(k, stamp_ns, fit.R, fit.t)
        if fit.dof > 0 and self.options.sigma_px is None:
            # (the sum of squared pixel residuals: with variances, not chi^2 s^2)
            self._pool_reprojection(k, fit.chi2 * (sigma**2 + bias**2) if variances is None
                                    else fit.rms_px**2 * fit.n_inliers, fit.dof)
        return BodyResult(body.name, TRACKED, "", self._R_wl @ fit.R,
                          self._R_wl @ fit.t + self._t_wl, cov, fit.n_inliers, rejected,
                          tri.rms_m, fit.chi2)

    def _pooled_s2(self, k: int | None) -> float:
        """Body ``k``'s pooled residual variance (px^2; 0 before any fit, or for None)."""
        return 0.0 if k is None else self._reproj_pool.get(k, (0.0, 0.0))[0]

    def _pool_reprojection(self, k: int, rss: float, dof: int) -> None:
        """Pool a consistent per-body fit's residuals into body ``k``'s (METHODS.md eq. 20e).

        A running mean of rss / dof over about ``_NOISE_MEMORY`` degrees of freedom, as the
        batched fit's corner noise (eq. 20d), one per body: the bias floor differs between
        bodies (e.g. how obliquely and how far off a fisheye's axis their markers are seen).
        The point screen's floor of the body (eq. 3d) follows the raised floor.

        Args:
            k: body index.
            rss: the fit's sum of squared pixel residuals (px^2; a rigid fit's chi-square
                times the variance its point covariances were scaled to).
            dof: its degrees of freedom.
        """
        self._reproj_pool[k] = forgetting_mean(*self._reproj_pool.get(k, (0.0, 0.0)), rss, dof)
        # the body's points are screened with the floor its fits now use (from the next
        # frame on: at this frame's sigma^2)
        self._screen_b2[k] = self._floor_px(self.bodies[k], k) ** 2

    def _reprojection_starts(self, k: int, body: Body,
                             fid: tuple[FiducialDetections, FiducialDetections],
                             tri: BodyResult, stamp_ns: int, sigma: float, bias: float
                             ) -> list[tuple[FloatArray, FloatArray, float | None]]:
        """Start poses of the per-body reprojection fit (left camera frame).

        The triangulated fit when it succeeded (with a screen for gross outliers); without
        it, several starts, the best fit kept: the pose of a moment ago (Gauss-Newton's
        basin is wide) and a PnP on the corners of the body's markers in each image (one
        marker's corners are planar-ambiguous).

        Args:
            k: body index.
            body: that body.
            fid: the (left, right) detections of the body's dictionary.
            tri: the body's result of the per-body rigid fit.
            stamp_ns: the frame's stamp (ns).
            sigma: the pixel noise (px).
            bias: the noise model's bias floor (px).

        Returns:
            ``(R0, t0, screen_px)`` per start (screen_px None: no screen); maybe empty.
        """
        starts: list[tuple[FloatArray, FloatArray, float | None]] = []
        last = self._last_pose(k)
        if tri.tracked:
            R_tri, t_tri = tri.pose()
            starts.append((self._R_wl.T @ R_tri, self._R_wl.T @ (t_tri - self._t_wl),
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
        return starts

    def _best_reprojection_fit(self, obs: StereoObservations,
                               starts: list[tuple[FloatArray, FloatArray, float | None]],
                               sigma: float, bias: float, marker_var_m2: float = 0.0,
                               markers: tuple[IntArray, IntArray] | None = None,
                               variances: tuple[FloatArray, FloatArray] | None = None
                               ) -> tuple[ReprojectionPose | None, str]:
        """The best per-body reprojection fit over ``starts``.

        Fewer rejected points first, then the smaller chi-square.

        Args:
            obs: the body's observations in both images.
            starts: ``(R0, t0, screen_px)`` per start (:meth:`_reprojection_starts`).
            sigma: the pixel noise (px).
            bias: the noise model's bias floor (px).
            marker_var_m2: the marker-level shared variance tau^2 (m^2; eq. 20h).
            markers: the (left, right) marker of each observation.
            variances: the (left, right) pixel variance of each observation (px^2; eq. 20i).

        Returns:
            The best fit (None when every start failed) and the last failure's message.
        """
        o = self.options
        assert self._reprojection is not None
        fit: ReprojectionPose | None = None
        error = ""
        for R0, t0, screen in starts:
            try:
                f = self._reprojection.fit(obs, R0, t0, sigma_px=sigma, bias_px=bias,
                                           k_sigma=o.k_sigma, screen_px=screen,
                                           marker_var_m2=marker_var_m2, markers=markers,
                                           variances=variances)
            except CalibError as err:
                error = str(err)
                continue
            # fewer rejected points first, then the smaller chi-square
            if fit is None or (f.n_inliers, -f.chi2) > (fit.n_inliers, -fit.chi2):
                fit = f
        return fit, error

    def _fit_body(self, k: int, body: Body, X: FloatArray, C: FloatArray, pid: IntArray,
                  one_camera: list[str]) -> BodyResult:
        """The per-body robust rigid fit of body ``k``'s triangulated points, then the gate.

        Args:
            k: body index.
            body: that body.
            X: (N, 3) its triangulated points, world frame (m).
            C: (N, 3, 3) their covariances (m^2).
            pid: (N,) their model point ids.
            one_camera: the body's markers seen in one camera only (for the reason).

        Returns:
            The tracked pose with its 6x6 covariance, or a lost result with the reason.
        """
        o = self.options
        n_min = 3
        if len(X) < n_min:
            parts = [f"{len(X)} of {len(body)} points seen in both cameras ({n_min} needed)"]
            if one_camera:
                parts.append(f"markers seen in one camera only: {', '.join(one_camera)}")
            return BodyResult(body.name, LOST, "; ".join(parts))
        rows = np.array([self._row_of[k][int(p)] for p in pid])
        model = body.points[rows]
        # The noise model with the detector's bias floor: s^2 = sigma^2 + b^2 instead of
        # sigma^2, for the outlier test, the gate and the covariance alike (METHODS.md
        # section 7a; the triangulated covariances scale with the pixel variance).
        # (a marker-level shared error, eq. 20h, stands in for eq. 20e's raise on this fit)
        shared = self._shares_marker_error(body)
        if shared:
            # each point with its own pixel variance in each image (eq. 20i), pooled over
            # the body's fits
            unit = self._image_unit_covariances(X)
            Ck = np.einsum("nc,ncij->nij", self._point_variances(k, rows).reshape(-1, 4), unit)
        else:
            Ck = C * self._bias_factor(body, k)
        try:
            fit = fit_rigid_robust(model, X, covariances=Ck, k_sigma=o.k_sigma)
        except (NotEnoughPointsError, DegenerateGeometryError) as err:
            return BodyResult(body.name, LOST, f"inconsistent fit: {err}")
        except CalibError as err:  # solver failure: never a pose
            return BodyResult(body.name, LOST, f"fit failed: {err}")
        d = np.asarray(fit.normalized_residuals)  # always set by fit_rigid_robust
        chi = float(np.sum(d[fit.inliers] ** 2))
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
        cov = fit.covariance
        if shared:
            # the marker-level error shared by both images (eq. 20h): a 3-D shift of each
            # marker's centre, variance tau_k^2 per axis, in the covariance (a sandwich:
            # the weights are the pixel noise's, sigma^2 + b^2 with the detector's floor)
            trace, S = point_shift_terms(model, fit, Ck)
            # tau^2: the larger of the body's pooled estimate and this frame's own
            tau2 = shift_variance(self._marker_var_m2(k), chi, dof, trace)
            cov = cov + tau2 * (cov @ S @ cov)
            if dof > 0 and o.sigma_px is None:
                # what the residuals see of the shifts, beyond the pixel noise in the weights
                self._pool_marker_error(k, chi - dof, trace, dof)
                self._pool_point_variances(k, rows[fit.inliers],
                                           *point_variance_terms(model, fit, Ck, unit), dof)
        elif body.kind != "dots" and dof > 0 and o.sigma_px is None:
            # its residuals in px^2 (the covariances scaled to sigma^2 + b^2) into the body's
            # floor (eq. 20e): they see the part of the markers' bias that differs between
            # markers, which the epipolar noise estimate cannot
            self._pool_reprojection(k, chi * self._sigma2 * self._bias_factor(body, k), dof)
        return BodyResult(body.name, TRACKED, "", fit.R_world_body, fit.t_world_body,
                          cov, fit.n_inliers, rejected, fit.rms_m, chi)

    def _shares_marker_error(self, body: Body) -> bool:
        """Whether ``body``'s per-body fits model a marker-level shared error (eq. 20h).

        Fiducial centres on a fisheye rig (the fitted squares of eq. 20g, where a
        neighbouring face hides a corner in both images); pinhole rigs keep eq. 20e.
        """
        return body.kind != "dots" and body.point_mode == "center" and \
            (self.left.is_fisheye or self.right.is_fisheye)

    def _marker_var_m2(self, k: int) -> float:
        """Body ``k``'s marker-level shared variance tau_k^2 (m^2 per axis; eq. 20h)."""
        num, den, _ = self._tau_pool.get(k, (0.0, 0.0, 0.0))
        return max(num / den, 0.0) if den > 0.0 else 0.0

    def _pool_marker_error(self, k: int, excess: float, trace: float, dof: int) -> None:
        """Pool one fit into body ``k``'s moment estimate of tau_k^2 (METHODS.md eq. 20h).

        E[chi^2 - dof] = tau^2 tr(W M): the excesses and the traces, each a running mean
        over about ``_NOISE_MEMORY`` degrees of freedom (eq. 20d's forgetting); tau_k^2 is
        their ratio.
        """
        num, den, w = self._tau_pool.get(k, (0.0, 0.0, 0.0))
        num, _ = forgetting_mean(num, w, excess, dof)
        den, w = forgetting_mean(den, w, trace, dof)
        self._tau_pool[k] = (num, den, w)

    def point_pixel_sd(self, k: int) -> FloatArray | None:
        """(n, 2, 2) body ``k``'s points' pixel noise (px; point, image, axis; eq. 20i).

        The per-point noise model of fisheye rigs' fiducial centres (None before any fit of
        body ``k``, or elsewhere; NaN for a point not seen yet).
        """
        pool = self._var_pool.get(k)
        return None if pool is None else np.sqrt(pool[3])

    def _image_unit_covariances(self, X: FloatArray) -> FloatArray:
        """(N, 4, 3, 3) what each image axis's pixel noise does to triangulated points.

        METHODS.md eq. 20i: per unit pixel variance of the left image's x, y and the right
        image's x, y, at the world points ``X``: N^-1 p^T p N^-1, p = d u / d X the row of
        the projection's Jacobian P_c of that image axis and N = P_0^T P_0 + P_1^T P_1 (the
        triangulation weighs all four alike; their sum is its covariance per unit variance).
        """
        x_l = (X - self._t_wl) @ self._R_wl  # the left camera frame
        P0 = self.left.project_jacobian(x_l)[1] @ self._R_wl.T
        P1 = self.right.project_jacobian(x_l @ self.R.T + self.T)[1] @ (self.R @ self._R_wl.T)
        P = np.concatenate([P0, P1], axis=1)  # (N, 4, 3): rows left x, y, right x, y
        Ninv = np.linalg.inv(P.transpose(0, 2, 1) @ P)
        K = P @ Ninv  # (N, 4, 3): each row's p N^-1
        return K[:, :, :, None] * K[:, :, None, :]

    def _point_variances(self, k: int, rows: IntArray) -> FloatArray:
        """(N, 2, 2) pixel variances (px^2) of body ``k``'s points ``rows``: image, axis.

        The pooled estimate of :meth:`_pool_point_variances` (METHODS.md eq. 20i); sigma^2 +
        b^2 with the detector's floor b for a point not seen yet, and at least sigma^2 (the
        images' white noise, which the epipolar estimate measures).
        """
        v0 = self._sigma2 + self.options.bias_floor_px**2
        pool = self._var_pool.get(k)
        v = np.full((len(rows), 2, 2), v0) if pool is None else pool[3][rows]
        return np.maximum(np.where(np.isfinite(v), v, v0), self._sigma2)

    def _pool_point_variances(self, k: int, rows: IntArray, q: FloatArray, F: FloatArray,
                              dof: int) -> None:
        """Pool a rigid fit's moments into body ``k``'s point variances (METHODS.md eq. 20i).

        Sums of q and F (:func:`~calib_ros.tracking.rigid.point_variance_terms`) per model
        point, image and image axis, forgotten as eq. 20d's running means (about
        ``_NOISE_MEMORY`` degrees of freedom); the variances v solve
        (F + diag p) v = q + p v0, v >= sigma^2, with a prior of ``_NOISE_PRIOR`` degrees of
        freedom on v0 = sigma^2 + b^2 (the detector's floor) for each, p = ``_NOISE_PRIOR``
        / v_w^2 at the variances v_w the fits weighed with (F scales as their inverse
        square). Hand-written active set (a few unknowns per body; the bound holds at
        sigma^2 those the residuals do not lift).

        Args:
            k: body index.
            rows: (n,) the fit's inliers' model point rows.
            q: (n, 4) the fit's statistics.
            F: (n, 4, n, 4) their coefficients.
            dof: the fit's degrees of freedom.
        """
        m = 4 * len(self.bodies[k].points)
        F_sum, q_sum, w, v_last = self._var_pool.get(k, (np.zeros((m, m)), np.zeros(m), 0.0,
                                                          None))
        keep = forgotten_weight(w, dof) / w if w > 0 else 0.0
        F_sum, q_sum = F_sum * keep, q_sum * keep
        idx = (4 * rows[:, None] + np.arange(4)).reshape(-1)
        F_sum[np.ix_(idx, idx)] += F.reshape(len(idx), len(idx))
        q_sum[idx] += q.reshape(-1)
        seen = np.flatnonzero(np.diag(F_sum) > 0)
        v0 = self._sigma2 + self.options.bias_floor_px**2
        # the prior's weight: _NOISE_PRIOR degrees of freedom at the variances the fits
        # weighed with (F scales as their inverse square)
        v_w = np.full(m, v0) if v_last is None else v_last.reshape(-1)
        v_w = np.maximum(np.where(np.isfinite(v_w), v_w, v0), self._sigma2)[seen]
        lhs = F_sum[np.ix_(seen, seen)] + np.diag(_NOISE_PRIOR / v_w**2)
        rhs = q_sum[seen] + _NOISE_PRIOR * v0 / v_w**2
        free = np.ones(len(seen), bool)
        sol = np.full(len(seen), self._sigma2)
        for _ in range(len(seen)):
            # the free points' variances with the bounded ones held at sigma^2
            sol[free] = np.linalg.solve(lhs[np.ix_(free, free)],
                                        rhs[free] - lhs[np.ix_(free, ~free)] @ sol[~free])
            low = free & (sol < self._sigma2)
            if not low.any():
                break
            free &= ~low
            sol[~free] = self._sigma2
        v = np.full(m, np.nan)
        v[seen] = sol
        self._var_pool[k] = (F_sum, q_sum, keep * w + dof, v.reshape(-1, 2, 2))

    def _bias_factor(self, body: Body, k: int | None = None) -> float:
        """(sigma^2 + b^2) / sigma^2 of the body's points, b = :meth:`_floor_px`."""
        return 1.0 + self._floor_px(body, k) ** 2 / self._sigma2

    def _floor_px(self, body: Body, k: int | None = None) -> float:
        """The detector's bias floor b (px) of the body's points (METHODS.md section 7a).

        ``dot_bias_floor_px`` for dots; for fiducials ``bias_floor_px``, raised to what
        body ``k``'s per-body fits' residuals say (eq. 20e; None: not raised), and at least
        ``_CORNER_BIAS_PX`` for corners.
        """
        if body.kind == "dots":
            return self.options.dot_bias_floor_px
        b = self._raised_floor_px(self.options.bias_floor_px, k)
        return max(b, _CORNER_BIAS_PX) if body.point_mode == "corners" else b

    def _raised_floor_px(self, b: float, k: int | None) -> float:
        """The floor ``b`` (px) raised to what body ``k``'s fits' residuals say (eq. 20e)."""
        return float(np.sqrt(max(b**2, self._pooled_s2(k) - self._sigma2)))


__all__ = ["PerBodyFits"]
