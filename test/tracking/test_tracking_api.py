"""The tracking library API (track_bag -> TrackRun), the inverse-dynamics export against
analytic motions, and the Newton-Euler example against the analytic scene of the sample bag."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from calib_ros.core.errors import InputError
from calib_ros.core.rotation import matrix_to_quaternion, rotvec_to_matrix
from calib_ros.io.truth import tracking_truth_from_mapping
from calib_ros.synth.tracking import HelixMotion, PendulumMotion
from calib_ros.tracking import TrackRun, track_bag
from calib_ros.tracking.export import dynamics_export, euler_parameters
from calib_ros.tracking.kinematics import estimate_trajectory
from calib_ros.tracking.poses import CSV_COLUMNS, write_poses_csv

ROOT = Path(__file__).resolve().parents[2]
BAG = ROOT / "bags" / "tracking_aruco"


@pytest.fixture(scope="module")
def run() -> TrackRun:
    return track_bag(BAG, calibration=BAG, bodies=BAG / "bodies.yaml")


def test_track_bag_returns_the_run_with_errors_against_the_truth(run: TrackRun) -> None:
    assert run.cameras == "stereo" and run.frame_id == "left_camera_optical_frame"
    assert len(run.frames) == 30 and [t.name for t in run.tracks] == ["pendulum", "helix"]
    for t in run.tracks:
        e = t.errors
        assert t.n_tracked == 30 and not t.lost
        assert t.n_kinematics >= 26  # centered: all but the first and last frame or two
        assert e["position_rmse_m"] < 0.0015 and e["rotation_rmse_deg"] < 0.6
        # honest per-frame covariance: NEES near 3, most errors inside the 95 % ellipsoid
        assert 1.8 < e["position_nees"] < 4.5 and e["position_inside_95"] >= 0.9
        # honest derivative sigmas (rate sigmas include the truncation bias)
        for key in ("velocity_rmse_mps", "angular_velocity_rmse_radps", "accel_rmse_mps2",
                    "angular_accel_rmse_radps2"):
            assert e[f"{key}_within_2_sigma"] >= 0.85, (t.name, key, e)
    s = run.summary()
    assert s["bodies"]["helix"]["tracked"] == 30 and set(s["median_ms"]) >= {"detection"}


def test_bad_api_arguments_are_input_errors() -> None:
    with pytest.raises(InputError, match="no center_of_mass"):
        track_bag(BAG, calibration=BAG, bodies=BAG / "bodies.yaml", point="center_of_mass")
    with pytest.raises(InputError, match="gravity must be"):
        track_bag(BAG, calibration=BAG, bodies=BAG / "bodies.yaml", gravity=[0, 0, 0])
    with pytest.raises(InputError, match="mode must be"):
        track_bag(BAG, calibration=BAG, bodies=BAG / "bodies.yaml", mode="fast")


def _dense(motion: object, t: np.ndarray) -> dict[str, np.ndarray]:
    st = [motion.state(float(x)) for x in t]  # type: ignore[attr-defined]
    return {k: np.array([getattr(s, k) for s in st]) for k in (
        "R", "position", "velocity", "acceleration", "angular_velocity",
        "angular_acceleration")}


def test_export_matches_analytic_derivatives_of_a_helix() -> None:
    motion = HelixMotion(np.array([0.2, 0.05, 1.05]), 0.07, 2 * np.pi * 0.45, 0.05, np.eye(3),
                         np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]), 0.35, 0.25,
                         0.6, 0.9)
    t = np.arange(0, 2.0, 1 / 200)
    tr = _dense(motion, t)
    traj = estimate_trajectory((t * 1e9).astype(np.int64), tr["R"], tr["position"],
                               window_s=0.05, degree=3)
    c = np.array([0.01, -0.02, 0.03])
    ex = dynamics_export(traj, point_body=c, gravity=[0, 2, 0])
    idx = np.searchsorted((t * 1e9).astype(np.int64), ex.stamps_ns)
    R, w, al = tr["R"][idx], tr["angular_velocity"][idx], tr["angular_acceleration"][idx]
    r = np.einsum("mij,j->mi", R, c)
    vc = tr["velocity"][idx] + np.cross(w, r)
    ac = tr["acceleration"][idx] + np.cross(al, r) + np.cross(w, np.cross(w, r))
    np.testing.assert_allclose(ex.point_positions, tr["position"][idx] + r, atol=1e-6)
    np.testing.assert_allclose(ex.point_velocities, vc, atol=2e-4)
    np.testing.assert_allclose(ex.point_accelerations, ac, atol=2e-2)  # alpha: 0.2 %
    np.testing.assert_allclose(ex.point_velocities_body, np.einsum("mji,mj->mi", R, vc),
                               atol=2e-4)
    np.testing.assert_allclose(ex.angular_accelerations_body,
                               np.einsum("mji,mj->mi", R, al), atol=2e-2)
    np.testing.assert_allclose(ex.gravity, [0, 1, 0])
    # Euler parameters and their rates against central differences of the exact ones
    e = euler_parameters(np.array([matrix_to_quaternion(m) for m in tr["R"]]))
    de = np.gradient(e, t, axis=0)
    dde = np.gradient(de, t, axis=0)
    inner = slice(2, -2)
    np.testing.assert_allclose(ex.euler[inner], e[idx][inner], atol=1e-6)
    np.testing.assert_allclose(ex.euler_rates[inner], de[idx][inner], atol=2e-4)
    np.testing.assert_allclose(ex.euler_accelerations[inner], dde[idx][inner], atol=1e-2)
    np.testing.assert_allclose(np.sum(ex.euler**2, axis=1), 1.0, atol=1e-12)


def test_euler_parameters_stay_continuous_through_full_turns() -> None:
    t = np.arange(0, 3.0, 1 / 30)
    motion = PendulumMotion(np.zeros(3), np.array([0.0, 0.0, 1.0]), np.array([0.1, 0, 1.0]),
                            np.eye(3), 4.0, 0.3)  # swings +-229 degrees: through 180
    tr = _dense(motion, t)
    traj = estimate_trajectory((t * 1e9).astype(np.int64), tr["R"], tr["position"])
    ex = dynamics_export(traj)
    assert np.max(np.linalg.norm(np.diff(ex.euler, axis=0), axis=1)) < 0.3
    assert np.min(ex.euler[:, 0]) < -0.3  # the scalar part goes negative: not forced >= 0


def test_kinematics_across_a_short_occlusion_with_honest_sigmas() -> None:
    rng = np.random.default_rng(3)
    t = np.arange(0, 2.0, 1 / 30)
    motion = PendulumMotion(np.array([0, -0.4, 1.0]), np.array([0, 0, 1.0]),
                            np.array([0, 0, 1.0]), np.eye(3), 0.3, 0.7)
    tr = _dense(motion, t)
    keep = np.ones(len(t), bool)
    keep[30:34] = False  # 4 frames (0.13 s) hidden
    st = (t * 1e9).astype(np.int64)
    R = np.array([rotvec_to_matrix(rng.normal(0, 2e-3, 3)) @ m for m in tr["R"]])
    p = tr["position"] + rng.normal(0, 5e-4, tr["position"].shape)
    traj = estimate_trajectory(st[keep], R[keep], p[keep], query_stamps_ns=st)
    got = set(traj.stamps_ns.tolist())
    # every frame of the gap but its middle gets an estimate (poses within window_s / 4)
    assert sum(int(s) in got for s in st[30:34]) >= 2
    assert all(int(s) in got for s in st[26:38] if not 30 <= np.searchsorted(st, s) < 34)
    idx = np.searchsorted(st, traj.stamps_ns)
    err = np.abs(traj.angular_accelerations - tr["angular_acceleration"][idx])
    assert np.mean(err <= 2.5 * traj.sigmas[:, 5]) >= 0.85


def _analytic_wrench(truth: object, name: str, c: np.ndarray, mass: float, I: np.ndarray,
                     g: np.ndarray) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    st = truth.states[name]  # type: ignore[attr-defined]
    out = {}
    for i, s in enumerate(truth.stamps_ns):  # type: ignore[attr-defined]
        R, w, al = st["R"][i], st["angular_velocity"][i], st["angular_acceleration"][i]
        r = R @ c
        ac = st["acceleration"][i] + np.cross(al, r) + np.cross(w, np.cross(w, r))
        wb, alb = R.T @ w, R.T @ al
        out[int(s)] = (mass * (ac - g), I @ alb + np.cross(wb, I @ wb))
    return out


def test_newton_euler_example_against_the_analytic_scene(tmp_path: Path) -> None:
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        from newton_euler import G, newton_euler
    finally:
        sys.path.pop(0)
    bodies = yaml.safe_load((BAG / "bodies.yaml").read_text())
    com = {"pendulum": [0.01, 0.0, -0.02], "helix": [-0.005, 0.01, -0.015]}
    for b in bodies["bodies"]:
        b["center_of_mass"] = com[b["name"]]
    (tmp_path / "bodies.yaml").write_text(yaml.safe_dump(bodies))
    run = track_bag(BAG, calibration=BAG, bodies=tmp_path / "bodies.yaml",
                    point="center_of_mass", gravity=[0.0, 1.0, 0.0])
    paths = write_poses_csv(tmp_path / "csv", run)
    with open(paths[0]) as f:
        assert tuple(next(csv.reader(f))) == CSV_COLUMNS
    truth = tracking_truth_from_mapping(yaml.safe_load((BAG / "truth.yaml").read_text()))
    mass, I = 0.4, np.diag([2e-3, 3e-3, 4e-3])
    for path, track in zip(paths, run.tracks, strict=True):
        stamps, F, M = newton_euler(path, mass, I)
        assert len(stamps) >= 26
        exact = _analytic_wrench(truth, track.name, np.array(com[track.name]), mass, I,
                                 G * np.array([0.0, 1.0, 0.0]))
        F_true = np.array([exact[int(s)][0] for s in stamps])
        M_true = np.array([exact[int(s)][1] for s in stamps])
        inertial = F_true + mass * G * np.array([0.0, 1.0, 0.0])  # m a_c: the dynamic part
        f_err = np.sqrt(np.mean(np.sum((F - F_true) ** 2, axis=1)))
        m_err = np.sqrt(np.mean(np.sum((M - M_true) ** 2, axis=1)))
        f_sig = np.sqrt(np.mean(np.sum(inertial**2, axis=1)))
        m_sig = np.sqrt(np.mean(np.sum(M_true**2, axis=1)))
        assert f_err < 0.3 * f_sig, (track.name, f_err, f_sig)
        assert m_err < 0.5 * m_sig, (track.name, m_err, m_sig)


def test_track_bag_example_runs_without_ros(tmp_path: Path) -> None:
    block = ("import sys, runpy; sys.modules['rclpy'] = None; sys.argv = sys.argv[1:]; "
             "runpy.run_path(sys.argv[0], run_name='__main__')")
    res = subprocess.run([sys.executable, "-c", block, str(ROOT / "examples" / "track_bag.py"),
                          str(BAG), "--csv", str(tmp_path)], capture_output=True, text=True,
                         timeout=300, check=False)
    assert res.returncode == 0, res.stderr
    assert "pendulum: tracked 30/30" in res.stdout and "position RMSE" in res.stdout
    assert (tmp_path / "helix.csv").is_file()


def test_the_first_start_after_an_install_says_it_compiles(tmp_path: Path) -> None:
    # numba's cache for this Python beside the package: silent; none (a fresh install, or a
    # cache of another Python only): the warning that a minute of compiling follows
    from calib_ros.tracking import _compile_pending

    assert _compile_pending(tmp_path)  # no __pycache__ yet
    cache = tmp_path / "__pycache__"
    cache.mkdir()
    (cache / "batch_pose._fit_kernel-10.py39.nbi").write_bytes(b"")  # another Python's
    assert _compile_pending(tmp_path)
    tag = f"py{sys.version_info[0]}{sys.version_info[1]}"
    (cache / f"batch_pose._fit_kernel-10.{tag}.nbi").write_bytes(b"")
    assert not _compile_pending(tmp_path)
