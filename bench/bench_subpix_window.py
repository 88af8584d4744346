"""Sub-pixel window sizes for chessboard corners, measured on supersampled renders.

Run: ``.venv/bin/python bench/bench_subpix_window.py [--seeds 3] [--k 0.2,0.3,0.4]``

A 9 x 6 chessboard (cols + rows odd) is rendered by an exact homography warp of the
pattern texture (``ChessboardPattern.sample``, 4 x 4 supersampling per pixel, pixel
(0, 0) = centre of the top-left pixel), tilted about a random axis by 0..60 degrees at
five distances, blurred by a Gaussian PSF and given sensor noise. For every image the
same initial corners (``findChessboardCorners``, unrefined) are refined by
``cornerSubPix`` with each rule, and the RMS distance to the true projections is
printed per distance bin (mean square pixel size of the board in the image) and over all.

Rules: fixed half-windows 2, 3, 5, 8, 11 px; ROS camera_calibration's
``ceil(min spacing / 2)``; and the adaptive rule ``clip(ceil(k d), 2, cap)`` with ``d``
the local spacing of each corner, for several k. All use the same termination criteria
(``detection.SUBPIX_CRITERIA``), so only the window differs. Images the classic detector
misses start from the sb detector's corners rounded to whole pixels; corners whose start
is more than a third of a square off (detector failures) are left out and counted.

Result (3 seeds, chosen rule k = 0.4, cap 11; the full table is in
``calib_ros/calibration/detection.py``): RMS over all three conditions ROS d/2 0.154 px,
adaptive 0.062 px, best fixed (3 px) 0.173 px; about 100 s on one core.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from calib_ros.calibration import detection as det
from calib_ros.core.camera import CameraModel
from calib_ros.core.targets import CharucoPattern, ChessboardPattern

FloatArray = NDArray[np.float64]


def render_plane(pattern: ChessboardPattern | CharucoPattern, K: FloatArray, R: FloatArray,
                 t: FloatArray, image_size: tuple[int, int], *, D: FloatArray | None = None,
                 supersample: int = 4, blur_sigma: float = 0.0, noise: float = 0.0,
                 seed: int = 0, dark: float = 30.0, bright: float = 220.0,
                 background: float = 0.55) -> tuple[NDArray[np.uint8], FloatArray]:
    """Render a planar pattern seen by a pinhole camera with optional lens distortion.

    Each pixel averages ``supersample**2`` samples of the pattern texture; a sample's ray
    is undistorted (``camera.undistort_normalized``) and intersected with the board plane
    through the homography [r1 r2 t].

    Args:
        pattern: the printed pattern (face coordinates a, b in metres).
        K: (3, 3) camera matrix, px.
        R, t: board-to-camera pose, x_cam = R [a, b, 0] + t (m).
        image_size: (width, height), px.
        D: plumb_bob distortion (k1, k2, p1, p2, k3) or None.

    Returns:
        (H, W) uint8 image and the (N, 2) true pixel positions of the pattern's corners.
    """
    cam = CameraModel(image_size, K, np.zeros(5) if D is None else D)
    w, h = image_size
    Hn = np.column_stack([R[:, 0], R[:, 1], t])  # board (a, b, 1) -> normalized rays
    Hinv = np.linalg.inv(Hn)
    a0, a1, b0, b1 = pattern.bounds
    s = np.linspace(0.0, 1.0, 50)
    edge = np.concatenate([
        np.column_stack([a0 + (a1 - a0) * s, np.full_like(s, b0)]),
        np.column_stack([a0 + (a1 - a0) * s, np.full_like(s, b1)]),
        np.column_stack([np.full_like(s, a0), b0 + (b1 - b0) * s]),
        np.column_stack([np.full_like(s, a1), b0 + (b1 - b0) * s])])
    box = cam.project(np.column_stack([edge, np.zeros(len(edge))]) @ R.T + t)
    x0 = int(np.clip(np.floor(np.nanmin(box[:, 0])) - 1, 0, w))
    x1 = int(np.clip(np.ceil(np.nanmax(box[:, 0])) + 2, 0, w))
    y0 = int(np.clip(np.floor(np.nanmin(box[:, 1])) - 1, 0, h))
    y1 = int(np.clip(np.ceil(np.nanmax(box[:, 1])) + 2, 0, h))
    refl = np.full((h, w), background)
    if x1 > x0 and y1 > y0:
        n = supersample
        off = (np.arange(n) + 0.5) / n - 0.5
        us = (np.arange(x0, x1)[:, None] + off[None, :]).ravel()
        vs = (np.arange(y0, y1)[:, None] + off[None, :]).ravel()
        U, V = np.meshgrid(us, vs)
        xy = cam.undistort_points(np.column_stack([U.ravel(), V.ravel()]))
        q = Hinv @ np.vstack([xy.T, np.ones(len(xy))])
        a = q[0] / q[2]
        b = q[1] / q[2]
        val = np.asarray(pattern.sample(a, b), float)
        inside = (a >= a0) & (a <= a1) & (b >= b0) & (b <= b1) & (q[2] > 0)
        val = np.where(inside, val, background).reshape(len(vs), len(us))
        refl[y0:y1, x0:x1] = val.reshape(y1 - y0, n, x1 - x0, n).mean(axis=(1, 3))
    img = dark + (bright - dark) * refl
    if blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma)
    if noise > 0:
        img = img + np.random.default_rng(seed).normal(0.0, noise, img.shape)
    p = pattern.points_2d
    truth = cam.project(np.column_stack([p, np.zeros(len(p))]) @ R.T + t)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), truth


def board_pose(pattern: ChessboardPattern, distance: float, tilt_deg: float,
               rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
    """Board centred on the optical axis at ``distance`` m, tilted about a random axis."""
    ax = rng.normal(size=2)
    ax = np.array([ax[0], ax[1], 0.0]) / np.linalg.norm(ax)
    R = Rotation.from_rotvec(np.deg2rad(tilt_deg) * ax).as_matrix()
    R = R @ Rotation.from_euler("z", rng.uniform(-20, 20), degrees=True).as_matrix()
    centre = np.array([(pattern.cols - 1) * pattern.square / 2,
                       (pattern.rows - 1) * pattern.square / 2, 0.0])
    shift = rng.normal(0, 0.02 * distance, 3) * np.array([1, 1, 0])
    t = np.array([0.0, 0.0, distance]) + shift - R @ centre
    return R, t


RULES_FIXED = (2, 3, 5, 8, 11)

#: (name, PSF sigma px, distortion) of the imaging conditions.
CONDITIONS = (
    ("sharp (PSF 0.8)", 0.8, None),
    ("soft (PSF 1.5)", 1.5, None),
    ("barrel k1=-0.3, PSF 0.8", 0.8, np.array([-0.3, 0.08, 0.0, 0.0, 0.0])),
)


def _rule_names(ks: list[float], caps: list[int]) -> list[str]:
    return ([f"fixed {w}" for w in RULES_FIXED] + ["ROS d/2"]
            + [f"k={k:g} cap {c}" for c in caps for k in ks])


def _half_window(name: str, grid: FloatArray, spacing: FloatArray) -> NDArray[np.int64] | int:
    if name.startswith("fixed"):
        return int(name.split()[1])
    if name.startswith("ROS"):
        return det.ros_half_window(grid)
    k = float(name.split()[0][2:])
    cap = int(name.split()[2])
    return np.clip(np.ceil(k * spacing), det.MIN_HALF_WINDOW, cap).astype(np.int64)


def run(seeds: int, ks: list[float], caps: list[int]) -> None:
    pattern = ChessboardPattern(9, 6, 0.03)
    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    size = (640, 480)
    distances = (2.0, 1.3, 0.85, 0.55, 0.33)
    tilts = (0.0, 20.0, 40.0, 50.0, 60.0)
    names = _rule_names(ks, caps)
    total: dict[str, list[float]] = {n: [] for n in names}
    for cname, psf, D in CONDITIONS:
        sq_err: dict[str, list[list[float]]] = {n: [[] for _ in distances] for n in names}
        sq_px: list[list[float]] = [[] for _ in distances]
        missed = via_sb = bad_start = 0
        t_start = time.perf_counter()
        for seed in range(seeds):
            rng = np.random.default_rng(seed)
            for di, dist in enumerate(distances):
                for tilt in tilts:
                    R, t = board_pose(pattern, dist, tilt, rng)
                    img, truth = render_plane(pattern, K, R, t, size, D=D, blur_sigma=psf,
                                              noise=2.0, seed=int(rng.integers(1 << 30)))
                    flags = det._cv_flags(det.DetectorOptions())
                    found, c0 = cv2.findChessboardCorners(
                        img, (pattern.cols, pattern.rows), flags=flags.classic)
                    if not found:  # small boards: the sb detector, its corners rounded
                        found, c0 = cv2.findChessboardCornersSB(
                            img, (pattern.cols, pattern.rows), flags=flags.sb)
                        if not found:
                            missed += 1
                            continue
                        c0 = np.rint(c0)
                        via_sb += 1
                    c0 = c0.reshape(-1, 2).astype(float)
                    # match OpenCV's order to the truth (it may be reversed)
                    if np.linalg.norm(c0[0] - truth[0]) > np.linalg.norm(c0[0] - truth[-1]):
                        c0 = c0[::-1]
                    grid = c0.reshape(pattern.rows, pattern.cols, 2)
                    spacing = det._grid_spacing(grid).ravel()
                    # a start farther than a third of a square off is a detector failure
                    # that no window repairs: left out (and counted)
                    good = np.linalg.norm(c0 - truth, axis=1) < spacing / 3
                    bad_start += int((~good).sum())
                    sq_px[di].append(float(np.mean(spacing)))
                    for name in names:
                        ref = det.refine_corners(img, c0, _half_window(name, grid, spacing))
                        e = np.sum((ref - truth) ** 2, axis=1)[good].tolist()
                        sq_err[name][di].extend(e)
                        total[name].extend(e)
        elapsed = time.perf_counter() - t_start
        print(f"\n{cname}: {seeds * len(distances) * len(tilts)} images, {missed} not found, "
              f"{via_sb} started from sb corners, {bad_start} corners with a start > d/3 off "
              f"left out; {elapsed:.1f} s. RMS error vs truth per square size, px; "
              "then median px and % of corners > 0.25 px")
        print("square px       " + " ".join(f"{np.mean(s):6.0f}" for s in sq_px) + " |    all")
        for name in names:
            per = [np.sqrt(np.mean(e)) if e else np.nan for e in sq_err[name]]
            allv = np.sqrt(np.mean(np.concatenate([np.asarray(e) for e in sq_err[name]])))
            e_all = np.sqrt(np.concatenate([np.asarray(e) for e in sq_err[name]]))
            print(f"{name:15s} " + " ".join(f"{v:6.3f}" for v in per) + f" | {allv:6.3f}"
                  f" | {np.median(e_all):5.3f} {100 * np.mean(e_all > 0.25):5.1f}%")
    print("\nall conditions: " + ", ".join(
        f"{n} {np.sqrt(np.mean(total[n])):.3f}" for n in names))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--k", default="0.3,0.4,0.5,0.6")
    parser.add_argument("--cap", default="11")
    args = parser.parse_args()
    run(args.seeds, [float(k) for k in args.k.split(",")], [int(c) for c in args.cap.split(",")])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
