"""ML poses of many fiducial bodies at once: every body of a frame in one set of array calls.

The same estimate as :class:`calib_ros.tracking.reprojection.StereoReprojection` (METHODS.md
section 7, eq. 20: the pose minimizing the reprojection error of every observed model
point of either camera), for all bodies of a frame together: the observations of every
body are one (P, ...) array, the per-body normal equations one matrix product (one-hot
rows) and the 7x7 solves one batched ``np.linalg.solve``. Start: the weighted Kabsch/Horn
fit of the body's triangulated points (tracking.rigid's step 1, batched over bodies) or
its pose of a moment ago; then Gauss-Newton on the left-multiplicative update
x = cay(dtheta) R X + t + dt (the Cayley map: a rotation equal to exp(dtheta^) to second
order). Hand-written rather than scipy.optimize.least_squares: two or three 7x7 steps per
body from a start within a few standard deviations, where least_squares' set-up per call
(one per body and frame) would cost more than the whole frame's budget.

Corner inset: refined fiducial corners are biased towards their marker's centre (about
0.2 px on small rendered markers, the same in both cameras), which the rigid model cannot
absorb except by moving the body away (a millimetre-level depth bias at 1 m). The model of
a corner observation therefore has one more parameter per body, the inset beta (px):
u = pi_c(R X + t) + beta d, d the unit image direction from the observed corner towards
its marker's observed centre (the intersection of the diagonals, where the inset cancels);
beta is estimated with the pose and marginalized out of its covariance.

Outliers: observations beyond the k-sigma circle of their body's noise and near its worst
are rejected and the fit repeated, until every inlier is inside and every rejected one
outside (a badly refined corner); a body with more than a quarter of its
observations rejected (a mislabelled marker, a reflection), an unstable inlier set or any
other doubt is reported inconsistent and left to the robust per-body path of the tracker.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

from calib_ros.core.camera import CameraModel
from calib_ros.core.information import determined
from calib_ros.tracking.reprojection import rig_constants

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

def _hat_basis() -> FloatArray:
    """(3, 9) B with (v @ B).reshape(3, 3) = v^ (the skew matrix of v) for rows v."""
    B = np.zeros((3, 3, 3))
    B[0, 2, 1], B[0, 1, 2] = 1.0, -1.0
    B[1, 0, 2], B[1, 2, 0] = 1.0, -1.0
    B[2, 1, 0], B[2, 0, 1] = 1.0, -1.0
    return B.reshape(3, 9)


_HAT = _hat_basis()
_EYE3, _EYE7 = np.eye(3), np.eye(7)
_HAT_T = _HAT.reshape(3, 3, 3).transpose(0, 2, 1).reshape(3, 9)  # (v @ _HAT_T) = (v^)^T

#: Smallest ratio of the second to the first singular value of a body's centred
#: triangulated points for the Kabsch start (collinear points: left to the robust path).
_SPREAD_RATIO = 1e-3


@dataclass(frozen=True, slots=True, eq=False)
class BatchPoses:
    """Poses of B bodies in the left camera frame (:func:`fit_batch`).

    Attributes:
        R: (B, 3, 3), t: (B, 3): x_left = R x_body + t (m).
        covariance: (B, 6, 6) s^2 (J^T J)^-1, order (x, y, z, rot_x, rot_y, rot_z) about
            the left camera's axes (m, rad).
        chi2: (B,) sum of squared normalized residuals of the inliers (eq. 20 at the
            solution).
        n_obs: (B,) inlier image points per body.
        dof: (B,) degrees of freedom of the chi-square: 2 n_obs - 6, less one for the
            inset of a body observed by its corners.
        consistent: (B,) the inlier set stable (every inlier within the k-sigma circle,
            every rejected observation outside it), at most a quarter of the body's
            observations rejected, the normal equations well determined and the steps
            converged.
        rms_px: (B,) RMS reprojection error of the inliers (px).
        inliers: (P,) observations kept (outside the k-sigma circle: rejected).
        inset_px: (B,) the estimated inward bias beta of the body's corners (px).
    """

    R: FloatArray
    t: FloatArray
    covariance: FloatArray
    chi2: FloatArray
    n_obs: IntArray
    dof: IntArray
    consistent: BoolArray
    rms_px: FloatArray
    inliers: BoolArray
    inset_px: FloatArray


def kabsch_batch(model: FloatArray, measured: FloatArray, starts: IntArray,
                 weights: FloatArray | None = None) -> tuple[FloatArray, FloatArray, BoolArray]:
    """Weighted Kabsch/Horn fits of many bodies at once (tracking.rigid step 1, batched).

    Args:
        model: (P, 3) model points (body frames, m), grouped by body.
        measured: (P, 3) the same points measured (m).
        starts: (B,) index of each body's first row (rows of body b: starts[b] to
            starts[b + 1]); every body has at least 3 rows.
        weights: (P,) positive weights (default 1).

    Returns:
        R (B, 3, 3), t (B, 3) with measured ~ R model + t, and ok (B,): False where the
        model points are collinear (rotation undetermined).
    """
    counts = np.diff(np.append(starts, len(model)))
    if weights is None:  # unit weights: every product by w would be exact, so none is formed
        wsum = counts.astype(float)
        x0 = np.add.reduceat(model, starts) / wsum[:, None]
        y0 = np.add.reduceat(measured, starts) / wsum[:, None]
        xc = model - np.repeat(x0, counts, axis=0)
        xw = xc
        # the model points' spread depends on the model points only: kept per pattern
        ok = _spread_ok(np.ascontiguousarray(model, float).tobytes(),
                        np.asarray(starts, np.int64).tobytes())
    else:
        w = np.asarray(weights, float)
        wsum = np.add.reduceat(w, starts)
        x0 = np.add.reduceat(model * w[:, None], starts) / wsum[:, None]
        y0 = np.add.reduceat(measured * w[:, None], starts) / wsum[:, None]
        xc = model - np.repeat(x0, counts, axis=0)
        xw = xc * w[:, None]
        ok = _spread_of(xw, xc, starts)
    yc = measured - np.repeat(y0, counts, axis=0)
    H = np.add.reduceat(xw[:, :, None] * yc[:, None, :], starts)
    U, _, Vt = np.linalg.svd(H)
    V = Vt.transpose(0, 2, 1)
    Ut = U.transpose(0, 2, 1)
    R = V @ Ut
    # det(V) det(U) = det(V U^T) = +-1: one determinant instead of two; a reflection gets
    # diag(1, 1, -1)
    flip = np.linalg.det(R) < 0
    if flip.any():
        V[flip, :, 2] *= -1.0
        R = V @ Ut
    t = y0 - np.einsum("bij,bj->bi", R, x0)
    return R, t, ok


def _spread_of(xw: FloatArray, xc: FloatArray, starts: IntArray) -> BoolArray:
    """(B,) whether each body's centred model points are not collinear (kabsch_batch)."""
    S = np.add.reduceat(xw[:, :, None] * xc[:, None, :], starts)
    ev = np.linalg.eigvalsh(S)  # ascending: the spread of the model points
    ok: BoolArray = ev[:, 1] > (_SPREAD_RATIO**2) * np.maximum(ev[:, 2], 1e-300)
    return ok


@lru_cache(maxsize=64)
def _spread_ok(model_bytes: bytes, starts_bytes: bytes) -> BoolArray:
    """:func:`_spread_of` at unit weights, cached per model-point pattern (the arrays' bytes).

    A tracker sees the same markers frame after frame: the spread test is then done once.
    """
    model = np.frombuffer(model_bytes, np.float64).reshape(-1, 3)
    starts = np.frombuffer(starts_bytes, np.int64)
    counts = np.diff(np.append(starts, len(model)))
    x0 = np.add.reduceat(model, starts) / counts.astype(float)[:, None]
    xc = model - np.repeat(x0, counts, axis=0)
    ok = _spread_of(xc, xc, starts)
    ok.setflags(write=False)
    return ok


def cayley_batch(w: FloatArray) -> FloatArray:
    """(B, 3, 3) rotations of (B, 3) vectors by the Cayley map (I - c^)^-1 (I + c^), c = w/2.

    The retraction of the Gauss-Newton updates: a rotation for any w, equal to exp(w^) to
    second order (so the steps keep the left-multiplicative Jacobian), and in closed form
    I + 2 (c^ + c^2) / (1 + |c|^2) (hand-written: no library takes a batch in one call).

    Args:
        w: (B, 3) rotation vectors (rad).

    Returns:
        (B, 3, 3) rotation matrices.
    """
    c = 0.5 * w
    C = (c @ _HAT).reshape(-1, 3, 3)
    k = 2.0 / (1.0 + np.einsum("bi,bi->b", c, c))
    return _EYE3 + k[:, None, None] * (C + C @ C)


class BatchReprojection:
    """The rig's constant parts for :meth:`fit` (built once per tracker).

    Args:
        left: left camera model (raw, distorted pixels; zero skew).
        right: right camera model (raw, distorted pixels; zero skew).
        R: (3, 3) stereo rotation, x_right = R x_left + T.
        T: (3,) stereo translation (m).

    Raises:
        DegenerateGeometryError: a camera model with skew.
    """

    def __init__(self, left: CameraModel, right: CameraModel, R: FloatArray,
                 T: FloatArray) -> None:
        self._K, self._D, self._R, self._T = rig_constants(left, right, R, T)
        self._zero = np.zeros(3)
        self._arange = np.arange(0)

    def _rows(self, n: int) -> IntArray:
        if len(self._arange) < n:
            self._arange = np.arange(2 * n)
        return self._arange[:n]

    def _terms(self, model: FloatArray, uv: FloatArray, inward: FloatArray, n_left: int,
               body: IntArray, R: FloatArray, t: FloatArray, beta: FloatArray
               ) -> tuple[FloatArray, FloatArray]:
        """Residuals and Jacobians of every observation at the current poses.

        Args:
            model: (P, 3) model points (body frames, m).
            uv: (P, 2) observed pixels.
            inward: (P, 2) unit inward directions of the corners (zero for centres).
            n_left: rows [0, n_left) are of the left camera, the others of the right one.
            body: (P,) body index of each row.
            R: (B, 3, 3) body rotations, x_left = R x_body + t.
            t: (B, 3) body translations (m).
            beta: (B,) corner insets (px).

        Returns:
            (P, 2) residuals (px) and (P, 2, 7) Jacobians in (dt, dtheta, beta).
        """
        # R_b X for every row: X times every body's R^T side by side, then each row's block
        RX = (model @ R.transpose(0, 2, 1).transpose(1, 0, 2).reshape(3, -1)).reshape(
            len(model), -1, 3)[self._rows(len(model)), body]
        xl = RX + t[body]
        res = np.empty((len(model), 2))
        J = np.empty((len(model), 2, 7))
        Jx = J[:, :, :3]
        for cam, sl in ((0, slice(0, n_left)), (1, slice(n_left, len(model)))):
            if sl.stop <= sl.start:
                continue
            xc = xl[sl] if cam == 0 else xl[sl] @ self._R.T + self._T
            proj, jac = cv2.projectPoints(xc, self._zero, self._zero, self._K[cam],
                                          self._D[cam])
            res[sl] = proj.reshape(-1, 2) - uv[sl]
            j = jac[:, 3:6]  # d u / d x_cam (tvec columns at rvec = 0), 2 rows per point
            # d u / d x_left; one (2n, 3) @ (3, 3) product (a third of the broadcast one's
            # cost, the same bits)
            Jx[sl] = (j if cam == 0 else j @ self._R).reshape(-1, 2, 3)
        # d u / d dtheta = -Jx (R X)^ = Jx ((R X)^)^T
        J[:, :, 3:6] = Jx @ (RX @ _HAT_T).reshape(-1, 3, 3)
        J[:, :, 6] = inward
        res += beta[body, None] * inward
        return res, J

    def fit(self, model: FloatArray, uv: FloatArray, inward: FloatArray, body: IntArray,
            n_left: int, R0: FloatArray, t0: FloatArray, *, s2: FloatArray, r2_unit: float,
            iterations: int = 6) -> BatchPoses:
        """Eq. 20 for every body from (R0, t0) (module docstring).

        Args:
            model: (P, 3) model points (body frames, m): the ``n_left`` observations of the
                left camera, then those of the right camera.
            uv: (P, 2) their observed pixels.
            inward: (P, 2) unit image direction from a corner towards its marker's centre
                (zero for observations without the inset, e.g. marker centres).
            body: (P,) body index 0..B-1 of each row; at least 4 rows per body.
            n_left: rows of the left camera.
            R0: (B, 3, 3) starting rotations, x_left = R0 x_body + t0.
            t0: (B, 3) starting translations (m).
            s2: (B,) noise variance s^2 = sigma^2 + b^2 of each body's observations (px^2).
            r2_unit: squared radius of the k-sigma circle of one observation in units of
                s^2 (the chi-square(2) quantile of the k-sigma tail).
            iterations: Gauss-Newton steps per pass at most (at least 2; from a start
                within a few standard deviations two are enough).

        Returns:
            BatchPoses; H is that of the last evaluation, before the last step, the
            residuals those after it to first order (converged: the next step predicted
            below 0.01 standard deviations).
        """
        B = len(R0)
        s2 = np.asarray(s2, float).reshape(B)
        counts = np.bincount(body, minlength=B)
        # the residual vector's rows (2 per observation) in their body's block of M: the
        # per-body normal equations J_b^T J_b and J_b^T r_b as one matrix product each
        M_rows = np.zeros((2 * len(body), B, 7))
        rows2, body2 = self._rows(2 * len(body)), np.repeat(body, 2)
        # bodies without inset observations: a prior pins beta at 0 (1e-3 px)
        prior = np.zeros((B, 7, 7))
        has_inset = np.bincount(body, weights=np.abs(inward).sum(axis=1), minlength=B) > 0
        prior[~has_inset, 6, 6] = 1e6
        R, t = np.array(R0, float), np.array(t0, float)
        beta = np.zeros(B)
        inlier = np.ones(len(body), bool)
        r2_max = r2_unit * s2[body]
        converged = np.zeros(B, bool)

        def judged(res: FloatArray, J: FloatArray, step: FloatArray
                   ) -> tuple[FloatArray, BoolArray]:
            """Squared residuals after ``step`` (to first order) and the inlier set they give.

            Beyond the circle and near the body's worst (within 2x in distance) out; an
            outlier drags the fit, so its neighbours' residuals grow too: they are judged
            again after the refit without it.
            """
            res = res + np.einsum("pkj,pj->pk", J, step[body])
            r2 = np.einsum("pk,pk->p", res, res)
            worst = np.zeros(B)
            np.maximum.at(worst, body, np.where(inlier, r2, 0.0))
            return r2, (r2 <= r2_max) | (inlier & (r2 < 0.25 * worst[body]))

        for pass_ in range(4):  # fit; reject the worst observations beyond the circle, refit
            early: BoolArray | None = None
            inlier2 = np.repeat(inlier, 2)[:, None]  # per residual row
            # a body left with too few observations: kept solvable, reported inconsistent
            few = (np.bincount(body, weights=inlier, minlength=B) < 4)[:, None, None]
            prior_p = prior + few * _EYE7
            lengths: list[FloatArray] = []
            for it in range(iterations):
                res, J = self._terms(model, uv, inward, n_left, body, R, t, beta)
                Jf = J.reshape(-1, 7)
                # (7B, 2P): each residual row's Jacobian in its body's block, zero elsewhere
                # and for outliers (the block rows written in place: half the cost of a
                # broadcast product with the one-hot weights, the same values)
                M_rows[rows2, body2] = Jf * inlier2
                M = M_rows.reshape(len(Jf), 7 * B).T
                H = (M @ Jf).reshape(B, 7, 7) + prior_p
                g = (M @ res.reshape(-1)).reshape(B, 7)
                try:
                    step = -np.linalg.solve(H, g[:, :, None])[:, :, 0]
                except np.linalg.LinAlgError:
                    return _inconsistent(R, t, counts, inlier)
                t = t + step[:, :3]
                R = cayley_batch(step[:, 3:6]) @ R
                beta = beta + step[:, 6]
                # squared step length in standard deviations: step^T H step / s^2;
                # converged: the next step, predicted from the contraction of the last
                # two (L_next ~ L_last^2 / L_before), below 0.01 standard deviations
                lengths.append(np.einsum("bi,bij,bj->b", step, H, step) / s2)
                if it:
                    nxt = lengths[-1] ** 2 / np.maximum(lengths[-2], 1e-300)
                    converged = np.minimum(lengths[-1], nxt) < 1e-4
                    if converged.all():
                        break
                    if pass_ == 0 and it == 1:
                        # Two steps from the start are within a few standard deviations
                        # of the optimum: outliers are plain there, and a changed inlier
                        # set ends this pass now instead of converging first on points
                        # about to be rejected (the refit converges on the new set and
                        # judges it again, so the stable-set rule below is unchanged).
                        _, new = judged(res, J, step)
                        if not np.array_equal(new, inlier):
                            early = new
                            break
            if early is not None:
                converged[:] = False
                inlier = early
                continue
            # the residuals after the last step, to first order in it
            r2, new = judged(res, J, step)
            if np.array_equal(new, inlier):
                break
            inlier = new
        n_in = np.bincount(body, weights=inlier, minlength=B).astype(np.int64)
        rss = np.bincount(body, weights=r2 * inlier, minlength=B)
        stable = np.bincount(body, weights=inlier != (r2 <= r2_max), minlength=B) == 0
        # at most a quarter of a body's observations rejected (else: the robust path), and
        # a pose (with its inset) that the observations determine
        ok = converged & stable & (4 * n_in >= 3 * counts) & (n_in >= 4) & determined(H)
        cov = np.full((B, 6, 6), np.nan)
        if ok.any():  # the pose block of the inverse: beta marginalized out
            cov[ok] = np.linalg.inv(H[ok])[:, :6, :6] * s2[ok, None, None]
        dof = 2 * n_in - 6 - has_inset
        return BatchPoses(R, t, cov, rss / s2, n_in, dof, ok,
                          np.sqrt(rss / np.maximum(n_in, 1)), inlier, beta)


def _inconsistent(R: FloatArray, t: FloatArray, counts: IntArray,
                  inlier: BoolArray) -> BatchPoses:
    """Every body left to the robust path (a singular system somewhere in the batch)."""
    B = len(counts)
    return BatchPoses(R, t, np.full((B, 6, 6), np.nan), np.full(B, np.nan), counts,
                      2 * counts - 7, np.zeros(B, bool), np.full(B, np.nan), inlier,
                      np.zeros(B))


__all__ = ["BatchPoses", "BatchReprojection", "cayley_batch", "kabsch_batch"]
