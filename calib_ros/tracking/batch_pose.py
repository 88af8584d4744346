"""ML poses of many fiducial bodies at once: every body of a frame in one compiled call.

The same estimate as :class:`calib_ros.tracking.reprojection.StereoReprojection` (METHODS.md
section 7, eq. 20: the pose minimizing the reprojection error of every observed model
point of either camera), for all bodies of a frame in one call of a numba kernel
(:func:`_fit_kernel`), each body fitted on its own: its steps, outlier passes and
convergence do not depend on the other bodies of the frame.
Each observation is undistorted once and the lens linearized there (eq. 20c), so every
step projects through a pinhole with its analytic Jacobian. Start (the tracker's): the
body's pose of the frame before, extrapolated, or the weighted Kabsch/Horn fit of its
triangulated points (tracking.rigid's step 1, batched over bodies); then Gauss-Newton on
the left-multiplicative update x = cay(dtheta) R X + t + dt (the Cayley map: a rotation
equal to exp(dtheta^) to second order), stopped when the next step is predicted below
0.01 standard deviations. Hand-written rather than scipy.optimize.least_squares: two or
three 8x8 steps per body from a start within a few standard deviations, where
least_squares' set-up per call (one per body and frame) would cost more than the whole
frame's budget. Compiled loops rather than numpy: a frame holds a few bodies of a few
dozen observations, where numpy's cost per call (some microseconds, some 500 calls a
frame in the array version this replaces) was ten times the arithmetic; the 8x8 normal
equations are solved by a hand-written Cholesky factorization (a LAPACK call's set-up per
body and step would cost more than the factor), whose failure (H not positive definite)
leaves the body to the robust path, and the determinacy test of
:func:`calib_ros.core.information.determined` is certified from the factor's inverse
(``_finish_kernel``), asking determined itself only where the bound does not decide.

Corner inset: refined fiducial corners are biased towards their marker's centre (about
0.2 px on small rendered markers, the same in both cameras), which the rigid model cannot
absorb except by moving the body away (a millimetre-level depth bias at 1 m). The model of
a corner observation therefore has one more parameter per body, the inset beta (px):
u = pi_c(R X + t) + beta d, d the unit image direction from the observed corner towards
its marker's observed centre (the intersection of the diagonals, where the inset cancels);
beta is estimated with the pose and marginalized out of its covariance. Likewise the
corners' twist gamma (px), a common turn of every corner of the body about its marker's
centre, along d turned +90 degrees (u = pi_c(R X + t) + beta d + gamma d'; METHODS.md eq.
20f): the refined corners of markers seen at the same in-image angle turn together, and
without gamma the pose turns about the viewing axis instead.

Outliers: observations beyond the k-sigma circle of their body's noise and near its worst
are rejected and the fit repeated, until every inlier is inside and every rejected one
outside (a badly refined corner); a body with more than a quarter of its
observations rejected (a mislabelled marker, a reflection), an unstable inlier set or any
other doubt is reported inconsistent and left to the robust per-body path of the tracker.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numba import njit
from numpy.typing import NDArray

from calib_ros.core.camera import CameraModel
from calib_ros.core.information import determined
from calib_ros.core.pinhole_kernels import (
    _lens_pixel_kernel,
    _undistort_points_kernel,
    lens_arrays,
)
from calib_ros.core.rotation import skew
from calib_ros.tracking.reprojection import rig_constants

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

#: Parameters per body: translation (3), rotation (3), corner inset beta and twist gamma.
_NP = 8
#: Prior sigma of the corners' twist gamma (px): of the order of the inset (0.2 px), well
#: above the twists measured (METHODS.md section 7a); it decides only for a body seen by
#: one marker, whose twist and turn about the marker's normal are otherwise one.
_TWIST_PRIOR_PX = 0.2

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
            inset of a body observed by its corners and one for its twist where the data
            rather than its prior determine it (two markers or more; METHODS.md eq. 20f).
        consistent: (B,) the inlier set stable (every inlier within the k-sigma circle,
            every rejected observation outside it), at most a quarter of the body's
            observations rejected, the normal equations well determined and the steps
            converged.
        rms_px: (B,) RMS reprojection error of the inliers (px).
        inliers: (P,) observations kept (outside the k-sigma circle: rejected).
        inset_px: (B,) the estimated inward bias beta of the body's corners (px).
        twist_px: (B,) the estimated common twist gamma of the body's corners about their
            markers' centres (px, along the inward direction turned +90 degrees).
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
    twist_px: FloatArray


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
    I + 2 (c^ + c^2) / (1 + |c|^2) (hand-written, :func:`_cayley_into`: the fit's kernel
    updates each body with it).

    Args:
        w: (B, 3) rotation vectors (rad).

    Returns:
        (B, 3, 3) rotation matrices.
    """
    return _cayley_kernel(np.ascontiguousarray(w, float).reshape(-1, 3))


@njit("void(float64[:, ::1], int64, int64, float64[::1], float64[::1], float64[:, ::1], "
      "float64[:, :, ::1])", cache=True, nogil=True, error_model="numpy")
def _undistort_kernel(uv: FloatArray, start: int, stop: int, lens: FloatArray, k: FloatArray,
                      n: FloatArray, A: FloatArray) -> None:
    """Rows [start, stop) of one camera: undistorted normalized points n, lens Jacobians A.

    cv2.undistortPoints' default five fixed-point iterations
    (``core.camera._undistort_points_kernel``), then one Newton step on the exact lens
    model (``core.camera._lens_pixel_kernel``); METHODS.md eq. 20c.

    Args:
        uv: (P, 2) pixels.
        start: the camera's first row.
        stop: the row after its last.
        lens: (4,) fx, fy, cx, cy of the camera.
        k: (8,) its distortion coefficients.
        n: (P, 2) out: the rows' undistorted normalized points.
        A: (P, 2, 2) out: their lens Jacobians (px).
    """
    fx, fy, cx, cy = lens[0], lens[1], lens[2], lens[3]
    m = stop - start
    x = np.empty(m)
    y = np.empty(m)
    _undistort_points_kernel(uv, start, stop, lens, k, 5, 0.0, x, y)
    for i in range(m):
        r = start + i
        pu, pv, a00, a01, a10, a11 = _lens_pixel_kernel(x[i], y[i], fx, fy, cx, cy, k)
        # one Newton step: A^-1 (u - pi(x)) by Cramer's rule
        d0, d1 = uv[r, 0] - pu, uv[r, 1] - pv
        det = a00 * a11 - a01 * a10
        n[r, 0] = x[i] + (a11 * d0 - a01 * d1) / det
        n[r, 1] = y[i] + (a00 * d1 - a10 * d0) / det
        A[r, 0, 0], A[r, 0, 1], A[r, 1, 0], A[r, 1, 1] = a00, a01, a10, a11


@njit("Tuple((float64[:, ::1], float64[:, :, ::1]))(float64[:, ::1], int64, float64[:, ::1], "
      "float64[:, ::1])", cache=True, nogil=True, error_model="numpy")
def _observations_kernel(uv: FloatArray, n_left: int, lens: FloatArray, D: FloatArray
                         ) -> tuple[FloatArray, FloatArray]:
    """:meth:`BatchReprojection.observations`: :func:`_undistort_kernel` of both cameras' rows.

    Hand-written loops: numpy's and OpenCV's per-call cost on a frame's few rows exceeds
    the arithmetic.

    Args:
        uv: (P, 2) pixels, rows [0, n_left) of the left camera.
        n_left: rows of the left camera.
        lens: (2, 4) fx, fy, cx, cy per camera.
        D: (2, 8) distortion coefficients per camera.

    Returns:
        (P, 2) undistorted normalized points and (P, 2, 2) lens Jacobians (px).
    """
    P = uv.shape[0]
    n = np.empty((P, 2))
    A = np.empty((P, 2, 2))
    _undistort_kernel(uv, 0, n_left, lens[0], D[0], n, A)
    _undistort_kernel(uv, n_left, P, lens[1], D[1], n, A)
    return n, A


@njit("float64[::1](float64[:, ::1], float64[:, :, ::1], int64, float64[:, ::1])",
      cache=True, nogil=True, error_model="numpy")
def _epipolar_kernel(n: FloatArray, A: FloatArray, N: int, E: FloatArray) -> FloatArray:
    """:meth:`BatchReprojection.epipolar_sse` of the 2N rows (left, then right): eq. 3b.

    Hand-written loops: numpy's per-call cost on a frame's few rows exceeds the arithmetic.
    """
    out = np.empty(N)
    for i in range(N):
        xl, yl, xr, yr = n[i, 0], n[i, 1], n[N + i, 0], n[N + i, 1]
        e0 = E[0, 0] * xl + E[0, 1] * yl + E[0, 2]  # E n_l: g_r, and f = n_r^T E n_l
        e1 = E[1, 0] * xl + E[1, 1] * yl + E[1, 2]
        e2 = E[2, 0] * xl + E[2, 1] * yl + E[2, 2]
        f = xr * e0 + yr * e1 + e2
        g0 = xr * E[0, 0] + yr * E[1, 0] + E[2, 0]  # E^T n_r: g_l
        g1 = xr * E[0, 1] + yr * E[1, 1] + E[2, 1]
        q = 0.0
        for j, h0, h1 in ((i, g0, g1), (N + i, e0, e1)):  # |A^-T g|^2 by Cramer's rule
            a, b, c, d = A[j, 0, 0], A[j, 0, 1], A[j, 1, 0], A[j, 1, 1]
            det = a * d - b * c
            v0 = (d * h0 - c * h1) / det
            v1 = (a * h1 - b * h0) / det
            q += v0 * v0 + v1 * v1
        out[i] = f * f / q
    return out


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
        self._E = skew(self._T) @ self._R
        # (the fit's kernel takes C-contiguous arrays)
        self._Rc, self._Tc = np.ascontiguousarray(self._R), np.ascontiguousarray(self._T)
        #: The lenses as the kernels take them (:func:`_undistort_kernel`): (2, 4) fx, fy,
        #: cx, cy and (2, 8) distortion coefficients per camera.
        self.lens, self.distortion = lens_arrays((left, right))

    def observations(self, uv: FloatArray, n_left: int) -> tuple[FloatArray, FloatArray]:
        """The observed pixels as undistorted normalized points and their lens Jacobians.

        Each pixel u is undistorted (cv2.undistortPoints' five fixed-point iterations,
        3e-3 px on the default rig's corners, then one Newton step on cv2.projectPoints'
        exact model: 7e-9 px), and the fit's residual is linearized in the lens model
        there: pi(x) - u ~ A (x_n - n), A = d u / d x_n at the observed point (METHODS.md
        eq. 20c). The error of that linearization is |pi''| |x_n - n|^2, below 1e-5 px for
        residuals of a few pixels on the rigs the batched fit serves (pinhole lenses), and
        every Gauss-Newton step is then a pinhole projection instead of a full lens model
        with its Jacobian. Each point on its own: a frame's points are undistorted together,
        once (the tracker's epipolar screen and batched fit read the same rows). One
        compiled kernel (:func:`_observations_kernel`).

        Args:
            uv: (P, 2) observed pixels: rows [0, n_left) of the left camera, the others
                of the right one.
            n_left: rows of the left camera.

        Returns:
            (P, 2) undistorted normalized points n and (P, 2, 2) Jacobians A (px).

        Raises:
            ValueError: ``uv`` not (P, 2) or ``n_left`` outside 0..P.
        """
        uv = np.ascontiguousarray(uv, np.float64)
        if uv.ndim != 2 or uv.shape[1] != 2 or not 0 <= n_left <= len(uv):
            # (the kernel writes rows [0, n_left) unchecked)
            raise ValueError(f"observations of (P, 2) pixels with 0 <= n_left <= P, not "
                             f"{uv.shape} and n_left {n_left}")
        return _observations_kernel(uv, int(n_left), self.lens, self.distortion)

    def epipolar_sse(self, uv_left: FloatArray, uv_right: FloatArray, *,
                     undistorted: tuple[FloatArray, FloatArray] | None = None) -> FloatArray:
        """Per matched pair, the squared pixel error of its ML stereo triangulation.

        To first order (the Sampson error, METHODS.md eq. 3b): with n the undistorted
        normalized points, A their lens Jacobians (:meth:`observations`) and E = [T]x R,
        f = n_r^T E n_l and the error f^2 / (|A_l^-T g_l|^2 + |A_r^-T g_r|^2),
        g_l = (E^T n_r)_xy, g_r = (E n_l)_xy: the sum over both images of the squared
        residuals of the ML point, without triangulating it (the tracker's noise estimate
        and point screen, 2 rms^2 of :func:`calib_ros.core.triangulate.refine_points`).
        One compiled kernel (:func:`_epipolar_kernel`).

        Args:
            uv_left: (N, 2) left pixels.
            uv_right: (N, 2) right pixels of the same points.
            undistorted: :meth:`observations` of the 2N rows (left, then right) when
                already computed; None: computed here.

        Returns:
            (N,) squared errors (px^2).

        Raises:
            ValueError: shapes that do not agree.
        """
        N = len(uv_left)
        if len(uv_right) != N:
            raise ValueError(f"{N} left pixels but {len(uv_right)} right ones")
        n, A = self.observations(np.concatenate([uv_left, uv_right]), N) \
            if undistorted is None else undistorted
        n = np.ascontiguousarray(n, np.float64)
        A = np.ascontiguousarray(A, np.float64)
        if n.shape != (2 * N, 2) or A.shape != (2 * N, 2, 2):  # (the kernel reads 2N rows)
            raise ValueError(f"undistorted rows {n.shape}, {A.shape} for {N} pairs")
        return _epipolar_kernel(n, A, N, self._E)

    def fit(self, model: FloatArray, uv: FloatArray, inward: FloatArray, body: IntArray,
            n_left: int, R0: FloatArray, t0: FloatArray, *, s2: FloatArray, r2_unit: float,
            iterations: int = 6,
            undistorted: tuple[FloatArray, FloatArray] | None = None) -> BatchPoses:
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
            undistorted: ``uv`` already undistorted, :meth:`observations` of it (the
                tracker's, once per frame for every point); None: undistorted here.

        Returns:
            BatchPoses; H is that of the last evaluation, before the last step, the
            residuals those after it to first order (converged: the next step predicted
            below 0.01 standard deviations from the contraction of the last two, or, for
            a refit after rejections, of the pass before). Each body is fitted on its own
            (its steps, passes and convergence do not depend on the other bodies); a body
            whose normal matrix is not positive definite is reported inconsistent.

        Raises:
            ValueError: shapes that do not agree with ``body`` and ``R0``, ``n_left``
                outside 0..P, ``iterations`` below 1, or a body index outside 0..B-1.
        """
        B = len(R0)
        n, A = self.observations(uv, n_left) if undistorted is None else undistorted
        c = np.ascontiguousarray
        arrays = (c(model, float), c(n, float), c(A, float), c(inward, float),
                  c(body, np.int64), c(R0, float), c(t0, float))
        # the kernel's loops index every array by row and body unchecked (it checks the
        # body indices themselves)
        P = len(arrays[4])
        shapes = tuple(a.shape for a in arrays)
        if shapes != ((P, 3), (P, 2), (P, 2, 2), (P, 2), (P,), (B, 3, 3), (B, 3)) \
                or not 0 <= n_left <= P or iterations < 1:
            raise ValueError(f"fit of {P} rows and {B} bodies: shapes {shapes}, "
                             f"n_left {n_left}, iterations {iterations}")
        R, t, cov, chi2, n_in, dof, ok, rms, inliers, inset, twist, H, doubt = _fit_kernel(
            *arrays[:5], n_left, *arrays[5:], c(np.asarray(s2, float).reshape(B)),
            float(r2_unit), iterations, self._Rc, self._Tc)
        if doubt.any():  # (the norms' certificate did not decide: the eigenvalues do)
            idx = np.flatnonzero(doubt)
            sure = determined(H[idx])
            ok[idx] = sure
            cov[idx[~sure]] = np.nan
        return BatchPoses(R, t, cov, chi2, n_in, dof, ok, rms, inliers, inset, twist)


# ---------------------------------------------------------------- the compiled fit
#
# Hand-written loops compiled by numba (the module docstring): a frame fits a few bodies of
# a few dozen observations each, where numpy's cost per call (some microseconds, hundreds of
# calls a frame) was many times the arithmetic. Explicit signatures (compiled at import,
# cached in __pycache__), no fastmath (IEEE results), one core.

#: Input arrays of the kernels: read only, C-contiguous (writable arrays match too).
_IN1F = "Array(float64, 1, 'C', readonly=True)"
_IN2F = "Array(float64, 2, 'C', readonly=True)"
_IN3F = "Array(float64, 3, 'C', readonly=True)"
_IN1I = "Array(int64, 1, 'C', readonly=True)"


@njit("void(float64, float64, float64, float64[:, ::1])", cache=True, nogil=True,
      error_model="numpy")
def _cayley_into(wx: float, wy: float, wz: float, C: FloatArray) -> None:
    """C = cay(w) = (I - c^)^-1 (I + c^), c = w / 2: I + 2 (c^ + c^2) / (1 + |c|^2).

    Written out with c^2 = c c^T - |c|^2 I (:func:`cayley_batch`).
    """
    x, y, z = 0.5 * wx, 0.5 * wy, 0.5 * wz
    s = x * x + y * y + z * z
    k = 2.0 / (1.0 + s)
    xy, xz, yz = x * y, x * z, y * z
    C[0, 0] = 1.0 + k * (x * x - s)
    C[0, 1] = k * (xy - z)
    C[0, 2] = k * (xz + y)
    C[1, 0] = k * (xy + z)
    C[1, 1] = 1.0 + k * (y * y - s)
    C[1, 2] = k * (yz - x)
    C[2, 0] = k * (xz - y)
    C[2, 1] = k * (yz + x)
    C[2, 2] = 1.0 + k * (z * z - s)


@njit("float64[:, :, ::1](" + _IN2F + ")", cache=True, nogil=True, error_model="numpy")
def _cayley_kernel(w: FloatArray) -> FloatArray:
    """(B, 3, 3) Cayley rotations of (B, 3) vectors (:func:`cayley_batch`)."""
    out = np.empty((w.shape[0], 3, 3))
    for b in range(w.shape[0]):
        _cayley_into(w[b, 0], w[b, 1], w[b, 2], out[b])
    return out


@njit("boolean(float64[:, ::1], float64[:, ::1])", cache=True, nogil=True, error_model="numpy")
def _cholesky(H: FloatArray, L: FloatArray) -> bool:
    """L L^T = H (lower triangle of L; H symmetric, its lower triangle read).

    Hand-written: an 8 x 8 factor per body and step, where a LAPACK call's set-up per body
    would cost more than the factor. False where a pivot is not positive (or not finite):
    H not positive definite to working precision.
    """
    n = H.shape[0]
    for j in range(n):
        s = H[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            s = H[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / d
    return True


@njit("void(float64[:, ::1], float64[::1], float64[::1])", cache=True, nogil=True,
      error_model="numpy")
def _cholesky_solve(L: FloatArray, b: FloatArray, x: FloatArray) -> None:
    """Solve L L^T x = b: forward, then back substitution."""
    n = L.shape[0]
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]


@njit("void(float64[:, ::1], float64[:, ::1], float64[:, ::1])", cache=True, nogil=True,
      error_model="numpy")
def _cholesky_inverse(L: FloatArray, W: FloatArray, Hinv: FloatArray) -> None:
    """Hinv = (L L^T)^-1 = L^-T L^-1 (W: work, L^-1 in its lower triangle)."""
    n = L.shape[0]
    for j in range(n):
        W[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, n):
            s = 0.0
            for k in range(j, i):
                s -= L[i, k] * W[k, j]
            W[i, j] = s / L[i, i]
    for i in range(n):
        for j in range(i + 1):
            s = 0.0
            for k in range(i, n):
                s += W[k, i] * W[k, j]
            Hinv[i, j] = s
            Hinv[j, i] = s


@njit("float64(float64, float64)", cache=True, nogil=True, error_model="numpy")
def _max_nan(a: float, b: float) -> float:
    """np.maximum of two floats (NaN if either is)."""
    if a != a or b != b:
        return math.nan
    return a if a >= b else b


@njit("float64(float64, float64)", cache=True, nogil=True, error_model="numpy")
def _min_nan(a: float, b: float) -> float:
    """np.minimum of two floats (NaN if either is)."""
    if a != a or b != b:
        return math.nan
    return a if a <= b else b


@njit("void(" + ", ".join([_IN2F, _IN3F, _IN2F, _IN2F, _IN1I, "int64", "int64", "int64",
                          "float64[:, ::1]", "float64[::1]", "float64", "float64",
                          _IN2F, _IN1F, "float64[:, :, ::1]"]) + ")",
      cache=True, nogil=True, error_model="numpy")
def _terms_kernel(model: FloatArray, A: FloatArray, An: FloatArray, inward: FloatArray,
                  order: IntArray, f0: int, f1: int, n_left: int, R: FloatArray,
                  t: FloatArray, beta: float, gamma: float, Rs: FloatArray, Ts: FloatArray,
                  J: FloatArray) -> None:
    """Jacobians and residuals of one body's observations at its pose (eq. 20c, 20f).

    Rows ``order[f0:f1]`` of the observations; J[j, r] (j = f0..f1-1, image axis r) gets
    the Jacobian in (dt, dtheta, beta, gamma) of the left-multiplicative update
    x = cay(dtheta) R X + t + dt, and as its ninth entry the residual
    A (p(x) - n) + beta d + gamma d' (px); d' = d turned +90 degrees.
    """
    for j in range(f0, f1):
        i = order[j]
        X0, X1, X2 = model[i, 0], model[i, 1], model[i, 2]
        # R X (left camera frame), then the point in the observing camera
        r0 = R[0, 0] * X0 + R[0, 1] * X1 + R[0, 2] * X2
        r1 = R[1, 0] * X0 + R[1, 1] * X1 + R[1, 2] * X2
        r2 = R[2, 0] * X0 + R[2, 1] * X1 + R[2, 2] * X2
        x, y, z = r0 + t[0], r1 + t[1], r2 + t[2]
        right = i >= n_left
        if right:
            x, y, z = (Rs[0, 0] * x + Rs[0, 1] * y + Rs[0, 2] * z + Ts[0],
                       Rs[1, 0] * x + Rs[1, 1] * y + Rs[1, 2] * z + Ts[1],
                       Rs[2, 0] * x + Rs[2, 1] * y + Rs[2, 2] * z + Ts[2])
        iz = 1.0 / z
        xn, yn = x * iz, y * iz
        d0, d1 = inward[i, 0], inward[i, 1]
        for r in range(2):
            a0, a1 = A[i, r, 0], A[i, r, 1]
            axy = a0 * xn + a1 * yn
            # d u_r / d x_cam = A_r [I, -x_n] / z (the pinhole's Jacobian, then the lens')
            j0, j1, j2 = a0 * iz, a1 * iz, -axy * iz
            if right:  # d x_right / d x_left = Rs
                j0, j1, j2 = (j0 * Rs[0, 0] + j1 * Rs[1, 0] + j2 * Rs[2, 0],
                              j0 * Rs[0, 1] + j1 * Rs[1, 1] + j2 * Rs[2, 1],
                              j0 * Rs[0, 2] + j1 * Rs[1, 2] + j2 * Rs[2, 2])
            Jr = J[j, r]
            Jr[0], Jr[1], Jr[2] = j0, j1, j2
            # d u / d dtheta = -Jx (R X)^ = (R X) x Jx
            Jr[3] = r1 * j2 - r2 * j1
            Jr[4] = r2 * j0 - r0 * j2
            Jr[5] = r0 * j1 - r1 * j0
            dr = d0 if r == 0 else d1
            dpr = -d1 if r == 0 else d0
            Jr[6], Jr[7] = dr, dpr
            Jr[8] = (axy - An[i, r]) + beta * dr + gamma * dpr


@njit("boolean(float64[:, :, ::1], float64[::1], boolean[::1], boolean[::1], float64[::1], "
      "float64[:, ::1], int64, int64, float64)", cache=True, nogil=True, error_model="numpy")
def _judge_kernel(J: FloatArray, step: FloatArray, inlier: BoolArray, new: BoolArray,
                  r2: FloatArray, after: FloatArray, f0: int, f1: int, r2_max: float) -> bool:
    """One body's inlier set judged on its residuals after ``step``, to first order.

    (J: the Jacobian and residuals of the last evaluation.) Beyond the k-sigma circle and
    near the body's worst (within 2x in distance) out; an outlier drags the fit, so its
    neighbours' residuals grow too: they are judged again after the refit without it.
    Writes the residuals after the step (``after``), their squares (``r2``) and the new
    set (``new``); returns whether it differs from ``inlier``.
    """
    worst = 0.0
    for j in range(f0, f1):
        for r in range(2):
            s = J[j, r, 8]
            for a in range(8):
                s += J[j, r, a] * step[a]
            after[j, r] = s
        v = after[j, 0] * after[j, 0] + after[j, 1] * after[j, 1]
        r2[j] = v
        if inlier[j] and (v > worst or v != v):  # (np.maximum's: NaN wins)
            worst = v
    changed = False
    for j in range(f0, f1):
        keep = r2[j] <= r2_max or (inlier[j] and r2[j] < 0.25 * worst)
        new[j] = keep
        changed |= keep != inlier[j]
    return changed

@njit("boolean(float64[:, :, ::1], boolean[::1], int64, int64, float64[::1], float64, "
      "float64, float64[::1], float64[:, ::1], float64[:, ::1], float64[:, ::1], "
      "float64[::1])", cache=True, nogil=True, error_model="numpy")
def _step_kernel(J: FloatArray, inlier: BoolArray, f0: int, f1: int, prior: FloatArray,
                 twist_prior: float, s2: float, x: FloatArray, R: FloatArray, H: FloatArray,
                 L: FloatArray, work: FloatArray) -> bool:
    """One Gauss-Newton step of one body from the terms in ``J`` (eq. 20, 20f).

    The normal equations of the inliers (rows ``f0:f1`` of ``J``) with the diagonal
    ``prior`` and the twist prior's own gradient, solved by :func:`_cholesky`; the step
    updates ``x`` (translation, -, inset, twist) and ``R`` (left-multiplied by its Cayley
    rotation). Writes H and its factor L; ``work[0]`` gets the squared step length in
    standard deviations, step^T H step / s^2 (= -g^T step, as H step = -g), ``work[1:]``
    the step.

    Returns:
        False where H is not positive definite (no step taken).
    """
    M = np.zeros((_NP + 1, _NP + 1))  # [[H, g], [g^T, rss]] less the prior (upper triangle)
    for j in range(f0, f1):
        if not inlier[j]:
            continue
        for r in range(2):
            v = J[j, r]
            for a in range(_NP + 1):
                va = v[a]
                for c in range(a, _NP + 1):
                    M[a, c] += va * v[c]
    ng = np.empty(_NP)  # -g: the step solves H step = -g
    for a in range(_NP):
        for c in range(a):
            H[a, c] = H[c, a] = M[c, a]
        H[a, a] = M[a, a] + prior[a]
        ng[a] = -M[a, _NP]
    # the twist prior's own gradient (it pulls gamma towards 0: without it the prior only
    # damps each step, and a one-marker body's twist drifts along its turn about the
    # marker's normal, step after step)
    ng[7] -= twist_prior * x[7]
    if not _cholesky(H, L):
        return False
    step = np.empty(_NP)
    _cholesky_solve(L, ng, step)
    length = 0.0
    for a in range(_NP):
        length += ng[a] * step[a]
    work[0] = length / s2
    for a in (0, 1, 2, 6, 7):  # translation, inset and twist
        x[a] += step[a]
    C = np.empty((3, 3))
    _cayley_into(step[3], step[4], step[5], C)
    Rn = np.empty((3, 3))
    for a in range(3):
        for c in range(3):
            Rn[a, c] = C[a, 0] * R[0, c] + C[a, 1] * R[1, c] + C[a, 2] * R[2, c]
    R[:, :] = Rn
    work[1:1 + _NP] = step
    return True


_BODY_SIGNATURE = (
    "int64(" + ", ".join([_IN2F, _IN3F, _IN2F, _IN2F, _IN1I, "int64", "int64", "int64",
                          "float64", "float64", "float64", "float64", "int64",
                          _IN2F, _IN1F, "float64[::1]", "float64[:, ::1]",
                          "float64[:, :, ::1]", "float64[:, ::1]", "float64[::1]",
                          "boolean[::1]", "float64[:, ::1]", "float64[:, ::1]"]) + ")")


@njit(_BODY_SIGNATURE, cache=True, nogil=True, error_model="numpy")
def _body_kernel(model: FloatArray, A: FloatArray, An: FloatArray, inward: FloatArray,
                 order: IntArray, f0: int, f1: int, n_left: int, s2: float, r2_max: float,
                 prior_beta: float, twist_prior: float, iterations: int, Rs: FloatArray,
                 Ts: FloatArray, x: FloatArray, R: FloatArray, J: FloatArray,
                 after: FloatArray, r2: FloatArray, inlier: BoolArray, H: FloatArray,
                 L: FloatArray) -> int:
    """Gauss-Newton of one body from (R, x) with its outlier passes (eq. 20, 20c, 20f).

    Fit; reject the observations beyond the k-sigma circle and near the worst; refit,
    until the inlier set is stable (at most 4 passes). Updates R, x (translation, -,
    inset, twist), the inlier set, the squared residuals after the last step (``r2``)
    and the last H with its factor L; J and ``after`` are work rows.

    Returns:
        1 converged, 0 not, -1 H not positive definite (the body left to the robust path).
    """
    new = np.empty(len(inlier), np.bool_)
    work = np.empty(1 + _NP)  # the step's squared length, the step
    prior = np.empty(_NP)
    count = f1 - f0
    converged = False
    # the contraction of the last two steps of the pass before (a refit's rate)
    contraction, has_contraction = 0.0, False
    # A refit's first step from the residuals after the last step to first order and the
    # Jacobian of the evaluation before it (one step of the converged pass behind: a
    # difference of second order in that step, below 1e-6 standard deviations)
    linear = False
    for pass_ in range(4):  # fit; reject the worst observations beyond the circle, refit
        n_in = np.count_nonzero(inlier[f0:f1])
        # a body left with too few observations: kept solvable, reported inconsistent
        prior[:] = 1.0 if (n_in if pass_ else count) < 4 else 0.0
        prior[6] += prior_beta
        prior[7] += twist_prior
        last = before = 0.0  # squared lengths of the last two steps (standard deviations)
        n_steps = 0
        fresh = not linear  # this pass evaluates the terms
        early = False
        for it in range(iterations):
            if it or not linear:
                _terms_kernel(model, A, An, inward, order, f0, f1, n_left, R, x[:3], x[6],
                              x[7], Rs, Ts, J)
                fresh = True
            else:
                J[f0:f1, :, _NP] = after[f0:f1]
            if not _step_kernel(J, inlier, f0, f1, prior, twist_prior, s2, x, R, H, L, work):
                return -1
            # converged: the next step, predicted from the contraction of the last two
            # (L_next ~ L_last^2 / L_before), below 0.01 standard deviations (a refit
            # after rejections, at its first step: the contraction of the pass before,
            # the same problem less a few observations)
            before, last = last, work[0]
            n_steps += 1
            if it or has_contraction:
                rate = last / _max_nan(before, 1e-300) if it else contraction
                converged = _min_nan(last, last * rate) < 1e-4
                if converged:
                    break
                # Two steps from the start are within a few standard deviations of the
                # optimum: outliers are plain there, and a changed inlier set ends this
                # pass now instead of converging first on points about to be rejected
                # (the refit converges on the new set and judges it again, so the
                # stable-set rule is unchanged).
                early = pass_ == 0 and it == 1 and _judge_kernel(
                    J, work[1:], inlier, new, r2, after, f0, f1, r2_max)
                if early:
                    break
        if early:
            converged = False
            inlier[f0:f1] = new[f0:f1]
            continue
        if n_steps > 1:
            contraction = _min_nan(last / _max_nan(before, 1e-300), 1.0)
            has_contraction = True
        # the residuals after the last step, to first order in it
        if not _judge_kernel(J, work[1:], inlier, new, r2, after, f0, f1, r2_max):
            break
        inlier[f0:f1] = new[f0:f1]
        # (once: a refit's refit evaluates the terms again)
        linear = has_contraction and fresh
    return 1 if converged else 0


@njit("void(boolean[::1], float64[::1], int64, int64, float64, float64, float64, boolean, "
      "boolean, float64[:, ::1], float64[:, ::1], float64[:, ::1], float64[::1], int64[::1], "
      "boolean[::1])", cache=True, nogil=True, error_model="numpy")
def _finish_kernel(inlier: BoolArray, r2: FloatArray, f0: int, f1: int, r2_max: float,
                   s2: float, twist_prior: float, has_inset: bool, converged: bool,
                   H: FloatArray, L: FloatArray, cov: FloatArray, stats: FloatArray,
                   counts: IntArray, flags: BoolArray) -> None:
    """One fitted body's covariance, chi-square, RMS, counts and consistency (eq. 20f).

    ``H`` is the last normal matrix, ``L`` its Cholesky factor. Writes cov (6, 6: NaN
    unless consistent or in doubt), stats (chi2, rms_px), counts (n_obs, dof) and flags
    (consistent, doubt: determinacy undecided by the certificate).
    """
    n_in = 0
    rss = 0.0
    stable = True  # every inlier within the k-sigma circle, every rejected one outside
    for j in range(f0, f1):
        n_in += inlier[j]
        rss += r2[j] * inlier[j]
        stable &= inlier[j] == (r2[j] <= r2_max)
    # the pose block of the inverse: beta and gamma marginalized out
    H_inv = np.empty((_NP, _NP))
    _cholesky_inverse(L, np.zeros((_NP, _NP)), H_inv)
    # determined (core.information.determined) certified by the norms: every |eigenvalue|
    # of a symmetric matrix lies in [1 / ||H^-1||_F, ||H||_F], and H is a Gram matrix plus
    # a non-negative prior (its eigenvalues those of a positive semi-definite matrix to
    # within n eps tr(H), n the observation rows): a product of the norms below 1e10 bounds
    # the condition number by 1e10 (the inverse's own error, cond eps ~ 1e-6, far inside
    # the margin to determined's 1e12) and every eigenvalue away from zero by more than
    # n eps tr(H) <= n eps sqrt(8) ||H||_F: determined is True
    h2 = i2 = 0.0
    for a in range(_NP):
        for c in range(_NP):
            h2 += H[a, c] * H[a, c]
            i2 += H_inv[a, c] * H_inv[a, c]
    # at most a quarter of a body's observations rejected (else: the robust path), and a
    # pose (with its inset) that the observations determine
    rest = converged and stable and 4 * n_in >= 3 * (f1 - f0) and n_in >= 4
    flags[0] = rest and h2 * i2 < 1e20
    flags[1] = rest and not flags[0]
    if rest:
        for a in range(6):
            for c in range(6):
                cov[a, c] = H_inv[a, c] * s2
    # degrees of freedom: the pose, the inset, and the twist as far as the data (not its
    # prior) determine it, 1 - P (H^-1)_77 rounded: 1 with two markers or more, 0 with
    # one, where the prior alone fixes twist-or-turn (METHODS.md eq. 20f)
    twist_share = 1.0 - twist_prior * H_inv[7, 7]
    counts[0] = n_in
    counts[1] = 2 * n_in - 6 - has_inset - (has_inset and twist_share > 0.5)
    stats[0] = rss / s2
    stats[1] = math.sqrt(rss / max(n_in, 1))



_FIT_SIGNATURE = (
    "Tuple((float64[:, :, ::1], float64[:, ::1], float64[:, :, ::1], float64[::1], "
    "int64[::1], int64[::1], boolean[::1], float64[::1], boolean[::1], float64[::1], "
    "float64[::1], float64[:, :, ::1], boolean[::1]))("
    + ", ".join([_IN2F, _IN2F, _IN3F, _IN2F, _IN1I, "int64", _IN3F, _IN2F, _IN1F, "float64",
                 "int64", _IN2F, _IN1F]) + ")")


@njit(_FIT_SIGNATURE, cache=True, nogil=True, error_model="numpy")
def _fit_kernel(model: FloatArray, n: FloatArray, A: FloatArray, inward: FloatArray,
                body: IntArray, n_left: int, R0: FloatArray, t0: FloatArray, s2: FloatArray,
                r2_unit: float, iterations: int, Rs: FloatArray, Ts: FloatArray
                ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, IntArray,
                           IntArray, BoolArray, FloatArray, BoolArray, FloatArray,
                           FloatArray, FloatArray, BoolArray]:
    """Eq. 20 with eq. 20c and 20f for every body (:meth:`BatchReprojection.fit`).

    Each body on its own (:func:`_body_kernel`), then its marginalized covariance,
    chi-square, degrees of freedom and consistency. Hand-written loops (numpy's cost per
    call on a frame's few rows, the module docstring).

    Returns:
        R, t, covariance, chi2, n_obs, dof, consistent, rms_px, inliers, inset, twist as
        :class:`BatchPoses` has them, then each body's last normal matrix H (B, 8, 8)
        and ``doubt`` (B,): bodies consistent in every respect but the determinacy, which
        the certificate (:func:`_finish_kernel`) did not decide (their covariance kept;
        :meth:`~BatchReprojection.fit` asks :func:`~calib_ros.core.information.determined`).
    """
    P, B = body.shape[0], R0.shape[0]
    # each body's observations, in their order (a counting sort)
    first = np.zeros(B + 1, np.int64)
    for i in range(P):
        if not 0 <= body[i] < B:  # (the loops below index by it, unchecked)
            raise ValueError("a body index outside 0..B-1")
        first[body[i] + 1] += 1
    for b in range(B):
        first[b + 1] += first[b]
    order = np.empty(P, np.int64)
    fill = first[:B].copy()
    for i in range(P):
        order[fill[body[i]]] = i
        fill[body[i]] += 1
    An = np.empty((P, 2))  # A n, the lens-linearized observation (eq. 20c)
    for i in range(P):
        for r in range(2):
            An[i, r] = A[i, r, 0] * n[i, 0] + A[i, r, 1] * n[i, 1]
    R_out = np.empty((B, 3, 3))
    x_out = np.zeros((B, _NP))  # translation, (unused: the rotation is R), inset, twist
    cov = np.full((B, 6, 6), np.nan)
    stats = np.full((B, 2), np.nan)  # chi2, rms_px
    counts = np.empty((B, 2), np.int64)  # n_obs, dof
    flags = np.zeros((B, 2), np.bool_)  # consistent, doubt
    inliers = np.empty(P, np.bool_)
    H = np.empty((B, _NP, _NP))
    # work arrays, per observation in ``order``
    J = np.empty((P, 2, _NP + 1))  # Jacobian in (dt, dtheta, beta, gamma), residual
    after = np.empty((P, 2))  # residuals after the last step, to first order
    r2 = np.zeros(P)
    inlier = np.ones(P, np.bool_)
    L = np.zeros((_NP, _NP))
    for b in range(B):
        f0, f1 = first[b], first[b + 1]
        has_inset = False
        for j in range(f0, f1):
            has_inset |= inward[order[j], 0] != 0.0 or inward[order[j], 1] != 0.0
        # bodies without inset observations: a prior pins beta and gamma at 0 (1e-3 px);
        # the others' twist has the prior N(0, _TWIST_PRIOR_PX^2) (in units of s^2: H is
        # J^T J), which the data outweigh whenever two markers are seen
        twist_prior = s2[b] / _TWIST_PRIOR_PX**2 if has_inset else 1e6
        R_out[b] = R0[b]
        x_out[b, :3] = t0[b]
        status = _body_kernel(model, A, An, inward, order, f0, f1, n_left, s2[b],
                              r2_unit * s2[b], 0.0 if has_inset else 1e6, twist_prior,
                              iterations, Rs, Ts, x_out[b], R_out[b], J, after, r2, inlier,
                              H[b], L)
        for j in range(f0, f1):
            inliers[order[j]] = inlier[j]
        if status < 0:  # (H not positive definite: left to the robust path)
            x_out[b, 6:] = 0.0
            counts[b, 0], counts[b, 1] = f1 - f0, 2 * (f1 - f0) - 8
            continue
        _finish_kernel(inlier, r2, f0, f1, r2_unit * s2[b], s2[b], twist_prior, has_inset,
                       status == 1, H[b], L, cov[b], stats[b], counts[b], flags[b])
    return (R_out, x_out[:, :3].copy(), cov, stats[:, 0].copy(), counts[:, 0].copy(),
            counts[:, 1].copy(), flags[:, 0].copy(), stats[:, 1].copy(), inliers,
            x_out[:, 6].copy(), x_out[:, 7].copy(), H, flags[:, 1].copy())


__all__ = ["BatchPoses", "BatchReprojection", "cayley_batch", "kabsch_batch"]
