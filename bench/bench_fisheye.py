"""Fisheye (equidistant) calibration on rendered 150 and 190 degree lenses, beside OpenCV.

Run: ``.venv/bin/python bench/bench_fisheye.py [--fov 150,190] [--seeds 10] [--frames 24]
[--folds 5] [--noise 1.0] [--supersample 8] [--no-heldout] [--no-curvature]
[--real DIR:GLOB:COLSxROWS:SQUARE ...]``

For each field of view (``calib_ros.synth.rig.fisheye_camera``: the image circle of that
horizontal field spans the 640-px width, so it is cut by the top and bottom edges) and each
seed, a still sequence of the 9 x 6 chessboard (``calibration_scene`` ``good`` keyframes,
boards facing the camera up to the edge of the field) is rendered for the left camera
(ray casting with ``--supersample`` x ``--supersample`` samples per pixel, blur 0.6 px,
noise ``--noise`` grey levels) and measured. The default 8 samples per side keep the
render's own sampling error below the detector's: at 3 (``RenderOptions``' default) the
detected corners' RMS error is 0.051 instead of 0.035 px (median per view, 150 degrees),
and that extra, deterministic error biases the focal length of the 150 degree lens by
about one sigma (``bench/bench_fisheye_corners.py``).

1. Detection: ``findChessboardCorners`` (classic) and ``findChessboardCornersSB`` (sb, as
   ``fisheye_detector`` sets it up: with ``cornerSubPix`` and its curvature correction,
   ``subpix_curvature``; ``--no-curvature`` turns the correction off), both through
   ``calib_ros.calibration.detection.detect``: boards found, the RMS distance of their
   corners to the true projections (``visible_corners``) and the mean radial component
   of their errors (outwards from the principal point).
2. Our calibration (``calibrate_mono``, ``model="equidistant"``, k1..k4 free, no guess,
   the gate off) on the sb detections: |error| / sigma of fx, fy, cx, cy, k1..k4 against
   truth; the fraction of them <= 2 over all seeds (the issue asks >= 90 % over >= 10 seeds)
   and the largest.
3. Held-out reprojection error, k-fold (``--folds``): the intrinsics are fitted on the
   other folds, each held-out view's board pose is refitted with them fixed (the same
   least-squares pose fit, ``scipy.optimize.least_squares`` on the 6 pose parameters from
   the best of the homography/IPPE candidates, for both), and the RMS of its residuals over
   all held-out corners is printed for ours and for ``cv2.fisheye.calibrate`` (flags
   RECOMPUTE_EXTRINSIC | FIX_SKEW, no intrinsic guess; when it raises, once more with
   CALIB_USE_INTRINSIC_GUESS from f = (w / 2) / (fov / 2)), with the solve time of both.
   OpenCV's model cannot image corners at 90 degrees or more (it takes atan(r / z)); such
   corners are counted.
4. Control: the same views calibrated from the true corners plus Gaussian noise of the
   detections' RMS (|error| / sigma as in 2): what the detector's own error costs.

5. Real images, ``--real DIR:GLOB:COLSxROWS:SQUARE`` (repeatable; ``--fov ''`` skips the
   renders): boards found by the fisheye detector (``thorough``), our calibration of all
   views (no guess) and the lens's horizontal field from it, ``cv2.fisheye.calibrate`` on all
   views, and the k-fold held-out error of both as in 3 (with the fallback guess from a
   180 degree field); the ratio is taken over the folds where OpenCV returned a result.
   None are in the repository: e.g. the BSD-licensed fisheye sets of ros-perception/
   image_pipeline (``camera_calibration_fisheye/fiseye_cal_reference/{mono,stereo}``,
   8 x 6 chessboard), extracted with ``git show`` to ``~/.cache/calib_ros_real``.

Not a test; with ``--no-heldout`` about 8 minutes per lens on one core.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from calib_ros.calibration.calibrate import CalibrationOptions, QualityGate, calibrate_mono
from calib_ros.calibration.detection import DetectorOptions, detect
from calib_ros.calibration.fisheye import _view_pose, fisheye_detector
from calib_ros.core.camera import CameraModel, ParameterMask
from calib_ros.core.errors import CalibError
from calib_ros.core.observations import Detection
from calib_ros.core.rotation import matrix_to_rotvec, rotvec_to_matrix
from calib_ros.core.targets import Target, chessboard
from calib_ros.io.images import read_image_file
from calib_ros.synth.render import RenderOptions, render_view, visible_corners
from calib_ros.synth.rig import fisheye_rig
from calib_ros.synth.scenes import calibration_scene, frame_rng

FloatArray = NDArray[np.float64]
BOARD_COLS, BOARD_ROWS = 9, 6
BOARD = chessboard(BOARD_COLS, BOARD_ROWS, 0.03)
PARAMS = ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")
FREE = ParameterMask(fix_distortion=())


def _params(cam: CameraModel) -> dict[str, float]:
    return dict(zip(PARAMS, (cam.fx, cam.fy, cam.cx, cam.cy, *cam.D), strict=True))


def render_set(fov: float, seed: int, frames: int, noise: float,  # type: ignore[no-untyped-def]
               supersample: int = 3):
    """(camera, images, truths): left-camera stills of a fisheye calibration scene."""
    rig = fisheye_rig(fov)
    options = RenderOptions(noise_sigma=noise, blur_sigma_px=0.6, supersample=supersample)
    scene = calibration_scene(rig, BOARD, n_frames=frames, rate_hz=1.0, seed=seed,
                              options=options)
    images, truths = [], []
    for i in range(frames):
        (R, t), _ = scene.poses(i)
        images.append(render_view(rig.left, BOARD, R, t, options=options,
                                  rng=frame_rng(seed, i, 0)))
        truths.append(visible_corners(rig.left, BOARD, R, t))
    return rig.left, images, truths


#: ``sb`` is what ``calibrate --model equidistant`` uses (``fisheye_detector``).
DETECTORS = {"classic": DetectorOptions(method="classic"),
             "sb": fisheye_detector(DetectorOptions())}


def detection_errors(images, truths, method: str, camera: CameraModel  # type: ignore[no-untyped-def]
                     ) -> tuple[list[Detection], list[float], list[float]]:
    """Detections found by ``DETECTORS[method]``, their RMS distance to the truth (px) and
    the mean radial component (outwards from the principal point) of their errors (px)."""
    found, rms, radial = [], [], []
    for img, tr in zip(images, truths, strict=True):
        d = detect(img, BOARD, options=DETECTORS[method])
        if d is None:
            continue
        found.append(d)
        truth = dict(zip(tr.ids.tolist(), tr.uv, strict=True))
        if all(i in truth for i in d.point_ids.tolist()):
            ref = np.array([truth[i] for i in d.point_ids.tolist()])
            err = d.image_points - ref
            rms.append(float(np.sqrt(np.mean(np.sum(err**2, axis=1)))))
            out = ref - [camera.cx, camera.cy]
            out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-9)
            radial.append(float(np.mean(np.sum(err * out, axis=1))))
    return found, rms, radial


def refit_pose_rms(camera: CameraModel, det: Detection,
                   starts: list[CameraModel], board: Target = BOARD) -> tuple[float, int]:
    """(sum of squared residuals, corners) of one view's pose refitted with ``camera`` fixed,
    best of the starts given by each camera of ``starts`` (both methods get the same)."""
    obj = board.points_for_ids(det.point_ids)

    def fun(p: FloatArray) -> FloatArray:
        uv = camera.project(obj @ rotvec_to_matrix(p[:3]).T + p[3:])
        r = (uv - det.image_points).ravel()
        return np.where(np.isfinite(r), r, 1e3)

    best = np.inf
    for cam0 in starts:
        try:
            R0, t0 = _view_pose(cam0, obj[:, :2], det.image_points)
        except CalibError:
            continue
        sol = least_squares(fun, np.r_[matrix_to_rotvec(R0), t0], method="lm")
        best = min(best, float(np.sum(sol.fun**2)))
    return best, len(obj)


def cv2_fisheye(dets: list[Detection], image_size: tuple[int, int], fov: float,
                board: Target = BOARD) -> tuple[CameraModel | None, str, float]:
    """cv2.fisheye.calibrate without a guess (then with one when it raises)."""
    obj = [board.points_for_ids(d.point_ids).reshape(1, -1, 3).astype(np.float64) for d in dets]
    img = [d.image_points.reshape(1, -1, 2).astype(np.float64) for d in dets]
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
    w, h = image_size
    f0 = (w / 2) / np.radians(fov / 2)
    t0 = time.perf_counter()
    failed = ""
    for how, extra, K0 in (("no guess", 0, np.eye(3)),
                           ("guess", cv2.fisheye.CALIB_USE_INTRINSIC_GUESS,
                            np.array([[f0, 0, (w - 1) / 2], [0, f0, (h - 1) / 2], [0, 0, 1]]))):
        try:
            _, K, D, _, _ = cv2.fisheye.calibrate(obj, img, image_size, K0.copy(), np.zeros(4),
                                                  flags=flags | extra, criteria=crit)
            return (CameraModel(image_size, K, D.ravel(), "equidistant"),
                    f"{how} after no guess failed" if failed else how,
                    time.perf_counter() - t0)
        except (cv2.error, CalibError) as err:
            failed = f"{how} failed ({str(err).strip().splitlines()[-1][:60]})"
    return None, failed, time.perf_counter() - t0


def ours(dets: list[Detection], board: Target = BOARD) -> tuple[object, float]:
    t0 = time.perf_counter()
    cal = calibrate_mono(dets, board, options=CalibrationOptions(
        model="equidistant", mask=FREE, gate=QualityGate(enabled=False)))
    return cal, time.perf_counter() - t0


def held_out(dets: list[Detection], fov: float, folds: int,  # type: ignore[no-untyped-def]
             board: Target = BOARD):
    """k-fold held-out RMS (px) and solve times of ours and OpenCV's."""
    idx = np.arange(len(dets))
    sq = {"ours": 0.0, "cv2": 0.0, "ours_common": 0.0}
    n = {"ours": 0, "cv2": 0, "ours_common": 0}
    failed = 0
    times = {"ours": 0.0, "cv2": 0.0}
    how = set()
    for k in range(folds):
        test = idx[k::folds]
        train = [dets[i] for i in idx if i not in set(test)]
        cal, t_ours = ours(train, board)
        times["ours"] += t_ours
        cam_cv, h, t_cv = cv2_fisheye(train, dets[0].image_size, fov, board)
        times["cv2"] += t_cv
        how.add(h)
        failed += cam_cv is None
        starts = [cal.camera] + ([cam_cv] if cam_cv is not None else [])  # type: ignore[attr-defined]
        for i in test:
            s, m = refit_pose_rms(cal.camera, dets[i], starts, board)  # type: ignore[attr-defined]
            sq["ours"] += s
            n["ours"] += m
            if cam_cv is not None:
                sq["ours_common"] += s
                n["ours_common"] += m
                s, m = refit_pose_rms(cam_cv, dets[i], starts, board)
                sq["cv2"] += s
                n["cv2"] += m
    rms = {k: float(np.sqrt(sq[k] / n[k])) if n[k] else float("nan") for k in sq}
    if failed:
        how.add(f"no result in {failed} of {folds} folds")
    return rms, times, sorted(how)


def lens_field_deg(camera: CameraModel) -> float:
    """Horizontal field of view (deg) of a calibrated camera: the angle between the rays of
    the image's left and right edge pixels on the principal point's row."""
    w = camera.image_size[0]
    rays = camera.unproject(np.array([[0.0, camera.cy], [w - 1.0, camera.cy]]))
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    return float(np.degrees(np.arccos(np.clip(rays[0] @ rays[1], -1.0, 1.0))))


def real_set(spec: str, folds: int) -> None:
    """``--real DIR:PATTERN:COLSxROWS:SQUARE``: one real fisheye image folder."""
    try:
        folder, pattern, grid, square = spec.rsplit(":", 3)
        cols, rows = (int(v) for v in grid.lower().split("x"))
        board = chessboard(cols, rows, float(square))
    except ValueError as err:
        raise SystemExit(f"--real {spec!r}: expected DIR:PATTERN:COLSxROWS:SQUARE ({err})") from err
    files = sorted(Path(folder).expanduser().glob(pattern))
    if not files:
        raise SystemExit(f"--real: no file matches {pattern!r} in {folder}")
    options = replace(fisheye_detector(DetectorOptions(thorough=True)),
                      subpix_curvature=DETECTORS["sb"].subpix_curvature)
    t0 = time.perf_counter()
    dets = []
    for f in files:
        d = detect(read_image_file(f), board, options=options)
        if d is not None:
            dets.append(d)
    t_det = time.perf_counter() - t0
    w, h = dets[0].image_size if dets else (0, 0)
    print(f"== real: {folder} {pattern}, {cols} x {rows} chessboard, {w}x{h}: boards found in "
          f"{len(dets)} of {len(files)} images ({t_det:.1f} s)")
    if len(dets) < 2 * folds:
        print("  too few boards for the k-fold comparison")
        return
    cal, t_ours = ours(dets, board)
    cam = cal.camera  # type: ignore[attr-defined]
    hfov = lens_field_deg(cam)
    print(f"  ours, all views, no guess: init {cal.init_method}, rms {cal.rms_px:.4f} px, "  # type: ignore[attr-defined]
          f"fx {cam.fx:.2f} fy {cam.fy:.2f} cx {cam.cx:.2f} cy {cam.cy:.2f} "
          f"k {np.array2string(cam.D, precision=4)} ({t_ours:.2f} s); lens field: "
          f"{hfov:.0f} deg across the width")
    cam_cv, how, t_cv = cv2_fisheye(dets, (w, h), 180.0, board)
    if cam_cv is None:
        print(f"  cv2.fisheye.calibrate, all views: {how} ({t_cv:.2f} s)")
    else:
        print(f"  cv2.fisheye.calibrate, all views: {how}, fx {cam_cv.fx:.2f} fy {cam_cv.fy:.2f}"
              f" cx {cam_cv.cx:.2f} cy {cam_cv.cy:.2f} k {np.array2string(cam_cv.D, precision=4)}"
              f" ({t_cv:.2f} s)")
    rms, times, hows = held_out(dets, 180.0, folds, board)
    print(f"  held-out ({folds} folds): ours {rms['ours']:.4f} px ({times['ours']:.2f} s), "
          f"cv2.fisheye {rms['cv2']:.4f} px ({times['cv2']:.2f} s, {', '.join(hows)}); "
          f"on the folds where both have a result: ours {rms['ours_common']:.4f} px, ratio "
          f"ours/cv2 {rms['ours_common'] / rms['cv2']:.3f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fov", default="150,190")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--noise", type=float, default=1.0)
    ap.add_argument("--no-heldout", action="store_true", help="skip the k-fold comparison")
    ap.add_argument("--real", action="append", default=[], metavar="DIR:PATTERN:COLSxROWS:SQUARE",
                    help="also (or, with --fov '', only) measure a folder of real fisheye "
                         "images; repeatable")
    ap.add_argument("--supersample", type=int, default=8,
                    help="render samples per pixel side (RenderOptions.supersample)")
    ap.add_argument("--no-curvature", action="store_true",
                    help="sb detections without the curvature correction (subpix_curvature)")
    args = ap.parse_args()
    if args.no_curvature:
        DETECTORS["sb"] = replace(DETECTORS["sb"], subpix_curvature=False)
    for spec in args.real:
        real_set(spec, args.folds)
    for fov in (float(v) for v in args.fov.split(",") if v.strip()):
        print(f"== {fov:g} deg equidistant lens, 640x480, {args.frames} stills x {args.seeds} "
              f"seeds, noise {args.noise} grey levels")
        z_all = []
        z_exact = []
        z_inner = []
        det_stats: dict[str, list] = {m: [0, 0, [], []] for m in DETECTORS}  # type: ignore[type-arg]
        ho_rows = []
        beyond90 = 0
        for seed in range(args.seeds):
            cam, images, truths = render_set(fov, seed, args.frames, args.noise,
                                             args.supersample)
            sb = None
            for method in DETECTORS:
                found, rms, radial = detection_errors(images, truths, method, cam)
                det_stats[method][0] += len(found)
                det_stats[method][1] += len(images)
                det_stats[method][2] += rms
                det_stats[method][3] += radial
                if method == "sb":
                    sb = found
            assert sb is not None
            for d in sb:
                rays = cam.unproject(d.image_points)
                beyond90 += int((rays[:, 2] <= 0).sum())
            cal, _ = ours(sb)
            est, true = _params(cal.camera), _params(cam)
            z = [(est[k] - true[k]) / cal.sigma[k] for k in PARAMS]
            z_all.append(z)
            # control: the same views with the true corners plus Gaussian noise of the same
            # RMS as the detections' residuals (isolates the detector's systematic error)
            rng = np.random.default_rng(seed)
            sd = cal.rms_px / np.sqrt(2)
            exact = [Detection(tr.uv + rng.normal(0, sd, tr.uv.shape), tr.ids, cam.image_size)
                     for tr in truths if len(tr.ids) >= 20]
            cal_x, _ = ours(exact)
            est_x = _params(cal_x.camera)  # type: ignore[attr-defined]
            z_exact.append([(est_x[k] - true[k]) / cal_x.sigma[k] for k in PARAMS])  # type: ignore[attr-defined]
            # control: the same detections without the board's outermost row and column
            # of corners on each side (localizes the detector's systematic error)
            inner = []
            for d in sb:
                col, row = d.point_ids % BOARD_COLS, d.point_ids // BOARD_COLS
                keep = (col > 0) & (col < BOARD_COLS - 1) & (row > 0) & (row < BOARD_ROWS - 1)
                inner.append(Detection(d.image_points[keep], d.point_ids[keep], d.image_size))
            cal_i, _ = ours(inner)
            est_i = _params(cal_i.camera)  # type: ignore[attr-defined]
            z_inner.append([(est_i[k] - true[k]) / cal_i.sigma[k] for k in PARAMS])  # type: ignore[attr-defined]
            if args.no_heldout:
                print(f"  seed {seed}: {len(sb)} views, rms {cal.rms_px:.3f} px, |err|/sigma max "
                      f"{np.max(np.abs(z)):.2f} (exact corners + noise: "
                      f"{np.max(np.abs(z_exact[-1])):.2f})", flush=True)
                continue
            rms, times, how = held_out(sb, fov, args.folds)
            ho_rows.append((rms, times, how))
            print(f"  seed {seed}: {len(sb)} views, rms {cal.rms_px:.3f} px, init "
                  f"{cal.init_method}, |err|/sigma max {np.max(np.abs(z)):.2f}; held-out "
                  f"ours {rms['ours']:.4f} px ({times['ours']:.2f} s) cv2.fisheye "
                  f"{rms['cv2']:.4f} px ({times['cv2']:.2f} s, {', '.join(how)})", flush=True)
        for method, (nf, ni, r, rad) in det_stats.items():
            print(f"  detection {method:7s}: {nf}/{ni} boards, corner RMS vs truth median "
                  f"{np.median(r):.3f} px, max {np.max(r):.3f} px; radial error (outwards) "
                  f"mean {np.mean(rad):+.4f} px, views with it > 0: "
                  f"{100 * np.mean(np.array(rad) > 0):.0f} %")
        za = np.abs(np.array(z_all))
        per = dict(zip(PARAMS, np.round(100 * (za <= 2).mean(axis=0)).tolist(), strict=True))
        print(f"  |error|/sigma <= 2: {100 * (za <= 2).mean():.1f} % of {za.size} "
              f"(per parameter {per}), "
              f"<= 3: {100 * (za <= 3).mean():.1f} %, max {za.max():.2f}")
        zx = np.abs(np.array(z_exact))
        print(f"  control, true corners + Gaussian noise: |error|/sigma <= 2: "
              f"{100 * (zx <= 2).mean():.1f} %, max {zx.max():.2f}")
        zi = np.abs(np.array(z_inner))
        per = dict(zip(PARAMS, np.round(100 * (zi <= 2).mean(axis=0)).tolist(), strict=True))
        print(f"  control, detections without the board's border corners: |error|/sigma <= 2: "
              f"{100 * (zi <= 2).mean():.1f} % (per parameter {per}), max {zi.max():.2f}")
        if not ho_rows:
            continue
        o = np.array([r[0]["ours_common"] for r in ho_rows])  # folds where cv2 has a result
        c = np.array([r[0]["cv2"] for r in ho_rows])
        print(f"  held-out RMS (folds where cv2 has a result): ours median "
              f"{np.nanmedian(o):.4f} px, cv2.fisheye median {np.nanmedian(c):.4f} px, "
              f"ratio ours/cv2 median {np.nanmedian(o / c):.3f}; "
              f"solve time ours {np.mean([r[1]['ours'] for r in ho_rows]):.2f} s, cv2 "
              f"{np.mean([r[1]['cv2'] for r in ho_rows]):.2f} s per {args.folds} folds; "
              f"sb corners at >= 90 deg: {beyond90}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
