"""Are the reported sigmas honest? Disjoint halves of a real set, and renders against truth.

Run: ``.venv/bin/python bench/bench_uncertainty.py [--real DIR] [--splits 10] [--seeds 10]
[--frames 30] [--bags]``

1. Real halves. Every pair of the real stereo set (default the in-repo copy
   ``test/data/real/stereo_usb_640x480``: 8 x 11 chessboard, 12 mm) where
   ``calibration.detection.detect`` finds both boards is used; ``--splits`` random
   disjoint halves (seeded) are calibrated with ``calibrate_stereo`` (gate off) and, for
   fx, fy, cx, cy of both cameras and the baseline, z = (a - b) / sqrt(sigma_a^2 + sigma_b^2)
   is pooled over the splits. Printed per covariance estimator: the share of |z| <= 2
   (aim >= 85 %) and the largest |z| (aim <= 3.5); and the published baseline 49.30 mm
   against the full-set estimate in its sigmas.
2. Renders. ``--seeds`` scenes of ``synth.scenes.calibration_scene`` (the ``good``
   sequence of ``calib-ros synth calibration``, ``--frames`` stills, 9 x 6 board) are
   rendered in memory, detected and calibrated; z = (estimate - truth) / sigma over the
   same nine quantities (aim: 90-98 % of |z| <= 2), and the ratio of each sigma to the
   white-noise one (aim: within 1.5x).
3. ``--bags``: the quality-gate measures of the sample bags (``calib-ros calibrate --bag
   ... --no-gate --json``) beside their limits.

Estimators: ``model`` = sigma^2 (J^T J)^-1 (METHODS.md 8, ``sigma_model``); ``default`` =
what the library reports (eq. 11.2); and candidates computed from the same Jacobian and
residuals (captured from the final joint solve): ``sandwich`` = C_s of eq. 11.2 alone;
``floor`` = C_s floored by the model covariance in the Loewner order; ``inflate`` = the
model covariance times max(1, mean generalized ratio tr(C_m^-1 C_s) / p over the p
intrinsics and rig parameters). Not a test.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.sparse import csr_matrix

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import calib_ros.calibration.bundle as bundle  # noqa: E402
from calib_ros.calibration.calibrate import (  # noqa: E402
    CalibrationOptions,
    QualityGate,
    calibrate_stereo,
    projection_sigma,
)
from calib_ros.calibration.detection import detect  # noqa: E402
from calib_ros.calibration.uncertainty import view_clustered_covariance  # noqa: E402
from calib_ros.core.observations import Detection  # noqa: E402
from calib_ros.core.results import StereoCalibration  # noqa: E402
from calib_ros.core.targets import Target, chessboard  # noqa: E402

FloatArray = NDArray[np.float64]
Pair = tuple[Detection, Detection]
QUANTITIES = ("L fx", "L fy", "L cx", "L cy", "R fx", "R fy", "R cx", "R cy", "baseline")
PUBLISHED_BASELINE_M = 0.04930
NO_GATE = CalibrationOptions(gate=QualityGate(enabled=False))
PROJECTION: list[FloatArray] = []  # (median, worst) left, right of each solve, in order

# The final joint solve's problem, solution and Jacobian, for the candidate estimators.
_CAPTURED: list[tuple[object, FloatArray, csr_matrix | None]] = []
_solve = bundle._solve


def _capturing_solve(problem, x0, **kw):  # type: ignore[no-untyped-def]
    out = _solve(problem, x0, **kw)
    _CAPTURED.append((problem, out[0], problem.jacobian(out[0]) if out[1] is not None else None))
    return out


bundle._solve = _capturing_solve  # type: ignore[assignment]


def _candidates(problem, x: FloatArray, J: csr_matrix) -> dict[str, FloatArray]:  # type: ignore[no-untyped-def]
    r = problem.residuals(x)
    M, n = J.shape
    H = (J.T @ J).toarray()
    Hi = np.linalg.inv(H)
    Cm = Hi * (r @ r / (M - n))
    rows = np.concatenate([np.repeat(v, 2) for v in problem.view_idx])
    V = problem.n_views
    Cs = view_clustered_covariance(J, r, rows, V, Cm, pseudo_views=0.0)
    L = np.linalg.cholesky(Cm)
    A = np.linalg.solve(L, np.linalg.solve(L, Cs).T)
    lam, Q = np.linalg.eigh(0.5 * (A + A.T))
    floor = L @ ((Q * np.maximum(lam, 1.0)) @ Q.T) @ L.T
    g = np.r_[np.arange(problem.intr_slices[0].start, problem.rig_slice.stop)]
    k2 = np.trace(np.linalg.solve(Cm[np.ix_(g, g)], Cs[np.ix_(g, g)])) / len(g)
    return {"sandwich": Cs, "floor": floor, "inflate": Cm * max(1.0, k2)}


def _sigmas(problem, res: StereoCalibration, cov: FloatArray) -> FloatArray:  # type: ignore[no-untyped-def]
    out = []
    for c in range(2):
        names = problem.param_names(c)
        for p in ("fx", "fy", "cx", "cy"):
            i = problem.intr_slices[c].start + names.index(p)
            out.append(np.sqrt(cov[i, i]))
    u = res.T / np.linalg.norm(res.T)
    rig = cov[problem.rig_slice, problem.rig_slice]
    out.append(np.sqrt(u @ rig[3:, 3:] @ u))
    return np.array(out)


def projection(res: StereoCalibration) -> FloatArray:
    """(median, worst) projection sigma (px) of the left and the right camera (eq. 11.1)."""
    out = []
    for cal in (res.left, res.right):
        ps = projection_sigma(cal)
        out += [ps.median_px, ps.worst_px] if ps is not None else [np.nan, np.nan]
    return np.array(out)


def solve(pairs: Sequence[Pair], target: Target) -> tuple[FloatArray, dict[str, FloatArray]]:
    """Values of the nine quantities and their sigmas per estimator (and "projection")."""
    _CAPTURED.clear()
    res = calibrate_stereo(list(pairs), target, options=NO_GATE)
    problem, x, J = _CAPTURED[-1]
    values = np.array([res.left.camera.fx, res.left.camera.fy, res.left.camera.cx,
                       res.left.camera.cy, res.right.camera.fx, res.right.camera.fy,
                       res.right.camera.cx, res.right.camera.cy, res.baseline_m])
    sig = {"model": np.array([*(res.left.sigma_model[p] for p in ("fx", "fy", "cx", "cy")),
                              *(res.right.sigma_model[p] for p in ("fx", "fy", "cx", "cy")),
                              res.sigma_baseline_model_m]),
           "default": np.array([*(res.left.sigma[p] for p in ("fx", "fy", "cx", "cy")),
                                *(res.right.sigma[p] for p in ("fx", "fy", "cx", "cy")),
                                res.sigma_baseline_m])}
    for name, cov in _candidates(problem, x, J).items():
        sig[name] = _sigmas(problem, res, cov)
    PROJECTION.append(projection(res))
    return values, sig


def table(title: str, z: dict[str, list[FloatArray]],
          ratio: dict[str, list[FloatArray]] | None = None) -> None:
    print(f"\n{title}")
    print(f"{'estimator':10s} {'n':>4s} {'|z|<=2':>7s} {'max|z|':>7s}"
          + ("  sigma/model median  max" if ratio else ""))
    for name, zs in z.items():
        a = np.abs(np.concatenate(zs))
        line = f"{name:10s} {len(a):4d} {100 * np.mean(a <= 2):6.1f}% {a.max():7.2f}"
        if ratio:
            r = np.concatenate(ratio[name])
            line += f"  {np.median(r):18.2f} {r.max():5.2f}"
        print(line)


def real_halves(folder: Path, splits: int) -> None:
    target = chessboard(8, 11, 0.012)
    pairs = []
    for left in sorted((folder / "images").glob("leftPic*.jpg")):
        right = left.with_name(left.name.replace("left", "right"))
        dl = detect(cv2.imread(str(left)), target)
        dr = detect(cv2.imread(str(right)), target) if right.exists() else None
        if dl is not None and dr is not None:
            pairs.append((dl, dr))
    values, sig = solve(pairs, target)
    print(f"real set {folder}: {len(pairs)} pairs with both boards")
    print(f"{'':10s}" + "".join(f"{q:>10s}" for q in QUANTITIES))
    print(f"{'value':10s}" + "".join(f"{v:10.3f}" for v in values[:8])
          + f"{1000 * values[8]:10.3f}")
    for name, s in sig.items():
        print(f"{'s ' + name:10s}" + "".join(f"{v:10.3f}" for v in s[:8])
              + f"{1000 * s[8]:10.4f}")
    for name in ("model", "default"):
        zb = (values[8] - PUBLISHED_BASELINE_M) / sig[name][8]
        print(f"published baseline 49.30 mm: estimate {1000 * values[8]:.3f} mm, "
              f"z = {zb:+.2f} ({name} sigma)")
    gate = QualityGate()
    full = PROJECTION[-1]
    print(f"projection sigma (eq. 11.1) median / worst: left {full[0]:.2f} / {full[1]:.2f} px, "
          f"right {full[2]:.2f} / {full[3]:.2f} px (limits {gate.max_projection_sigma_median_px:g}"
          f" / {gate.max_projection_sigma_px:g})")
    PROJECTION.clear()
    rng = np.random.default_rng(0)
    z: dict[str, list[FloatArray]] = {}
    for _ in range(splits):
        perm = rng.permutation(len(pairs))
        half = len(pairs) // 2
        a = solve([pairs[i] for i in sorted(perm[:half])], target)
        b = solve([pairs[i] for i in sorted(perm[half:])], target)
        for name in a[1]:
            z.setdefault(name, []).append((a[0] - b[0]) / np.hypot(a[1][name], b[1][name]))
    table(f"real halves: {splits} random splits x 9 quantities, z = (a - b) / "
          "sqrt(sa^2 + sb^2)", z)
    if PROJECTION:
        p = np.array(PROJECTION)
        print(f"halves' largest projection sigma median / worst: "
              f"{np.nanmax(p[:, [0, 2]]):.2f} / {np.nanmax(p[:, [1, 3]]):.2f} px")


def renders(seeds: int, frames: int) -> None:
    from calib_ros.synth.rig import default_rig
    from calib_ros.synth.scenes import calibration_scene

    target = chessboard(9, 6, 0.03)
    rig = default_rig()
    truth = np.array([rig.left.fx, rig.left.fy, rig.left.cx, rig.left.cy, rig.right.fx,
                      rig.right.fy, rig.right.cx, rig.right.cy, float(np.linalg.norm(rig.T))])
    z: dict[str, list[FloatArray]] = {}
    ratio: dict[str, list[FloatArray]] = {}
    for seed in range(seeds):
        scene = calibration_scene(rig, target, n_frames=frames, rate_hz=1.0, seed=seed)
        pairs = []
        for i in range(len(scene)):
            left, right = scene.render_frame(i)
            dl, dr = detect(left, target, stamp_ns=i), detect(right, target, stamp_ns=i)
            if dl is not None and dr is not None:
                pairs.append((dl, dr))
        values, sig = solve(pairs, target)
        for name, s in sig.items():
            z.setdefault(name, []).append((values - truth) / s)
            ratio.setdefault(name, []).append(s / sig["model"])
        print(f"seed {seed}: {len(pairs)} pairs, z(default) "
              + " ".join(f"{v:+.1f}" for v in z["default"][-1]), flush=True)
    table(f"renders: {seeds} seeds x 9 quantities, z = (estimate - truth) / sigma", z, ratio)


def bags() -> None:
    print("\nquality-gate measures of the sample bags (calib-ros calibrate --no-gate --json)")
    for bag in ("stereo_chessboard", "stereo_charuco", "corner_chessboard",
                "fronto_chessboard"):
        run: Callable[..., subprocess.CompletedProcess[str]] = subprocess.run
        p = run([sys.executable, "-m", "calib_ros", "calibrate", "--bag", str(ROOT / "bags" / bag),
                 "--no-gate", "--json", "--no-report"], capture_output=True, text=True, cwd=ROOT)
        if p.returncode != 0:
            print(f"{bag}: exit {p.returncode}: {p.stderr.strip().splitlines()[-1]}")
            continue
        doc = json.loads(p.stdout)
        m, lim = doc["measures"], doc["measure_limits"]
        shown = [f"{k} {m[k]:.4g} ({'>=' if lim[k]['kind'] == 'min' else '<='} {lim[k]['limit']:g})"
                 for k in lim if lim[k]["kind"] != "advised_min"]
        print(f"{bag}: " + "; ".join(shown))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--real", type=Path, default=ROOT / "test/data/real/stereo_usb_640x480")
    ap.add_argument("--splits", type=int, default=10)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--bags", action="store_true", help="also the gate measures of bags/")
    args = ap.parse_args()
    real_halves(args.real, args.splits)
    if args.seeds:
        renders(args.seeds, args.frames)
    if args.bags:
        bags()


if __name__ == "__main__":
    main()
