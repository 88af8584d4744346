"""The thesis's vanishing-point solver experiment (METHODS.md sections 6.3 and 8), reproduced.

Run: ``.venv/bin/python bench/bench_vanishing.py [--seed 0] [--noise 0.5] [--tau 1.0]``

A synthetic 9 x 7 chessboard seen by an 800 px camera (640 x 480) with a tilt that puts
the row and column vanishing points a few thousand pixels away; its corners get
Gaussian pixel noise. A total-least-squares line is fitted to every row and every
column (:func:`calib_ros.calibration.vanishing.fit_line`). On those same lines, each family's
vanishing point p (pixels) minimizes F(p) = sum_i d_i(p)^2, d_i the distance of p to
line i (:func:`calib_ros.calibration.vanishing.line_distances_px`), with three solvers started
from the image centre:

(a) Levenberg-Marquardt with a *fixed* damping mu = tau * max(diag(J^T J)) and a
    forward-difference Jacobian (step 1e-6 px), every step accepted, stopped when
    ||h|| <= eps2 (||x|| + eps2) or after 100000 iterations: the thesis's solver;
(b) adaptive-damping trust-region LM (``scipy.optimize.least_squares``);
(c) Nelder-Mead (``scipy.optimize.minimize``).

Printed side by side: the objective reached, the iterations and the function
evaluations. The thesis found (a) stopping far above (c) (13.35 vs 7.45, and 5.36 vs
4.82); (b) must reach the lowest objective in the fewest iterations, otherwise the
script exits with status 1.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares, minimize

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from calib_ros.calibration.vanishing import fit_line, grid_families, line_distances_px
from calib_ros.core.rotation import rotvec_to_matrix

FloatArray = NDArray[np.float64]

K = np.array([[800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]])
IMAGE_SIZE = (640, 480)
START = np.array([320.0, 240.0])


@dataclass(frozen=True, slots=True)
class SolverRun:
    """One solver on one family: objective F reached, iterations, evaluations, time."""

    solver: str
    family: str
    objective: float
    iterations: int
    nfev: int
    seconds: float
    point_px: tuple[float, float]


def board_lines(*, seed: int = 0, noise_px: float = 0.5) -> dict[str, FloatArray]:
    """(L, 3) TLS lines of the rows and of the columns of a noisy synthetic board image."""
    rng = np.random.default_rng(seed)
    rows, cols, square = 7, 9, 0.03
    j, i = np.meshgrid(np.arange(cols), np.arange(rows))
    B = np.column_stack([j.ravel() * square, i.ravel() * square, np.zeros(rows * cols)])
    R = rotvec_to_matrix(np.array([0.35, -0.25, 0.05]))
    t = np.array([0.0, 0.0, 0.5]) - R @ np.array([(cols - 1) * square / 2,
                                                  (rows - 1) * square / 2, 0.0])
    p = (B @ R.T + t) @ K.T
    uv = p[:, :2] / p[:, 2:] + rng.normal(0.0, noise_px, (len(B), 2))
    fam = grid_families(uv.reshape(rows, cols, 2))
    return {"rows": np.array([fit_line(s).line for s in fam.rows]),
            "columns": np.array([fit_line(s).line for s in fam.columns])}


def fixed_damping_lm(fun: Callable[[FloatArray], FloatArray], x0: FloatArray, *,
                     tau: float = 1.0, step: float = 1e-6, eps2: float = 1e-8,
                     k_max: int = 100_000) -> tuple[FloatArray, int, int]:
    """The thesis's LM: constant mu, forward differences, every step accepted.

    Hand-written on purpose (no library ships a fixed-damping LM): it is the baseline
    METHODS.md section 8 warns against.

    Returns:
        (x, iterations, function evaluations).
    """
    x = np.asarray(x0, float).copy()
    n = len(x)
    nfev = 0
    mu = None
    for k in range(1, k_max + 1):
        f = fun(x)
        J = np.empty((len(f), n))
        for c in range(n):
            dx = np.zeros(n)
            dx[c] = step
            J[:, c] = (fun(x + dx) - f) / step
        nfev += 1 + n
        A = J.T @ J
        if mu is None:
            mu = tau * float(np.max(np.diag(A)))
        h = np.linalg.solve(A + mu * np.eye(n), -J.T @ f)
        x = x + h
        if np.linalg.norm(h) <= eps2 * (np.linalg.norm(x) + eps2):
            return x, k, nfev
    return x, k_max, nfev


def run_benchmark(*, seed: int = 0, noise_px: float = 0.5, tau: float = 1.0,
                  k_max: int = 100_000) -> list[SolverRun]:
    """All three solvers on both families; see the module docstring."""
    runs = []
    for family, lines in board_lines(seed=seed, noise_px=noise_px).items():

        def fun(p: FloatArray, lines: FloatArray = lines) -> FloatArray:
            return line_distances_px(lines, p)

        def F(p: FloatArray, fun: Callable[[FloatArray], FloatArray] = fun) -> float:
            return float(np.sum(fun(p) ** 2))

        t0 = time.perf_counter()
        x, it, nfev = fixed_damping_lm(fun, START, tau=tau, k_max=k_max)
        runs.append(SolverRun("fixed-mu LM (thesis)", family, F(x), it, nfev,
                              time.perf_counter() - t0, (float(x[0]), float(x[1]))))
        t0 = time.perf_counter()
        sol = least_squares(fun, START, method="trf", x_scale="jac", xtol=1e-12,
                            ftol=1e-12, gtol=1e-12)
        runs.append(SolverRun("adaptive LM (least_squares)", family, F(sol.x),
                              int(sol.njev or sol.nfev), int(sol.nfev),
                              time.perf_counter() - t0, (float(sol.x[0]), float(sol.x[1]))))
        t0 = time.perf_counter()
        nm = minimize(F, START, method="Nelder-Mead",
                      options={"xatol": 1e-8, "fatol": 1e-12, "maxiter": k_max,
                               "maxfev": 4 * k_max})
        runs.append(SolverRun("Nelder-Mead", family, float(nm.fun), int(nm.nit),
                              int(nm.nfev), time.perf_counter() - t0,
                              (float(nm.x[0]), float(nm.x[1]))))
    return runs


def adaptive_wins(runs: list[SolverRun]) -> bool:
    """True when least_squares has the lowest objective (to 1e-9 relative) and the
    fewest iterations in every family."""
    ok = True
    for family in dict.fromkeys(r.family for r in runs):
        rs = [r for r in runs if r.family == family]
        ad = next(r for r in rs if r.solver.startswith("adaptive"))
        others = [r for r in rs if r is not ad]
        ok &= all(ad.objective <= o.objective * (1 + 1e-9) + 1e-12 for o in others)
        ok &= all(ad.iterations < o.iterations for o in others)
    return ok


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise", type=float, default=0.5, help="corner noise (px)")
    parser.add_argument("--tau", type=float, default=1.0,
                        help="fixed damping mu = tau * max diag(J^T J) of solver (a)")
    parser.add_argument("--k-max", type=int, default=100_000)
    args = parser.parse_args(argv)
    runs = run_benchmark(seed=args.seed, noise_px=args.noise, tau=args.tau,
                         k_max=args.k_max)
    print(f"{'family':8s} {'solver':28s} {'objective F (px^2)':>20s} {'iterations':>10s} "
          f"{'nfev':>8s} {'time s':>8s}  vanishing point (px)")
    for r in runs:
        print(f"{r.family:8s} {r.solver:28s} {r.objective:20.10f} {r.iterations:10d} "
              f"{r.nfev:8d} {r.seconds:8.3f}  ({r.point_px[0]:.2f}, {r.point_px[1]:.2f})")
    ok = adaptive_wins(runs)
    print("adaptive LM reaches the lowest objective in the fewest iterations: "
          + ("yes" if ok else "NO"))
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
