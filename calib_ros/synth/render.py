"""Ray-cast renderer of targets seen by a distorted pinhole camera, with exact corners.

For every output pixel the renderer takes ``S x S`` sub-pixel samples, turns each
into an undistorted ray with :meth:`CameraModel.undistort_points` (the inverse of
METHODS.md eq. 1; the ray grid is cached per camera because it is the same in
every frame), intersects the ray with the plane of every face of the
:class:`~calib_ros.core.targets.Target` (nearest positive depth wins), samples the
face's reflectance there and area-averages the samples (a box filter, so edges are
anti-aliased like a real sensor's pixel integrates light). Rays that miss all
faces see the background, a mid-grey wall with mild low-frequency texture. Then a
camera-like chain: optional defocus blur, vignetting, exposure, gamma, Gaussian
noise, quantization to 8 bits.

The renderer only uses the ``Target``/``Face``/``Pattern`` interface (faces with
``R_target_face``, ``t_target_face``, ``pattern.bounds`` and ``pattern.sample``): a
new target is a new function producing faces, never a change here.

Ground truth never comes from a detector: :func:`visible_corners` projects the
target's object points with the same camera model (eq. 1) and keeps those in front
of the camera, on the front side of their face, not hidden by another face and
inside the image.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, fields
from typing import NamedTuple, TypeVar

import cv2
import numpy as np
from numpy.typing import NDArray

from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import InputError
from calib_ros.core.targets import Face, Target

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

ENCODINGS = ("mono8", "bgr8")

#: Sub-pixel tile size (samples) of the ray-bound table used to skip rays that cannot hit a face.
_TILE = 32


@dataclass(frozen=True, slots=True)
class RenderOptions:
    """How an image is formed. The defaults are a *clean* render (no blur, no noise).

    Attributes:
        supersample: sub-pixel samples per pixel side (S x S samples, area-averaged).
        jitter_seed: None (default): every pixel takes the same S x S "n-rooks" sample
            pattern; an integer: each pixel its own multi-jittered pattern (one sample per
            stratum and per row and column of the S^2 x S^2 sub-grid, placed at random
            within them), drawn once per camera from this seed. The fixed pattern's
            coverage errors repeat with an edge's sub-pixel phase, which the two images of
            a point share in y; the jittered ones are independent from pixel to pixel.
        blur_sigma_px: Gaussian defocus blur, standard deviation in pixels (0 = off).
        noise_sigma: additive Gaussian noise, standard deviation in grey levels (0..255).
        exposure: multiplies the radiance before the gamma curve.
        gamma: output = 255 * (exposure * radiance) ** (1 / gamma).
        vignetting: fractional brightness loss at the image corners (0 = off, 0.2 = -20 %).
        black_level: radiance of the printed black (0..1).
        white_level: radiance of the paper white (0..1).
        background_level: mean radiance of the background wall (0..1).
        background_texture: relative amplitude of the background's low-frequency texture.
        background_seed: seed of the background texture (a fixed wall, same in every frame).
        backside_level: radiance of a face seen from behind (the back of the board).
        encoding: ``mono8`` (H, W) or ``bgr8`` (H, W, 3) output.
    """

    supersample: int = 3
    jitter_seed: int | None = None
    blur_sigma_px: float = 0.0
    noise_sigma: float = 0.0
    exposure: float = 1.0
    gamma: float = 1.0
    vignetting: float = 0.0
    black_level: float = 0.08
    white_level: float = 0.86
    background_level: float = 0.45
    background_texture: float = 0.12
    background_seed: int = 0
    backside_level: float = 0.55
    encoding: str = "mono8"

    def __post_init__(self) -> None:
        if not 1 <= int(self.supersample) <= 8:
            raise InputError(f"supersample must be 1 to 8 samples per pixel side, "
                             f"got {self.supersample}")
        if self.jitter_seed is not None and not (isinstance(self.jitter_seed, int)
                                                 and self.jitter_seed >= 0):
            raise InputError(f"jitter_seed must be None or an integer >= 0, "
                             f"got {self.jitter_seed!r}")
        for name in ("blur_sigma_px", "noise_sigma", "vignetting", "background_texture"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise InputError(f"render option {name} must be >= 0, got {value}")
        if not (self.exposure > 0 and self.gamma > 0):
            raise InputError(f"exposure and gamma must be > 0, got {self.exposure}, {self.gamma}")
        if self.vignetting >= 1:
            raise InputError(f"vignetting is a fraction below 1, got {self.vignetting}")
        if self.encoding not in ENCODINGS:
            raise InputError(f"unknown encoding {self.encoding!r}; use one of {ENCODINGS}")

    @classmethod
    def camera_like(cls, *, noise_sigma: float = 1.5, blur_sigma_px: float = 0.6,
                    encoding: str = "mono8") -> RenderOptions:
        """Return options for what a webcam-class camera gives: mild noise, defocus, vignetting.

        Args:
            noise_sigma: Gaussian noise sigma, grey levels.
            blur_sigma_px: defocus blur sigma, pixels.
            encoding: ``mono8`` or ``bgr8``.
        """
        return cls(noise_sigma=noise_sigma, blur_sigma_px=blur_sigma_px, vignetting=0.12,
                   encoding=encoding)

    def to_mapping(self) -> dict[str, object]:
        """Plain values for truth.yaml (``render`` key)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_mapping(cls, d: object) -> RenderOptions:
        """Build options from :meth:`to_mapping`'s values (its inverse).

        Args:
            d: the ``render`` mapping of a truth.yaml (any subset of the fields).

        Raises:
            InputError: ``d`` is not a mapping, has unknown keys or invalid values.
        """
        if not isinstance(d, dict):
            raise InputError(f"render options must be a mapping, got {d!r}")
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise InputError(f"unknown render options {sorted(unknown)}; known: {sorted(known)}")
        return cls(**d)


class _RayGrid(NamedTuple):
    """Cached per camera and supersampling: undistorted rays of all sub-pixel samples."""

    x: NDArray[np.float32]  # (H*S, W*S) ray x/z, NaN outside the invertible field
    y: NDArray[np.float32]
    tile_bounds: NDArray[np.float64]  # (tiles_y, tiles_x, 4) xmin, xmax, ymin, ymax
    #: fisheye only: x, y, z are then the unit ray (rays beyond 90 degrees have z <= 0)
    z: NDArray[np.float32] | None = None


_RAY_CACHE: dict[tuple[object, ...], _RayGrid] = {}
_PIXEL_CACHE: dict[tuple[object, ...], NDArray[np.float32]] = {}
_CACHE_SIZE = 8


def _camera_key(camera: CameraModel) -> tuple[object, ...]:
    """Return the render caches' key of a camera (image size, K, D, model).

    Args:
        camera: the camera.
    """
    return (camera.image_size, camera.K.tobytes(), camera.D.tobytes(), camera.distortion_model)


_V = TypeVar("_V")


def _remember(cache: dict[tuple[object, ...], _V], key: tuple[object, ...], value: _V) -> None:
    """Store ``value`` under ``key``, evicting the oldest entry when the cache is full.

    Args:
        cache: a render cache (at most ``_CACHE_SIZE`` entries, insertion order).
        key: the entry's key (camera and sampling).
        value: the entry.
    """
    if len(cache) >= _CACHE_SIZE:
        cache.pop(next(iter(cache)))
    cache[key] = value


def _sample_offsets(S: int, h: int, w: int, jitter_seed: int | None
                    ) -> tuple[FloatArray, FloatArray]:
    """Return the sub-pixel sample offsets (from the pixel centre) of every pixel.

    Sample (i, j) (row i, column j of the S x S strata) of pixel (u, v) sits at
    u - 0.5 + (j S + p + e) / S^2, v - 0.5 + (i S + q + f) / S^2 (pixel (0, 0) is the centre
    of the top-left pixel). Without a seed p = i, q = j and e = f = 0.5: one sample per
    stratum of the pixel's unit square and all S^2 samples on distinct columns and rows
    ("n-rooks"), the same in every pixel. A regular grid would see an axis-aligned edge in
    only S steps (edge positions quantized to 1 / S px, which biases sub-pixel corners by up
    to 1 / (2 S) px); n-rooks resolves it in S^2 steps. With a seed, p (for each column j a
    permutation of 0..S-1 over i), q (for each row i one over j) and e, f (uniform in
    [0, 1)) are drawn per pixel: multi-jittered sampling (Chiu, Shirley and Wang 1994),
    still one sample per stratum, row and column, its coverage errors no longer repeating
    from pixel to pixel.

    Args:
        S: supersampling factor.
        h: image height (px).
        w: image width (px).
        jitter_seed: None for the fixed n-rooks pattern, else the seed of the jitter.

    Returns:
        (dx, dy), each (h, S, w, S): the offsets of sample (i, j) of pixel (v, u) at
        [v, i, u, j] (the row-major (h*S, w*S) sub-pixel layout).
    """
    i, j = np.meshgrid(np.arange(S), np.arange(S), indexing="ij")
    if jitter_seed is None:
        dx = (j * S + i + 0.5) / S**2 - 0.5  # (S, S) offsets of sample (i, j)
        dy = (i * S + j + 0.5) / S**2 - 0.5
        shape = (h, S, w, S)
        return (np.broadcast_to(dx[None, :, None, :], shape),
                np.broadcast_to(dy[None, :, None, :], shape))
    rng = np.random.default_rng([int(jitter_seed), S, h, w])
    ranks = np.broadcast_to(np.arange(S), (h, w, S, S))
    p = rng.permuted(ranks, axis=-1).swapaxes(-1, -2)  # p[..., i, j]: a permutation over i
    q = rng.permuted(ranks, axis=-1)  # q[..., i, j]: a permutation over j
    e, f = rng.random((2, h, w, S, S))
    dx = (j * S + p + e) / S**2 - 0.5  # (h, w, S, S)
    dy = (i * S + q + f) / S**2 - 0.5
    return dx.transpose(0, 2, 1, 3), dy.transpose(0, 2, 1, 3)


def _ray_grid(camera: CameraModel, S: int, jitter_seed: int | None = None) -> _RayGrid:
    """Return the (cached) rays of every sub-pixel sample of a camera.

    Args:
        camera: the camera.
        S: supersampling factor (S x S samples per pixel, :func:`_sample_offsets`).
        jitter_seed: :attr:`RenderOptions.jitter_seed`.

    Returns:
        The (H*S, W*S) ray grid; pinhole grids carry the per-tile ray bounds, fisheye
        grids unit rays (``z`` set) instead.
    """
    key = (*_camera_key(camera), S, jitter_seed)
    grid = _RAY_CACHE.get(key)
    if grid is not None:
        return grid
    w, h = camera.image_size
    dx, dy = _sample_offsets(S, h, w, jitter_seed)
    U = np.arange(w, dtype=float)[None, None, :, None] + dx
    V = np.arange(h, dtype=float)[:, None, None, None] + dy
    if camera.is_fisheye:  # unit rays (METHODS.md eq. 1f inverted), any direction
        rays = camera.unproject(np.stack([U.ravel(), V.ravel()], axis=1)).astype(np.float32)
        grid = _RayGrid(rays[:, 0].reshape(h * S, w * S), rays[:, 1].reshape(h * S, w * S),
                        np.zeros((0, 0, 4)), rays[:, 2].reshape(h * S, w * S))
        _remember(_RAY_CACHE, key, grid)
        return grid
    xy = camera.undistort_points(np.stack([U.ravel(), V.ravel()], axis=1))
    x = xy[:, 0].reshape(h * S, w * S)
    y = xy[:, 1].reshape(h * S, w * S)
    ty, tx = -(-(h * S) // _TILE), -(-(w * S) // _TILE)
    pad_x = np.full((ty * _TILE, tx * _TILE), np.nan)
    pad_y = np.full((ty * _TILE, tx * _TILE), np.nan)
    pad_x[: h * S, : w * S] = x
    pad_y[: h * S, : w * S] = y
    tiles_x = pad_x.reshape(ty, _TILE, tx, _TILE)
    tiles_y = pad_y.reshape(ty, _TILE, tx, _TILE)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN tiles (outside the lens field)
        bounds = np.stack([np.nanmin(tiles_x, axis=(1, 3)), np.nanmax(tiles_x, axis=(1, 3)),
                           np.nanmin(tiles_y, axis=(1, 3)), np.nanmax(tiles_y, axis=(1, 3))],
                          axis=-1)
    grid = _RayGrid(x.astype(np.float32), y.astype(np.float32), bounds)
    _remember(_RAY_CACHE, key, grid)
    return grid


def _background(camera: CameraModel, options: RenderOptions, S: int) -> NDArray[np.float32]:
    """Return the (cached) background radiance: a far wall with smooth sinusoidal blotches.

    It is a function of the ray direction, so the left and right cameras see (almost)
    the same wall, and the same wall in every frame.

    Args:
        camera: the camera.
        options: render options (``background_level``, ``_texture`` and ``_seed``).
        S: supersampling factor.

    Returns:
        (H*S, W*S) float32 radiance.
    """
    key = (*_camera_key(camera), S, options.jitter_seed, options.background_level,
           options.background_texture, options.background_seed, "bg")
    bg = _PIXEL_CACHE.get(key)
    if bg is not None:
        return bg
    grid = _ray_grid(camera, S, options.jitter_seed)
    rs = np.random.default_rng(options.background_seed)
    x = np.nan_to_num(grid.x.astype(np.float64))
    y = np.nan_to_num(grid.y.astype(np.float64))
    tex = np.zeros_like(x)
    for _ in range(5):
        freq = rs.uniform(2.0, 7.0) * np.array([np.cos(a := rs.uniform(0, np.pi)), np.sin(a)])
        tex += rs.uniform(0.5, 1.0) * np.sin(freq[0] * x + freq[1] * y + rs.uniform(0, 2 * np.pi))
    tex /= 5 * 0.75
    bg = (options.background_level * (1.0 + options.background_texture * tex)).astype(np.float32)
    _remember(_PIXEL_CACHE, key, bg)
    return bg


def _vignetting(camera: CameraModel, strength: float) -> NDArray[np.float32]:
    """Return the (cached) vignetting gain 1 - strength * (d / d_corner)^2.

    Args:
        camera: the camera (d is the distance to its principal point, pixels; d_corner
            that of the farthest image corner).
        strength: brightness loss at that corner, fraction.

    Returns:
        (H, W) float32 gain.
    """
    key = (*_camera_key(camera), strength, "vig")
    gain = _PIXEL_CACHE.get(key)
    if gain is not None:
        return gain
    w, h = camera.image_size
    U, V = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    d2 = (U - camera.cx) ** 2 + (V - camera.cy) ** 2
    corners = [(0, 0), (w - 1, 0), (0, h - 1), (w - 1, h - 1)]
    d2_max = max((cu - camera.cx) ** 2 + (cv - camera.cy) ** 2 for cu, cv in corners)
    gain = (1.0 - strength * d2 / d2_max).astype(np.float32)
    _remember(_PIXEL_CACHE, key, gain)
    return gain


class _FaceInCamera(NamedTuple):
    """A face's plane seen from a camera: [a, b, 1] ~ G [x, y, 1] for rays (x, y, 1)."""

    face: Face
    G: FloatArray  # (3, 3) inverse of the plane homography H = [r1 r2 t]
    front: bool  # the camera is on the printed side
    corners_cam: FloatArray  # (4, 3) corners of the printed area, camera frame (m)


def _faces_in_camera(target: Target, R_cam_target: FloatArray,
                     t_cam_target: FloatArray) -> list[_FaceInCamera]:
    """Place the target's faces in the camera frame; edge-on faces are left out.

    Args:
        target: the target.
        R_cam_target: (3, 3) rotation, ``x_cam = R x_target + t``.
        t_cam_target: (3,) translation, metres.
    """
    out = []
    for face in target.faces:
        R = R_cam_target @ np.asarray(face.R_target_face, float)
        t = R_cam_target @ np.asarray(face.t_target_face, float) + t_cam_target
        H = np.column_stack([R[:, 0], R[:, 1], t])
        # Edge-on (the plane passes through the optical centre): the face is a line, invisible.
        if abs(np.linalg.det(H)) < 1e-12 * max(1.0, float(np.linalg.norm(t))) ** 3:
            continue
        a0, a1, b0, b1 = face.pattern.bounds
        local = np.array([[a0, b0, 0.0], [a1, b0, 0.0], [a1, b1, 0.0], [a0, b1, 0.0]])
        # The printed side faces -z of the face frame (a board seen from the front has its z
        # axis pointing away from the camera, as in OpenCV): camera centre at z < 0 in the face.
        front = float((-R.T @ t)[2]) < 0.0
        out.append(_FaceInCamera(face, np.linalg.inv(H), front, local @ R.T + t))
    return out


def _fisheye_window(camera: CameraModel, grid: _RayGrid, corners_cam: FloatArray,
                    S: int) -> tuple[slice, slice] | None:
    """Return the sub-pixel window of a face seen by a fisheye.

    The window is the bounding box of the projection of the face's densely sampled
    outline (the projection maps the face's cone of rays onto the region the outline's
    image encloses), plus a margin.

    Args:
        camera: the fisheye camera.
        grid: its cached ray grid (sets the sub-pixel shape).
        corners_cam: the face's four corners in the camera frame, 4 x 3 (metres), in
            outline order.
        S: supersampling factor (sub-pixels per pixel and axis).

    Returns:
        (rows, cols) slices of the sub-pixel grid; all rows/cols when some outline point is
        beyond the lens's range; None when the window is empty.
    """
    shape = grid.x.shape
    s = np.linspace(0.0, 1.0, 65)[:-1, None]
    outline = np.concatenate([(1 - s) * corners_cam[i] + s * corners_cam[(i + 1) % 4]
                              for i in range(4)])
    uv = camera.project(outline)
    if not np.isfinite(uv).all():
        return slice(0, shape[0]), slice(0, shape[1])
    span = uv.max(axis=0) - uv.min(axis=0)
    lo = (uv.min(axis=0) - 0.05 * span - 3.0 + 0.5) * S
    hi = (uv.max(axis=0) + 0.05 * span + 3.0 + 0.5) * S
    r0, r1 = max(int(lo[1]), 0), min(int(np.ceil(hi[1])), shape[0])
    c0, c1 = max(int(lo[0]), 0), min(int(np.ceil(hi[0])), shape[1])
    if r1 <= r0 or c1 <= c0:
        return None
    return slice(r0, r1), slice(c0, c1)


def _window(grid: _RayGrid, corners_cam: FloatArray) -> tuple[slice, slice] | None:
    """Return the sub-pixel rows/cols whose pinhole rays may hit a face (conservative).

    Args:
        grid: the camera's ray grid (with its tile bounds).
        corners_cam: (4, 3) corners of the face's printed area, camera frame, metres.

    Returns:
        (rows, cols) slices; all rows/cols when the face crosses the camera plane; None
        when no ray can hit it.
    """
    z = corners_cam[:, 2]
    shape = grid.x.shape
    if np.all(z <= 0):
        return None
    if np.any(z <= 1e-9):  # the face crosses the camera plane: its image is unbounded
        return slice(0, shape[0]), slice(0, shape[1])
    q = corners_cam[:, :2] / z[:, None]
    b = grid.tile_bounds
    hit = ((b[..., 1] >= q[:, 0].min()) & (b[..., 0] <= q[:, 0].max())
           & (b[..., 3] >= q[:, 1].min()) & (b[..., 2] <= q[:, 1].max()))
    if not hit.any():
        return None
    rows = np.flatnonzero(hit.any(axis=1))
    cols = np.flatnonzero(hit.any(axis=0))
    return (slice(rows[0] * _TILE, min((rows[-1] + 1) * _TILE, shape[0])),
            slice(cols[0] * _TILE, min((cols[-1] + 1) * _TILE, shape[1])))


def _intersect(fc: _FaceInCamera, x: NDArray[np.floating], y: NDArray[np.floating],
               rz: NDArray[np.floating] | None = None,
               ) -> tuple[NDArray[np.floating], NDArray[np.floating], NDArray[np.floating],
                          NDArray[np.bool_]]:
    """Intersect rays with a face: face coordinates, depth and whether the print is hit.

    Args:
        fc: the face in the camera frame.
        x: ray x (x/z of a pinhole ray, or of the unit ray of a fisheye).
        y: ray y, same shape as ``x``.
        rz: fisheye only: the unit ray's z, same shape; None for pinhole rays (x, y, 1).

    Returns:
        (a, b, z, inside): face coordinates (metres), depth (metres; for a fisheye the
        distance along the unit ray) and whether the ray hits the printed area in front
        of the camera, each of the shape of ``x``.
    """
    G = fc.G
    # Element-wise (not a matmul) so the result does not depend on the BLAS build.
    if rz is None:
        w = G[2, 0] * x + G[2, 1] * y + G[2, 2]
        c0, c1 = G[0, 2], G[1, 2]
    else:
        w = G[2, 0] * x + G[2, 1] * y + G[2, 2] * rz
        c0, c1 = G[0, 2] * rz, G[1, 2] * rz
    with np.errstate(divide="ignore", invalid="ignore"):
        z = 1.0 / w
        a = (G[0, 0] * x + G[0, 1] * y + c0) * z
        b = (G[1, 0] * x + G[1, 1] * y + c1) * z
        a0, a1, b0, b1 = fc.face.pattern.bounds
        inside = (w > 0) & (a >= a0) & (a < a1) & (b >= b0) & (b < b1)
    return a, b, z, inside


def render_radiance(camera: CameraModel, target: Target, R_cam_target: FloatArray,
                    t_cam_target: FloatArray, *, options: RenderOptions) -> NDArray[np.float32]:
    """Area-averaged scene radiance (0..1) before blur, vignetting, gamma and noise.

    Args:
        camera: the camera model (its ray grid is cached).
        target: the target (one or more faces).
        R_cam_target: (3, 3) rotation, ``x_cam = R x_target + t``.
        t_cam_target: (3,) translation (m).
        options: render options (``supersample`` and the radiance levels are used).

    Returns:
        (H, W) float32 radiance.
    """
    S = int(options.supersample)
    grid = _ray_grid(camera, S, options.jitter_seed)
    value = _background(camera, options, S).copy()
    depth = np.full(value.shape, np.inf, dtype=np.float32)
    R = np.asarray(R_cam_target, float).reshape(3, 3)
    t = np.asarray(t_cam_target, float).reshape(3)
    lo, span = options.black_level, options.white_level - options.black_level
    for fc in _faces_in_camera(target, R, t):
        win = (_fisheye_window(camera, grid, fc.corners_cam, S) if grid.z is not None
               else _window(grid, fc.corners_cam))
        if win is None:
            continue
        a, b, z, hit = _intersect(fc, grid.x[win], grid.y[win],
                                  None if grid.z is None else grid.z[win])
        d = depth[win]
        hit &= z < d
        if not hit.any():
            continue
        d[hit] = z[hit]
        v = value[win]
        if fc.front:
            refl = fc.face.pattern.sample(np.asarray(a[hit], dtype=np.float64),
                                          np.asarray(b[hit], dtype=np.float64))
            v[hit] = lo + span * np.asarray(refl, np.float32)
        else:
            v[hit] = options.backside_level
    w, h = camera.image_size
    return value.reshape(h, S, w, S).mean(axis=(1, 3), dtype=np.float32)


def render_view(camera: CameraModel, target: Target, R_cam_target: FloatArray,
                t_cam_target: FloatArray, *, options: RenderOptions | None = None,
                rng: np.random.Generator | None = None) -> NDArray[np.uint8]:
    """Render one camera image of a target.

    Args:
        camera: the camera model.
        target: the target.
        R_cam_target: (3, 3) rotation of the target in the camera (x_cam = R x_target + t).
        t_cam_target: (3,) translation (m).
        options: render options (default: clean, :class:`RenderOptions`).
        rng: random generator for the noise; required when ``options.noise_sigma > 0``.

    Returns:
        uint8 image, (H, W) for mono8 or (H, W, 3) for bgr8 (grey scene, noise per channel).

    Raises:
        InputError: noise requested without an ``rng``.
    """
    options = options or RenderOptions()
    if options.noise_sigma > 0 and rng is None:
        raise InputError("render_view needs rng=np.random.default_rng(seed) when noise_sigma > 0")
    img = render_radiance(camera, target, R_cam_target, t_cam_target, options=options)
    if options.blur_sigma_px > 0:
        # (float32 in, float32 out: the stub's return type is any numeric array)
        img = np.asarray(cv2.GaussianBlur(img, (0, 0), float(options.blur_sigma_px),
                                          borderType=cv2.BORDER_REFLECT), dtype=np.float32)
    if options.vignetting > 0:
        img = img * _vignetting(camera, float(options.vignetting))
    img = np.clip(img * np.float32(options.exposure), 0.0, 1.0)
    if options.gamma != 1.0:
        img = img ** np.float32(1.0 / options.gamma)
    img = img * np.float32(255.0)
    if options.encoding == "bgr8":
        img = np.repeat(img[:, :, None], 3, axis=2)
    if options.noise_sigma > 0 and rng is not None:
        img = img + np.float32(options.noise_sigma) * rng.standard_normal(img.shape,
                                                                           dtype=np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


class VisibleCorners(NamedTuple):
    """True image positions of the target corners a camera sees.

    Attributes:
        ids: (N,) target point ids (``Target.point_ids``), ascending order of the target.
        uv: (N, 2) exact pixel positions (METHODS.md eq. 1), (0, 0) = centre of top-left pixel.
    """

    ids: IntArray
    uv: FloatArray


def visible_corners(camera: CameraModel, target: Target, R_cam_target: FloatArray,
                    t_cam_target: FloatArray, *, border_px: float = 0.0) -> VisibleCorners:
    """Exact projections of the target corners that are visible in the image.

    A corner is kept when it is in front of the camera, on the printed side of its
    face, not hidden by another face, its projection lies in
    ``[border_px, w - 1 - border_px] x [border_px, h - 1 - border_px]`` and the
    projection is the lens's real image of it (undistorting it gives its ray back:
    strong distortion folds far-out points into the image, which a lens does not).

    Args:
        camera: the camera model.
        target: the target.
        R_cam_target: (3, 3) rotation, x_cam = R x_target + t.
        t_cam_target: (3,) translation (m).
        border_px: keep corners at least this far from the image edge.

    Returns:
        The visible corners (ids and uv).
    """
    R = np.asarray(R_cam_target, float).reshape(3, 3)
    t = np.asarray(t_cam_target, float).reshape(3)
    P = target.object_points @ R.T + t
    uv = camera.project(P)
    w, h = camera.image_size
    fisheye = camera.is_fisheye
    ok = np.isfinite(uv).all(axis=1) & (fisheye | (P[:, 2] > 0))
    ok &= (uv[:, 0] >= border_px) & (uv[:, 0] <= w - 1 - border_px)
    ok &= (uv[:, 1] >= border_px) & (uv[:, 1] <= h - 1 - border_px)
    idx = np.flatnonzero(ok)
    if len(idx) and fisheye:
        ray = P[idx] / np.linalg.norm(P[idx], axis=1, keepdims=True)
        back = camera.unproject(uv[idx])
        real = np.isfinite(back).all(axis=1) & (np.abs(back - ray).max(axis=1) < 1e-7)
        idx = idx[real]
    elif len(idx):
        ray = P[idx, :2] / P[idx, 2:3]
        back = camera.undistort_points(uv[idx])
        real = np.isfinite(back).all(axis=1) & (np.abs(back - ray).max(axis=1) < 1e-7)
        idx = idx[real]
    faces = _faces_in_camera(target, R, t)
    by_face = {id(fc.face): fc for fc in faces}
    keep = []
    for i in idx:
        own = target.faces[int(target.face_of_point[i])]
        fc = by_face.get(id(own))
        if fc is None or not fc.front:
            continue
        if fisheye:
            n = float(np.linalg.norm(P[i]))
            x, y, rz, depth = (np.array([P[i, 0] / n]), np.array([P[i, 1] / n]),
                               np.array([P[i, 2] / n]), n)
        else:
            x, y, rz, depth = (np.array([P[i, 0] / P[i, 2]]), np.array([P[i, 1] / P[i, 2]]),
                               None, P[i, 2])
        hidden = False
        for other in faces:
            if other.face is own:
                continue
            _, _, z, inside = _intersect(other, x, y, rz)
            if inside[0] and z[0] < depth * (1 - 1e-9):
                hidden = True
                break
        if not hidden:
            keep.append(i)
    keep_idx = np.asarray(keep, dtype=np.int64)
    return VisibleCorners(target.point_ids[keep_idx].copy(), uv[keep_idx].copy())


__all__ = [
    "ENCODINGS",
    "RenderOptions",
    "VisibleCorners",
    "render_radiance",
    "render_view",
    "visible_corners",
]
