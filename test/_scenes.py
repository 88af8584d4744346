"""Seeded synthetic calibration scenes for engine tests: exact projections plus noise."""

from __future__ import annotations

import numpy as np

from calib_ros.core.camera import CameraModel
from calib_ros.core.observations import Detection
from calib_ros.core.rotation import rotvec_to_matrix
from calib_ros.core.targets import Target, chessboard

LEFT = CameraModel((640, 480), [[620.0, 0, 330.0], [0, 615.0, 235.0], [0, 0, 1]],
                   [-0.25, 0.1, 0.001, -0.0005, 0.0])
RIGHT = CameraModel((640, 480), [[610.0, 0, 318.0], [0, 612.0, 242.0], [0, 0, 1]],
                    [-0.22, 0.08, 0.0, 0.0005, 0.0])
R_RIG = rotvec_to_matrix(np.array([0.01, -0.02, 0.005]))
T_RIG = np.array([-0.12, 0.001, 0.002])
BOARD = chessboard(9, 6, 0.03)


def random_poses(rng: np.random.Generator, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Board poses in the left camera: tilted up to ~35 deg, 0.45-0.8 m away, in view."""
    poses = []
    while len(poses) < n:
        rv = rng.normal(0.0, 0.35, 3)
        t = np.array([rng.uniform(-0.2, 0.05), rng.uniform(-0.13, 0.05), rng.uniform(0.45, 0.8)])
        R = rotvec_to_matrix(rv)
        ok = True
        for cam, RR, tt in ((LEFT, R, t), (RIGHT, R_RIG @ R, R_RIG @ t + T_RIG)):
            uv = cam.project_world(RR, tt, BOARD.object_points)
            if not (np.isfinite(uv).all() and (uv > 5).all() and (uv[:, 0] < 635).all()
                    and (uv[:, 1] < 475).all()):
                ok = False
        if ok:
            poses.append((R, t))
    return poses


def stereo_views(seed: int, n: int = 30, *, noise_px: float = 0.1,
                 outlier_fraction: float = 0.0,
                 target: Target = BOARD) -> list[tuple[Detection, Detection]]:
    """(left, right) detections of a board at random poses, Gaussian pixel noise."""
    rng = np.random.default_rng(seed)
    bad_rng = np.random.default_rng(seed + 10_000)  # outliers do not change the clean data
    pairs = []
    for R, t in random_poses(rng, n):
        dets = []
        for cam, RR, tt in ((LEFT, R, t), (RIGHT, R_RIG @ R, R_RIG @ t + T_RIG)):
            uv = cam.project_world(RR, tt, target.object_points)
            uv = uv + rng.normal(0.0, noise_px, uv.shape)
            if outlier_fraction:
                bad = bad_rng.random(len(uv)) < outlier_fraction
                k = int(bad.sum())
                uv[bad] += bad_rng.uniform(3, 10, (k, 2)) * bad_rng.choice([-1, 1], (k, 2))
            dets.append(Detection(uv, target.point_ids, cam.image_size))
        pairs.append((dets[0], dets[1]))
    return pairs
