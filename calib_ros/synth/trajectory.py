"""Target motions for synthetic calibration sequences: per frame the target pose in the left camera.

A sequence is a list of *keyframes* (where the target centre appears in the left
image, how far it is, how it is tilted) interpolated smoothly over any number of
frames (slerp of the rotation, linear motion of the centre, eased so that the
target dwells near each keyframe like a person holding a board). Every frame is
then *fitted*: the target is pushed back along its line of sight (the smallest
factor, by bisection) until its printed area lies inside the wanted region of
BOTH images, because OpenCV's chessboard detector needs the whole board; but
never beyond the depth where its squares get too small to detect
(:func:`max_detectable_depth`): a ChArUco board, whose markers need more pixels,
is left partly outside the image near the image corners instead.

Sequences:
- ``good``: sweeps the field of view (left, right, top, bottom, centre), near and
  far, tilted up to 40-45 degrees about both board axes, with some roll.
- ``fronto``: fronto-parallel only (R = I: the board normal is the optical axis),
  translations only; Zhang's method is degenerate on it (METHODS.md section 3).
- ``corner``: a small board that always stays in the top-left image quadrant.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation, Slerp

from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import InputError
from calib_ros.core.targets import Target
from calib_ros.synth.rig import StereoRig

FloatArray = NDArray[np.float64]

#: Region of an image as fractions (u_min, u_max, v_min, v_max) of width and height.
Region = tuple[float, float, float, float]
FULL_IMAGE: Region = (0.0, 1.0, 0.0, 1.0)
TOP_LEFT_QUADRANT: Region = (0.0, 0.5, 0.0, 0.5)


@dataclass(frozen=True, slots=True)
class Keyframe:
    """One pose of a sequence, described the way a person would place the board.

    Attributes:
        u: horizontal position of the target centre in the left image (0 left .. 1 right).
        v: vertical position (0 top .. 1 bottom).
        depth: distance of the target centre along the optical axis, in units of the
            target's size (its printed diagonal); fitting may push it further.
        tilt_x_deg: rotation about the board's x axis (top edge towards/away from camera).
        tilt_y_deg: rotation about the board's y axis (left/right edge).
        roll_deg: rotation about the optical axis.
    """

    u: float
    v: float
    depth: float
    tilt_x_deg: float = 0.0
    tilt_y_deg: float = 0.0
    roll_deg: float = 0.0


@dataclass(frozen=True, slots=True, eq=False)
class Trajectory:
    """Per-frame poses of the target in the left camera.

    Attributes:
        name: sequence name (``good``, ``fronto``, ``corner``).
        rvecs: (N, 3) rotation vectors (rad) of R_left_target.
        tvecs: (N, 3) translations t_left_target (m); x_left = R x_target + t.
    """

    name: str
    rvecs: FloatArray
    tvecs: FloatArray

    def __len__(self) -> int:
        return len(self.rvecs)

    def pose(self, index: int) -> tuple[FloatArray, FloatArray]:
        """(R_left_target (3, 3), t_left_target (3,)) of frame ``index``."""
        return Rotation.from_rotvec(self.rvecs[index]).as_matrix(), self.tvecs[index].copy()


# (u, v, depth in target diagonals, tilt_x, tilt_y, roll): an order that moves smoothly.
GOOD_KEYFRAMES: tuple[Keyframe, ...] = tuple(Keyframe(*k) for k in (
    (0.50, 0.50, 1.05, 0, 0, 0),
    (0.50, 0.50, 1.15, 38, 0, 5),
    (0.50, 0.30, 1.60, 30, 0, 15),
    (0.2, 0.22, 1.90, 20, 30, -10),
    (0.14, 0.50, 1.70, 0, 38, 0),
    (0.2, 0.78, 1.90, -20, 30, 5),
    (0.50, 0.72, 1.60, -30, 0, -15),
    (0.50, 0.50, 1.15, -38, 0, -5),
    (0.50, 0.50, 1.10, 0, 42, 0),
    (0.8, 0.78, 1.90, -20, -30, -5),
    (0.86, 0.50, 1.70, 0, -38, 0),
    (0.8, 0.22, 1.90, 20, -30, 10),
    (0.50, 0.50, 1.10, 0, -42, 10),
    (0.50, 0.50, 2.40, 25, 25, 20),
    (0.35, 0.38, 2.70, -25, 20, -20),
    (0.65, 0.62, 2.70, 25, -20, 30),
    (0.40, 0.58, 1.40, 42, 12, 8),
    (0.60, 0.42, 1.40, -42, -12, -8),
    (0.50, 0.50, 2.00, -12, 45, 12),
    (0.50, 0.50, 1.00, 15, -15, -3),
))

FRONTO_KEYFRAMES: tuple[Keyframe, ...] = tuple(Keyframe(*k) for k in (
    (0.50, 0.50, 1.2), (0.30, 0.35, 1.8), (0.70, 0.35, 1.8), (0.70, 0.65, 1.8),
    (0.30, 0.65, 1.8), (0.50, 0.50, 1.6), (0.25, 0.50, 2.2), (0.75, 0.50, 2.2),
    (0.50, 0.30, 2.0), (0.50, 0.70, 2.0),
))

CORNER_KEYFRAMES: tuple[Keyframe, ...] = tuple(Keyframe(*k) for k in (
    (0.25, 0.25, 4.0, 0, 0, 0), (0.20, 0.22, 4.5, 15, -10, 5), (0.28, 0.20, 4.5, -15, 10, -5),
    (0.22, 0.28, 4.2, 10, 15, 10), (0.27, 0.27, 4.8, -10, -15, -10), (0.24, 0.23, 4.0, 20, 0, 0),
))


def _outline(target: Target) -> FloatArray:
    """(M, 3) points along the printed area of every face (bounds shrunk by half a square)."""
    pts = []
    for face in target.faces:
        a0, a1, b0, b1 = face.pattern.bounds
        m = 0.5 * face.pattern.square
        a0, a1, b0, b1 = a0 + m, a1 - m, b0 + m, b1 - m
        s = np.linspace(0.0, 1.0, 9)[:-1]
        edge = np.concatenate([
            np.column_stack([a0 + (a1 - a0) * s, np.full_like(s, b0)]),
            np.column_stack([np.full_like(s, a1), b0 + (b1 - b0) * s]),
            np.column_stack([a1 - (a1 - a0) * s, np.full_like(s, b1)]),
            np.column_stack([np.full_like(s, a0), b1 - (b1 - b0) * s]),
        ])
        local = np.column_stack([edge, np.zeros(len(edge))])
        pts.append(local @ np.asarray(face.R_target_face).T + np.asarray(face.t_target_face))
    return np.concatenate(pts)


def _centre_and_size(target: Target) -> tuple[FloatArray, float]:
    """Centre of the printed outline (target frame, m) and its diagonal (m)."""
    out = _outline(target)
    lo, hi = out.min(axis=0), out.max(axis=0)
    return 0.5 * (lo + hi), float(np.linalg.norm(hi - lo))


def _inside(camera: CameraModel, P_cam: FloatArray, region: Region, margin_px: float) -> bool:
    w, h = camera.image_size
    if camera.is_fisheye:  # any direction the lens images (eq. 1f), beyond 90 degrees too
        uv = camera.project(P_cam)
        back = camera.unproject(uv)
        unit = P_cam / np.linalg.norm(P_cam, axis=1, keepdims=True)
        if not np.allclose(back, unit, atol=1e-7, equal_nan=False):
            return False
    else:
        if np.any(P_cam[:, 2] <= 0):
            return False
        uv = camera.project(P_cam)
        # Points the lens model folds back into the image are not really seen: check the ray.
        back = camera.undistort_points(uv)
        if not np.allclose(back, P_cam[:, :2] / P_cam[:, 2:3], atol=1e-7, equal_nan=False):
            return False
    u0, u1, v0, v1 = region
    u, v = uv[:, 0], uv[:, 1]
    return bool(np.all((u >= u0 * (w - 1) + margin_px) & (u <= u1 * (w - 1) - margin_px)
                       & (v >= v0 * (h - 1) + margin_px) & (v <= v1 * (h - 1) - margin_px)))


def fits(rig: StereoRig, target: Target, R_left_target: FloatArray, t_left_target: FloatArray,
         *, region: Region = FULL_IMAGE, margin_px: float = 4.0) -> bool:
    """Whether the printed area of the target lies inside ``region`` of both images."""
    out = _outline(target)
    P_left = out @ R_left_target.T + t_left_target
    R_r, t_r = rig.right_pose(R_left_target, t_left_target)
    return (_inside(rig.left, P_left, region, margin_px)
            and _inside(rig.right, out @ R_r.T + t_r, region, margin_px))


def _fit_depth(rig: StereoRig, target: Target, R: FloatArray, centre_cam: FloatArray,
               centre_target: FloatArray, region: Region, margin_px: float,
               max_depth_m: float) -> FloatArray:
    """Push the centre back by the smallest factor that makes the target fit; returns t.

    The depth of the centre stays at most ``max_depth_m``: there the target is left
    partly outside the images rather than made too small to detect.
    """
    def t_of(k: float) -> FloatArray:
        return k * centre_cam - R @ centre_target

    # (a fisheye's boards may sit beyond 90 degrees: there the distance is the depth)
    reach = float(np.linalg.norm(centre_cam)) if rig.left.is_fisheye else float(centre_cam[2])
    k_max = max_depth_m / reach
    lo = min(1.0, k_max)
    if fits(rig, target, R, t_of(lo), region=region, margin_px=margin_px):
        return t_of(lo)
    hi = min(2.0 * lo, k_max)
    while not fits(rig, target, R, t_of(hi), region=region, margin_px=margin_px):
        if hi >= k_max:  # cannot fit within the depth limit: partial view at the limit
            return t_of(k_max)
        lo, hi = hi, min(2.0 * hi, k_max)
    for _ in range(14):  # 2^-14 relative: far below a pixel
        mid = 0.5 * (lo + hi)
        if fits(rig, target, R, t_of(mid), region=region, margin_px=margin_px):
            hi = mid
        else:
            lo = mid
    return t_of(hi)


def max_detectable_depth(camera: CameraModel, target: Target, *,
                         min_square_px: float | None = None) -> float:
    """Depth (m) at which the target's smallest square spans ``min_square_px`` pixels.

    Defaults: 14 px for chessboards, 30 px for ChArUco boards (OpenCV needs about 4 px
    per marker bit to decode them, measured on this renderer with mild blur and noise).
    """
    from calib_ros.core.targets import CharucoPattern

    patterns = [f.pattern for f in target.faces]
    if min_square_px is None:
        min_square_px = 30.0 if any(isinstance(p, CharucoPattern) for p in patterns) else 14.0
    square = min(float(p.square) for p in patterns)
    return min(camera.fx, camera.fy) * square / float(min_square_px)


#: Fisheye keyframes bring the board closer than a pinhole's (by this factor): the wide
#: field makes a board small, and the coverage gate wants it to fill part of the image.
FISHEYE_DEPTH_SCALE = 0.6


def _facing(ray: FloatArray) -> Rotation:
    """Rotation turning the optical axis (0, 0, 1) onto the unit ``ray`` (shortest arc)."""
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, ray)
    n = float(np.linalg.norm(axis))
    if n < 1e-12:
        return Rotation.identity()
    return Rotation.from_rotvec(axis / n * np.arctan2(n, float(ray @ z)))


def _keyframe_rotation(k: Keyframe) -> Rotation:
    # Board axes start aligned with the camera (x right, y down, z away: its front faces the
    # camera); tilt about the board's own x then y axes, roll about the optical axis last.
    return (Rotation.from_euler("z", k.roll_deg, degrees=True)
            * Rotation.from_euler("xy", [k.tilt_x_deg, k.tilt_y_deg], degrees=True))


def keyframe_trajectory(name: str, keyframes: Sequence[Keyframe], rig: StereoRig, target: Target,
                        n_frames: int, *, region: Region = FULL_IMAGE, margin_px: float = 4.0,
                        seed: int | None = None, jitter: float = 0.0,
                        max_depth_m: float | None = None) -> Trajectory:
    """Interpolate keyframes over ``n_frames`` frames and fit every frame into both images.

    Args:
        name: sequence name stored in the trajectory.
        keyframes: the keyframes, in the order the target visits them.
        rig: the stereo rig (both images must contain the target).
        target: the target.
        n_frames: number of frames (>= 1); fewer frames than keyframes visit a spread subset.
        region: image region (fractions of the image) the target must stay in.
        margin_px: distance kept from the region edge (px).
        seed: perturbs the keyframes (different seeds give different, similar sequences);
            None keeps them exact.
        jitter: size of that perturbation (1 = +-4 degrees, +-2 % of the image, +-5 % depth).
        max_depth_m: farthest depth of the target centre (default
            :func:`max_detectable_depth`); beyond it the target is left partly outside
            the images instead (ChArUco boards are detected from partial views).

    Returns:
        The trajectory.
    """
    if n_frames < 1:
        raise InputError(f"a sequence needs at least 1 frame, got {n_frames}")
    if len(keyframes) < 1:
        raise InputError("a sequence needs at least one keyframe")
    kf = list(keyframes)
    if seed is not None and jitter > 0:
        rs = np.random.default_rng(seed)
        kf = [Keyframe(k.u + jitter * rs.uniform(-0.02, 0.02),
                       k.v + jitter * rs.uniform(-0.02, 0.02),
                       k.depth * (1 + jitter * rs.uniform(-0.05, 0.05)),
                       k.tilt_x_deg + jitter * rs.uniform(-4, 4),
                       k.tilt_y_deg + jitter * rs.uniform(-4, 4),
                       k.roll_deg + jitter * rs.uniform(-4, 4)) for k in kf]
    centre_target, size = _centre_and_size(target)
    rots = Rotation.concatenate([_keyframe_rotation(k) for k in kf])
    w, h = rig.left.image_size
    pix = np.array([[k.u * (w - 1), k.v * (h - 1)] for k in kf])
    depths = np.array([k.depth * size for k in kf])
    if rig.left.is_fisheye:
        # A fisheye sees boards far off axis: place the centre at the keyframe's distance
        # along its ray and turn the board to face the camera (the keyframe's tilts are then
        # relative to that ray), so boards near the edge of the field stay detectable.
        rays = rig.left.unproject(pix)
        centres = rays * (FISHEYE_DEPTH_SCALE * depths)[:, None]
        rots = Rotation.concatenate([_facing(r) * q for r, q in zip(rays, rots, strict=True)])
    else:
        rays = rig.left.undistort_points(pix)
        centres = np.column_stack([rays, np.ones(len(kf))]) * depths[:, None]
    K = len(kf)
    if K == 1:
        s = np.zeros(n_frames)
    else:
        s = np.linspace(0.0, K - 1, n_frames) if n_frames > 1 else np.zeros(1)
        seg = np.minimum(np.floor(s), K - 2)
        f = s - seg
        s = seg + f * f * (3.0 - 2.0 * f)  # smoothstep: dwell near keyframes
    if K > 1:
        R_frames = Slerp(np.arange(K, dtype=float), rots)(s)
        seg = np.minimum(np.floor(s).astype(int), K - 2)
        f = (s - seg)[:, None]
        c_frames = (1 - f) * centres[seg] + f * centres[seg + 1]
    else:
        R_frames = Rotation.concatenate([rots] * n_frames)
        c_frames = np.repeat(centres, n_frames, axis=0)
    Rm = R_frames.as_matrix().reshape(-1, 3, 3)
    if max_depth_m is None:
        max_depth_m = max_detectable_depth(rig.left, target)
    tvecs = np.array([_fit_depth(rig, target, Rm[i], c_frames[i], centre_target, region,
                                 margin_px, max_depth_m) for i in range(n_frames)])
    rvecs = R_frames.as_rotvec().reshape(-1, 3)
    return Trajectory(name, rvecs, tvecs)


def good_sequence(rig: StereoRig, target: Target, n_frames: int, *,
                  seed: int | None = None) -> Trajectory:
    """Sweeps the field of view, near and far, tilted +-30-45 degrees, some roll."""
    return keyframe_trajectory("good", GOOD_KEYFRAMES, rig, target, n_frames, seed=seed,
                               jitter=1.0)


def fronto_sequence(rig: StereoRig, target: Target, n_frames: int, *,
                    seed: int | None = None) -> Trajectory:
    """Fronto-parallel only (R_left_target = I), translations across the image."""
    return keyframe_trajectory("fronto", FRONTO_KEYFRAMES, rig, target, n_frames)


def corner_sequence(rig: StereoRig, target: Target, n_frames: int, *,
                    seed: int | None = None) -> Trajectory:
    """A small board that stays in the top-left quadrant of both images."""
    return keyframe_trajectory("corner", CORNER_KEYFRAMES, rig, target, n_frames,
                               region=TOP_LEFT_QUADRANT, margin_px=6.0, seed=seed, jitter=0.5,
                               max_depth_m=np.inf)  # small is the point of this sequence


SEQUENCES: dict[str, Callable[..., Trajectory]] = {
    "good": good_sequence,
    "fronto": fronto_sequence,
    "corner": corner_sequence,
}


def make_sequence(name: str, rig: StereoRig, target: Target, n_frames: int, *,
                  seed: int | None = None) -> Trajectory:
    """Sequence by name (``good``, ``fronto``, ``corner``)."""
    try:
        builder = SEQUENCES[name]
    except KeyError:
        raise InputError(f"unknown sequence {name!r}; use one of {', '.join(SEQUENCES)}") from None
    return builder(rig, target, n_frames, seed=seed)


__all__ = [
    "CORNER_KEYFRAMES",
    "FRONTO_KEYFRAMES",
    "FULL_IMAGE",
    "GOOD_KEYFRAMES",
    "SEQUENCES",
    "TOP_LEFT_QUADRANT",
    "Keyframe",
    "Region",
    "Trajectory",
    "corner_sequence",
    "fits",
    "fronto_sequence",
    "good_sequence",
    "keyframe_trajectory",
    "make_sequence",
    "max_detectable_depth",
]
