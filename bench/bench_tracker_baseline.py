"""Tracking accuracy on rendered scenes no test uses, against a careful baseline, same frames.

Renders the pendulum + helix scene (2 bodies x 4 ArUco markers, 640x480, 30 Hz) with seeds
no test uses, clean and with 30 % of the marker images hidden (each marker left out of each
camera's image with probability 0.3, per frame), and runs on the same frames:

- ``ours``: ``calib_ros.tracking.track_bag``'s pipeline and defaults (the reprojection ML
  pose on every image point of either camera; centered local-cubic kinematics over 0.35 s);
- ``triangulation``: the previous defaults (``pose_fit='triangulation'``: markers seen by
  both cameras only; centered local-quadratic kinematics over 0.25 s): "today";
- ``baseline``: the careful independent baseline: the same ArUco detections and sub-pixel
  settings, the ML stereo rigid fit over the marker centres seen by both cameras, and
  Savitzky-Golay kinematics (scipy.signal.savgol_filter, window 9 frames, order 2, on the
  positions and the sign-continuous quaternion; omega = 2 q_dot q*, alpha = 2 q_ddot q*,
  world frame) over runs of consecutive tracked frames.

Prints per scene and body: frames tracked, frames with velocities, position RMSE (mm),
rotation RMSE (deg), angular velocity and acceleration RMSE, position NEES and the fraction
inside the 95 % ellipsoid, the same of the rotation (``rot_nees``, ``rot_in95``: its error
about the world axes against the covariance's rotation block), and for the angular velocity
and acceleration, the velocity and the acceleration the fraction of errors (per axis) within
2 sigma (``*_2s``) and the RMS of error / sigma (``*_z``: 1 when honest, below 1 when the
sigmas are too large); then the ratios ours / baseline. ``--split`` prints, for ``ours``,
each derivative's error split into the noise and the local fit's truncation bias (the same
fit on the true poses at the same stamps), the bias term of the sigmas against the true
bias, and the noise's RMS error / sigma with the noise from the poses' covariances (the
default, METHODS.md eq. 21c) and from the windows' residual variances. ``--live`` adds
``ours live``: the same poses with the tracker's live kinematics options (TrackerOptions:
causal, 0.25 s, quadratic), whose every estimate is at its window's end. Rendering is the
slow part (about 2 s a frame): ``--cache DIR`` keeps the frames between runs.

Run: ``.venv/bin/python bench/bench_tracker_baseline.py [--frames 60] [--cache /tmp/bt]
[--seeds 1101 1102] [--split] [--live]``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from bench_tracker import pose_nees
from scipy.signal import savgol_filter
from scipy.stats import chi2

from calib_ros.core.rotation import matrix_to_quaternion, rotation_angle
from calib_ros.synth.tracking import TrackingScene, tracking_scene
from calib_ros.tracking.api import _trajectories
from calib_ros.tracking.export import euler_parameters
from calib_ros.tracking.kinematics import estimate_trajectory
from calib_ros.tracking.tracker import FrameResult, Tracker, TrackerOptions

SEEDS = (1101, 1102)
CHI2_95 = float(chi2.ppf(0.95, 3))


def frames_of(scene: TrackingScene, cache: Path | None, tag: str) -> list[tuple[np.ndarray,
                                                                               np.ndarray]]:
    out = []
    for i in range(len(scene)):
        f = cache / f"{tag}_{i:03d}.npz" if cache is not None else None
        if f is not None and f.is_file():
            d = np.load(f)
            out.append((d["left"], d["right"]))
            continue
        left, right = scene.render_frame(i)
        if f is not None:
            np.savez_compressed(f, left=left, right=right)
        out.append((left, right))
    return out


def track(scene: TrackingScene, frames: list, pose_fit: str) -> list[FrameResult]:
    rig = scene.rig
    tracker = Tracker(rig.left, rig.right, rig.R, rig.T, scene.bodies,
                      options=TrackerOptions(pose_fit=pose_fit))
    return [tracker.process(int(scene.left_stamps_ns[i]), left, right)
            for i, (left, right) in enumerate(frames)]


def savgol_kinematics(stamps: np.ndarray, R: np.ndarray, t: np.ndarray, dt: float
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(stamps, omega, alpha) by Savitzky-Golay on runs of >= 9 consecutive frames."""
    keep_s, om, al = [], [], []
    gaps = np.flatnonzero(np.diff(stamps) > 1.5 * dt * 1e9) + 1
    for run in np.split(np.arange(len(stamps)), gaps):
        if len(run) < 9:
            continue
        e = euler_parameters(np.array([matrix_to_quaternion(r) for r in R[run]]))
        e_d = savgol_filter(e, 9, 2, deriv=1, delta=dt, axis=0)
        e_dd = savgol_filter(e, 9, 2, deriv=2, delta=dt, axis=0)
        e_s = savgol_filter(e, 9, 2, axis=0)
        e_s /= np.linalg.norm(e_s, axis=1, keepdims=True)
        conj = e_s * np.array([1.0, -1.0, -1.0, -1.0])
        # omega = 2 e_dot (x) e*, alpha = 2 (e_ddot (x) e* + e_dot (x) e_dot*) (vector parts)
        w = 2.0 * _qmul(e_d, conj)[:, 1:]
        a = 2.0 * (_qmul(e_dd, conj) + _qmul(e_d, e_d * np.array([1.0, -1, -1, -1])))[:, 1:]
        edge = slice(4, len(run) - 4)  # the filter's ends extrapolate: left out
        keep_s.append(stamps[run][edge])
        om.append(w[edge])
        al.append(a[edge])
    if not keep_s:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(keep_s), np.concatenate(om), np.concatenate(al)


def _qmul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product row by row, scalar first."""
    w = p[:, 0] * q[:, 0] - np.einsum("ij,ij->i", p[:, 1:], q[:, 1:])
    v = p[:, :1] * q[:, 1:] + q[:, :1] * p[:, 1:] + np.cross(p[:, 1:], q[:, 1:])
    return np.concatenate([w[:, None], v], axis=1)


def _rmse(e: np.ndarray) -> float:
    e = np.asarray(e, float).reshape(-1, 3)
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1)))) if len(e) else float("nan")


def evaluate(scene: TrackingScene, results: list[FrameResult], *, savgol: bool,
             window_s: float = 0.35, degree: int = 3, mode: str = "centered"
             ) -> list[dict[str, float]]:
    rows = []
    stamps_all = np.asarray(scene.left_stamps_ns)
    if not savgol:
        trajs = _trajectories(results, scene.bodies, mode=mode, window_s=window_s,
                              degree=degree)
    for k in range(len(scene.bodies)):
        tr_idx = [i for i, r in enumerate(results) if r.bodies[k].tracked]
        pos = [results[i].bodies[k].t_world_body - scene.state(i, k).position for i in tr_idx]
        rot = [rotation_angle(results[i].bodies[k].R_world_body @ scene.state(i, k).R.T)
               for i in tr_idx]
        both = np.array([pose_nees(b.R_world_body, b.t_world_body, b.covariance, s.R,
                                   s.position)
                         for b, s in ((results[i].bodies[k], scene.state(i, k))
                                      for i in tr_idx)]).reshape(-1, 2)
        nees, rot_nees = both[:, 0], both[:, 1]
        d = {"tracked": len(tr_idx) / len(results), "position_mm": 1e3 * _rmse(np.array(pos)),
             "rotation_deg": float(np.degrees(np.sqrt(np.mean(np.square(rot))))),
             "nees": float(np.mean(nees)), "in95": float(np.mean(nees <= CHI2_95)),
             "rot_nees": float(np.mean(rot_nees)),
             "rot_in95": float(np.mean(rot_nees <= CHI2_95))}
        if savgol:
            st = stamps_all[tr_idx]
            R = np.array([results[i].bodies[k].R_world_body for i in tr_idx])
            t = np.array([results[i].bodies[k].t_world_body for i in tr_idx])
            ks, w, a = savgol_kinematics(st, R, t, 1.0 / scene.rate_hz)
            idx = np.searchsorted(stamps_all, ks)
            sig_w = sig_a = None
        else:
            tr = trajs[k]
            if tr is None:  # too few tracked frames for any estimate
                tr = estimate_trajectory([], np.zeros((0, 3, 3)), np.zeros((0, 3)))
            idx = np.searchsorted(stamps_all, tr.stamps_ns)
            w, a = tr.angular_velocities, tr.angular_accelerations
            sig_w, sig_a = tr.sigmas[:, 4], tr.sigmas[:, 5]
        tw = np.array([scene.state(i, k).angular_velocity for i in idx]).reshape(-1, 3)
        ta = np.array([scene.state(i, k).angular_acceleration for i in idx]).reshape(-1, 3)
        d["with_velocity"] = len(idx) / len(results)
        d["omega"] = _rmse(w - tw)
        d["alpha"] = _rmse(a - ta)
        errors = {"omega": (w - tw, sig_w), "alpha": (a - ta, sig_a)}
        if not savgol:
            errors["v"] = (tr.velocities - np.array(
                [scene.state(i, k).velocity for i in idx]).reshape(-1, 3), tr.sigmas[:, 2])
            errors["a"] = (tr.accelerations - np.array(
                [scene.state(i, k).acceleration for i in idx]).reshape(-1, 3), tr.sigmas[:, 3])
        for key in ("omega", "alpha", "v", "a"):
            e, sig = errors.get(key, (None, None))
            d[f"{key}_2s"], d[f"{key}_z"] = _honesty(e, sig)
        rows.append(d)
    return rows


def _honesty(e: np.ndarray | None, sig: np.ndarray | None) -> tuple[float, float]:
    """(fraction of |e| <= 2 sigma, RMS of e / sigma) per axis; NaN without sigmas."""
    if e is None or sig is None or not len(e):
        return float("nan"), float("nan")
    return float(np.mean(np.abs(e) <= 2 * sig)), float(np.sqrt(np.mean((e / sig) ** 2)))


def split_errors(scene: TrackingScene, results: list[FrameResult], *, window_s: float = 0.35,
                 degree: int = 3) -> list[str]:
    """Per body and derivative, the error split into noise and truncation bias (``--split``).

    The truncation bias is the same fit on the true poses at the tracked stamps (noise
    free); the noise part is the rest. Lines: RMS of the error, of the true bias, of the
    noise; RMS of the sigmas' bias term (eq. 21b);
    RMS noise / noise sigma with the noise from the poses' covariances (eq. 21c) and from
    the windows' pooled residual variances; the per-frame rotation error's lag-1
    autocorrelation (mean over the axes), which the residual variance cannot see.
    """
    from calib_ros.core.rotation import matrix_to_rotvec
    from calib_ros.tracking.kinematics import _estimate_at

    lines = []
    stamps_all = np.asarray(scene.left_stamps_ns)
    for k, body in enumerate(scene.bodies):
        tr_idx = [i for i, r in enumerate(results) if r.bodies[k].tracked]
        st = stamps_all[tr_idx]
        R = np.array([results[i].bodies[k].R_world_body for i in tr_idx])
        t = np.array([results[i].bodies[k].t_world_body for i in tr_idx])
        C = np.array([results[i].bodies[k].covariance for i in tr_idx])
        Rt = np.array([scene.state(i, k).R for i in tr_idx])
        tt = np.array([scene.state(i, k).position for i in tr_idx])
        opts = {"window_s": window_s, "degree": degree, "mode": "centered"}
        cov = estimate_trajectory(st, R, t, covariances=C, query_stamps_ns=stamps_all, **opts)
        res = estimate_trajectory(st, R, t, query_stamps_ns=cov.stamps_ns, **opts)
        clean = estimate_trajectory(st, Rt, tt, query_stamps_ns=cov.stamps_ns, **opts)
        # (M, 3, 6) the estimates' residual variances and bias terms, each noise source
        b_cov, b_res = (np.array([_estimate_at(st, R, t, int(q), window_s, degree, "centered",
                                               degree + 2, window_s / 4, None, sample_var)
                                  .residual_variances for q in cov.stamps_ns])
                        for sample_var in (np.diagonal(C, axis1=1, axis2=2), None))
        idx = np.searchsorted(stamps_all, cov.stamps_ns)
        w = np.array([matrix_to_rotvec(a @ b.T) for a, b in zip(R, Rt, strict=True)])
        ac1 = np.mean([np.corrcoef(w[:-1, j], w[1:, j])[0, 1] for j in range(3)])
        for name, field, row, sl, truth in (
                ("omega", "angular_velocities", 4, (1, slice(3, 6)), "angular_velocity"),
                ("alpha", "angular_accelerations", 5, (2, slice(3, 6)),
                 "angular_acceleration"),
                ("v", "velocities", 2, (1, slice(0, 3)), "velocity"),
                ("a", "accelerations", 3, (2, slice(0, 3)), "acceleration")):
            true = np.array([getattr(scene.state(i, k), truth) for i in idx])
            e = getattr(cov, field) - true
            bias = getattr(clean, field) - true
            noise = e - bias
            b2 = b_cov[:, sl[0], sl[1]]
            n_cov = cov.variances[:, row] - b2
            n_res = res.variances[:, row] - b_res[:, sl[0], sl[1]]
            lines.append(
                f"{body.name:9s} {name:5s} rms error {_rms(e):.4f} = truncation bias "
                f"{_rms(bias):.4f} (+) noise {_rms(noise):.4f}; bias term (eq. 21b) "
                f"{np.sqrt(np.mean(b2)):.4f}; noise / sigma rms: from covariances "
                f"{_rms(noise / np.sqrt(n_cov)):.2f}, from residuals "
                f"{_rms(noise / np.sqrt(n_res)):.2f}; rotation error lag-1 corr {ac1:.2f}")
    return lines


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--cache", type=Path, help="folder keeping rendered frames")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    parser.add_argument("--live", action="store_true",
                        help="also ours with the tracker's live kinematics (TrackerOptions)")
    parser.add_argument("--split", action="store_true",
                        help="the derivatives' errors split into noise and truncation bias")
    args = parser.parse_args()
    if args.cache is not None:
        args.cache.mkdir(parents=True, exist_ok=True)
    keys = ("tracked", "with_velocity", "position_mm", "rotation_deg", "omega", "alpha",
            "nees", "in95", "rot_nees", "rot_in95", "omega_2s", "alpha_2s", "v_2s", "a_2s",
            "omega_z", "alpha_z", "v_z", "a_z")
    print(f"{'scene':22s} {'body':9s} {'method':13s} " + " ".join(f"{k:>9s}" for k in keys))
    for seed in args.seeds:
        for hidden in (0.0, 0.3):
            scene = tracking_scene(n_frames=args.frames, seed=seed, n_bodies=2,
                                   hidden_fraction=hidden)
            frames = frames_of(scene, args.cache, f"s{seed}_h{int(100 * hidden)}")
            res = {m: track(scene, frames, f) for m, f in (("ours", "reprojection"),
                                                           ("triangulation", "triangulation"))}
            # triangulation: the previous defaults too (rigid fit, 0.25 s quadratic window)
            table = {"ours": evaluate(scene, res["ours"], savgol=False),
                     "triangulation": evaluate(scene, res["triangulation"], savgol=False,
                                               window_s=0.25, degree=2),
                     "baseline": evaluate(scene, res["triangulation"], savgol=True)}
            if args.live:  # the tracker's live kinematics options on the same poses
                live = TrackerOptions()
                table["ours live"] = evaluate(scene, res["ours"], savgol=False,
                                              window_s=live.window_s, degree=live.degree,
                                              mode=live.mode)
            name = f"seed {seed}, {int(100 * hidden)}% hidden"
            for k, body in enumerate(scene.bodies):
                for m, rows in table.items():
                    print(f"{name:22s} {body.name:9s} {m:13s} "
                          + " ".join(f"{rows[k][key]:9.4f}" for key in keys))
                b, o, t = table["baseline"][k], table["ours"][k], table["triangulation"][k]
                print(f"{name:22s} {body.name:9s} {'ratios':13s} ours/baseline omega "
                      f"{o['omega'] / b['omega']:.2f} alpha {o['alpha'] / b['alpha']:.2f}; "
                      f"ours/today alpha {o['alpha'] / t['alpha']:.2f}")
            if args.split:
                for line in split_errors(scene, res["ours"]):
                    print(f"{name:22s} split {line}")


if __name__ == "__main__":
    main()
