"""Per-stereo-frame cost of the tracking pipeline (tracking.tracker.Tracker) and its accuracy.

Renders 4 bodies of 4 markers (ArUco centres, then dots) moving on pendulums and helices,
at 640x480 and 1280x720, runs the tracker (causal kinematics, as live) and prints per
stage the median time per stereo frame: detection, matching, triangulation, fitting,
kinematics; the achievable frame rate (one core); and the position error against the
analytic truth beside the bound the published covariance predicts (RMS of the predicted
standard deviations, a Cramer-Rao-style bound for the ML fit at the estimated pixel noise).

Times are CPU time of the tracking thread (``time.thread_time``: on a shared machine other
processes do not count; run with ``OPENBLAS_NUM_THREADS=1`` for one core). Stages: pose is
the ML pose (the batched reprojection fit, and the per-body robust path where needed), gate
the consistency gate of the batched poses; triangulation for ArUco bodies is the epipolar
screen and noise estimate and the start poses (the points are triangulated only for a body
seen anew or read from the result, which this bench does not). It prints the position and
rotation NEES per body and the shares inside the 95 % ellipsoids.

For ArUco bodies it also times, on the same frames and detections, a plain Kabsch
baseline: markers matched by id, centres undistorted and triangulated by
``cv2.triangulatePoints``, one SVD (Kabsch) fit per body; it prints our time beyond
detection beside it.

Run: ``OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_tracker.py [--frames 120]``
(120 frames a scene by default, enough for the share inside the 95 % ellipsoid to mean
something: bench/README.md; several minutes, mostly rendering); ``--fisheye 150 190``
runs 640x480 equidistant rigs instead (the scene placed as ``calib-ros synth tracking
--lens equidistant`` places it);
``--profile`` profiles the ArUco 640x480 case beyond detection (cProfile over one more
pass with the detections of the timed pass reused) and prints the function calls per
frame, the numpy ones among them (numpy's Python functions, its C functions and array
methods; arithmetic operators on arrays are not function calls, so not counted), the
functions taking the most time, and from one more pass without the profiler the CPU per
frame of the main parts (each timed around its calls).
``--mode centered`` runs the pinhole scenes and ``--same-process`` with the centered
kinematics (default causal, as live). ``--markers dots`` runs one marker type,
``--dot-bias-floor 0.003`` another dot bias floor,
``--no-dot-disc-offset`` the plain dot centroids (the tracker moves them to the image of
the disc's centre by default, eq. 3f).

``--code DIR [DIR ...] [--rounds 6]`` compares checkouts on a loaded machine: it renders the
ArUco 640x480 scene once, then runs this checkout and each DIR (another checkout's package
on ``PYTHONPATH``, this script's worker) one after the other, ``--rounds`` times in
alternating order, each process timing 8 passes of the frames beyond detection (the
stages' CPU, detections computed before) and the Kabsch baseline, and prints per code the
medians over rounds of its beyond-detection time, of the Kabsch time and of their ratio, and
the median ratio of this checkout's time to each other's in the same round.
``--same-process`` runs every checkout in this one process instead (each checkout's package
imported in turn, its own tracker, detections and scene objects), passes alternating
between them: a pass is some 60 ms, so the load of a shared machine, which changes over
seconds, weighs nearly alike on both sides of each ratio (printed: the median of the
per-pass ratios with their quartiles, and the largest difference of the tracked positions,
m, between the checkouts; then the same of the kinematics stage alone). With
``--markers dots`` (the first of ``--markers``) it times the dot scene instead.
"""

from __future__ import annotations

import argparse
import cProfile
import importlib
import io
import json
import os
import pstats
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import cv2
import numpy as np

from calib_ros.core.camera import CameraModel
from calib_ros.core.rotation import matrix_to_rotvec
from calib_ros.synth.rig import StereoRig, default_rig, fisheye_rig, stereo_extrinsics
from calib_ros.synth.tracking import FISHEYE_DISTANCE_M, FISHEYE_SPREAD, tracking_scene
from calib_ros.tracking import tracker as tracker_module
from calib_ros.tracking.batch_pose import BatchReprojection
from calib_ros.tracking.markers import detect_fiducials
from calib_ros.tracking.stage import KinematicsStage
from calib_ros.tracking.tracker import Tracker, TrackerOptions

STAGES = ("detection", "matching", "triangulation", "pose", "gate", "kinematics")
CHI2_3_95 = 7.814727903251178  # scipy.stats.chi2.ppf(0.95, 3)
#: Frames per scene of the accuracy runs: with an honest covariance, each frame falls
#: outside the 95 % ellipsoid with probability 0.05, so a body's share inside is binomial;
#: the share falls under the issue's 90 % for 12 % of honest bodies at 24 frames, 0.7 % at
#: 120 (bench/README.md).
ACCURACY_FRAMES = 120
#: Frames of the ``--code`` timing comparison (the times are medians over frames: few do).
SPEED_FRAMES = 24


def pose_nees(R: np.ndarray, t: np.ndarray, cov: np.ndarray, R_true: np.ndarray,
              t_true: np.ndarray) -> tuple[float, float]:
    """Position and rotation NEES of a pose against the truth (chi2(3) each if honest).

    The rotation error is the rotation vector of R_true R^T (about the fixed world axes,
    the covariance's convention: BodyResult.covariance).
    """
    e = t - t_true
    w = matrix_to_rotvec(R_true @ R.T)
    return (float(e @ np.linalg.solve(cov[:3, :3], e)),
            float(w @ np.linalg.solve(cov[3:, 3:], w)))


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


def kabsch_ms(rig: StereoRig, bodies: tuple, frames: list) -> float:
    """Median ms per frame beyond detection of the Kabsch baseline (module docstring)."""
    P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = np.hstack([rig.R, rig.T.reshape(3, 1)])
    K1, D1 = np.asarray(rig.left.K), np.asarray(rig.left.D)
    K2, D2 = np.asarray(rig.right.K), np.asarray(rig.right.D)
    dets = [(detect_fiducials(left, "DICT_4X4_50"), detect_fiducials(right, "DICT_4X4_50"))
            for left, right in frames]
    models = [{m.marker_id: m.position for m in b.markers} for b in bodies]
    times = []
    for rep in range(2):
        for L, R in dets:
            t0 = time.thread_time()
            common = np.intersect1d(L.ids, R.ids)
            cl = L.centers[np.searchsorted(L.ids, common)]
            cr = R.centers[np.searchsorted(R.ids, common)]
            ul = cv2.undistortPoints(cl.reshape(-1, 1, 2), K1, D1).reshape(-1, 2)
            ur = cv2.undistortPoints(cr.reshape(-1, 1, 2), K2, D2).reshape(-1, 2)
            X = cv2.triangulatePoints(P1, P2, ul.T, ur.T)
            X = (X[:3] / X[3]).T
            for model in models:
                sel = [i for i, m in enumerate(common) if int(m) in model]
                if len(sel) < 3:
                    continue
                A = np.array([model[int(common[i])] for i in sel])
                B = X[sel]
                a0, b0 = A.mean(0), B.mean(0)
                U, _, Vt = np.linalg.svd((A - a0).T @ (B - b0))
                d = np.sign(np.linalg.det(Vt.T @ U.T))
                Rk = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
                _ = b0 - Rk @ a0
            if rep:
                times.append(1e3 * (time.thread_time() - t0))
    return float(np.median(times))


def profile_beyond_detection(tracker: Tracker, frames: list, stamps: list[int]) -> None:
    """Print the calls per frame beyond detection and the costliest functions (``--profile``).

    One more pass of ``frames`` under cProfile, the fiducial detections of each image
    computed before it (``tracker.detect_fiducials`` replaced by a lookup for the pass).
    """
    o = tracker.options
    cache = {}
    for left, right in frames:
        for img in (left, right):
            for d in tracker._dictionaries:
                cache[(id(img), d)] = detect_fiducials(
                    img, d, refine_win_px=o.refine_win_px,
                    camera=tracker.left if img is left else tracker.right)
    real = tracker_module.detect_fiducials
    tracker_module.detect_fiducials = lambda img, d, **_: cache[(id(img), d)]
    tracker.reset()
    prof = cProfile.Profile()
    try:
        prof.enable()
        for (left, right), stamp in zip(frames, stamps, strict=True):
            tracker.process(stamp, left, right)
        prof.disable()
    finally:
        tracker_module.detect_fiducials = real
    stats = pstats.Stats(prof)
    n = len(frames)
    # numpy's Python functions (its path) and its C functions and methods (their names)
    numpy_calls = sum(v[1] for (path, _, name), v in stats.stats.items()  # type: ignore[attr-defined]
                      if "numpy" in path or "numpy" in name)
    total = stats.total_calls  # type: ignore[attr-defined]
    print(f"      profile beyond detection: {total / n:.0f} function calls per frame, "
          f"{numpy_calls / n:.0f} of numpy (cProfile; array operators not counted)")
    out = io.StringIO()
    pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(12)
    for line in out.getvalue().splitlines():
        if line.strip() and ("/" in line or "{" in line) and "ncalls" not in line:
            print("        " + line.strip())
    # CPU per frame of the main parts, without the profiler: each wrapped in a timer
    spent: dict[str, float] = {}
    parts = [(BatchReprojection, "fit"), (Tracker, "_fit_batch"), (Tracker, "_undistorted"),
             (Tracker, "_predicted_starts"), (Tracker, "_screen"),
             (Tracker, "_match_fiducials"), (KinematicsStage, "step")]
    saved = [(owner, name, owner.__dict__.get(name)) for owner, name in parts]

    def timed(f: Callable[..., object], label: str) -> Callable[..., object]:
        def g(*a: object, **k: object) -> object:
            t0 = time.thread_time()
            try:
                return f(*a, **k)
            finally:
                spent[label] = spent.get(label, 0.0) + time.thread_time() - t0
        return g

    try:
        for owner, name in parts:
            setattr(owner, name, timed(getattr(owner, name), f"{owner.__name__}.{name}"))
        tracker_module.detect_fiducials = lambda img, d, **_: cache[(id(img), d)]
        tracker.reset()
        for (left, right), stamp in zip(frames, stamps, strict=True):
            tracker.process(stamp + 10**10, left, right)
    finally:
        tracker_module.detect_fiducials = real
        for owner, name, f in saved:
            if f is None:
                delattr(owner, name)
            else:
                setattr(owner, name, f)
    print("      CPU per frame (thread_time around each; nested ones inside their callers): "
          + ", ".join(f"{k} {1e3 * v / n:.3f}" for k, v in spent.items()) + " ms")


def run(markers: str, rig: StereoRig, n_frames: int, *, distance_m: float = 1.0,
        spread: float = 1.0, profile: bool = False, mode: str = "causal",
        dot_bias_floor_px: float | None = None, dot_disc_offset: bool = True) -> None:
    scene = tracking_scene(markers=markers, n_frames=n_frames, n_bodies=4, rig=rig,
                           distance_m=distance_m, spread=spread)
    frames = [scene.render_frame(i) for i in range(n_frames)]
    floor = {} if dot_bias_floor_px is None else {"dot_bias_floor_px": dot_bias_floor_px}
    tracker = Tracker(rig.left, rig.right, rig.R, rig.T, scene.bodies,
                      options=TrackerOptions(mode=mode, dot_disc_offset=dot_disc_offset,
                                             **floor))
    tracker.clock = time.thread_time  # CPU time of this thread: other processes don't count
    times, err2, pred2, tracked = [], [], [], 0
    nees: list[list[float]] = [[] for _ in scene.bodies]
    rot_nees: list[list[float]] = [[] for _ in scene.bodies]
    for rep in range(2):  # the first pass warms caches; the second is timed
        tracker.reset()
        for i, (left, right) in enumerate(frames):
            stamp = int(scene.left_stamps_ns[i]) + rep * 10**10
            r = tracker.process(stamp, left, right)
            if rep == 0:
                continue
            t = r.timings
            times.append([t.detection_ms, t.matching_ms, t.triangulation_ms, t.fitting_ms,
                          t.gate_ms, t.kinematics_ms])
            for k, b in enumerate(r.bodies):
                if b.tracked:
                    tracked += 1
                    e = b.t_world_body - scene.state(i, k).position
                    err2.append(np.sum(e**2))
                    pred2.append(np.trace(b.covariance[:3, :3]))
                    s = scene.state(i, k)
                    n_pos, n_rot = pose_nees(b.R_world_body, b.t_world_body, b.covariance,
                                             s.R, s.position)
                    nees[k].append(n_pos)
                    rot_nees[k].append(n_rot)
    med = np.median(np.array(times), axis=0)
    w, h = rig.left.image_size
    split = ", ".join(f"{s} {v:.3f}" for s, v in zip(STAGES, med, strict=True))
    math_ms = med[2] + med[3] + med[4] + med[5]
    print(f"{markers:5s} {w}x{h}, 4 bodies x 4 markers: {split} ms")
    print(f"      total {med.sum():.2f} ms -> {1e3 / med.sum():.0f} frames/s on one core; "
          f"triangulation + pose + gate + kinematics {math_ms:.2f} ms")
    print(f"      tracked {tracked}/{4 * n_frames} body-frames; position error RMS "
          f"{1e3 * np.sqrt(np.mean(err2)):.3f} mm vs covariance bound "
          f"{1e3 * np.sqrt(np.mean(pred2)):.3f} mm (pixel noise estimate "
          f"{tracker.sigma_px:.3f} px)")
    print("      position NEES per body (goal 2 to 4.5; 3 = honest): "
          + ", ".join(f"{np.mean(v):.2f}" for v in nees) + "; inside the 95 % ellipsoid: "
          + ", ".join(f"{np.mean(np.array(v) <= CHI2_3_95):.2f}" for v in nees))
    print("      rotation NEES per body: " + ", ".join(f"{np.mean(v):.2f}" for v in rot_nees)
          + "; inside the 95 % ellipsoid: "
          + ", ".join(f"{np.mean(np.array(v) <= CHI2_3_95):.2f}" for v in rot_nees))
    if markers == "aruco" and not rig.left.is_fisheye:
        base = kabsch_ms(rig, scene.bodies, frames)
        beyond = med.sum() - med[0]
        print(f"      beyond detection: ours {beyond:.2f} ms, Kabsch baseline {base:.2f} ms "
              f"(ratio {beyond / base:.1f}x; goal <= 1.5 ms)")
        if profile and (w, h) == (640, 480):
            profile_beyond_detection(tracker, frames, [int(s) + 2 * 10**10
                                                       for s in scene.left_stamps_ns[:n_frames]])


def worker(frames_file: str, n_frames: int, passes: int) -> None:
    """``--worker``: this process's code timed on the frames in ``frames_file`` (JSON out).

    Beyond detection per frame (the stages' CPU less detection, median over the frames
    of a pass, detections computed before the passes), per pass, and the Kabsch baseline's
    median: what ``--code`` compares.
    """
    rig = default_rig()
    scene = tracking_scene(markers="aruco", n_frames=n_frames, n_bodies=4, rig=rig)
    with np.load(frames_file) as z:
        frames = list(zip(z["left"], z["right"], strict=True))
    tracker = Tracker(rig.left, rig.right, rig.R, rig.T, scene.bodies,
                      options=TrackerOptions(mode="causal"))
    tracker.clock = time.thread_time
    o = tracker.options
    cache = {(side, i, d): detect_fiducials(img, d, refine_win_px=o.refine_win_px,
                                            camera=tracker.right if side else tracker.left)
             for i, pair in enumerate(frames) for side, img in enumerate(pair)
             for d in tracker._dictionaries}
    key = {id(img): (side, i) for i, pair in enumerate(frames) for side, img in enumerate(pair)}
    tracker_module.detect_fiducials = lambda img, d, **_: cache[(*key[id(img)], d)]
    out = []
    for rep in range(passes + 1):  # the first pass warms caches
        tracker.reset()
        beyond = []
        for i, (left, right) in enumerate(frames):
            t = tracker.process(int(scene.left_stamps_ns[i]) + rep * 10**10, left, right).timings
            beyond.append(t.matching_ms + t.triangulation_ms + t.fitting_ms + t.gate_ms
                          + t.kinematics_ms)
        if rep:
            out.append(float(np.median(beyond)))
    print(json.dumps({"beyond": out, "kabsch": kabsch_ms(rig, scene.bodies, frames)}))


def compare_codes(codes: list[Path], n_frames: int, rounds: int) -> None:
    """``--code``: this checkout and the others, interleaved (module docstring)."""
    here = Path(__file__).resolve().parents[1]
    codes = [here, *[c.resolve() for c in codes]]
    scene = tracking_scene(markers="aruco", n_frames=n_frames, n_bodies=4, rig=default_rig())
    frames = [scene.render_frame(i) for i in range(n_frames)]
    res: dict[Path, list[dict[str, list[float] | float]]] = {c: [] for c in codes}
    with tempfile.TemporaryDirectory() as tmp:
        frames_file = str(Path(tmp) / "frames.npz")
        np.savez(frames_file, left=np.array([f[0] for f in frames]),
                 right=np.array([f[1] for f in frames]))
        for r in range(rounds):
            for code in (codes if r % 2 == 0 else codes[::-1]):
                env = dict(os.environ, PYTHONPATH=str(code), OPENBLAS_NUM_THREADS="1")
                proc = subprocess.run(
                    [sys.executable, __file__, "--worker", frames_file, "--frames",
                     str(n_frames)], cwd=code, env=env, capture_output=True, text=True,
                    check=True)
                res[code].append(json.loads(proc.stdout.splitlines()[-1]))
    ours = {c: np.array([float(np.median(v["beyond"])) for v in res[c]]) for c in codes}
    kab = {c: np.array([float(v["kabsch"]) for v in res[c]]) for c in codes}  # type: ignore[arg-type]
    print(f"aruco 640x480, 4 bodies x 4 markers, {rounds} rounds interleaved, ms per frame "
          "beyond detection (median of 8 passes per process; medians over rounds):")
    for c in codes:
        line = (f"  {c!s:<40} ours {np.median(ours[c]):.2f}, Kabsch {np.median(kab[c]):.2f} "
                f"(ratio {np.median(ours[c] / kab[c]):.1f}x)")
        if c != here:
            line += f"; this checkout / it: {np.median(ours[here] / ours[c]):.2f}"
        print(line)


def _checkout_modules(code: Path) -> tuple[ModuleType, ModuleType, ModuleType]:
    """The tracker, rig and scene modules of the checkout at ``code`` (its own package copy)."""
    for name in [m for m in sys.modules if m == "calib_ros" or m.startswith("calib_ros.")]:
        del sys.modules[name]
    sys.path.insert(0, str(code))
    try:
        return (importlib.import_module("calib_ros.tracking.tracker"),
                importlib.import_module("calib_ros.synth.rig"),
                importlib.import_module("calib_ros.synth.tracking"))
    finally:
        sys.path.pop(0)


def _memoized_dots(detect: Callable[..., object]) -> Callable[..., object]:
    """``detect_dots`` remembering its detections by image content and polarity.

    The dots' detections of ``--same-process`` (computed on a checkout's first pass, the
    warm-up, then looked up; inside the detection stage, which the comparison leaves out).
    """
    seen: dict[tuple[bytes, object], object] = {}

    def lookup(img: np.ndarray, **kw: object) -> object:
        k = (img.tobytes(), kw.get("polarity"))
        if k not in seen:
            seen[k] = detect(img, **kw)
        return seen[k]
    return lookup


def compare_same_process(codes: list[Path], n_frames: int, rounds: int,
                         mode: str = "causal", markers: str = "aruco") -> None:
    """``--code ... --same-process``: the checkouts in this process, passes alternated."""
    here = Path(__file__).resolve().parents[1]
    codes = [here, *[c.resolve() for c in codes]]
    scene = tracking_scene(markers=markers, n_frames=n_frames, n_bodies=4, rig=default_rig())
    frames = [scene.render_frame(i) for i in range(n_frames)]
    key = {id(img): (side, i) for i, pair in enumerate(frames) for side, img in enumerate(pair)}
    runs = []
    for code in codes:
        tm, rig_mod, scene_mod = _checkout_modules(code)
        rig = rig_mod.default_rig()
        sc = scene_mod.tracking_scene(markers=markers, n_frames=n_frames, n_bodies=4, rig=rig)
        tracker = tm.Tracker(rig.left, rig.right, rig.R, rig.T, sc.bodies,
                             options=tm.TrackerOptions(mode=mode))
        tracker.clock = time.thread_time
        o = tracker.options
        cache = {(side, i, d): tm.detect_fiducials(img, d, refine_win_px=o.refine_win_px,
                                                   camera=tracker.right if side else tracker.left)
                 for i, pair in enumerate(frames) for side, img in enumerate(pair)
                 for d in tracker._dictionaries}
        tm.detect_fiducials = lambda img, d, _c=cache, **_: _c[(*key[id(img)], d)]
        tm.detect_dots = _memoized_dots(tm.detect_dots)
        runs.append((tracker, [int(s) for s in sc.left_stamps_ns[:n_frames]]))
    times: list[list[float]] = [[] for _ in codes]
    kin_times: list[list[float]] = [[] for _ in codes]  # the kinematics stage alone
    positions: list[list[np.ndarray]] = [[] for _ in codes]
    for r in range(rounds + 1):  # round 0 warms caches
        for j in (range(len(codes)) if r % 2 else range(len(codes))[::-1]):
            tracker, stamps = runs[j]
            tracker.reset()
            beyond, kin = [], []
            for (left, right), stamp in zip(frames, stamps, strict=True):
                res = tracker.process(stamp + r * 10**10, left, right)
                t = res.timings
                beyond.append(t.matching_ms + t.triangulation_ms + t.fitting_ms + t.gate_ms
                              + t.kinematics_ms)
                kin.append(t.kinematics_ms)
                if r == 1:
                    positions[j] += [b.t_world_body if b.tracked else np.full(3, np.nan)
                                     for b in res.bodies]
            if r:
                times[j].append(float(np.median(beyond)))
                kin_times[j].append(float(np.median(kin)))
    ms = [np.array(v) for v in times]
    kms = [np.array(v) for v in kin_times]
    print(f"{markers} 640x480, 4 bodies x 4 markers, {rounds} passes each in one process, "
          "alternated, ms per frame beyond detection (median per pass; medians over passes):")
    for j, c in enumerate(codes):
        line = f"  {c!s:<40} {np.median(ms[j]):.2f}"
        if j:
            q = ms[0] / ms[j]
            diff = float(np.nanmax(np.abs(np.array(positions[0]) - np.array(positions[j]))))
            line += (f"; this checkout / it: {np.median(q):.3f} (quartiles "
                     f"{np.percentile(q, 25):.3f}-{np.percentile(q, 75):.3f}); tracked "
                     f"positions differ by {diff:.1e} m at most")
        print(line)
    for j, c in enumerate(codes):  # the kinematics stage alone (StageTimings.kinematics_ms)
        line = f"    kinematics stage {c!s:<23} {np.median(kms[j]):.3f}"
        if j:
            q = kms[0] / kms[j]
            line += (f"; this checkout / it: {np.median(q):.3f} (quartiles "
                     f"{np.percentile(q, 25):.3f}-{np.percentile(q, 75):.3f})")
        print(line)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=None,
                        help=f"frames per scene (default {ACCURACY_FRAMES}; --code: "
                             f"{SPEED_FRAMES})")
    parser.add_argument("--fisheye", type=float, nargs="*", default=[], metavar="FOV",
                        help="instead of the pinhole rigs, 640x480 equidistant rigs of these "
                             "fields of view (deg), the scene placed as `calib-ros synth "
                             "tracking --lens equidistant` places it")
    parser.add_argument("--dot-bias-floor", type=float, default=None, metavar="PX",
                        help="TrackerOptions.dot_bias_floor_px (default: the tracker's)")
    parser.add_argument("--dot-disc-offset", action=argparse.BooleanOptionalAction,
                        default=TrackerOptions().dot_disc_offset,
                        help="TrackerOptions.dot_disc_offset (METHODS.md eq. 3f; default: "
                             "the tracker's, on)")
    parser.add_argument("--markers", nargs="+", default=["aruco", "dots"])
    parser.add_argument("--profile", action="store_true",
                        help="profile the ArUco 640x480 case beyond detection (docstring)")
    parser.add_argument("--code", type=Path, nargs="+", default=[], metavar="DIR",
                        help="compare this checkout with these (module docstring)")
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--same-process", action="store_true",
                        help="with --code: every checkout in this process (docstring)")
    parser.add_argument("--mode", choices=("causal", "centered"), default="causal",
                        help="the kinematics mode (TrackerOptions.mode; default causal, as "
                             "live) of the ArUco pinhole runs and --same-process")
    parser.add_argument("--worker", metavar="FRAMES", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args.worker, args.frames, 8)
        return
    if args.code and args.same_process:
        compare_same_process(args.code, args.frames or SPEED_FRAMES, args.rounds, args.mode,
                             args.markers[0])
        return
    if args.code:
        compare_codes(args.code, args.frames or SPEED_FRAMES, args.rounds)
        return
    n_frames = args.frames or ACCURACY_FRAMES
    for markers in args.markers:
        if args.fisheye:
            for fov in args.fisheye:
                print(f"fisheye {fov:g} deg:", end=" ")
                run(markers, fisheye_rig(fov), n_frames, distance_m=FISHEYE_DISTANCE_M,
                    spread=FISHEYE_SPREAD, dot_bias_floor_px=args.dot_bias_floor,
                    dot_disc_offset=args.dot_disc_offset)
            continue
        for rig in (default_rig(), rig_720p()):
            run(markers, rig, n_frames, profile=args.profile, mode=args.mode,
                dot_bias_floor_px=args.dot_bias_floor, dot_disc_offset=args.dot_disc_offset)


if __name__ == "__main__":
    main()
