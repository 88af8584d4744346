"""Pinhole camera with lens distortion (METHODS.md section 1, eq. 1).

Conventions (REP 103 optical frame, OpenCV pixel grid): x right, y down, z
forward; pixel (0, 0) is the centre of the top-left pixel; ``image_size`` is
``(width, height)``.  Distortion acts on normalized coordinates
``(x, y) = (X/Z, Y/Z)`` in OpenCV/ROS order: ``plumb_bob`` = (k1, k2, p1, p2, k3),
``rational_polynomial`` = (k1, k2, p1, p2, k3, k4, k5, k6).  ``equidistant``
(REP 104's name for the Kannala-Brandt / ``cv2.fisheye`` model, METHODS.md eq. 1f)
= (k1, k2, k3, k4) acts on the angle theta = atan2(r, Z) of the ray to the optical
axis, so it also projects rays at and beyond 90 degrees (Z <= 0) of a fisheye lens.

The projection is written here in numpy (not ``cv2.projectPoints``) because the
model carries a skew term that OpenCV ignores, and because the bundle adjustment
and the renderer need it vectorized over many views; the inverse (undistortion)
is a vectorized Newton iteration for the same reason.

For the tracker's per-frame kernels (numba, a frame's few points) the pinhole lens
without skew is also written as compiled scalar code, in
:mod:`calib_ros.core.pinhole_kernels` (a module of its own: calibration imports no numba).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from calib_ros.core.errors import InputError

FloatArray = NDArray[np.float64]

DISTORTION_SIZES: dict[str, int] = {"plumb_bob": 5, "rational_polynomial": 8, "equidistant": 4}

#: REP 104 name of the fisheye (Kannala-Brandt, ``cv2.fisheye``) model.
EQUIDISTANT = "equidistant"

INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "skew")
DISTORTION_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
FISHEYE_NAMES = ("k1", "k2", "k3", "k4")


@dataclass(frozen=True, slots=True)
class ParameterMask:
    """Which intrinsic parameters are held fixed during refinement.

    Attributes:
        fix_skew: keep skew at its initial value (0 by default; cameras have none).
        equal_focal: estimate one focal length (fx = fy).
        fix_principal_point: keep cx, cy.
        fix_distortion: names of distortion coefficients kept at their initial
            value (``k3`` by default: with k1, k2 it is rarely observable).
    """

    fix_skew: bool = True
    equal_focal: bool = False
    fix_principal_point: bool = False
    fix_distortion: tuple[str, ...] = ("k3",)

    def free_indices(self, n_dist: int, names: tuple[str, ...] = DISTORTION_NAMES) -> list[int]:
        """Indices into [fx, fy, cx, cy, skew, D...] that are estimated.

        Args:
            n_dist: number of distortion coefficients of the model.
            names: the model's coefficient names (:func:`distortion_names`).
        """
        unknown = set(self.fix_distortion) - set(DISTORTION_NAMES)
        if unknown:
            raise InputError(f"unknown distortion coefficient(s) {sorted(unknown)}; "
                             f"use names from {DISTORTION_NAMES}")
        free = [0]
        if not self.equal_focal:
            free.append(1)
        if not self.fix_principal_point:
            free += [2, 3]
        if not self.fix_skew:
            free.append(4)
        free += [5 + i for i, name in enumerate(names[:n_dist])
                 if name not in self.fix_distortion]
        return free


def distortion_size(model: str) -> int:
    """Return the number of coefficients of a distortion model.

    Args:
        model: ``plumb_bob``, ``rational_polynomial`` or ``equidistant``.

    Returns:
        The length of ``D`` for that model.

    Raises:
        InputError: for an unknown model name.
    """
    try:
        return DISTORTION_SIZES[model]
    except KeyError:
        raise InputError(
            f"unknown distortion model {model!r}; use one of {sorted(DISTORTION_SIZES)}"
        ) from None


def distortion_names(model: str) -> tuple[str, ...]:
    """Return the names of a model's distortion coefficients, in the order of ``D``.

    Args:
        model: ``plumb_bob``, ``rational_polynomial`` or ``equidistant``.

    Returns:
        One name per coefficient (k1, k2, p1, ... or the fisheye's k1..k4).

    Raises:
        InputError: for an unknown model name.
    """
    n = distortion_size(model)
    return FISHEYE_NAMES if model == EQUIDISTANT else DISTORTION_NAMES[:n]


def _full_coefficients(D: FloatArray) -> FloatArray:
    """Pad a distortion vector to the 8 rational_polynomial coefficients.

    Args:
        D: plumb_bob or rational_polynomial coefficients (at most 8 are used).
    """
    out = np.zeros(8)
    out[: min(len(D), 8)] = D[:8]
    return out


def distort(xy: FloatArray, D: FloatArray) -> FloatArray:
    """Apply lens distortion to normalized coordinates.

    Args:
        xy: (N, 2) undistorted normalized coordinates (X/Z, Y/Z).
        D: distortion coefficients (k1, k2, p1, p2, k3[, k4, k5, k6]).

    Returns:
        (N, 2) distorted normalized coordinates.
    """
    k1, k2, p1, p2, k3, k4, k5, k6 = _full_coefficients(np.asarray(D, float))
    x = xy[..., 0]
    y = xy[..., 1]
    r2 = x * x + y * y
    r4 = r2 * r2
    r6 = r4 * r2
    radial = (1.0 + k1 * r2 + k2 * r4 + k3 * r6) / (1.0 + k4 * r2 + k5 * r4 + k6 * r6)
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


def _distort_jacobian(xy: FloatArray, D: FloatArray) -> FloatArray:
    """Return the Jacobian of :func:`distort` with respect to (x, y).

    Args:
        xy: (N, 2) undistorted normalized coordinates.
        D: plumb_bob or rational_polynomial coefficients.

    Returns:
        (N, 2, 2) Jacobians.
    """
    k1, k2, p1, p2, k3, k4, k5, k6 = _full_coefficients(np.asarray(D, float))
    x = xy[..., 0]
    y = xy[..., 1]
    r2 = x * x + y * y
    r4 = r2 * r2
    r6 = r4 * r2
    num = 1.0 + k1 * r2 + k2 * r4 + k3 * r6
    den = 1.0 + k4 * r2 + k5 * r4 + k6 * r6
    dnum = k1 + 2.0 * k2 * r2 + 3.0 * k3 * r4  # d num / d r2
    dden = k4 + 2.0 * k5 * r2 + 3.0 * k6 * r4
    radial = num / den
    dradial = (dnum * den - num * dden) / (den * den)  # d radial / d r2
    J = np.empty((*x.shape, 2, 2))
    J[..., 0, 0] = radial + x * dradial * 2 * x + 2 * p1 * y + p2 * 6 * x
    J[..., 0, 1] = x * dradial * 2 * y + 2 * p1 * x + p2 * 2 * y
    J[..., 1, 0] = y * dradial * 2 * x + p1 * 2 * x + 2 * p2 * y
    J[..., 1, 1] = radial + y * dradial * 2 * y + p1 * 6 * y + 2 * p2 * x
    return J


def undistort_normalized(xy_d: FloatArray, D: FloatArray, *, iterations: int = 20) -> FloatArray:
    """Invert :func:`distort` by Newton's method (vectorized).

    Args:
        xy_d: (N, 2) distorted normalized coordinates.
        D: distortion coefficients.
        iterations: maximum Newton steps (converges in 3 to 6 on real lenses).

    Returns:
        (N, 2) undistorted normalized coordinates; NaN where the lens model is
        not invertible (outside the valid field of a strong distortion).
    """
    xy_d = np.asarray(xy_d, float)
    if not np.any(D):
        return xy_d.copy()
    xy = xy_d.copy()
    for _ in range(iterations):
        r = distort(xy, D) - xy_d
        J = _distort_jacobian(xy, D)
        det = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            dx = (J[..., 1, 1] * r[..., 0] - J[..., 0, 1] * r[..., 1]) / det
            dy = (-J[..., 1, 0] * r[..., 0] + J[..., 0, 0] * r[..., 1]) / det
        xy[..., 0] -= dx
        xy[..., 1] -= dy
        if np.nanmax(np.abs(r), initial=0.0) < 1e-14:
            break
    bad = ~np.isfinite(xy).all(axis=-1) | (np.abs(distort(xy, D) - xy_d).max(axis=-1) > 1e-9)
    xy[bad] = np.nan
    return xy


def _fisheye_poly(theta: FloatArray, D: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Return theta_d(theta) of METHODS.md eq. 1f and its derivative d theta_d / d theta.

    Args:
        theta: angles to the optical axis, rad.
        D: the equidistant coefficients k1..k4.
    """
    k1, k2, k3, k4 = (float(v) for v in np.asarray(D, float)[:4])
    t2 = theta * theta
    theta_d = theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
    slope = 1.0 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
    return theta_d, slope


def fisheye_max_theta(D: FloatArray) -> float:
    """Largest off-axis angle (rad) where the equidistant model is valid (eq. 1f).

    theta_d(theta) must increase for the lens to be invertible: the range ends at the
    first positive root of d theta_d / d theta (a polynomial in theta^2), and at pi.

    Args:
        D: (4,) coefficients k1..k4.

    Returns:
        theta_max in (0, pi] (rad).
    """
    k1, k2, k3, k4 = (float(v) for v in np.asarray(D, float)[:4])
    return _max_theta(k1, k2, k3, k4)


@lru_cache(maxsize=256)
def _max_theta(k1: float, k2: float, k3: float, k4: float) -> float:
    """:func:`fisheye_max_theta` of the coefficients (cached: every projection asks)."""
    coeffs = np.array([9 * k4, 7 * k3, 5 * k2, 3 * k1, 1.0])  # in u = theta^2, highest first
    nz = np.flatnonzero(np.abs(coeffs) > 0)
    roots = np.roots(coeffs[nz[0]:]) if nz[0] < 4 else np.array([])
    u = [r.real for r in roots if abs(r.imag) < 1e-12 * max(1.0, abs(r)) and r.real > 0]
    return float(min([np.pi, *np.sqrt(u)]))


def fisheye_distort(points_cam: FloatArray, D: FloatArray) -> FloatArray:
    """Distorted normalized coordinates of camera-frame points, equidistant model (eq. 1f).

    x_d = theta_d (X, Y) / r with r = sqrt(X^2 + Y^2), theta = atan2(r, Z): defined for
    every direction but the optical axis' back (theta = pi), including Z <= 0.

    Args:
        points_cam: (N, 3) points in the camera frame (m, any Z).
        D: (4,) coefficients k1..k4.

    Returns:
        (N, 2) distorted normalized coordinates (pixels = K [x_d, 1]); NaN beyond
        :func:`fisheye_max_theta` and at the origin.
    """
    return _fisheye_jacobians(points_cam, D, jacobians=False)[0]


def _fisheye_jacobians(points_cam: FloatArray, D: FloatArray, *, jacobians: bool = True
                       ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Return x_d of METHODS.md eq. 1f and its Jacobians by the point and by k1..k4.

    Hand-written chain rule (OpenCV's fisheye Jacobians exclude skew-free ray angles
    beyond 90 degrees). With g = theta_d / r, x_d = g (X, Y) and
    d g / d(X, Y) = (X, Y) h, h = theta_d' Z / (r^2 rho^2) - theta_d / r^3,
    d g / d Z = -theta_d' / rho^2 (rho^2 = r^2 + Z^2); near the axis (r < 1e-6 rho)
    the series g = 1/Z + (k1 - 1/3) r^2 / Z^3 gives h = 2 (k1 - 1/3) / Z^3.

    Args:
        points_cam: (N, 3) points in the camera frame (any direction).
        D: the equidistant coefficients k1..k4.
        jacobians: compute the two Jacobians (else they are empty arrays).

    Returns:
        x_d (N, 2), d x_d / d X (N, 2, 3) and d x_d / d (k1..k4) (N, 2, 4).
    """
    P = np.asarray(points_cam, float).reshape(-1, 3)
    D = np.asarray(D, float)
    X, Y, Z = P[:, 0], P[:, 1], P[:, 2]
    r2 = X * X + Y * Y
    r = np.sqrt(r2)
    rho2 = r2 + Z * Z
    theta = np.arctan2(r, Z)
    theta_d, slope = _fisheye_poly(theta, D)
    near = r < 1e-6 * np.sqrt(rho2)
    with np.errstate(divide="ignore", invalid="ignore"):
        g = np.where(near, 1.0 / Z, theta_d / np.where(near, 1.0, r))
    bad = (theta > fisheye_max_theta(D)) | ~(rho2 > 0) | (near & ~(Z > 0))
    g = np.where(bad, np.nan, g)
    xd = np.stack([g * X, g * Y], axis=-1)
    if not jacobians:
        return xd, np.empty((0, 2, 3)), np.empty((0, 2, 4))
    with np.errstate(divide="ignore", invalid="ignore"):
        rs = np.where(near, 1.0, r)
        h = np.where(near, 2.0 * (float(D[0]) - 1.0 / 3.0) / Z**3,
                     slope * Z / (rs * rs * rho2) - theta_d / rs**3)
        gz = -slope / rho2
    J = np.empty((len(P), 2, 3))
    J[:, 0, 0] = g + X * X * h
    J[:, 0, 1] = X * Y * h
    J[:, 1, 0] = X * Y * h
    J[:, 1, 1] = g + Y * Y * h
    J[:, 0, 2] = X * gz
    J[:, 1, 2] = Y * gz
    # d theta_d / d k_i = theta^(2i+1); d x_d / d k_i = (X, Y) / r theta^(2i+1)
    # near the axis (X, Y) / r theta = (X, Y) / Z to first order
    with np.errstate(divide="ignore", invalid="ignore"):
        unit = np.where(near[:, None], P[:, :2] / Z[:, None], P[:, :2] * (theta / rs)[:, None])
    t2 = theta * theta
    powers = np.stack([t2, t2**2, t2**3, t2**4], axis=-1)  # (N, 4)
    dD = unit[:, :, None] * powers[:, None, :]
    J[bad] = np.nan
    dD[bad] = np.nan
    return xd, J, dD


def fisheye_unproject(xy_d: FloatArray, D: FloatArray, *, iterations: int = 30) -> FloatArray:
    """Unit rays of distorted normalized coordinates, equidistant model (inverse of eq. 1f).

    Solves theta_d(theta) = |x_d| for theta in [0, theta_max] by Newton's method kept
    inside a shrinking bracket (bisection when a step leaves it; theta_d is increasing
    there, so the root is unique); the ray is (sin theta x_d / |x_d|, cos theta), so rays
    beyond 90 degrees (Z < 0) come out as well.

    Args:
        xy_d: (N, 2) distorted normalized coordinates.
        D: (4,) coefficients k1..k4.
        iterations: maximum Newton steps.

    Returns:
        (N, 3) unit rays in the camera frame; NaN where |x_d| exceeds theta_d(theta_max)
        (outside the model's range).
    """
    xy_d = np.asarray(xy_d, float).reshape(-1, 2)
    D = np.asarray(D, float)
    rd = np.hypot(xy_d[:, 0], xy_d[:, 1])
    t_max = fisheye_max_theta(D)
    rd_max = float(_fisheye_poly(np.array(t_max), D)[0])
    inside = rd <= rd_max
    if not np.any(D):  # the ideal equidistant lens: theta = |x_d|
        theta = np.where(inside, rd, np.nan)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(rd > 0, np.sin(theta) / np.where(rd > 0, rd, 1.0), 1.0)
        rays = np.column_stack([xy_d * s[:, None], np.cos(theta)])
        rays[~inside] = np.nan
        return rays
    lo = np.zeros_like(rd)
    hi = np.full_like(rd, t_max)
    theta = np.clip(rd, 0.0, t_max)
    for _ in range(iterations):
        f, slope = _fisheye_poly(theta, D)
        err = f - rd
        lo = np.where(err < 0, theta, lo)
        hi = np.where(err > 0, theta, hi)
        with np.errstate(divide="ignore", invalid="ignore"):
            step = theta - err / slope
        ok = (step >= lo) & (step <= hi) & np.isfinite(step)
        theta = np.where(ok, step, 0.5 * (lo + hi))
        if np.nanmax(np.abs(err[inside]), initial=0.0) < 1e-15:
            break
    f, _ = _fisheye_poly(theta, D)
    inside &= np.abs(f - rd) < 1e-10
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(rd > 0, np.sin(theta) / np.where(rd > 0, rd, 1.0), 1.0)
    rays = np.column_stack([xy_d * s[:, None], np.cos(theta)])
    rays[~inside] = np.nan
    return rays


@dataclass(frozen=True, slots=True, eq=False)
class CameraModel:
    """Intrinsics of one camera.

    Attributes:
        image_size: (width, height) in pixels.
        K: (3, 3) camera matrix [[fx, skew, cx], [0, fy, cy], [0, 0, 1]] (px).
        D: distortion coefficients, length given by ``distortion_model``.
        distortion_model: ``plumb_bob``, ``rational_polynomial`` or ``equidistant``.
    """

    image_size: tuple[int, int]
    K: FloatArray
    D: FloatArray = field(default_factory=lambda: np.zeros(5))
    distortion_model: str = "plumb_bob"

    def __post_init__(self) -> None:
        K = np.array(self.K, dtype=float).reshape(3, 3)
        D = np.array(self.D, dtype=float).ravel()
        n = distortion_size(self.distortion_model)
        if len(D) > n:
            raise InputError(
                f"{len(D)} distortion coefficients given for {self.distortion_model!r}, "
                f"which has {n}"
            )
        D = np.concatenate([D, np.zeros(n - len(D))])
        if not (np.isfinite(K).all() and np.isfinite(D).all()):
            raise InputError("camera matrix or distortion contains NaN or Inf")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1 or K[1, 0] or K[2, 0] or K[2, 1]:
            raise InputError(
                f"camera matrix must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, "
                f"got {K.tolist()}"
            )
        w, h = (int(v) for v in self.image_size)
        if w <= 0 or h <= 0:
            raise InputError(f"image size must be positive, got {self.image_size}")
        K.setflags(write=False)
        D.setflags(write=False)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "D", D)
        object.__setattr__(self, "image_size", (w, h))

    @property
    def fx(self) -> float:
        """Horizontal focal length, pixels (``K[0, 0]``)."""
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        """Vertical focal length, pixels (``K[1, 1]``)."""
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        """Principal point x, pixels (``K[0, 2]``)."""
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        """Principal point y, pixels (``K[1, 2]``)."""
        return float(self.K[1, 2])

    @property
    def skew(self) -> float:
        """Skew, pixels (``K[0, 1]``; 0 for the usual sensor)."""
        return float(self.K[0, 1])

    def normalized_to_pixels(self, xy_d: FloatArray) -> FloatArray:
        """Map distorted normalized coordinates to pixels (applies K).

        Args:
            xy_d: (..., 2) distorted normalized coordinates.

        Returns:
            (..., 2) pixels.
        """
        K = self.K
        u = K[0, 0] * xy_d[..., 0] + K[0, 1] * xy_d[..., 1] + K[0, 2]
        v = K[1, 1] * xy_d[..., 1] + K[1, 2]
        return np.stack([u, v], axis=-1)

    def pixels_to_normalized(self, uv: FloatArray) -> FloatArray:
        """Map pixels to distorted normalized coordinates (applies K^-1).

        Args:
            uv: (..., 2) pixels.

        Returns:
            (..., 2) distorted normalized coordinates.
        """
        K = self.K
        y = (uv[..., 1] - K[1, 2]) / K[1, 1]
        x = (uv[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
        return np.stack([x, y], axis=-1)

    @property
    def is_fisheye(self) -> bool:
        """True for the ``equidistant`` (fisheye) model, whose rays may have Z <= 0."""
        return self.distortion_model == EQUIDISTANT

    @property
    def max_theta_rad(self) -> float:
        """Largest angle to the optical axis the model images, radians.

        pi/2 for the pinhole models, :func:`fisheye_max_theta` for ``equidistant``.
        """
        return fisheye_max_theta(self.D) if self.is_fisheye else 0.5 * np.pi

    def project(self, points_cam: FloatArray) -> FloatArray:
        """Project points given in this camera's optical frame (eq. 1, eq. 1f).

        Args:
            points_cam: (N, 3) points in metres, camera frame; Z > 0 for the pinhole
                models, any direction up to :attr:`max_theta_rad` for ``equidistant``.

        Returns:
            (N, 2) pixel coordinates; NaN for points the model does not image (at or
            behind the camera plane for a pinhole, beyond theta_max for a fisheye).
        """
        P = np.asarray(points_cam, float)
        if self.is_fisheye:
            shape = P.shape[:-1]
            xd = fisheye_distort(P.reshape(-1, 3), self.D)
            return self.normalized_to_pixels(xd).reshape(*shape, 2)
        z = P[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = P[..., :2] / np.where(z > 0, z, np.nan)[..., None]
        return self.normalized_to_pixels(distort(xy, self.D))

    def project_jacobian(self, points_cam: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Pixels of camera-frame points and their Jacobian d (u, v) / d (X, Y, Z).

        Eq. 1 / eq. 1f through the chain rule of the model's distortion (``_distort_jacobian``,
        ``_fisheye_jacobians``) and K (skew included).

        Args:
            points_cam: (N, 3) points in metres, camera frame (as :meth:`project`).

        Returns:
            ((N, 2) pixels, (N, 2, 3) Jacobians in px / m); NaN where :meth:`project` is.
        """
        P = np.asarray(points_cam, float).reshape(-1, 3)
        if self.is_fisheye:
            xd, J, _ = _fisheye_jacobians(P, self.D)
        else:
            z = P[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                iz = 1.0 / np.where(z > 0, z, np.nan)
            xy = P[:, :2] * iz[:, None]
            dxy = np.zeros((len(P), 2, 3))
            dxy[:, 0, 0] = dxy[:, 1, 1] = iz
            dxy[:, :, 2] = -xy * iz[:, None]
            xd = distort(xy, self.D)
            J = _distort_jacobian(xy, self.D) @ dxy
        return self.normalized_to_pixels(xd), self.K[:2, :2] @ J

    def project_world(self, R_cam_world: FloatArray, t_cam_world: FloatArray,
                      points_world: FloatArray) -> FloatArray:
        """Project world points seen by a camera at pose (R, t): x_cam = R x_world + t.

        Args:
            R_cam_world: (3, 3) rotation of the world in the camera frame.
            t_cam_world: (3,) translation, metres.
            points_world: (N, 3) points in the world frame, metres.

        Returns:
            (N, 2) pixels; NaN where :meth:`project` gives NaN.
        """
        P = np.asarray(points_world, float) @ np.asarray(R_cam_world).T + np.asarray(t_cam_world)
        return self.project(P)

    def undistort_points(self, uv: FloatArray) -> FloatArray:
        """Map pixels to undistorted normalized coordinates (rays z = 1).

        Args:
            uv: (N, 2) pixels.

        Returns:
            (N, 2) undistorted normalized coordinates; NaN where the lens model is not
            invertible and, for a fisheye, for rays at or beyond 90 degrees (they have
            no z = 1 point: use :meth:`unproject`).
        """
        uv = np.asarray(uv, float)
        if self.is_fisheye:
            rays = self.unproject(uv)
            with np.errstate(divide="ignore", invalid="ignore"):
                z = np.where(rays[..., 2] > 1e-12, rays[..., 2], np.nan)
                return rays[..., :2] / z[..., None]
        return undistort_normalized(self.pixels_to_normalized(uv), self.D)

    def unproject(self, uv: FloatArray) -> FloatArray:
        """Map pixels to unit rays in the camera frame (inverse of :meth:`project`).

        The one back-projection for every model: for a fisheye it returns rays beyond
        90 degrees (Z < 0) too.

        Args:
            uv: (N, 2) pixels.

        Returns:
            (N, 3) unit rays; NaN where the model is not invertible.
        """
        uv = np.asarray(uv, float)
        shape = uv.shape[:-1]
        xd = self.pixels_to_normalized(uv.reshape(-1, 2))
        if self.is_fisheye:
            return fisheye_unproject(xd, self.D).reshape(*shape, 3)
        xy = undistort_normalized(xd, self.D)
        rays = np.column_stack([xy, np.ones(len(xy))])
        return (rays / np.linalg.norm(rays, axis=1, keepdims=True)).reshape(*shape, 3)

    def with_params(self, *, K: FloatArray | None = None,
                    D: FloatArray | None = None) -> CameraModel:
        """Return a copy with another K and/or D (same image size and model).

        Args:
            K: the new (3, 3) camera matrix; None keeps this one's.
            D: the new distortion coefficients; None keeps this one's.

        Raises:
            InputError: an invalid K or D (as for the constructor).
        """
        return CameraModel(self.image_size, self.K if K is None else K,
                           self.D if D is None else D, self.distortion_model)


__all__ = [
    "DISTORTION_NAMES",
    "DISTORTION_SIZES",
    "EQUIDISTANT",
    "FISHEYE_NAMES",
    "INTRINSIC_NAMES",
    "CameraModel",
    "ParameterMask",
    "distort",
    "distortion_names",
    "distortion_size",
    "fisheye_distort",
    "fisheye_max_theta",
    "fisheye_unproject",
    "undistort_normalized",
]
