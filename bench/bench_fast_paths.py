"""The measurements behind the offline reader's fast paths, on the bench bag.

Run: ``.venv/bin/python bench/bench_fast_paths.py [--duration 20] [--rate 30] [--seed 0]``

Uses (or renders, as ``bench_offline.py`` does) the 20 s, 30 Hz, 640 x 480 stereo bag and
prints, for every constant the docstrings of ``calib_ros/calibration/selection.py`` and
``calib_ros/calibration/detection.py`` justify with it:

1. The pre-detection motion gate (``apparent_motion_px``) against the corner motion the
   view selector measures (detection + Lucas-Kanade into the preceding frame), over every
   left frame with the board found: the median of estimate / corner motion, and, at gate
   thresholds around the selector's 2 px, the share of frames skipped, the frames the
   selector would keep that the gate skips, and the moving frames it lets through.
2. OpenCV's classic detector on the half-resolution image, by the board's corner spacing
   (full resolution): how often it finds the board (``MIN_COARSE_SPACING_PX``).
3. Classic vs sector-based (``findChessboardCornersSB``) detectors at full resolution, on
   boards with corners closer than 12 px (``SMALL_SPACING_PX``) and farther: found counts,
   mean time, mean time of the classic detector's failures.
4. ``grid_cross_ratio_error`` of refined classic grids that agree with the sector-based
   detector (within 1 px) and of those that do not (``max_cross_ratio_error``).
5. On every image whose classic grid the cross-ratio test refuses, the sector-based
   second opinion on the whole image and on the crop around that grid
   (``SB_CROP_MARGIN_SPACINGS``): mean time of each and the largest difference of their
   refined corners.
6. A stream's look (``detect_next``, coarse search at half size) at left frames, and at the
   same frames with the board blurred away (``bench_board_absent.blur_board``), the latter
   with and without the whole-image sector-based search (``SB_PROBE_INTERVAL_NS``): mean
   CPU time of each.
7. The thorough classic search (no FAST_CHECK: a stream's look after one that had the
   board) against the sector-based one, by the board's corner spacing (every third
   image): found counts, mean and largest time (``THOROUGH_MIN_SPACING_PX``).

Every frame of both cameras is used for 2-5 (every other frame for 4). Not a test.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_offline import RIGS, bag_path  # noqa: E402

from calib_ros.calibration import detection as det  # noqa: E402
from calib_ros.calibration.segments import _track_back  # noqa: E402
from calib_ros.calibration.selection import (  # noqa: E402
    apparent_motion_px,
    corner_motion_px,
    motion_thumbnail,
)
from calib_ros.io.bags import decode_image, iter_raw  # noqa: E402
from calib_ros.io.truth import Truth, read_truth  # noqa: E402

#: Corner spacing (px) below which part 3 calls a board small.
SMALL_SPACING_PX = 12.0

LEFT, RIGHT = "/stereo/left/image_raw", "/stereo/right/image_raw"


def motion_gate(lefts: list[tuple[int, np.ndarray]], target: object) -> None:
    opts = det.DetectorOptions(coarse_scale=0.5)
    rows = []
    for (s0, a0), (s1, a1) in itertools.pairwise(lefts):
        d = det.detect(a1, target, options=opts, stamp_ns=s1)  # type: ignore[arg-type]
        if d is None:
            continue
        true = corner_motion_px(d, _track_back(a1, (s0, a0), d))
        if not np.isfinite(true):
            continue
        est = apparent_motion_px(motion_thumbnail(a1), motion_thumbnail(a0), a1.shape[1])
        rows.append((true, est * 1e9 / (30.0 * (s1 - s0))))
    r = np.array(rows)
    still = r[:, 0] <= 2.0
    print(f"1. motion gate: {len(r)} frames with the board, {still.sum()} the selector keeps "
          f"(corner motion <= 2 px); median estimate / corner motion "
          f"{np.median(r[:, 1] / np.maximum(r[:, 0], 1e-9)):.2f}")
    for thr in (1.5, 2.0, 2.5, 3.0):
        skip = r[:, 1] > thr
        print(f"   gate at {thr:.1f} px: skips {100 * skip.mean():.0f} % of the frames, "
              f"{(skip & still).sum()} of {still.sum()} kept ones, lets "
              f"{(~skip & ~still).sum()} moving ones through")


def coarse_by_spacing(images: list[np.ndarray], target: object) -> None:
    pattern = target.faces[0].pattern  # type: ignore[attr-defined]
    size = (pattern.cols, pattern.rows)
    flags = det._cv_flags(det.DetectorOptions())
    bins = [(0, 16), (16, 20), (20, 24), (24, 28), (28, 32), (32, 1e9)]
    found = {b: [0, 0] for b in bins}
    for im in images:
        ok, c = cv2.findChessboardCornersSB(im, size, flags=flags.sb)
        if not ok:
            continue
        spacing = det.corner_spacing_px(np.asarray(c, float).reshape(-1, 2))
        half = cv2.resize(im, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
        hit = cv2.findChessboardCorners(half, size, flags=flags.classic)[0]
        for b in bins:
            if b[0] <= spacing < b[1]:
                found[b][0] += int(hit)
                found[b][1] += 1
    print("2. classic detector at half resolution, by corner spacing at full resolution:")
    for (lo, hi), (hit, n) in found.items():
        label = f"{lo:.0f}-{hi:.0f} px" if hi < 1e9 else f">= {lo:.0f} px"
        if n:
            print(f"   {label:>9s}: found {hit} of {n} ({100 * hit / n:.0f} %)")


def _sb_then_classic(im: np.ndarray, size: tuple[int, int], classic_flags: int,
                     clock: Callable[[], float] = time.perf_counter
                     ) -> tuple[float, bool, float, float] | None:
    """(corner spacing, classic found, classic s, sb s) of one image, None when the
    sector-based detector (NORMALIZE_IMAGE) finds no board there (parts 3 and 7)."""
    flags = det._cv_flags(det.DetectorOptions())
    t = clock()
    ok_s, c = cv2.findChessboardCornersSB(im, size, flags=flags.sb)
    t_s = clock() - t
    if not ok_s:
        return None
    spacing = det.corner_spacing_px(np.asarray(c, float).reshape(-1, 2))
    t = clock()
    ok_c = cv2.findChessboardCorners(im, size, flags=classic_flags)[0]
    return spacing, bool(ok_c), clock() - t, t_s


def classic_vs_sb(images: list[np.ndarray], target: object) -> None:
    pattern = target.faces[0].pattern  # type: ignore[attr-defined]
    size = (pattern.cols, pattern.rows)
    flags = det._cv_flags(det.DetectorOptions())
    groups: dict[str, list[tuple[bool, float, bool, float]]] = {"small": [], "large": []}
    for im in images:
        got = _sb_then_classic(im, size, flags.classic)
        if got is None:
            continue
        spacing, ok_c, t_c, t_s = got
        key = "small" if spacing < SMALL_SPACING_PX else "large"
        groups[key].append((ok_c, t_c, True, t_s))
    print("3. full resolution, boards the sector-based detector finds:")
    for key, rows in groups.items():
        if not rows:
            continue
        r = np.array(rows, float)
        fail = r[:, 0] == 0
        fail_ms = f"{1e3 * r[fail, 1].mean():.1f}" if fail.any() else "-"
        print(f"   {key} (spacing {'<' if key == 'small' else '>='} "
              f"{SMALL_SPACING_PX:g} px), {len(r)} images: classic finds "
              f"{int(r[:, 0].sum())} in {1e3 * r[:, 1].mean():.1f} ms mean (its failures "
              f"{fail_ms} ms), sb {1e3 * r[:, 3].mean():.1f} ms mean")


def cross_ratios(images: list[np.ndarray], target: object) -> None:
    classic = det.DetectorOptions(method="classic", max_cross_ratio_error=0.0)
    sb = det.DetectorOptions(method="sb", max_cross_ratio_error=0.0)
    pattern = target.faces[0].pattern  # type: ignore[attr-defined]
    agree, disagree, sb_errs = [], [], []
    for im in images[::2]:
        a = det.detect(im, target, options=classic)  # type: ignore[arg-type]
        b = det.detect(im, target, options=sb)  # type: ignore[arg-type]
        if a is None or b is None:
            continue
        err = det.grid_cross_ratio_error(a.image_points.reshape(pattern.rows, pattern.cols, 2))
        sb_errs.append(det.grid_cross_ratio_error(
            b.image_points.reshape(pattern.rows, pattern.cols, 2)))
        off = float(np.linalg.norm(a.image_points - b.image_points, axis=1).max())
        (agree if off <= 1.0 else disagree).append(err)
    print(f"4. cross-ratio error of refined grids ({len(agree) + len(disagree)} images): "
          f"classic agreeing with sb (<= 1 px): max {max(agree):.3f}; sb: max "
          f"{max(sb_errs):.3f}; classic disagreeing: "
          f"{', '.join(f'{e:.3f}' for e in sorted(disagree)) or 'none'} "
          f"(limit {det.DetectorOptions().max_cross_ratio_error:g})")


def second_opinion_crop(images: list[np.ndarray], target: object) -> None:
    """5. The sector-based second opinion on refused classic grids: whole image vs crop."""
    pattern = target.faces[0].pattern  # type: ignore[attr-defined]
    opts = det.DetectorOptions()
    size = (pattern.cols, pattern.rows)
    rows = []
    for im in images:
        found, corners = cv2.findChessboardCorners(im, size, flags=det._cv_flags(opts).classic)
        if not found or det._refined_grid(im, pattern, opts, np.asarray(corners, float).reshape(
                -1, 2), "classic") is not None:
            continue
        raw = np.asarray(corners, float).reshape(-1, 2)
        t0 = time.perf_counter()
        ok, whole = cv2.findChessboardCornersSB(im, size, flags=det._cv_flags(opts).sb)
        t1 = time.perf_counter()
        near = det._find_sb_near(im, pattern, opts, raw)
        t2 = time.perf_counter()
        if not ok or near is None:
            rows.append((t1 - t0, t2 - t1, float("nan")))
            continue
        a = det._refined_grid(im, pattern, opts, np.asarray(whole, float).reshape(-1, 2), "sb")
        b = det._refined_grid(im, pattern, opts, near, "sb")
        diff = float("nan") if a is None or b is None else float(np.abs(a[0] - b[0]).max())
        rows.append((t1 - t0, t2 - t1, diff))
    if not rows:
        print("5. second opinion: no classic grid refused")
        return
    t_whole, t_crop, diffs = (np.array(c) for c in zip(*rows, strict=True))
    print(f"5. second opinion on {len(rows)} refused classic grids: sector-based search on the "
          f"whole image {1e3 * np.mean(t_whole):.1f} ms mean, on the crop around the grid "
          f"{1e3 * np.mean(t_crop):.1f} ms; refined corners of the two differ by at most "
          f"{np.nanmax(diffs) if np.isfinite(diffs).any() else float('nan'):.3f} px "
          f"({int(np.isnan(diffs).sum())} with one of them not found)")


def board_less_looks(lefts: list[tuple[int, np.ndarray]], truth: Truth, n: int = 30) -> None:
    """6. A stream's look at a frame without the board, with and without the whole-image
    sector-based search (``SB_PROBE_INTERVAL_NS``), against a look at the frame itself."""
    from bench_board_absent import blur_board

    target = truth.target()
    opts = det.DetectorOptions(coarse_scale=0.5)
    times: dict[str, list[float]] = {"with the board": [], "without, sb": [],
                                     "without, no sb": []}
    for f, (_, img) in zip(truth.frames[::20][:n], lefts[::20][:n], strict=False):
        if len(f.left.uv) < 2:
            continue
        empty = blur_board(img, f.left.uv)
        for name, image, hint in (("with the board", img, det.DetectionHint()),
                                  ("without, sb", empty, det.DetectionHint()),
                                  ("without, no sb", empty, det.DetectionHint(sb_probe_ns=0))):
            t0 = time.process_time()
            det.detect_next(image, target, hint, options=opts,  # type: ignore[arg-type]
                            stamp_ns=1)
            times[name].append(time.process_time() - t0)
    print(f"6. a stream's look at {len(times['with the board'])} left frames, CPU: " + ", ".join(
        f"{k} {1e3 * float(np.mean(v)):.1f} ms" for k, v in times.items()))


def thorough_by_spacing(images: list[np.ndarray], target: object) -> None:
    """7. The classic search without FAST_CHECK vs the sector-based one, by spacing."""
    pattern = target.faces[0].pattern  # type: ignore[attr-defined]
    size = (pattern.cols, pattern.rows)
    flags = det._cv_flags(det.DetectorOptions())
    bins = [(0, 8), (8, 10), (10, 12), (12, 16), (16, 20), (20, 1e9)]
    rows: dict[tuple[float, float], list[tuple[bool, float, bool, float]]] = {b: [] for b in bins}
    for im in images[::3]:
        got = _sb_then_classic(im, size, flags.classic_full, time.process_time)
        if got is None:
            continue
        spacing, ok_c, t_c, t_s = got
        for b in bins:
            if b[0] <= spacing < b[1]:
                rows[b].append((ok_c, t_c, True, t_s))
    print("7. full resolution, boards the sector-based detector finds, by corner spacing: "
          "the classic search without FAST_CHECK vs the sector-based one (CPU)")
    for (lo, hi), r in rows.items():
        if not r:
            continue
        a = np.array(r, float)
        label = f"{lo:.0f}-{hi:.0f} px" if hi < 1e9 else f">= {lo:.0f} px"
        print(f"   {label:>9s}, {len(a):3d} images: classic finds {int(a[:, 0].sum()):3d} in "
              f"{1e3 * a[:, 1].mean():6.1f} ms mean, {1e3 * a[:, 1].max():7.1f} max; sb "
              f"{1e3 * a[:, 3].mean():5.1f} ms mean, {1e3 * a[:, 3].max():6.1f} max")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--resolution", choices=sorted(RIGS), default="640x480")
    args = ap.parse_args()
    args.render_seconds = args.duration  # bench_offline's bag: one render, never repeated
    bag = bag_path(args)
    truth = read_truth(bag / "truth.yaml")
    target = truth.target()
    lefts: list[tuple[int, np.ndarray]] = []
    images: list[np.ndarray] = []
    for raw in iter_raw(bag, [LEFT, RIGHT]):
        img = decode_image(raw.data, raw.msgtype)
        images.append(img.array)
        if raw.topic == LEFT:
            lefts.append((img.stamp_ns, img.array))
    print(f"bag {bag.name}: {len(lefts)} stereo frames")
    motion_gate(lefts, target)
    coarse_by_spacing(images, target)
    classic_vs_sb(images, target)
    cross_ratios(images, target)
    second_opinion_crop(images, target)
    board_less_looks(lefts, truth)
    thorough_by_spacing(images, target)


if __name__ == "__main__":
    main()
