"""The stereo solve alone: ``calibrate_stereo`` on 40 detected pairs against OpenCV's solver.

Run: ``.venv/bin/python bench/bench_solve.py [--seeds 0 1 2] [--frames 40] [--repeat 5]
[--stages]``.

Each seed's bag is the one of ``bench_calibration.py`` (``calib-ros synth calibration
--frames 40 --rate 1``, stills, rendered once into ``bench/_data/``). Our detector finds
the corners once (not timed); then, alternating in one process so that both see the
same machine load, ``--repeat`` times each:

- **ours**: ``calibrate_stereo`` (default options: plumb_bob, k3 fixed, robust; the
  quality gate off), and the count of bundle-adjustment solves and their evaluations;
- **OpenCV**: ``calibrateCamera`` x 2 + ``stereoCalibrate`` (``CALIB_USE_INTRINSIC_GUESS``,
  k3 fixed, criteria (COUNT+EPS, 100, 1e-10)) on the same corners.

BLAS runs single-threaded, as the command line runs it. Printed per seed: the median wall
time of each (and ours/OpenCV) and its CPU time (``time.process_time``: steadier than wall
time on a shared machine; all threads of the process), the sum of |error| of
fx, fy, cx, cy of both cameras, |baseline error| and the rotation error against the
truth, RMS; then the medians over seeds and the verdict on issue 16's target (the
40-view solve <= 0.3 s). Each seed's timed runs follow one untimed run (lazy imports).
``--stages``: the CPU time of each stage (closed form, bundle
adjustments and the solver's parts, outlier checks, epipolar error, gate) per run of the
last seed (the timers add a little). Not a test.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

# Single-threaded BLAS, as the command line and the nodes run it (calib_ros/cli/__init__.py);
# set before numpy loads. The environment wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_calibration import (  # noqa: E402
    bag_for_seed,
    load_frames,
    metrics,
    run_ours,
    solve_cv,
    solve_ours,
)

import calib_ros.calibration.bundle as bundle  # noqa: E402
from calib_ros.core.targets import target_from_description  # noqa: E402

TARGET_S = 0.3


def _counted_solves() -> list[int]:
    """Wrap bundle._solve to record each solve's function evaluations (one list per run)."""
    log: list[int] = []
    inner = bundle._solve

    def counting(*args, **kwargs):  # type: ignore[no-untyped-def]
        out = inner(*args, **kwargs)
        log.append(out[2])
        return out

    bundle._solve = counting  # type: ignore[assignment]
    return log


#: ``--stages``: (label, module, attribute) of the timed stages; nested ones are indented
#: (their time is part of the stage above). Absent attributes (other versions of the code,
#: e.g. the one before issue 16's third pass) are skipped.
STAGES = (
    ("closed form (homographies, Zhang, poses)", "calibrate", "_build_views"),
    ("bundle adjustments (refine)", "calibrate", "refine"),
    ("  solver (_solve)", "bundle", "_solve"),
    ("    residuals", "bundle", "_Problem.camera_residuals"),
    ("    Jacobian as a sparse matrix", "bundle", "_Problem.jacobian"),
    ("    Jacobian blocks", "bundle", "_Problem.camera_blocks"),
    ("    normal equations by view", "bundle", "_normal_equations"),
    ("    Schur steps", "bundle", "_schur_step"),
    ("    dense preconditioners", "bundle", "_full_preconditioner"),
    ("outlier checks (eq. 12.1)", "calibrate", "_outlier_masks"),
    ("outlier check of the LS fits", "calibrate", "_has_outliers"),
    ("epipolar error", "calibrate", "epipolar_error"),
    ("quality gate (disabled here: not run, or run and discarded)", "calibrate", "_gate"),
)


def _timed_stages() -> dict[str, list[float]]:
    """Wrap the :data:`STAGES` to add up their CPU time (``time.process_time``) per label."""
    import calib_ros.calibration.calibrate as calibrate

    modules = {"calibrate": calibrate, "bundle": bundle}
    spent: dict[str, list[float]] = {}
    for label, module, attr in STAGES:
        owner: object = modules[module]
        *path, name = attr.split(".")
        for part in path:
            owner = getattr(owner, part)
        inner = getattr(owner, name, None)
        if inner is None:
            continue
        spent[label] = []

        def timed(*a, _inner=inner, _log=spent[label], **k):  # type: ignore[no-untyped-def]
            t0 = time.process_time()
            try:
                return _inner(*a, **k)
            finally:
                _log.append(time.process_time() - t0)

        setattr(owner, name, timed)
    return spent


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--rate", type=float, default=1.0)
    p.add_argument("--noise", type=float, default=1.5)
    p.add_argument("--blur", type=float, default=0.6)
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--stages", action="store_true",
                   help="also the CPU time of each stage of calibrate_stereo (the last seed)")
    args = p.parse_args()
    solves = _counted_solves()
    stages = _timed_stages() if args.stages else {}
    rows = []
    for seed in args.seeds:
        frames = load_frames(bag_for_seed(seed, args))
        target = target_from_description(frames.truth.board)
        det = run_ours(frames, target)
        size = frames.images[0][0].shape[::-1]
        t_ours, t_cv, c_ours, c_cv, nfev = [], [], [], [], []
        sol = sol_cv = None
        solve_ours(det.pairs, target)  # once untimed: the first run imports scipy's Rotation
        for log in stages.values():
            log.clear()
        for _ in range(args.repeat):
            solves.clear()
            t0, c0 = time.perf_counter(), time.process_time()
            sol = solve_ours(det.pairs, target)
            t_ours.append(time.perf_counter() - t0)
            c_ours.append(time.process_time() - c0)
            nfev = list(solves)
            t0, c0 = time.perf_counter(), time.process_time()
            sol_cv = solve_cv(det.pairs, target, size)
            t_cv.append(time.perf_counter() - t0)
            c_cv.append(time.process_time() - c0)
        assert sol is not None and sol_cv is not None
        m = metrics(sol, det, frames.truth, size, 0.0)
        mc = metrics(sol_cv, det, frames.truth, size, 0.0)
        rows.append((seed, len(det.pairs), statistics.median(t_ours), statistics.median(t_cv),
                     nfev, m, mc, statistics.median(c_ours), statistics.median(c_cv)))
    print(f"calibrate_stereo vs OpenCV's solver on the same corners, median of {args.repeat}")
    print(f"{'seed':>4s}{'pairs':>6s}{'ours s':>8s}{'cv s':>7s}{'ratio':>7s}{'CPU s':>7s}{'cv':>6s}"
          f"  {'solves (nfev)':18s}"
          f"{'intr sum px':>12s}{'cv':>7s}{'base mm':>9s}{'cv':>8s}{'rot deg':>9s}{'cv':>8s}"
          f"{'rms px':>8s}")
    for seed, n, to, tc, nfev, m, mc, co, cc in rows:
        print(f"{seed:4d}{n:6d}{to:8.3f}{tc:7.3f}{to / tc:7.2f}{co:7.3f}{cc:6.3f}  {nfev!s:18s}"
              f"{m['intrinsics_sum']:12.3f}{mc['intrinsics_sum']:7.3f}{m['baseline_mm']:9.4f}"
              f"{mc['baseline_mm']:8.4f}{m['rotation_deg']:9.4f}{mc['rotation_deg']:8.4f}"
              f"{m['rms_px']:8.4f}")
    if stages:
        n = args.repeat
        print(f"stages of calibrate_stereo, seed {rows[-1][0]}: CPU s per run (mean of {n}; "
              f"indented: part of the line above); total {statistics.mean(c_ours):.3f}")
        for label, log in stages.items():
            print(f"  {label:60s} {len(log) / n:5.1f} calls  {sum(log) / n:.4f}")
    med = statistics.median(r[2] for r in rows)
    med_cv = statistics.median(r[3] for r in rows)
    cpu = statistics.median(r[7] for r in rows)
    cpu_cv = statistics.median(r[8] for r in rows)
    print(f"median over seeds: ours {med:.3f} s, OpenCV {med_cv:.3f} s (ratio {med / med_cv:.2f});"
          f" CPU ours {cpu:.3f} s, OpenCV {cpu_cv:.3f} s (ratio {cpu / cpu_cv:.2f}); target "
          f"(issue 16) <= {TARGET_S} s wall: {'met' if med <= TARGET_S else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
