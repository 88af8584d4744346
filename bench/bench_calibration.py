"""Our calibration engine against OpenCV's best recipe, on the very same frames.

Run: ``.venv/bin/python bench/bench_calibration.py [--seeds 3] [--frames 40] [--repeat 2]
[--bag DIR ...]``

For each seed a stereo chessboard bag is rendered with ``calib-ros synth calibration``
(``--frames 40 --rate 1``: stills, one board pose a second; cached in ``bench/_data/`` by
its arguments) or the bags given by ``--bag`` are used (e.g. ``bags/stereo_chessboard``).
All frames are decoded once into memory (not timed), then, single process:

- ours: ``calib_ros.calibration.detection.detect`` (default options) on every image, then
  ``calibrate_stereo`` (plumb_bob, k3 fixed, zero skew, robust; quality gate off).
- OpenCV, four detection recipes, each followed by OpenCV's solver
  (``calibrateCamera`` per camera, then ``stereoCalibrate`` with
  ``CALIB_USE_INTRINSIC_GUESS``: joint refinement of both cameras and the rig; all with
  ``CALIB_FIX_K3`` and criteria (COUNT+EPS, 100, 1e-10)):
  ``classic+sp11`` = ``findChessboardCorners`` (default flags) + ``cornerSubPix``
  half-window (11, 11), criteria (COUNT+EPS, 30, 1e-3) as in OpenCV's tutorial;
  ``classic+sp5`` the same with (5, 5); ``sb`` = ``findChessboardCornersSB``
  (NORMALIZE_IMAGE); ``sb+acc`` the same with ``CALIB_CB_ACCURACY``.
  "OpenCV best" is the recipe with the smallest mean intrinsic error (sum of |error| of
  fx, fy, cx, cy of both cameras) over the seeds.
- crossed: our solver on each OpenCV recipe's corners, OpenCV's solver on our corners,
  so that detection and solve effects are separated.

OpenCV may label a chessboard grid in a rotated/mirrored order; its corners are put in
the target's order by choosing, among the grid's symmetric labellings, the one nearest
to the true projections (a relabelling only: no corner moves), so that a wrong order
does not stand in for poor accuracy. Only pairs found in both images are used.

Printed: per combination RMS reprojection error (ours: over inliers; OpenCV: its return
value, all points), epipolar error computed the ROS way for every combination
(``stereoRectify`` with zero disparity, ``undistortPoints(R=R1, P=P1)``, per-view RMS of
y_left - y_right, mean over views; ours' own Newton-undistorted figure too), |error|
against truth of fx, fy, cx, cy per camera, baseline (mm) and rig rotation (deg),
corner RMS against the true projections, wall times (best of ``--repeat`` runs: the
machine is shared), ours/OpenCV ratios (mean ± sample
standard deviation over seeds), and whether the target of issue 3 is met: accuracy equal
or better than OpenCV's best recipe at no more than 1.5x its time. Not a test.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from calib_ros.calibration.calibrate import CalibrationOptions, QualityGate, calibrate_stereo  # noqa: E402
from calib_ros.calibration.detection import DetectorOptions, detect  # noqa: E402
from calib_ros.core.observations import Detection  # noqa: E402
from calib_ros.core.rotation import rotation_angle  # noqa: E402
from calib_ros.core.targets import ChessboardPattern, Target  # noqa: E402
from calib_ros.io.bags import read_stereo  # noqa: E402
from calib_ros.io.images import to_gray8  # noqa: E402
from calib_ros.io.truth import Truth, read_truth  # noqa: E402

FloatArray = NDArray[np.float64]
Gray = NDArray[np.uint8]
Pair = tuple[Detection, Detection]

DATA = ROOT / "bench" / "_data"
#: OpenCV solver: plumb_bob with k3 fixed (our default), explicit criteria.
CV_FLAGS = cv2.CALIB_FIX_K3
CV_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10)
#: cornerSubPix criteria of OpenCV's calibration tutorial.
TUTORIAL_SUBPIX = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 1e-3)
TIME_TARGET = 1.5


# ----------------------------------------------------------------------------- data


def bag_for_seed(seed: int, args: argparse.Namespace) -> Path:
    """The rendered bag of one seed, cached in bench/_data by its arguments."""
    name = (f"calib_f{args.frames}_r{args.rate:g}_n{args.noise:g}_b{args.blur:g}_s{seed}")
    out = DATA / name
    if (out / "truth.yaml").exists() and (out / "metadata.yaml").exists():
        return out
    DATA.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "calib_ros", "synth", "calibration", "--out", str(out),
           "--frames", str(args.frames), "--rate", str(args.rate), "--seed", str(seed),
           "--board", "chessboard", "--noise", str(args.noise), "--blur", str(args.blur),
           "--force", "--no-progress"]
    print(f"rendering {out.name} ...", file=sys.stderr)
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    return out


@dataclass(frozen=True, slots=True)
class Frames:
    """Decoded gray stereo frames of one bag and their truth."""

    bag: Path
    images: list[tuple[Gray, Gray, int]]
    truth: Truth
    true_uv: dict[int, tuple[dict[int, FloatArray], dict[int, FloatArray]]]


def load_frames(bag: Path) -> Frames:
    truth = read_truth(bag / "truth.yaml")
    if truth.board.get("type") != "chessboard":
        raise SystemExit(f"{bag}: the OpenCV recipes need a chessboard bag, "
                         f"this one has a {truth.board.get('type')}")
    images = [(to_gray8(f.left.array, f.left.encoding), to_gray8(f.right.array, f.right.encoding),
               f.stamp_ns) for f in read_stereo(bag)]
    true_uv = {f.stamp_ns: ({int(i): uv for i, uv in zip(f.left.ids, f.left.uv, strict=True)},
                            {int(i): uv for i, uv in zip(f.right.ids, f.right.uv, strict=True)})
               for f in truth.frames}
    return Frames(bag, images, truth, true_uv)


# ----------------------------------------------------------------------------- detection


@dataclass(frozen=True, slots=True)
class Detected:
    """Pairs found in both images by one recipe, with its time and corner accuracy."""

    pairs: list[Pair]
    time_s: float
    images_found: int
    images: int
    corner_rms_px: float
    relabelled: int


def labellings(pattern: ChessboardPattern, corners: FloatArray) -> list[FloatArray]:
    """The orders of an OpenCV grid that keep its shape: identity, 180 deg, two mirrors."""
    grid = corners.reshape(pattern.rows, pattern.cols, 2)
    return [g.reshape(-1, 2) for g in (grid, grid[::-1, ::-1], grid[:, ::-1], grid[::-1, :])]


def label_by_truth(pattern: ChessboardPattern, corners: FloatArray,
                    true_uv: dict[int, FloatArray]) -> tuple[FloatArray, bool]:
    """Reorder OpenCV's corners to the target's ids (nearest labelling to the truth)."""
    ids = [i for i in range(pattern.cols * pattern.rows) if i in true_uv]
    ref = np.array([true_uv[i] for i in ids])
    cands = labellings(pattern, corners)
    errs = [float(np.mean(np.linalg.norm(c[ids] - ref, axis=1))) for c in cands]
    k = int(np.argmin(errs))
    return cands[k], k != 0


Finder = Callable[[Gray], "FloatArray | None"]


def cv_classic(pattern: ChessboardPattern, half: int) -> Finder:
    size = (pattern.cols, pattern.rows)

    def find(gray: Gray) -> FloatArray | None:
        found, corners = cv2.findChessboardCorners(gray, size)  # default flags
        if not found or corners is None:
            return None
        corners = cv2.cornerSubPix(gray, corners, (half, half), (-1, -1), TUTORIAL_SUBPIX)
        return np.asarray(corners, float).reshape(-1, 2)
    return find


def cv_sb(pattern: ChessboardPattern, *, accuracy: bool) -> Finder:
    size = (pattern.cols, pattern.rows)
    flags = cv2.CALIB_CB_NORMALIZE_IMAGE | (cv2.CALIB_CB_ACCURACY if accuracy else 0)

    def find(gray: Gray) -> FloatArray | None:
        found, corners = cv2.findChessboardCornersSB(gray, size, flags=flags)
        if not found or corners is None:
            return None
        return np.asarray(corners, float).reshape(-1, 2)
    return find


def _corner_sq_errors(det: Detection, true_uv: dict[int, FloatArray]) -> FloatArray:
    ref = np.array([true_uv[int(i)] for i in det.point_ids])
    return np.sum((det.image_points - ref) ** 2, axis=1)


def run_cv_recipe(frames: Frames, pattern: ChessboardPattern, finder: Finder,
                  repeat: int = 1) -> Detected:
    """Time one OpenCV recipe over all images (best of ``repeat``); label afterwards."""
    elapsed = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        raw = [(finder(left), finder(right), stamp) for left, right, stamp in frames.images]
        elapsed = min(elapsed, time.perf_counter() - t0)
    size = frames.truth.left.image_size
    pairs: list[Pair] = []
    sq: list[FloatArray] = []
    relabelled = 0
    found = 0
    for cl, cr, stamp in raw:
        found += (cl is not None) + (cr is not None)
        dets = []
        for c, truth_uv in ((cl, frames.true_uv[stamp][0]), (cr, frames.true_uv[stamp][1])):
            if c is None:
                dets.append(None)
                continue
            pts, flipped = label_by_truth(pattern, c, truth_uv)
            relabelled += flipped
            d = Detection(pts, np.arange(len(pts)), size, stamp_ns=stamp)
            sq.append(_corner_sq_errors(d, truth_uv))
            dets.append(d)
        if dets[0] is not None and dets[1] is not None:
            pairs.append((dets[0], dets[1]))
    return Detected(pairs, elapsed, found, 2 * len(raw),
                    float(np.sqrt(np.mean(np.concatenate(sq)))) if sq else float("nan"),
                    relabelled)


def run_ours(frames: Frames, target: Target, repeat: int = 1) -> Detected:
    options = DetectorOptions()
    elapsed = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        raw = [(detect(l, target, options=options, stamp_ns=s),
                detect(r, target, options=options, stamp_ns=s)) for l, r, s in frames.images]
        elapsed = min(elapsed, time.perf_counter() - t0)
    sq = [_corner_sq_errors(d, frames.true_uv[d.stamp_ns][k])
          for dl, dr in raw for k, d in enumerate((dl, dr)) if d is not None]
    found = sum((dl is not None) + (dr is not None) for dl, dr in raw)
    pairs = [(dl, dr) for dl, dr in raw if dl is not None and dr is not None]
    return Detected(pairs, elapsed, found, 2 * len(raw),
                    float(np.sqrt(np.mean(np.concatenate(sq)))) if sq else float("nan"), 0)


# ----------------------------------------------------------------------------- solvers


@dataclass(frozen=True, slots=True, eq=False)
class Solution:
    K1: FloatArray
    D1: FloatArray
    K2: FloatArray
    D2: FloatArray
    R: FloatArray
    T: FloatArray
    rms_px: float
    own_epipolar_px: float
    time_s: float


def solve_ours(pairs: Sequence[Pair], target: Target, repeat: int = 1) -> Solution:
    options = CalibrationOptions(gate=QualityGate(enabled=False))
    elapsed = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        st = calibrate_stereo(list(pairs), target, options=options)
        elapsed = min(elapsed, time.perf_counter() - t0)
    return Solution(st.left.camera.K, st.left.camera.D, st.right.camera.K, st.right.camera.D,
                    st.R, st.T, st.rms_px, st.epipolar_px, elapsed)


def solve_cv(pairs: Sequence[Pair], target: Target, size: tuple[int, int],
             repeat: int = 1) -> Solution:
    obj = [target.points_for_ids(a.point_ids).astype(np.float32) for a, _ in pairs]
    il = [a.image_points.astype(np.float32).reshape(-1, 1, 2) for a, _ in pairs]
    ir = [b.image_points.astype(np.float32).reshape(-1, 1, 2) for _, b in pairs]
    elapsed = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        _, K1, D1, _, _ = cv2.calibrateCamera(obj, il, size, None, None, flags=CV_FLAGS,
                                              criteria=CV_CRITERIA)
        _, K2, D2, _, _ = cv2.calibrateCamera(obj, ir, size, None, None, flags=CV_FLAGS,
                                              criteria=CV_CRITERIA)
        out = cv2.stereoCalibrate(obj, il, ir, K1, D1, K2, D2, size,
                                  flags=CV_FLAGS | cv2.CALIB_USE_INTRINSIC_GUESS,
                                  criteria=CV_CRITERIA)
        elapsed = min(elapsed, time.perf_counter() - t0)
    rms, K1, D1, K2, D2, R, T = out[:7]
    return Solution(K1, D1.ravel(), K2, D2.ravel(), R, T.ravel(), float(rms), float("nan"),
                    elapsed)


def epipolar_ros(sol: Solution, pairs: Sequence[Pair], size: tuple[int, int]) -> float:
    """ROS camera_calibration's epipolar error: mean over views of per-view RMS dy (px)."""
    R1, R2, P1, P2, *_ = cv2.stereoRectify(sol.K1, sol.D1, sol.K2, sol.D2, size, sol.R,
                                           sol.T.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY,
                                           alpha=0)
    per_view = []
    for dl, dr in pairs:
        _, il, ir = np.intersect1d(dl.point_ids, dr.point_ids, return_indices=True)
        yl = cv2.undistortPoints(dl.image_points[il].reshape(-1, 1, 2), sol.K1, sol.D1,
                                 R=R1, P=P1).reshape(-1, 2)[:, 1]
        yr = cv2.undistortPoints(dr.image_points[ir].reshape(-1, 1, 2), sol.K2, sol.D2,
                                 R=R2, P=P2).reshape(-1, 2)[:, 1]
        per_view.append(float(np.sqrt(np.mean((yl - yr) ** 2))))
    return float(np.mean(per_view))


def metrics(sol: Solution, det: Detected, truth: Truth, size: tuple[int, int],
            det_time_s: float) -> dict[str, float]:
    m: dict[str, float] = {"rms_px": sol.rms_px,
                           "epi_ros_px": epipolar_ros(sol, det.pairs, size),
                           "epi_own_px": sol.own_epipolar_px}
    intr = 0.0
    for side, K, cam in (("L", sol.K1, truth.left), ("R", sol.K2, truth.right)):
        for name, est, tv in (("fx", K[0, 0], cam.fx), ("fy", K[1, 1], cam.fy),
                              ("cx", K[0, 2], cam.cx), ("cy", K[1, 2], cam.cy)):
            m[f"{side} {name}"] = abs(float(est) - float(tv))
            intr += m[f"{side} {name}"]
    m["intrinsics_sum"] = intr
    m["baseline_mm"] = 1000 * abs(float(np.linalg.norm(sol.T)) - truth.baseline)
    m["rotation_deg"] = float(np.degrees(rotation_angle(sol.R @ truth.R.T)))
    m["corner_rms_px"] = det.corner_rms_px
    m["pairs"] = float(len(det.pairs))
    m["detect_s"] = det_time_s
    m["solve_s"] = sol.time_s
    m["total_s"] = det_time_s + sol.time_s
    return m


# ----------------------------------------------------------------------------- one bag

RECIPES = ("classic+sp11", "classic+sp5", "sb", "sb+acc")


def finders(pattern: ChessboardPattern) -> dict[str, Finder]:
    return {"classic+sp11": cv_classic(pattern, 11), "classic+sp5": cv_classic(pattern, 5),
            "sb": cv_sb(pattern, accuracy=False), "sb+acc": cv_sb(pattern, accuracy=True)}


def warm_up(frames: Frames, target: Target, pattern: ChessboardPattern) -> None:
    """First calls of each detector (caches, lazy initialisation), not timed."""
    left = frames.images[0][0]
    detect(left, target)
    for f in finders(pattern).values():
        f(left)


def bench_bag(frames: Frames, repeat: int = 1) -> dict[str, dict[str, float]]:
    """All combinations on one bag: {combination: metrics}; times are best of ``repeat``."""
    target = frames.truth.target()
    pattern = target.faces[0].pattern
    size = frames.truth.left.image_size
    warm_up(frames, target, pattern)
    rp = repeat
    ours = run_ours(frames, target, rp)
    cv = {name: run_cv_recipe(frames, pattern, f, rp) for name, f in finders(pattern).items()}
    out: dict[str, dict[str, float]] = {}
    out["ours"] = metrics(solve_ours(ours.pairs, target, rp), ours, frames.truth, size,
                          ours.time_s)
    out["cv solver on ours"] = metrics(solve_cv(ours.pairs, target, size, rp), ours,
                                       frames.truth, size, ours.time_s)
    for name, det in cv.items():
        m = metrics(solve_cv(det.pairs, target, size, rp), det, frames.truth, size, det.time_s)
        m["relabelled"] = float(det.relabelled)
        m["found"] = float(det.images_found)
        out[f"cv {name}"] = m
        out[f"ours solver on {name}"] = metrics(solve_ours(det.pairs, target, rp), det,
                                                frames.truth, size, det.time_s)
    out["ours"]["found"] = float(ours.images_found)
    out["ours"]["images"] = float(ours.images)
    return out


# ----------------------------------------------------------------------------- report


def _stats(runs: Sequence[dict[str, dict[str, float]]], combo: str,
           key: str) -> tuple[float, float]:
    vals = np.array([r[combo].get(key, np.nan) for r in runs], float)
    sd = float(np.std(vals, ddof=1)) if len(vals) > 1 else 0.0
    return float(np.mean(vals)), sd


def _cell(mean: float, sd: float, prec: int, n: int) -> str:
    if not np.isfinite(mean):
        return "-"
    return f"{mean:.{prec}f}" + (f" ±{sd:.{prec}f}" if n > 1 else "")


ROWS = [("rms_px", "RMS reprojection (px)", 3), ("epi_ros_px", "epipolar, ROS way (px)", 4),
        ("epi_own_px", "epipolar, ours' own (px)", 4),
        ("corner_rms_px", "corner RMS vs truth (px)", 3)] + [
    (f"{s} {n}", f"|err| {n} {'left' if s == 'L' else 'right'} (px)", 3)
    for s in ("L", "R") for n in ("fx", "fy", "cx", "cy")] + [
    ("intrinsics_sum", "sum of the 8 |err| (px)", 3), ("baseline_mm", "|err| baseline (mm)", 4),
    ("rotation_deg", "err rotation (deg)", 4), ("pairs", "stereo pairs used", 1),
    ("detect_s", "detection time (s)", 3), ("solve_s", "solve time (s)", 3),
    ("total_s", "total time (s)", 3)]


def print_report(runs: Sequence[dict[str, dict[str, float]]], bags: Sequence[Path]) -> bool:
    n = len(runs)
    best = min(RECIPES, key=lambda r: _stats(runs, f"cv {r}", "intrinsics_sum")[0])
    cols = ["ours", f"cv {best}", f"ours solver on {best}", "cv solver on ours"]
    heads = ["ours", f"OpenCV {best}", f"our solve+cv {best}", "cv solve+our det"]
    w = 22
    print(f"\n{n} bag(s): {', '.join(b.name for b in bags)}; "
          f"OpenCV {cv2.__version__} with {cv2.getNumThreads()} threads; mean ± sd over bags")
    print(f"{'':28s}" + "".join(f"{h:>{w}s}" for h in heads) + f"{'ours/cv':>9s}")
    for key, label, prec in ROWS:
        cells = [_cell(*_stats(runs, c, key), prec, n) for c in cols]
        mo, mb = _stats(runs, "ours", key)[0], _stats(runs, f"cv {best}", key)[0]
        ratio = f"{mo / mb:.2f}" if np.isfinite(mo) and np.isfinite(mb) and mb > 0 else "-"
        print(f"{label:28s}" + "".join(f"{c:>{w}s}" for c in cells) + f"{ratio:>9s}")

    print("\nAll OpenCV detection recipes (mean over bags): with OpenCV's solver | our solver")
    hdr = ("recipe", "found", "relab", "corner px", "det s", "total s", "intr sum", "base mm",
           "rot deg", "epi px", "intr sum*", "base mm*", "epi px*")
    print("".join(f"{h:>11s}" for h in hdr))
    for r in ("ours", *RECIPES):
        a = "ours" if r == "ours" else f"cv {r}"
        b = "cv solver on ours" if r == "ours" else f"ours solver on {r}"
        images = _stats(runs, "ours", "images")[0]
        vals = [f"{_stats(runs, a, 'found')[0]:.0f}/{images:.0f}",
                f"{_stats(runs, a, 'relabelled')[0]:.1f}" if r != "ours" else "-",
                f"{_stats(runs, a, 'corner_rms_px')[0]:.3f}",
                f"{_stats(runs, a, 'detect_s')[0]:.2f}",
                f"{_stats(runs, a, 'total_s')[0]:.2f}",
                f"{_stats(runs, a, 'intrinsics_sum')[0]:.3f}",
                f"{_stats(runs, a, 'baseline_mm')[0]:.4f}",
                f"{_stats(runs, a, 'rotation_deg')[0]:.4f}",
                f"{_stats(runs, a, 'epi_ros_px')[0]:.4f}",
                f"{_stats(runs, b, 'intrinsics_sum')[0]:.3f}",
                f"{_stats(runs, b, 'baseline_mm')[0]:.4f}",
                f"{_stats(runs, b, 'epi_ros_px')[0]:.4f}"]
        print(f"{r:>11s}" + "".join(f"{v:>11s}" for v in vals))
    print("  (* = the other solver on the same corners: ours' row uses OpenCV's solver, "
          "OpenCV's rows ours)")

    checks = [(k, label) for k, label in (("intrinsics_sum", "intrinsics (sum of |err|)"),
                                          ("baseline_mm", "baseline"),
                                          ("rotation_deg", "rotation"),
                                          ("epi_ros_px", "epipolar (ROS way)"))]
    ok_all = True
    print(f"\nTarget (issue 3): accuracy >= OpenCV best ({best}) at <= {TIME_TARGET}x its time")
    for key, label in checks:
        mo, mb = _stats(runs, "ours", key)[0], _stats(runs, f"cv {best}", key)[0]
        wins = sum(r["ours"][key] <= r[f"cv {best}"][key] for r in runs)
        ok = mo <= mb
        ok_all &= ok
        print(f"  {label:28s} ours {mo:.4f}  OpenCV {mb:.4f}  ratio {mo / mb:5.2f}  "
              f"better on {wins}/{n} bags  {'met' if ok else 'NOT met'}")
    to, tb = _stats(runs, "ours", "total_s")[0], _stats(runs, f"cv {best}", "total_s")[0]
    ok_t = to <= TIME_TARGET * tb
    print(f"  {'time (detect + solve)':28s} ours {to:.3f} s  OpenCV {tb:.3f} s  "
          f"ratio {to / tb:5.2f}  (limit {TIME_TARGET})  {'met' if ok_t else 'NOT met'}")
    fastest = min(RECIPES, key=lambda r: _stats(runs, f"cv {r}", "total_s")[0])
    tf = _stats(runs, f"cv {fastest}", "total_s")[0]
    worse = [label for key, label in checks
             if _stats(runs, "ours", key)[0] > _stats(runs, f"cv {fastest}", key)[0]]
    print(f"  (for reference, the fastest OpenCV recipe {fastest}: {tf:.3f} s, ours/it "
          f"{to / tf:.2f}; ours less accurate than it on: {', '.join(worse) or 'nothing'})")
    met = ok_all and ok_t
    print(f"  => target {'MET' if met else 'NOT MET'} (wall times on a shared 2-core machine)")
    return met


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bag", type=Path, nargs="+", help="chessboard bag(s) with truth.yaml "
                   "instead of rendering (e.g. bags/stereo_chessboard)")
    p.add_argument("--seeds", type=int, default=3, help="rendered bags, seeds 0..N-1")
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--rate", type=float, default=1.0)
    p.add_argument("--noise", type=float, default=1.5, help="grey levels (synth default)")
    p.add_argument("--blur", type=float, default=0.6, help="px (synth default)")
    p.add_argument("--repeat", type=int, default=2, help="times are the best of N runs "
                   "(the machine is shared; results are deterministic)")
    args = p.parse_args()
    bags = args.bag or [bag_for_seed(s, args) for s in range(args.seeds)]
    runs = []
    for bag in bags:
        frames = load_frames(bag)
        t0 = time.perf_counter()
        r = bench_bag(frames, max(1, args.repeat))
        o, c = r["ours"], r["cv classic+sp11"]
        print(f"{bag.name}: {len(frames.images)} frames; ours {o['pairs']:.0f} pairs, "
              f"{o['total_s']:.2f} s, intr sum {o['intrinsics_sum']:.3f} px; cv classic+sp11 "
              f"{c['pairs']:.0f} pairs, {c['total_s']:.2f} s, intr sum "
              f"{c['intrinsics_sum']:.3f} px ({time.perf_counter() - t0:.0f} s)",
              file=sys.stderr)
        runs.append(r)
    print_report(runs, bags)
    return 0


if __name__ == "__main__":
    sys.exit(main())
