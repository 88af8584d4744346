"""ML poses of many fiducial bodies at once: every body of a frame in one set of array calls.

The same estimate as :class:`calib_ros.tracking.reprojection.StereoReprojection` (METHODS.md
section 7, eq. 20: the pose minimizing the reprojection error of every observed model
point of either camera), for all bodies of a frame together: the observations of every
body are one padded (..., 2, B, Q) array (per camera and body Q columns; each component
one contiguous slab, so that every array operation is one loop over whole rows), the
per-body normal equations one batched matrix product and the 8x8 solves one batched
``np.linalg.solve``.
Each observation is undistorted once and the lens linearized there (eq. 20c), so every
step projects through a pinhole with its analytic Jacobian. Start (the tracker's): the
body's pose of the frame before, extrapolated, or the weighted Kabsch/Horn fit of its
triangulated points (tracking.rigid's step 1, batched over bodies); then Gauss-Newton on
the left-multiplicative update x = cay(dtheta) R X + t + dt (the Cayley map: a rotation
equal to exp(dtheta^) to second order), stopped when the next step is predicted below
0.01 standard deviations. Hand-written rather than scipy.optimize.least_squares: two or
three 8x8 steps per body from a start within a few standard deviations, where
least_squares' set-up per call (one per body and frame) would cost more than the whole
frame's budget.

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

from calib_ros.core.camera import (
    CameraModel,
    _full_coefficients,
    _lens_pixel_kernel,
    _undistort_points_kernel,
)
from calib_ros.core.information import determined
from calib_ros.core.rotation import _FEW_ROWS, HAT, skew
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
_EYE2, _EYE3, _EYE_NP = np.eye(2), np.eye(3), np.eye(_NP)
#: A padding row of :meth:`BatchReprojection.fit`'s block: zero but for the model's z = 1.
_PADDING = np.zeros(13)
_PADDING[10] = 1.0
_PADDING.setflags(write=False)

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


@lru_cache(maxsize=64)
def _layout(body_bytes: bytes, n_left: int, B: int
            ) -> tuple[IntArray, IntArray, int, BoolArray, IntArray]:
    """The padded layout of :meth:`BatchReprojection.fit`, cached per observation pattern.

    A tracker sees the same markers frame after frame: the layout is then built once.

    Args:
        body_bytes: the (P,) int64 body index of each observation, as bytes (the key).
        n_left: observations [0, n_left) are of the left camera, the others of the right.
        B: number of bodies.

    Returns:
        ``(gather, slot, Q, real, counts)``: per place of the (2, B, Q) layout (camera,
        body, column) the observation it holds (P: none, padding), stable order within
        each camera's block; each observation's place in the flattened (B, 2Q) layout
        (body, camera-major column); the block length Q, the (B, 2Q) mask of the places
        that hold an observation and the (B,) observations per body.
    """
    body = np.frombuffer(body_bytes, np.int64)
    P = len(body)
    rows = np.arange(P)
    block = 2 * body + (rows >= n_left)
    n_block = np.bincount(block, minlength=2 * B)
    Q = int(n_block.max())
    order = np.argsort(block, kind="stable")
    first = np.concatenate([[0], np.cumsum(n_block)[:-1]])
    slot = np.empty(P, np.int64)
    slot[order] = block[order] * Q + (rows - first[block[order]])
    flat = np.zeros(2 * B * Q, bool)
    flat[slot] = True
    real: BoolArray = flat.reshape(B, 2 * Q)
    counts = np.bincount(body, minlength=B)
    gather = np.full(2 * B * Q, P, np.int64)
    gather[((slot // Q) % 2) * (B * Q) + (slot // (2 * Q)) * Q + slot % Q] = rows
    for a in (gather, slot, real, counts):
        a.setflags(write=False)
    return gather, slot, Q, real, counts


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
    if len(w) <= _FEW_ROWS:
        few = _cayley_rows(w.tolist())
        if few is not None:
            return np.array(few)
    c = 0.5 * w
    C = (c @ HAT).reshape(-1, 3, 3)
    k = 2.0 / (1.0 + np.add.reduce(c * c, axis=1))
    return _EYE3 + k[:, None, None] * (C + C @ C)


def _cayley_rows(rows: list[list[float]]) -> list[list[list[float]]] | None:
    """:func:`cayley_batch` on Python floats, row by row (None: a row not finite).

    The same map, written out with c^2 = c c^T - |c|^2 I (its values to rounding, 1e-16),
    for the few rows of a frame's bodies, where numpy's per-call cost exceeds the
    arithmetic (as :func:`calib_ros.core.rotation.rotvec_to_matrix` does for few rows).
    """
    out = []
    for wx, wy, wz in rows:
        x, y, z = 0.5 * wx, 0.5 * wy, 0.5 * wz
        s = x * x + y * y + z * z
        if not math.isfinite(s):
            return None
        k = 2.0 / (1.0 + s)
        xy, xz, yz = x * y, x * z, y * z
        out.append([[1.0 + k * (x * x - s), k * (xy - z), k * (xz + y)],
                    [k * (xy + z), 1.0 + k * (y * y - s), k * (yz - x)],
                    [k * (xz - y), k * (yz + x), 1.0 + k * (z * z - s)]])
    return out


@dataclass(frozen=True, slots=True, eq=False)
class _Padded:
    """The observations of :meth:`BatchReprojection.fit`, padded (:func:`_padded`).

    Layout (component, camera, body, column): per component one (2, B, Q) slab, the
    body's observations in each camera in columns [0, n), padding after them.

    Attributes:
        Q: columns per camera and body.
        AT: (2, 2, 2, B, Q) lens Jacobians, transposed: AT[k, r] = A_rk.
        An: (2, 2, B, Q) the products A n with the undistorted observations n.
        model: (B, 3, 2Q) model points (body frames, m; padding z = 1), per body the
            left camera's columns then the right one's (the operand of R X).
        S: (11, 2, 2, B, Q) the work rows of :meth:`BatchReprojection._terms` per image
            axis r: cyclic copies y, z of the translation Jacobian, the Jacobians in (dt,
            dtheta, beta, gamma) and the residuals; the beta and gamma rows (d and d',
            d turned +90 degrees) set here.
        RX: (5, 2, B, Q) work rows of ``_terms``: R X, rows y, z, x, y, z.
    """

    Q: int
    AT: FloatArray
    An: FloatArray
    model: FloatArray
    S: FloatArray
    RX: FloatArray


def _padded(block: FloatArray) -> _Padded:
    """The padded observations of a (13, 2, B, Q) block: n, A^T, (A n), model, inward.

    Args:
        block: (13, 2, B, Q) per component n (2), A transposed (4: a00, a10, a01, a11),
            space for A n (2, filled here), model point (3), inward direction (2).

    Returns:
        :class:`_Padded` (views of ``block`` but for ``model`` and ``S``).
    """
    _, _, B, Q = block.shape
    AT = block[2:6].reshape(2, 2, 2, B, Q)
    An = block[6:8]
    # A n on the padded rows, component-major (not P stacked 2 x 2 products)
    np.multiply(AT[0], block[0], out=An)
    An += AT[1] * block[1]
    inset = block[11:13]
    S = np.empty((_NP + 3, 2, 2, B, Q))
    S[8] = inset
    S[9, 0] = -inset[1]  # d' = d turned +90 degrees: the twist's direction
    S[9, 1] = inset[0]
    model = np.ascontiguousarray(block[8:11].transpose(2, 0, 1, 3)).reshape(B, 3, 2 * Q)
    return _Padded(Q, AT, An, model, S, np.empty((5, 2, B, Q)))


@njit("void(float64[:, ::1], int64, int64, float64[::1], float64[::1], float64[:, ::1], "
      "float64[:, :, ::1])", cache=True, nogil=True)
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
      "float64[:, ::1])", cache=True, nogil=True)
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
      cache=True, nogil=True)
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
        #: The lenses as the kernels take them (:func:`_undistort_kernel`): (2, 4) fx, fy,
        #: cx, cy and (2, 8) distortion coefficients per camera.
        self.lens = np.array([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]] for K in self._K])
        self.distortion = np.array([_full_coefficients(D) for D in self._D])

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
        """
        return _observations_kernel(np.ascontiguousarray(uv, np.float64), int(n_left),
                                    self.lens, self.distortion)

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
        """
        N = len(uv_left)
        n, A = self.observations(np.concatenate([uv_left, uv_right]), N) \
            if undistorted is None else undistorted
        return _epipolar_kernel(np.ascontiguousarray(n, np.float64),
                                np.ascontiguousarray(A, np.float64), N, self._E)

    def _terms(self, pad: _Padded, R: FloatArray, t: FloatArray, beta: FloatArray,
               J: FloatArray) -> None:
        """Jacobians and residuals of every observation at the current poses (eq. 20c).

        Computed in the padded (component, camera, body, column) layout of ``pad``:
        every component one contiguous slab over all bodies and both cameras, so that
        each operation is one loop over whole rows (padding: A zero, so residual and
        Jacobian are exactly zero and weigh nothing); then written to ``J`` in the
        per-body layout of the normal equations.

        Args:
            pad: the fit's padded observations (:class:`_Padded`).
            R: (B, 3, 3) body rotations, x_left = R x_body + t.
            t: (B, 3) body translations (m).
            beta: (B, 2) corner insets and twists (px).
            J: (B, 9, 2, 2Q) out: per column and image axis r, the Jacobians in
                (dt, dtheta, beta, gamma) and, as the ninth column, the residuals
                A (x_n - n) + beta d + gamma d' (px); per body the left camera's
                observations in [0, Q), the right one's in [Q, 2Q). (The residuals
                beside the Jacobian: one product J J^T of its (B, 9, 4Q) view gives the
                normal equations' H and g, and one [step, 1] J the residuals after a
                step, to first order.)
        """
        B, Q, S, RX = len(R), pad.Q, pad.S, pad.RX
        # R X in the left camera frame (per body one product), in the padded layout, its
        # rows in the cyclic order y, z, x, y, z (R X itself from the third)
        RX[2:5] = (R @ pad.model).reshape(B, 3, 2, Q).transpose(1, 2, 0, 3)
        RX[0:2] = RX[3:5]
        xc = RX[2:5] + t.T[:, None, :, None]
        xr = xc[:, 1].reshape(3, B * Q)  # (the right camera's: a view)
        np.add(self._R @ xr, self._T[:, None], out=xr)
        iz = 1.0 / xc[2]
        xy = xc[:2] * iz
        # d u / d x_cam = A [I, -x_n] / z (the pinhole's Jacobian, then the lens' A), in
        # rows 2-4 of S (x, y, z)
        np.multiply(pad.AT, iz, out=S[2:4])
        Axy = pad.AT[0] * xy[0] + pad.AT[1] * xy[1]  # A x_n: (2, 2, B, Q)
        np.multiply(Axy, -iz, out=S[4])
        # d x_right / d x_left = R: column m of the right camera's sum_k J_k R_km (per
        # image axis one product over every body)
        right = S[2:5, :, 1].transpose(1, 0, 2, 3).reshape(2, 3, B * Q)  # (a view)
        right[...] = self._R.T @ right
        # d u / d dtheta = -Jx (R X)^: for each image axis the cross product (R X) x Jx,
        # component m = r_(m+1) j_(m+2) - r_(m+2) j_(m+1) (indices mod 3): all three from
        # slices of the cyclic sequences (S's rows 0-4: y, z, x, y, z)
        S[0:2] = S[3:5]
        RXr = RX[:, None]  # (over both image axes)
        np.subtract(RXr[0:3] * S[1:4], RXr[1:4] * S[0:3], out=S[5:8])
        res = np.subtract(Axy, pad.An, out=S[10])
        res += beta[:, 0, None] * S[8]
        res += beta[:, 1, None] * S[9]
        J.reshape(B, _NP + 1, 2, 2, Q)[...] = S[2:].transpose(3, 0, 1, 2, 4)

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
            a refit after rejections, of the pass before).
        """
        B = len(R0)
        s2 = np.asarray(s2, float).reshape(B)
        # The padded layout (_layout): body b's observations in camera c in columns
        # [c Q, c Q + n) of its (13, 2Q) block, padding after them; the per-body normal
        # equations are then one batched (9, 4Q) @ (4Q, 9) product.
        gather, slot, Q, real0, counts = _layout(
            np.ascontiguousarray(body, np.int64).tobytes(), n_left, B)
        n_obs, A = self.observations(uv, n_left) if undistorted is None else undistorted
        # one padded (13, 2, B, Q) block (_Padded): n (2), A transposed (4: a00, a10, a01,
        # a11), A n (2), model (3), inward (2); padding (the last row) all zero (A = 0:
        # residuals and Jacobians exactly zero) but for a model point in front of the
        # camera (z = 1); gathered in the padded order (np.take), then component-major
        P = len(uv)
        rows = np.empty((P + 1, 13))
        rows[:P, 0:2] = n_obs
        rows[:P, 2:6] = A.transpose(0, 2, 1).reshape(-1, 4)
        rows[:P, 8:11] = model
        rows[:P, 11:13] = inward
        rows[P] = _PADDING
        block = np.ascontiguousarray(np.take(rows, gather, axis=0).T).reshape(13, 2, B, Q)
        pad = _padded(block)
        J = np.empty((B, _NP + 1, 2, 2 * Q))  # Jacobian columns (8), residual (1)
        has_inset = np.logical_or.reduce(pad.S[8], axis=(0, 1, 3))  # (S[8]: the inward d)
        real = real0
        # bodies without inset observations: a prior pins beta and gamma at 0 (1e-3 px);
        # the others' twist has the prior N(0, _TWIST_PRIOR_PX^2) (in units of s^2: H is
        # J^T J), which the data outweigh whenever two markers are seen
        prior = np.zeros((B, _NP, _NP))
        prior[:, 6, 6] = np.where(has_inset, 0.0, 1e6)
        twist_prior = np.where(has_inset, s2 / _TWIST_PRIOR_PX**2, 1e6)
        prior[:, 7, 7] = twist_prior
        R = np.array(R0, float)
        # translation, (unused: the rotation is R), inset and twist: one update adds the
        # whole step; t and beta are views of it
        x = np.zeros((B, _NP))
        x[:, :3] = t0
        t, beta = x[:, :3], x[:, 6:8]
        inlier = real.copy()
        r2_max = r2_unit * s2[:, None]
        converged = np.zeros(B, bool)

        def judged(step: FloatArray) -> tuple[FloatArray, BoolArray, FloatArray]:
            """Residuals after ``step`` to first order: squared, the inlier set, themselves.

            (Of the terms in ``J``: the Jacobian and residuals of the last evaluation.)

            Beyond the circle and near the body's worst (within 2x in distance) out; an
            outlier drags the fit, so its neighbours' residuals grow too: they are judged
            again after the refit without it.
            """
            step1[:, :_NP] = step
            # (one matrix-vector product per body, not one per row)
            res = (step1[:, None, :] @ J2).reshape(B, 2, 2 * Q)
            r2 = res[:, 0] * res[:, 0] + res[:, 1] * res[:, 1]
            # (the ufuncs' own reductions: np.max's and ndarray.sum's wrappers cost more on
            # these few rows than the arithmetic)
            worst = np.maximum.reduce(np.where(inlier, r2, 0.0), axis=1, keepdims=True)
            return r2, real & ((r2 <= r2_max) | (inlier & (r2 < 0.25 * worst))), res

        contraction: FloatArray | None = None  # of the last two steps of the pass before
        # A refit's first step from the residuals after the last step to first order and
        # the Jacobian of the evaluation before it (one step of the converged pass behind:
        # a difference of second order in that step, below 1e-6 standard deviations)
        linear: FloatArray | None = None
        J2 = J.reshape(B, _NP + 1, 4 * Q)
        step1 = np.ones((B, _NP + 1))  # [step, 1]: J's columns times it, the residual after it
        for pass_ in range(4):  # fit; reject the worst observations beyond the circle, refit
            early: BoolArray | None = None
            # outliers weigh nothing (padding rows are zero already): a weight per
            # observation, the same for both image axes
            w = None if pass_ == 0 else inlier[:, None, None, :]
            # a body left with too few observations: kept solvable, reported inconsistent
            few = np.add.reduce(inlier, axis=1) < 4 if pass_ else counts < 4
            prior_p = prior + few[:, None, None] * _EYE_NP if few.any() else prior
            lengths: list[FloatArray] = []
            fresh = linear is None  # this pass evaluates the terms
            for it in range(iterations):
                if it or linear is None:
                    self._terms(pad, R, t, beta, J)
                    fresh = True
                else:
                    J[:, _NP] = linear
                M = (J2 if w is None else (J * w).reshape(J2.shape)) @ J2.transpose(0, 2, 1)
                # (M: [[H, g], [g^T, rss]] less the prior)
                H = M[:, :_NP, :_NP] + prior_p
                # -g: the step solves H step = -g (negation is exact: the same bits as
                # the negated solution)
                ng = np.negative(M[:, :_NP, _NP])
                # the twist prior's own gradient (it pulls gamma towards 0: without it
                # the prior only damps each step, and a one-marker body's twist drifts
                # along its turn about the marker's normal, step after step)
                ng[:, 7] -= twist_prior * beta[:, 1]
                try:
                    step = np.linalg.solve(H, ng[:, :, None])[:, :, 0]
                except np.linalg.LinAlgError:
                    return _inconsistent(R, t.copy(), counts, np.take(inlier, slot))
                x += step  # (t and beta)
                R = cayley_batch(step[:, 3:6]) @ R
                # squared step length in standard deviations: step^T H step / s^2 (= -g^T
                # step, as H step = -g); converged: the next step, predicted from the
                # contraction of the last two (L_next ~ L_last^2 / L_before), below 0.01
                # standard deviations
                lengths.append(np.add.reduce(ng * step, axis=1) / s2)
                if it or contraction is not None:
                    # (a refit after rejections: the contraction of the pass before, the
                    # same problem less a few observations)
                    rate = lengths[-1] / np.maximum(lengths[-2], 1e-300) if it or \
                        contraction is None else contraction
                    converged = np.minimum(lengths[-1], lengths[-1] * rate) < 1e-4
                    if converged.all():
                        break
                    if pass_ == 0 and it == 1:
                        # Two steps from the start are within a few standard deviations
                        # of the optimum: outliers are plain there, and a changed inlier
                        # set ends this pass now instead of converging first on points
                        # about to be rejected (the refit converges on the new set and
                        # judges it again, so the stable-set rule below is unchanged).
                        _, new, _ = judged(step)
                        if (new != inlier).any():
                            early = new
                            break
            if early is not None:
                converged[:] = False
                inlier = early
                continue
            if len(lengths) > 1:
                contraction = np.minimum(lengths[-1] / np.maximum(lengths[-2], 1e-300), 1.0)
            # the residuals after the last step, to first order in it
            r2, new, res_after = judged(step)
            if not (new != inlier).any():
                break
            inlier = new
            # (once: a refit's refit evaluates the terms again)
            linear = res_after if contraction is not None and fresh else None
        n_in = np.add.reduce(inlier, axis=1)  # (np.count_nonzero's count, without its wrapper)
        # (the ufuncs' and arrays' own reductions: cheaper than np.sum's, np.any's wrappers)
        rss = np.add.reduce(r2 * inlier, axis=1)
        stable = ~(real & (inlier != (r2 <= r2_max))).any(axis=1)
        # the pose block of the inverse: beta and gamma marginalized out (every body's H
        # was solved above, so each is invertible; one inverse of the stack, the others
        # then NaN)
        H_inv = np.linalg.inv(H)
        # at most a quarter of a body's observations rejected (else: the robust path), and
        # a pose (with its inset) that the observations determine
        ok = converged & stable & (4 * n_in >= 3 * counts) & (n_in >= 4) & \
            _gram_determined(H, H_inv)
        cov = H_inv[:, :6, :6] * s2[:, None, None]
        if not ok.all():
            cov[~ok] = np.nan
        # degrees of freedom: the pose, the inset, and the twist as far as the data (not
        # its prior) determine it, 1 - P (H^-1)_77 rounded: 1 with two markers or more, 0
        # with one, where the prior alone fixes twist-or-turn (METHODS.md eq. 20f)
        twist_share = 1.0 - twist_prior * H_inv[:, 7, 7]
        dof = 2 * n_in - 6 - has_inset - (has_inset & (twist_share > 0.5))
        return BatchPoses(R, t.copy(), cov, rss / s2, n_in, dof, ok,
                          np.sqrt(rss / np.maximum(n_in, 1)),
                          np.take(inlier, slot), beta[:, 0], beta[:, 1])


def _gram_determined(H: FloatArray, H_inv: FloatArray) -> BoolArray:
    """:func:`calib_ros.core.information.determined` of normal matrices, mostly without eigenvalues.

    ``H`` is a computed J^T J plus a non-negative diagonal prior (a Gram matrix: its
    eigenvalues are those of a positive semi-definite matrix to within gamma_n tr(H),
    gamma_n = n eps ~ 1e-14 for n = 4Q observation rows), ``H_inv`` its computed
    inverse. For a symmetric matrix every |eigenvalue| lies in [1 / ||H^-1||_F, ||H||_F],
    so ||H||_F ||H^-1||_F < 1e10 bounds the condition number by 1e10 (the inverse's own
    error, cond eps ~ 1e-6, is then far inside the margin to determined's 1e12) and every
    eigenvalue away from zero by more than gamma_n tr(H) <= gamma_n sqrt(n) ||H||_F: none
    is negative, and determined's answer is True. The matrices without that certificate
    (or not finite: their norms are not finite) get determined's own test. The same
    answers, without an eigendecomposition of the stack on every frame.

    Args:
        H: (B, n, n) normal matrices of the fit.
        H_inv: (B, n, n) their inverses (``np.linalg.inv``).

    Returns:
        (B,) determined(H).
    """
    # (einsum: the Frobenius norms squared, one call each)
    sure: BoolArray = np.einsum("bij,bij->b", H, H) * np.einsum("bij,bij->b", H_inv, H_inv) \
        < 1e20
    if sure.all():
        return sure
    return determined(H)


def _inconsistent(R: FloatArray, t: FloatArray, counts: IntArray,
                  inlier: BoolArray) -> BatchPoses:
    """Every body left to the robust path (a singular system somewhere in the batch)."""
    B = len(counts)
    return BatchPoses(R, t, np.full((B, 6, 6), np.nan), np.full(B, np.nan), counts,
                      2 * counts - 8, np.zeros(B, bool), np.full(B, np.nan), inlier,
                      np.zeros(B), np.zeros(B))


__all__ = ["BatchPoses", "BatchReprojection", "cayley_batch", "kabsch_batch"]
