"""The batched pose fit (batch_pose.BatchReprojection.fit) against another checkout's.

Tracks the ArUco scene of ``tracker_equivalence.py`` (4 bodies, 24 frames, causal mode)
with this checkout, keeps every call of the batched fit, and gives the same calls to the
fit of ``--code DIR`` (another checkout's ``calib_ros/tracking/batch_pose.py``, imported
from its file): once as called (every body of the frame in one batch) and once body by
body (a batch of one). Prints, per output, the largest difference relative to the
output's largest magnitude, the discrete outputs that differ (counts, degrees of freedom,
consistency, inlier sets) and the largest position and rotation difference in the
standard deviations of the other checkout's covariance. Also this checkout's fit of the
whole batch against its fit body by body (each body is fitted on its own: bit for bit),
the fit's CPU time per frame (``time.thread_time``, median of 7 runs of every call) for
both checkouts, and with ``--import-cost`` the cold and warm import of this checkout's
tracker with its compiled kernels (a fresh ``NUMBA_CACHE_DIR``, then the same again).

Run: ``OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_pose_kernel.py --code DIR``
``[--import-cost]`` (about half a minute; the cold import some seconds more).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from calib_ros.synth.rig import default_rig
from calib_ros.synth.tracking import tracking_scene
from calib_ros.tracking.batch_pose import BatchReprojection
from calib_ros.tracking.tracker import Tracker, TrackerOptions

FIELDS = ("R", "t", "covariance", "chi2", "rms_px", "inset_px", "twist_px")
DISCRETE = ("n_obs", "dof", "consistent", "inliers")


def _module(code: Path) -> ModuleType:
    path = code / "calib_ros" / "tracking" / "batch_pose.py"
    spec = importlib.util.spec_from_file_location("other_batch_pose", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def _calls() -> list[tuple[tuple[Any, ...], dict[str, Any], Any]]:
    rig = default_rig()
    scene = tracking_scene(markers="aruco", n_frames=24, n_bodies=4, rig=rig)
    tracker = Tracker(rig.left, rig.right, rig.R, rig.T, scene.bodies,
                      options=TrackerOptions(mode="causal"))
    assert tracker._batch is not None
    fit = tracker._batch.fit
    calls = []

    def recording(*a: Any, **k: Any) -> Any:
        out = fit(*a, **k)
        calls.append((a, k, out))
        return out

    tracker._batch.fit = recording  # type: ignore[method-assign]
    for i in range(len(scene)):
        tracker.process(int(scene.left_stamps_ns[i]), *scene.render_frame(i))
    return calls


def _one_body(a: tuple[Any, ...], k: dict[str, Any], b: int
              ) -> tuple[np.ndarray, tuple[Any, ...], dict[str, Any]]:
    model, uv, inward, body, n_left, R0, t0 = a
    rows = np.flatnonzero(body == b)
    n, A = k["undistorted"]
    kk = dict(k, s2=np.asarray(k["s2"])[b:b + 1], undistorted=(n[rows], A[rows]))
    return rows, (model[rows], uv[rows], inward[rows], np.zeros(len(rows), np.int64),
                  int(np.count_nonzero(rows < n_left)), R0[b:b + 1], t0[b:b + 1]), kk


class _Tally:
    def __init__(self) -> None:
        self.rel = dict.fromkeys(FIELDS, 0.0)
        self.flips = dict.fromkeys(DISCRETE, 0)
        self.sd = [0.0, 0.0]

    def add(self, ref: Any, new: Any, rows: np.ndarray | None = None, b: int = 0) -> None:
        def pick(x: np.ndarray, name: str) -> np.ndarray:
            if rows is None:
                return x
            return x[rows] if name == "inliers" else x[b:b + 1]

        for name in DISCRETE:
            self.flips[name] += int(np.count_nonzero(getattr(ref, name)
                                                     != pick(getattr(new, name), name)))
        for name in FIELDS:
            x, y = getattr(ref, name), pick(getattr(new, name), name)
            fin = np.isfinite(x) & np.isfinite(y)
            if fin.any():
                d = np.abs(x[fin] - y[fin]).max() / max(np.abs(x[fin]).max(), 1e-300)
                self.rel[name] = max(self.rel[name], float(d))
        sd = np.sqrt(np.einsum("bii->bi", ref.covariance))
        dt = np.abs(ref.t - pick(new.t, "t")) / sd[:, :3]
        dw = Rotation.from_matrix(pick(new.R, "R") @ ref.R.transpose(0, 2, 1)).as_rotvec()
        for i, v in enumerate((dt, np.abs(dw) / sd[:, 3:])):
            if np.isfinite(v).any():
                self.sd[i] = max(self.sd[i], float(np.nanmax(v)))

    def line(self, what: str) -> str:
        rel = ", ".join(f"{k} {v:.2g}" for k, v in self.rel.items())
        flips = ", ".join(f"{k} {v}" for k, v in self.flips.items())
        return (f"{what}:\n  largest relative difference: {rel}\n  discrete differences: "
                f"{flips}\n  largest difference in standard deviations: position "
                f"{self.sd[0]:.2g}, rotation {self.sd[1]:.2g}")


def _cpu_per_frame(fit: Any, calls: list[tuple[tuple[Any, ...], dict[str, Any], Any]]
                   ) -> float:
    runs = []
    for _ in range(7):
        t = time.thread_time()
        for _ in range(20):
            for a, k, _out in calls:
                fit(*a, **k)
        runs.append((time.thread_time() - t) / (20 * len(calls)))
    return 1e3 * float(np.median(runs))


def _import_cost(other: Path) -> str:
    code = "import time; t = time.perf_counter(); import calib_ros.tracking.tracker; " \
           "print(time.perf_counter() - t)"

    def seconds(env: dict[str, str]) -> float:
        return float(subprocess.run([sys.executable, "-c", code], env=env, check=True,
                                    capture_output=True, text=True).stdout)

    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        cold, warm = seconds(env), seconds(env)
        theirs = [seconds(dict(env, PYTHONPATH=str(other.resolve()))) for _ in range(2)][1]
    return (f"import of calib_ros.tracking.tracker: cold (every kernel compiled) {cold:.2f} s, "
            f"warm (from the cache) {warm:.2f} s; {other}'s (warm) {theirs:.2f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--code", type=Path, required=True, metavar="DIR")
    parser.add_argument("--import-cost", action="store_true")
    args = parser.parse_args()
    calls = _calls()
    other = _module(args.code)
    rig = default_rig()
    theirs = other.BatchReprojection(rig.left, rig.right, rig.R, rig.T)
    batch, single, self_single = _Tally(), _Tally(), _Tally()
    mine = BatchReprojection(rig.left, rig.right, rig.R, rig.T)
    for a, k, new in calls:
        batch.add(theirs.fit(*a, **k), new)
        for b in range(len(a[5])):
            rows, a1, k1 = _one_body(a, k, b)
            single.add(theirs.fit(*a1, **k1), new, rows, b)
            self_single.add(mine.fit(*a1, **k1), new, rows, b)
    print(f"{len(calls)} frames, {sum(len(a[5]) for a, _, _ in calls)} body fits; "
          f"{args.code} against this checkout")
    print(batch.line("its fit of each frame's batch"))
    print(single.line("its fit body by body"))
    print(self_single.line("this checkout's fit body by body against its batch"))
    print(f"fit CPU per frame: this checkout {_cpu_per_frame(mine.fit, calls):.3f} ms, "
          f"{args.code} {_cpu_per_frame(theirs.fit, calls):.3f} ms")
    if args.import_cost:
        print(_import_cost(args.code))


if __name__ == "__main__":
    main()
