"""Per-call timings of the tracking math (METHODS.md section 7): triangulation, rigid fit,
kinematics. Run: ``.venv/bin/python bench/bench_tracker_math.py`` (best of 7 repeats)."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from calib_ros.core.camera import CameraModel
from calib_ros.core.rotation import rotvec_to_matrix
from calib_ros.core.triangulate import stereo_triangulator, triangulate_stereo
from calib_ros.tracking.kinematics import KinematicsEstimator
from calib_ros.tracking.rigid import fit_rigid, fit_rigid_robust


def best_ms(fn: Callable[[], object], n: int = 200, repeats: int = 7) -> float:
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e3


def main() -> None:
    rng = np.random.default_rng(0)
    K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
    cam = CameraModel((640, 480), K, [-0.2, 0.05, 0.001, -0.0005, 0.01])
    R = rotvec_to_matrix([0.01, -0.08, 0.0])
    T = np.array([-0.12, 0.0, 0.0])
    for n_points in (16, 64):
        X = rng.uniform([-0.3, -0.2, 0.8], [0.3, 0.2, 1.6], (n_points, 3))
        uv_l = cam.project(X) + rng.normal(0, 0.5, (n_points, 2))
        uv_r = cam.project(X @ R.T + T) + rng.normal(0, 0.5, (n_points, 2))
        ms = best_ms(lambda: triangulate_stereo(cam, cam, R, T, uv_l, uv_r))  # noqa: B023
        print(f"triangulate_stereo {n_points:3d} points (undistort, eq. 3, ML refine, "
              f"covariance): {ms:.3f} ms")
        tri = stereo_triangulator(cam, cam, R, T)
        ms = best_ms(lambda: tri([uv_l, uv_r], sigma_px=1.0, drop_degenerate=True))  # noqa: B023
        print(f"Triangulator kept per rig (the tracker's call) {n_points:3d} points: {ms:.3f} ms")
    body = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.08, 0], [0.03, 0.03, 0.06]])
    Rb, tb = rotvec_to_matrix([0.3, 0.2, -0.4]), np.array([0.1, 0.0, 1.2])
    meas = body @ Rb.T + tb + rng.normal(0, 1e-3, (4, 3))
    C = np.tile(1e-6 * np.eye(3), (4, 1, 1))
    print(f"fit_rigid 4 points (weighted Kabsch): {best_ms(lambda: fit_rigid(body, meas)):.3f} ms")
    print(f"fit_rigid 4 points with covariances (ML): "
          f"{best_ms(lambda: fit_rigid(body, meas, covariances=C)):.3f} ms")
    print(f"fit_rigid_robust 4 points with covariances, no outlier: "
          f"{best_ms(lambda: fit_rigid_robust(body, meas, covariances=C)):.3f} ms")
    for mode in ("causal", "centered"):
        est = KinematicsEstimator(window_s=0.25, degree=2, mode=mode)
        for i in range(40):
            est.add(i * 33_333_333, rotvec_to_matrix([0.02 * i, 0, 0]), np.array([0.01 * i, 0, 0]))
        print(f"KinematicsEstimator.estimate ({mode}, 0.25 s window at 30 Hz): "
              f"{best_ms(est.estimate):.3f} ms")


if __name__ == "__main__":
    main()
