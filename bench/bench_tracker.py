"""Per-stereo-frame cost of the tracking pipeline (tracking.tracker.Tracker) and its accuracy.

Renders 4 bodies of 4 markers (ArUco centres, then dots) moving on pendulums and helices,
at 640x480 and 1280x720, runs the tracker (causal kinematics, as live) and prints per
stage the median time per stereo frame: detection, matching, triangulation, fitting,
kinematics; the achievable frame rate (one core); and the position error against the
analytic truth beside the bound the published covariance predicts (RMS of the predicted
standard deviations, a Cramer-Rao-style bound for the ML fit at the estimated pixel noise).

Run: ``.venv/bin/python bench/bench_tracker.py [--frames 24]`` (about 30 s).
"""

from __future__ import annotations

import argparse

import numpy as np

from calib_ros.core.camera import CameraModel
from calib_ros.synth.rig import StereoRig, default_rig, stereo_extrinsics
from calib_ros.synth.tracking import tracking_scene
from calib_ros.tracking.tracker import Tracker, TrackerOptions

STAGES = ("detection", "matching", "triangulation", "fitting", "kinematics")


def rig_720p() -> StereoRig:
    """A 1280x720 rig with the default rig's lenses at twice the focal length in pixels."""
    base = default_rig()

    def scaled(cam: CameraModel) -> CameraModel:
        K = cam.K.copy()
        K[0, 0] *= 2.0
        K[1, 1] *= 2.0
        K[0, 2] = 640.0 + (cam.cx - 320.0) * 2.0
        K[1, 2] = 360.0 + (cam.cy - 240.0) * 2.0
        return CameraModel((1280, 720), K, cam.D, cam.distortion_model)

    R, T = stereo_extrinsics()
    return StereoRig(scaled(base.left), scaled(base.right), R, T)


def run(markers: str, rig: StereoRig, n_frames: int) -> None:
    scene = tracking_scene(markers=markers, n_frames=n_frames, n_bodies=4, rig=rig)
    frames = [scene.render_frame(i) for i in range(n_frames)]
    tracker = Tracker(rig.left, rig.right, rig.R, rig.T, scene.bodies,
                      options=TrackerOptions(mode="causal"))
    times, err2, pred2, tracked = [], [], [], 0
    for rep in range(2):  # the first pass warms caches; the second is timed
        tracker.reset()
        for i, (left, right) in enumerate(frames):
            stamp = int(scene.left_stamps_ns[i]) + rep * 10**10
            r = tracker.process(stamp, left, right)
            if rep == 0:
                continue
            t = r.timings
            times.append([t.detection_ms, t.matching_ms, t.triangulation_ms, t.fitting_ms,
                          t.kinematics_ms])
            for k, b in enumerate(r.bodies):
                if b.tracked:
                    tracked += 1
                    err2.append(np.sum((b.t_world_body - scene.state(i, k).position) ** 2))
                    pred2.append(np.trace(b.covariance[:3, :3]))
    med = np.median(np.array(times), axis=0)
    w, h = rig.left.image_size
    split = ", ".join(f"{s} {v:.3f}" for s, v in zip(STAGES, med, strict=True))
    math_ms = med[2] + med[3] + med[4]
    print(f"{markers:5s} {w}x{h}, 4 bodies x 4 markers: {split} ms")
    print(f"      total {med.sum():.2f} ms -> {1e3 / med.sum():.0f} frames/s on one core; "
          f"triangulation + fitting + kinematics {math_ms:.2f} ms (goal < 2 ms)")
    print(f"      tracked {tracked}/{4 * n_frames} body-frames; position error RMS "
          f"{1e3 * np.sqrt(np.mean(err2)):.3f} mm vs covariance bound "
          f"{1e3 * np.sqrt(np.mean(pred2)):.3f} mm (pixel noise estimate "
          f"{tracker.sigma_px:.3f} px)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=24)
    args = parser.parse_args()
    for markers in ("aruco", "dots"):
        for rig in (default_rig(), rig_720p()):
            run(markers, rig, args.frames)


if __name__ == "__main__":
    main()
