"""Where the fisheye focal-length bias of bench_fisheye comes from: per-corner errors vs truth.

Run: ``.venv/bin/python bench/bench_fisheye_corners.py [--fov 150] [--seeds 9,4,6]
[--frames 24] [--supersample 3,8]``

The views of ``bench_fisheye.py`` (the 9 x 6 chessboard of ``calibration_scene`` ``good``
through ``fisheye_rig(fov).left``, blur 0.6 px) are rendered without noise, so every
detection error is deterministic, and detected by ``fisheye_detector`` (sb + cornerSubPix)
with and without the curvature correction (``subpix_curvature``). Printed per seed:

1. ``edge``: the same views (3 x 3 samples per pixel, curvature correction on) with an
   11 x 8 board whose inner 9 x 6 corners coincide with the 9 x 6 board's (one more ring
   of squares around it): RMS difference, px, of the detections of the corners that are
   the 9 x 6 board's border corners, and of its interior ones, and the fx error of a
   calibration from truth + the detection errors of those 54 corners on either board
   (views where both boards were found whole). Equal: the board's outer edge (its margin
   and what lies beyond) is not what biases fx.
2. Per supersampling and correction: corner RMS against truth (px), the mean radial
   error (outwards from the principal point, px), and the focal-length error (fx, fy, px)
   of ``calibrate_mono`` (equidistant, k1..k4 free) on truth + the detection errors: all
   of them, only those of the board's border corners (outermost rows and columns), only
   the interior ones. Without noise the calibration's error is its linear response to
   the detector's deterministic error. ``sigma fx`` is the calibration's own fx sigma on
   the same views rendered with noise 1.0 (what |error|/sigma of bench_fisheye divides by).

About 1 minute per seed and supersampling 3 on one core, 4 minutes at 8.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench_fisheye import BOARD, ours

from calib_ros.calibration.detection import DetectorOptions, detect
from calib_ros.calibration.fisheye import fisheye_detector
from calib_ros.core.observations import Detection
from calib_ros.core.targets import chessboard
from calib_ros.synth.render import RenderOptions, render_view, visible_corners
from calib_ros.synth.rig import fisheye_rig
from calib_ros.synth.scenes import calibration_scene, frame_rng

COLS, ROWS, SQUARE = 9, 6, 0.03
BIG = chessboard(COLS + 2, ROWS + 2, SQUARE)
SB = fisheye_detector(DetectorOptions())


def _truth_pairs(images, truths, options: DetectorOptions):  # type: ignore[no-untyped-def]
    """(detection, true uv of its ids) of every view whose board was found whole."""
    out = {}
    for i, (img, tr) in enumerate(zip(images, truths, strict=True)):
        d = detect(img, BOARD, options=options)
        if d is None or len(d.point_ids) != COLS * ROWS:
            continue
        ref = dict(zip(tr.ids.tolist(), tr.uv, strict=True))
        if all(k in ref for k in d.point_ids.tolist()):
            out[i] = (d, np.array([ref[k] for k in d.point_ids.tolist()]))
    return out


def _focal_error(pairs, cam, which: str) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """(fx, fy) error, px, of a calibration from truth + the errors of ``which`` corners."""
    dets = []
    for d, ref in pairs.values():
        col, row = d.point_ids % COLS, d.point_ids // COLS
        border = (col == 0) | (col == COLS - 1) | (row == 0) | (row == ROWS - 1)
        keep = {"all": np.ones_like(border), "border": border, "interior": ~border}[which]
        err = np.where(keep[:, None], d.image_points - ref, 0.0)
        dets.append(Detection(ref + err, d.point_ids, d.image_size))
    cal, _ = ours(dets)
    return cal.camera.fx - cam.fx, cal.camera.fy - cam.fy  # type: ignore[attr-defined]


def _edge_effect(cam, scene, frames: int, opts: RenderOptions):  # type: ignore[no-untyped-def]
    """RMS difference (border, interior), px, of the 9 x 6 board's corners detected on it
    and on the 11 x 8 board around it, and the fx error (px) of a calibration from truth +
    the detection errors of those corners on each board."""
    diff_b, diff_i = [], []
    pairs_small, pairs_big = {}, {}
    ids = BOARD.point_ids
    ring = np.zeros((ROWS, COLS), bool)
    ring[0] = ring[-1] = True
    ring[:, 0] = ring[:, -1] = True
    for i in range(frames):
        (R, t), _ = scene.poses(i)
        t_big = t - R[:, :2] @ np.array([SQUARE, SQUARE])
        got = []
        truth = visible_corners(cam, BOARD, R, t)
        if len(truth.ids) != COLS * ROWS:
            continue
        for board, tt, cols, rows in ((BOARD, t, COLS, ROWS), (BIG, t_big, COLS + 2, ROWS + 2)):
            d = detect(render_view(cam, board, R, tt, options=opts), board, options=SB)
            if d is None or len(d.point_ids) != cols * rows:
                break
            g = d.image_points.reshape(rows, cols, 2)
            got.append(g if cols == COLS else g[1:-1, 1:-1])
        if len(got) == 2:
            dd = got[0] - got[1]
            diff_b.append(dd[ring])
            diff_i.append(dd[~ring])
            for store, g in ((pairs_small, got[0]), (pairs_big, got[1])):
                store[i] = (Detection(g.reshape(-1, 2), ids, cam.image_size), truth.uv)
    rms = [float(np.sqrt(np.mean(np.sum(np.concatenate(v) ** 2, axis=1))))
           for v in (diff_b, diff_i)]
    fx = [_focal_error(p, cam, "all")[0] for p in (pairs_small, pairs_big)]
    return rms[0], rms[1], fx[0], fx[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fov", type=float, default=150.0)
    ap.add_argument("--seeds", default="9,4,6")
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--supersample", default="3,8")
    args = ap.parse_args()
    rig = fisheye_rig(args.fov)
    cam = rig.left
    for seed in (int(s) for s in args.seeds.split(",")):
        noisy = RenderOptions(noise_sigma=1.0, blur_sigma_px=0.6)
        scene = calibration_scene(rig, BOARD, n_frames=args.frames, rate_hz=1.0, seed=seed,
                                  options=noisy)
        poses = [scene.poses(i)[0] for i in range(args.frames)]
        truths = [visible_corners(cam, BOARD, R, t) for R, t in poses]
        images = [render_view(cam, BOARD, R, t, options=noisy, rng=frame_rng(seed, i, 0))
                  for i, (R, t) in enumerate(poses)]
        cal, _ = ours([d for d, _ in _truth_pairs(images, truths, SB).values()])
        sigma = cal.sigma["fx"]  # type: ignore[attr-defined]
        clean = RenderOptions(blur_sigma_px=0.6)
        b, i_, fx_small, fx_big = _edge_effect(cam, scene, args.frames, clean)
        print(f"seed {seed}: sigma fx {sigma:.4f} px (noise 1.0); edge (S 3, curvature on): "
              f"9x6 vs 11x8 detections of the same corners differ by {b:.4f} px RMS at the "
              f"9x6's border corners, {i_:.4f} px at its interior ones; fx error from them "
              f"{fx_small:+.4f} px (9x6), {fx_big:+.4f} px (11x8)", flush=True)
        for S in (int(s) for s in args.supersample.split(",")):
            opts = replace(clean, supersample=S)
            imgs = [render_view(cam, BOARD, R, t, options=opts) for R, t in poses]
            for curv in (False, True):
                pairs = _truth_pairs(imgs, truths, replace(SB, subpix_curvature=curv))
                err = np.concatenate([d.image_points - ref for d, ref in pairs.values()])
                ref = np.concatenate([r for _, r in pairs.values()])
                out = ref - [cam.cx, cam.cy]
                out /= np.linalg.norm(out, axis=1, keepdims=True)
                f = {w: _focal_error(pairs, cam, w) for w in ("all", "border", "interior")}
                print(f"  S {S} curvature {'on ' if curv else 'off'}: {len(pairs)} views, corner "
                      f"RMS {np.sqrt(np.mean(np.sum(err**2, axis=1))):.4f} px, radial "
                      f"{np.mean(np.sum(err * out, axis=1)):+.4f} px; fx, fy error from all "
                      f"errors {f['all'][0]:+.4f} {f['all'][1]:+.4f} px (fx "
                      f"{f['all'][0] / sigma:+.2f} sigma), border only "
                      f"{f['border'][0]:+.4f} {f['border'][1]:+.4f}, "
                      f"interior only {f['interior'][0]:+.4f} {f['interior'][1]:+.4f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
