"""Did a change to the tracker change its results? Dump every output, then compare.

Renders fixed scenes (4 ArUco bodies, 24 frames; 4 dot bodies, 12 frames), tracks them
twice over (the second pass after ``reset``) in causal mode, centered mode with a world
frame, and (ArUco) with a fixed pixel noise and the model's centres as observations, and
keeps per frame the points, their covariances, ids, the noise estimate and counters, and
per body status, reason, pose, quaternion, covariance, counts, chi-square and kinematics.

``dump FILE`` writes them (pickle) with the code on ``PYTHONPATH``; ``compare FILE`` runs
the same with the current code and prints the largest relative difference (per array,
relative to its largest magnitude), how many arrays differ at all and, per output, any
above 1e-9. Run before and after a change:

    PYTHONPATH=. .venv/bin/python bench/tracker_equivalence.py dump /tmp/before.pkl
    (change the code)
    PYTHONPATH=. .venv/bin/python bench/tracker_equivalence.py compare /tmp/before.pkl

(about half a minute, mostly rendering; not a test: it compares two versions of the code,
not the code against the truth).
"""

from __future__ import annotations

import argparse
import pickle
import re
from collections import defaultdict
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from calib_ros.synth.rig import default_rig
from calib_ros.synth.tracking import tracking_scene
from calib_ros.tracking.tracker import Tracker, TrackerOptions, WorldFrame

TOLERANCE = 1e-9


def _body_record(b: Any) -> dict[str, Any]:
    d = {"status": b.status, "reason": b.reason, "R": b.R_world_body, "t": b.t_world_body,
         "q": b.quaternion, "cov": b.covariance, "n": b.n_points, "rejected": b.rejected_ids,
         "rms": b.rms_m, "chi2": b.chi2, "kin_reason": b.kinematics_reason,
         "single": b.single_camera}
    k = b.kinematics
    if k is not None:
        d["kin"] = [k.stamp_ns, k.position, k.R, k.quaternion, k.velocity, k.acceleration,
                    k.angular_velocity, k.angular_acceleration, k.n_samples, k.variances,
                    k.residual_variances]
    return d


def run_all() -> dict[str, list[dict[str, Any]]]:
    """Every output of the tracker on the fixed scenes (module docstring)."""
    rig = default_rig()
    world = WorldFrame("world", Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix(),
                       np.array([0.1, -0.05, 0.9]))
    configs = {"causal": TrackerOptions(mode="causal"),
               "centered_world": TrackerOptions(mode="centered", world=world),
               "fixed_sigma_model": TrackerOptions(sigma_px=0.4,
                                                   fiducial_observations="model")}
    out: dict[str, list[dict[str, Any]]] = {}
    for markers, n in (("aruco", 24), ("dots", 12)):
        scene = tracking_scene(markers=markers, n_frames=n, n_bodies=4, rig=rig)
        frames = [scene.render_frame(i) for i in range(n)]
        for tag, opts in configs.items():
            if markers == "dots" and tag == "fixed_sigma_model":
                continue
            tracker = Tracker(rig.left, rig.right, rig.R, rig.T, scene.bodies, options=opts)
            records = []
            for rep in range(2):
                tracker.reset()
                for i, (left, right) in enumerate(frames):
                    r = tracker.process(int(scene.left_stamps_ns[i]) + rep * 10**10, left,
                                        right)
                    records.append({"points": r.points, "point_cov": r.point_covariances,
                                    "point_body": r.point_body, "point_ids": r.point_ids,
                                    "sigma_px": r.sigma_px, "counters": r.counters,
                                    "bodies": [_body_record(b) for b in r.bodies]})
            out[f"{markers}/{tag}"] = records
    return out


def _compare(a: Any, b: Any, path: str, stats: dict[str, Any]) -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _compare(a[k], b[k], f"{path}.{k}", stats)
    elif isinstance(a, list | tuple) and not isinstance(a, str):
        assert len(a) == len(b), f"{path}: {len(a)} vs {len(b)} items"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _compare(x, y, f"{path}[{i}]", stats)
    elif isinstance(a, float) or (isinstance(a, np.ndarray) and a.dtype.kind == "f"):
        x, y = np.asarray(a), np.asarray(b)
        assert x.shape == y.shape, f"{path}: shapes {x.shape} vs {y.shape}"
        fin = np.isfinite(x)
        assert np.array_equal(fin, np.isfinite(y)), f"{path}: non-finite entries differ"
        if not fin.any():
            return
        rel = float(np.abs(x[fin] - y[fin]).max() / max(np.abs(x[fin]).max(), 1e-300))
        stats["max"] = max(stats["max"], rel)
        stats["differ"] += rel > 0
        key = re.sub(r"\[\d+\]", "[]", path)
        if rel > TOLERANCE:
            stats["above"][key] = max(stats["above"][key], rel)
    elif isinstance(a, np.ndarray):
        assert np.array_equal(a, b), path
    else:
        assert a == b, f"{path}: {a!r} vs {b!r}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("action", choices=("dump", "compare"))
    parser.add_argument("file")
    args = parser.parse_args()
    results = run_all()
    if args.action == "dump":
        with open(args.file, "wb") as f:
            pickle.dump(results, f)
        print(f"wrote {sum(len(v) for v in results.values())} frame records to {args.file}")
        return
    with open(args.file, "rb") as f:
        reference = pickle.load(f)  # (a file this script wrote)
    stats: dict[str, Any] = {"max": 0.0, "differ": 0, "above": defaultdict(float)}
    _compare(reference, results, "", stats)
    print(f"largest relative difference {stats['max']:.3g}; arrays not bit-identical "
          f"{stats['differ']}; above {TOLERANCE:g}: "
          + (", ".join(f"{k} {v:.3g}" for k, v in stats["above"].items()) or "none"))


if __name__ == "__main__":
    main()
