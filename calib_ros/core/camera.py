"""Pinhole camera with lens distortion (METHODS.md section 1, eq. 1).

Conventions (REP 103 optical frame, OpenCV pixel grid): x right, y down, z
forward; pixel (0, 0) is the centre of the top-left pixel; ``image_size`` is
``(width, height)``.  Distortion acts on normalized coordinates
``(x, y) = (X/Z, Y/Z)`` in OpenCV/ROS order: ``plumb_bob`` = (k1, k2, p1, p2, k3),
``rational_polynomial`` = (k1, k2, p1, p2, k3, k4, k5, k6).

The projection is written here in numpy (not ``cv2.projectPoints``) because the
model carries a skew term that OpenCV ignores, and because the bundle adjustment
and the renderer need it vectorized over many views; the inverse (undistortion)
is a vectorized Newton iteration for the same reason.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from calib_ros.core.errors import InputError

FloatArray = NDArray[np.float64]

DISTORTION_SIZES: dict[str, int] = {"plumb_bob": 5, "rational_polynomial": 8}

INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "skew")
DISTORTION_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")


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

    def free_indices(self, n_dist: int) -> list[int]:
        """Indices into [fx, fy, cx, cy, skew, D...] that are estimated."""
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
        free += [5 + i for i, name in enumerate(DISTORTION_NAMES[:n_dist])
                 if name not in self.fix_distortion]
        return free


def distortion_size(model: str) -> int:
    """Number of coefficients of a distortion model name.

    Raises:
        InputError: for an unknown model name.
    """
    try:
        return DISTORTION_SIZES[model]
    except KeyError:
        raise InputError(
            f"unknown distortion model {model!r}; use one of {sorted(DISTORTION_SIZES)}"
        ) from None


def _full_coefficients(D: FloatArray) -> FloatArray:
    """Pad a distortion vector to the 8 rational_polynomial coefficients."""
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
    """(N, 2, 2) Jacobian of :func:`distort` with respect to (x, y)."""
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


@dataclass(frozen=True, slots=True, eq=False)
class CameraModel:
    """Intrinsics of one camera.

    Attributes:
        image_size: (width, height) in pixels.
        K: (3, 3) camera matrix [[fx, skew, cx], [0, fy, cy], [0, 0, 1]] (px).
        D: distortion coefficients, length given by ``distortion_model``.
        distortion_model: ``plumb_bob`` or ``rational_polynomial``.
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
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def skew(self) -> float:
        return float(self.K[0, 1])

    def normalized_to_pixels(self, xy_d: FloatArray) -> FloatArray:
        """(N, 2) distorted normalized coordinates to pixels (applies K)."""
        K = self.K
        u = K[0, 0] * xy_d[..., 0] + K[0, 1] * xy_d[..., 1] + K[0, 2]
        v = K[1, 1] * xy_d[..., 1] + K[1, 2]
        return np.stack([u, v], axis=-1)

    def pixels_to_normalized(self, uv: FloatArray) -> FloatArray:
        """(N, 2) pixels to distorted normalized coordinates (applies K^-1)."""
        K = self.K
        y = (uv[..., 1] - K[1, 2]) / K[1, 1]
        x = (uv[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
        return np.stack([x, y], axis=-1)

    def project(self, points_cam: FloatArray) -> FloatArray:
        """Project points given in this camera's optical frame (eq. 1).

        Args:
            points_cam: (N, 3) points in metres, camera frame, Z > 0.

        Returns:
            (N, 2) pixel coordinates; NaN for points at or behind the camera.
        """
        P = np.asarray(points_cam, float)
        z = P[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = P[..., :2] / np.where(z > 0, z, np.nan)[..., None]
        return self.normalized_to_pixels(distort(xy, self.D))

    def project_world(self, R_cam_world: FloatArray, t_cam_world: FloatArray,
                      points_world: FloatArray) -> FloatArray:
        """Project world points seen by a camera at pose (R, t): x_cam = R x_world + t."""
        P = np.asarray(points_world, float) @ np.asarray(R_cam_world).T + np.asarray(t_cam_world)
        return self.project(P)

    def undistort_points(self, uv: FloatArray) -> FloatArray:
        """(N, 2) pixels to undistorted normalized coordinates (rays z = 1)."""
        return undistort_normalized(self.pixels_to_normalized(np.asarray(uv, float)), self.D)

    def with_params(self, *, K: FloatArray | None = None,
                    D: FloatArray | None = None) -> CameraModel:
        """Copy with another K and/or D."""
        return CameraModel(self.image_size, self.K if K is None else K,
                           self.D if D is None else D, self.distortion_model)


__all__ = [
    "DISTORTION_NAMES",
    "DISTORTION_SIZES",
    "INTRINSIC_NAMES",
    "CameraModel",
    "ParameterMask",
    "distort",
    "distortion_size",
    "undistort_normalized",
]
