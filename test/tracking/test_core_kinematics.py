"""Kinematics for inverse dynamics: local polynomial fits on SO(3) against analytic motion."""

from __future__ import annotations

from collections import deque
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib_ros.core.errors import InputError, NotEnoughSamplesError
from calib_ros.core.rotation import matrix_to_quaternion, rotvec_to_matrix
from calib_ros.tracking.kinematics import (
    KinematicsEstimator,
    estimate_trajectory,
    left_jacobian,
    left_jacobian_rate,
)
from calib_ros.tracking.local_poly import _fit_window
from calib_ros.tracking.so3 import _angular_rates_kernel

AXIS = np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)
R0 = rotvec_to_matrix([0.3, -0.2, 0.5])
A_RAD, W_PEND = 0.8, 2 * np.pi * 0.7  # pendulum theta(t) = A sin(w t)
HELIX_R, HELIX_W, HELIX_C = 0.3, 2 * np.pi * 0.5, 0.1


def _stamps(rng: np.random.Generator, seconds: float = 4.0, rate_hz: float = 30.0,
            drop: float = 0.12) -> np.ndarray:
    """30 Hz with +-3 ms jitter and ~12 % dropped frames (ns)."""
    t = np.arange(0.0, seconds, 1.0 / rate_hz)
    t = t + rng.uniform(-3e-3, 3e-3, len(t))
    t = t[rng.uniform(size=len(t)) > drop]
    return np.round(t * 1e9).astype(np.int64)


def _pendulum_helix(t: np.ndarray) -> dict[str, np.ndarray]:
    th = A_RAD * np.sin(W_PEND * t)
    thd = A_RAD * W_PEND * np.cos(W_PEND * t)
    thdd = -A_RAD * W_PEND**2 * np.sin(W_PEND * t)
    R = Rotation.from_rotvec(th[:, None] * AXIS).as_matrix() @ R0
    c, s = np.cos(HELIX_W * t), np.sin(HELIX_W * t)
    p = np.c_[HELIX_R * c, HELIX_R * s, HELIX_C * t]
    v = np.c_[-HELIX_R * HELIX_W * s, HELIX_R * HELIX_W * c, np.full_like(t, HELIX_C)]
    a = np.c_[-HELIX_R * HELIX_W**2 * c, -HELIX_R * HELIX_W**2 * s, np.zeros_like(t)]
    return {"R": R, "p": p, "v": v, "a": a, "w": thd[:, None] * AXIS,
            "al": thdd[:, None] * AXIS}


def _spinner(t: np.ndarray) -> dict[str, np.ndarray]:
    """R = Rz(a) Rx(b), a = 3 t + 0.5 t^2 (turns through 180 deg), b = 0.5 sin(2 t)."""
    a, ad, add = 3 * t + 0.5 * t**2, 3 + t, np.ones_like(t)
    b, bd, bdd = 0.5 * np.sin(2 * t), np.cos(2 * t), -2 * np.sin(2 * t)
    Rz = Rotation.from_rotvec(a[:, None] * [0, 0, 1.0])
    R = (Rz * Rotation.from_rotvec(b[:, None] * [1.0, 0, 0])).as_matrix()
    ex = Rz.apply([1.0, 0, 0])
    ez = np.array([0, 0, 1.0])
    w = ad[:, None] * ez + bd[:, None] * ex
    al = add[:, None] * ez + bdd[:, None] * ex + (bd * ad)[:, None] * np.cross(ez, ex)
    return {"R": R, "w": w, "al": al}


def _rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def test_left_jacobian_and_its_rate_match_finite_differences() -> None:
    rng = np.random.default_rng(0)
    for phi in (rng.normal(size=3), 1e-4 * rng.normal(size=3), np.array([0.0, 0.0, 3.0])):
        phid = rng.normal(size=3)
        h = 1e-6
        # omega^ = d/dt exp(phi^) exp(-phi^) at phi(t) = phi + t phid
        dexp = (rotvec_to_matrix(phi + h * phid) - rotvec_to_matrix(phi - h * phid)) / (2 * h)
        W = dexp @ rotvec_to_matrix(phi).T
        assert np.allclose([W[2, 1], W[0, 2], W[1, 0]], left_jacobian(phi) @ phid, atol=1e-8)
        dJ = (left_jacobian(phi + h * phid) - left_jacobian(phi - h * phid)) / (2 * h)
        assert np.allclose(left_jacobian_rate(phi, phid), dJ, atol=1e-8)


def test_fast_paths_equal_the_matrix_and_scipy_forms() -> None:
    """The per-frame shortcuts (cross products, closed-form quaternion, cached lstsq operator)
    give the reference forms' results to rounding."""
    rng = np.random.default_rng(5)
    # omega, alpha as cross products vs the left Jacobian and its rate, on both sides of
    # both series thresholds (theta^2 = 1e-6 and 1e-4), the compiled kernel row by row
    # mixing the thresholds
    def reference(phi: np.ndarray, phid: np.ndarray, phidd: np.ndarray) -> tuple:
        Jl = left_jacobian(phi)
        return Jl @ phid, Jl @ phidd + left_jacobian_rate(phi, phid) @ phid

    rows = []
    for theta2 in (0.0, 1e-9, 5e-7, 2e-6, 5e-5, 2e-4, 0.3, 9.0):
        phi = rng.normal(size=3)
        rows.append(phi * np.sqrt(theta2) / max(np.linalg.norm(phi), 1e-300))
    phis, phids, phidds = np.array(rows), rng.normal(size=(8, 3)), rng.normal(size=(8, 3))
    for i in range(8):
        omega, alpha = reference(phis[i], phids[i], phidds[i])
        got = np.array(_angular_rates_kernel(*phis[i], *phids[i], *phidds[i]))
        assert np.allclose(got[:3], omega, rtol=0, atol=1e-14)
        assert np.allclose(got[3:], alpha, rtol=0, atol=1e-14)
    for sc in (1e-9, 1e-5, 0.1, 3.0):  # the exp map with every row on one side of 1e-4
        vecs = rng.normal(size=(5, 3)) * sc
        assert np.allclose(rotvec_to_matrix(vecs), Rotation.from_rotvec(vecs).as_matrix(), rtol=0,
                           atol=1e-15)
    vecs = np.concatenate([rng.normal(size=(20, 3)) * sc for sc in (1e-9, 1e-5, 1e-4, 0.1, 3.0)]
                          + [np.zeros((1, 3)), np.array([[np.pi, 0.0, 0.0]])])
    assert np.allclose(rotvec_to_matrix(vecs), Rotation.from_rotvec(vecs).as_matrix(), rtol=0,
                       atol=1e-15)
    # Quaternion: every branch of Markley's choice (identity, 180 deg about x, y, z, random),
    # w >= 0 as scipy's canonical form; a matrix off orthonormal by 1e-8 takes scipy's
    # orthogonalization.
    Rs = [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]),
          np.diag([-1.0, -1.0, 1.0]), *Rotation.random(200, random_state=6).as_matrix()]
    for R in Rs:
        assert np.allclose(matrix_to_quaternion(R), Rotation.from_matrix(R).as_quat(canonical=True),
                           rtol=0,
                           atol=1e-15)
    skewed = Rs[-1] + 1e-8 * rng.normal(size=(3, 3))
    assert np.allclose(matrix_to_quaternion(skewed),
                       Rotation.from_matrix(skewed).as_quat(canonical=True), rtol=0,
                       atol=1e-15)
    # The cached least-squares operator vs lstsq, with a repeated stamp pattern (cache hit).
    t_s = np.array([-0.2, -0.166, -0.133, -0.1, -0.066, -0.033, 0.0])
    Rs7 = Rotation.from_rotvec(np.outer(t_s, [1.0, -2.0, 0.5])).as_matrix()
    ts7 = rng.normal(size=(7, 3))
    for _ in range(2):
        p, _, _, v, a, _, _, var, s2b = _fit_window(t_s, Rs7, ts7, 0.0, 2, 4)
        s2 = s2b[0]
        V = (t_s / 0.2)[:, None] ** np.arange(3)
        coef = np.linalg.lstsq(V, ts7, rcond=None)[0]
        assert np.allclose(p, coef[0], rtol=0, atol=1e-13)
        assert np.allclose(v, coef[1] / 0.2, rtol=0, atol=1e-12)
        # accelerations: the Epanechnikov-weighted fit (METHODS.md eq. 21), by weighted lstsq
        u = t_s / 0.2
        sw = np.sqrt(1.0 - (u / (1.0 + 1.0 / (2 * 6))) ** 2)[:, None]
        coef_w = np.linalg.lstsq(V * sw, ts7 * sw, rcond=None)[0]
        assert np.allclose(a, 2 * coef_w[2] / 0.04, rtol=0, atol=1e-10)
        P_w = np.linalg.pinv(V * sw) * sw.T  # the weighted fit's operator on the samples
        # variances: residual variance x diag((V^T V)^-1), scaled to rate and acceleration
        rss = np.sum((ts7 - V @ coef) ** 2, axis=0) / (7 - 3)
        np.testing.assert_allclose(s2[:3], rss, rtol=1e-10)
        g = np.diag(np.linalg.inv(V.T @ V))
        np.testing.assert_allclose(var[0], rss * g[0], rtol=1e-9)
        # truncation biases (METHODS.md eq. 21b): the pilot (here the window itself; 7
        # samples do not determine degree 2 + 4, so degree 2 + 2) gives c3, c4; the rate
        # and acceleration operators turn c3 tau^3 + c4 tau^4 into the biases, added squared
        # (at least the estimate's variance s2 sum G^2)
        V5 = (t_s / 0.2)[:, None] ** np.arange(5)
        P5 = np.linalg.pinv(V5)[3:] / 0.2 ** np.arange(3, 5)[:, None]  # c3, c4 operators
        moments = np.stack([np.linalg.pinv(V)[1] / 0.2, 2 * P_w[2] / 0.04]) @ \
            t_s[:, None] ** np.arange(3, 5)
        G = moments @ P5
        b2 = np.maximum((G @ ts7) ** 2, rss * np.sum(G**2, axis=1)[:, None])
        np.testing.assert_allclose(s2b[1][:3], b2[0], rtol=1e-8)
        np.testing.assert_allclose(var[2], rss * g[1] / 0.2**2 + b2[0], rtol=1e-8)
        g_w = np.sum(P_w[2] ** 2)  # uniform noise through the weighted operator
        np.testing.assert_allclose(var[3], rss * 4 * g_w / 0.2**4 + b2[1], rtol=1e-8)
    with pytest.raises(NotEnoughSamplesError, match="too clustered"):
        _fit_window(np.array([-0.2, -0.2 + 1e-9, -0.2 + 2e-9, 0.0]), Rs7[:4], ts7[:4], 0.0,
                    3, 4)


def test_truncation_bias_term_is_the_closed_form_bias_of_a_polynomial_signal() -> None:
    """METHODS.md eq. 21b on signals one and two degrees above a quadratic fit's.

    A degree-2 fit on the equispaced window tau_i = i dt (i = -m..m) turns the cubic
    c3 (t_q + tau)^3 into a rate biased by c3 dt^2 (3 m^2 + 3 m - 1) / 5 (the uniform
    fit's sum tau^4 / sum tau^2, the quadratic term does not leak on a symmetric window),
    and the quartic c4 (t_q + tau)^4 into an acceleration biased by 2 c4 (M0 M6 - M2 M4) /
    (M0 M4 - M2^2), M_k = sum w_i tau_i^k with the Epanechnikov weights of eq. 21. The
    pilot (degree 6, twice the window) reproduces both signals, so with noise-free poses of
    zero variance the sigmas of the rate and the acceleration are exactly those biases,
    and so are the errors.
    """
    dt, m, c3, c4 = 0.05, 2, 0.7, -0.3
    st = np.arange(0, 41) * int(dt * 1e9)
    t = st * 1e-9
    Rs = np.tile(np.eye(3), (len(t), 1, 1))
    zero_cov = np.zeros((len(t), 6, 6))
    # the window of 0.25 s holds i = -2..2 (m = 2); the pilot, +-0.25 s, i = -5..5
    tau = np.arange(-m, m + 1) * dt
    rate_bias = c3 * dt**2 * (3 * m**2 + 3 * m - 1) / 5
    np.testing.assert_allclose(rate_bias, c3 * np.sum(tau**4) / np.sum(tau**2), rtol=1e-12)
    H = (m + 0.5) * dt  # eq. 21: max |tau| plus half the mean spacing
    M = [np.sum((1 - (tau / H) ** 2) * tau**k) for k in range(7)]
    acc_bias = 2 * c4 * (M[0] * M[6] - M[2] * M[4]) / (M[0] * M[4] - M[2] ** 2)
    for signal, row, bias, exact, field in (
            (c3 * t**3, 2, rate_bias, 3 * c3 * t**2, "velocities"),
            (c4 * t**4, 3, acc_bias, 12 * c4 * t**2, "accelerations")):
        ts = np.zeros((len(t), 3))
        ts[:, 0] = signal
        traj = estimate_trajectory(st, Rs, ts, window_s=0.25, degree=2, mode="centered",
                                   covariances=zero_cov)
        inner = (traj.stamps_ns >= st[5]) & (traj.stamps_ns <= st[-6])  # full pilots
        np.testing.assert_allclose(traj.sigmas[inner, row, 0], abs(bias), rtol=1e-6)
        err = getattr(traj, field)[inner, 0] - exact[np.searchsorted(st, traj.stamps_ns[inner])]
        np.testing.assert_allclose(err, bias, rtol=1e-6, atol=1e-9)


def test_noise_free_pendulum_on_helix_matches_analytic_derivatives() -> None:
    rng = np.random.default_rng(1)
    st = _stamps(rng)
    truth = _pendulum_helix(st * 1e-9)
    # Polynomial truncation error, centered degree 2 over 0.2 s (h = 0.1 s): bias of the rate
    # ~ y^(3) h^2 / 10 (~1 % of the amplitude, up to 2 % with irregular stamps); of the
    # acceleration ~ y^(4) h^2 / 14 (~1 %) on a symmetric window, but a dropped frame makes
    # the window lopsided and the cubic term leaks in: ~ y^(3) h * skew, up to ~6 %.
    traj = estimate_trajectory(st, truth["R"], truth["p"], window_s=0.2, degree=2,
                               mode="centered")
    # Refused: the ends and the few stamps next to double drops (lopsided windows).
    assert len(traj.stamps_ns) > 0.8 * len(st)
    assert all("window_s / 8" in reason for _, reason in traj.skipped)
    idx_all = np.searchsorted(st, traj.stamps_ns)
    vmax, amax = HELIX_R * HELIX_W, HELIX_R * HELIX_W**2
    # Windows with poses only window_s / 8 to window_s / 4 on one side (beside a double
    # drop) are lopsided: the cubic term leaks in, bounded but larger.
    assert np.max(np.linalg.norm(traj.accelerations - truth["a"][idx_all], axis=1)) < \
        0.15 * amax
    w4 = int(0.2e9) // 4
    sym = np.array([np.any((st >= s - 2 * w4) & (st <= s - w4)) and
                    np.any((st <= s + 2 * w4) & (st >= s + w4)) for s in traj.stamps_ns])
    assert sym.mean() > 0.8
    keep = np.flatnonzero(sym)
    traj = replace(traj, **{f: getattr(traj, f)[keep] for f in (
        "stamps_ns", "positions", "rotations", "quaternions", "velocities", "accelerations",
        "angular_velocities", "angular_accelerations", "n_samples")})
    idx = idx_all[keep]
    wmax, almax = A_RAD * W_PEND, A_RAD * W_PEND**2
    assert np.max(np.abs(traj.positions - truth["p"][idx])) < 1e-3 * HELIX_R
    assert np.max(np.linalg.norm(traj.velocities - truth["v"][idx], axis=1)) < 0.02 * vmax
    assert np.max(np.linalg.norm(traj.accelerations - truth["a"][idx], axis=1)) < 0.07 * amax
    assert np.max(np.linalg.norm(traj.angular_velocities - truth["w"][idx], axis=1)) < \
        0.035 * wmax  # the pendulum's y^(3) h^2 / 10 is 2 % of its amplitude
    assert np.max(np.linalg.norm(traj.angular_accelerations - truth["al"][idx], axis=1)) < \
        0.09 * almax
    # Body-frame angular velocity is R^T omega.
    k = KinematicsEstimator(window_s=0.2, mode="centered")
    for s, R, p in zip(st[:20], truth["R"][:20], truth["p"][:20], strict=True):
        k.add(int(s), R, p)
    j = int(np.searchsorted(st, traj.stamps_ns[5]))
    est = k.estimate(int(st[j]))
    assert np.allclose(est.angular_velocity_body, truth["R"][j].T @ truth["w"][j],
                       atol=0.035 * wmax)
    assert np.array_equal(est.angular_velocity, traj.angular_velocities[5])
    # Degree 3 removes most of the truncation error of the rate.
    cubic = estimate_trajectory(st, truth["R"], truth["p"], window_s=0.2, degree=3)
    idx3 = np.searchsorted(st, cubic.stamps_ns)
    assert _rmse(cubic.velocities, truth["v"][idx3]) < 0.2 * _rmse(traj.velocities,
                                                                    truth["v"][idx])
    assert np.max(np.linalg.norm(cubic.accelerations - truth["a"][idx3], axis=1)) < 0.015 * amax
    assert np.max(np.linalg.norm(cubic.angular_velocities - truth["w"][idx3], axis=1)) < \
        0.003 * wmax
    assert np.max(np.linalg.norm(cubic.angular_accelerations - truth["al"][idx3], axis=1)) < \
        0.025 * almax


def test_rotation_through_180_degrees_with_quaternion_sign_flips() -> None:
    rng = np.random.default_rng(2)
    st = _stamps(rng, seconds=3.0)
    truth = _spinner(st * 1e-9)
    q = Rotation.from_matrix(truth["R"]).as_quat()
    q *= np.where(rng.uniform(size=len(q)) < 0.5, -1.0, 1.0)[:, None]  # random sign flips
    # Wide window: the body turns ~180 degrees within it, exercising the unwrapping.
    for window in (0.2, 0.8):
        traj = estimate_trajectory(st, q, np.zeros((len(st), 3)), window_s=window, degree=3)
        idx = np.searchsorted(st, traj.stamps_ns)
        wmax = np.max(np.linalg.norm(truth["w"], axis=1))
        err_w = np.linalg.norm(traj.angular_velocities - truth["w"][idx], axis=1)
        err_al = np.linalg.norm(traj.angular_accelerations - truth["al"][idx], axis=1)
        assert np.max(err_w) < (0.003 if window == 0.2 else 0.06) * wmax
        assert np.max(err_al) < (0.05 if window == 0.2 else 0.5) * 4.0
        assert np.all(np.isfinite(traj.angular_accelerations))
        # Orientation itself, and output quaternions are sign-continuous.
        dR = Rotation.from_matrix(traj.rotations) * Rotation.from_matrix(truth["R"][idx]).inv()
        assert np.max(dR.magnitude()) < (1e-3 if window == 0.2 else 0.02)
        assert np.all(np.sum(traj.quaternions[1:] * traj.quaternions[:-1], axis=1) > 0)


def test_smoothing_beats_finite_differences_under_noise() -> None:
    rng = np.random.default_rng(3)
    st = _stamps(rng, seconds=6.0)
    t = st * 1e-9
    truth = _pendulum_helix(t)
    sigma_p, sigma_r = 1e-3, np.radians(0.3)
    p = truth["p"] + rng.normal(0, sigma_p, truth["p"].shape)
    R = Rotation.from_rotvec(rng.normal(0, sigma_r, (len(t), 3))).as_matrix() @ truth["R"]
    # Degree 3 over 0.5 s: the cubic term removes the y^(3) h^2 / 10 rate bias that limits a
    # degree-2 fit on this fast motion (0.7 Hz, 3.5 rad/s), so the window can be wide.
    traj = estimate_trajectory(st, R, p, window_s=0.5, degree=3, mode="centered")
    idx = np.searchsorted(st, traj.stamps_ns)
    inner = (idx > 0) & (idx < len(st) - 1)
    i = idx[inner]
    # Raw central finite differences on the irregular stamps.
    dt = t[i + 1] - t[i - 1]
    v_fd = (p[i + 1] - p[i - 1]) / dt[:, None]
    a_fd = 2 * ((p[i + 1] - p[i]) / (t[i + 1] - t[i])[:, None]
                - (p[i] - p[i - 1]) / (t[i] - t[i - 1])[:, None]) / dt[:, None]
    rel = Rotation.from_matrix(R[i + 1]) * Rotation.from_matrix(R[i - 1]).inv()
    w_fd = rel.as_rotvec() / dt[:, None]
    v_err = _rmse(traj.velocities[inner], truth["v"][i])
    a_err = _rmse(traj.accelerations[inner], truth["a"][i])
    w_err = _rmse(traj.angular_velocities[inner], truth["w"][i])
    al_err = _rmse(traj.angular_accelerations[inner], truth["al"][i])
    assert v_err < _rmse(v_fd, truth["v"][i]) / 3
    assert a_err < _rmse(a_fd, truth["a"][i]) / 10
    assert w_err < _rmse(w_fd, truth["w"][i]) / 3
    # Absolute accuracy with 1 mm / 0.3 deg noise at 30 Hz (stated figures).
    assert v_err < 0.012  # m/s (amplitude 0.94)
    assert a_err < 0.3  # m/s^2 (amplitude 3.0)
    assert w_err < 0.07  # rad/s (amplitude 3.5)
    assert al_err < 1.5  # rad/s^2 (amplitude 15.5)


def test_causal_mode_uses_no_future_and_centered_mode_is_more_accurate() -> None:
    rng = np.random.default_rng(4)
    st = _stamps(rng)
    truth = _pendulum_helix(st * 1e-9)
    causal = KinematicsEstimator(window_s=0.25, mode="causal")
    other = KinematicsEstimator(window_s=0.25, mode="causal")
    n = 60
    for j in range(45):
        causal.add(int(st[j]), truth["R"][j], truth["p"][j])
        # Same past, different future: cannot change a causal estimate at st[40].
        p = truth["p"][j] + (0.05 if j > 40 else 0.0)
        other.add(int(st[j]), truth["R"][j], p)
    a = causal.estimate(int(st[40]))
    b = other.estimate(int(st[40]))
    assert np.array_equal(a.velocity, b.velocity) and np.array_equal(a.acceleration,
                                                                     b.acceleration)
    for j in range(45, n):
        causal.add(int(st[j]), truth["R"][j], truth["p"][j])
    # Default query times: causal at the latest pose, centered window_s / 2 earlier.
    assert causal.estimate().stamp_ns == st[n - 1]
    centered = KinematicsEstimator(window_s=0.25, mode="centered")
    for j in range(n):
        centered.add(int(st[j]), truth["R"][j], truth["p"][j])
    assert centered.estimate().stamp_ns == st[n - 1] - 125_000_000
    with pytest.raises(NotEnoughSamplesError, match="both sides"):
        centered.estimate(int(st[n - 1]))
    # Over the trajectory the causal (extrapolating) fit has the larger truncation error.
    tc = estimate_trajectory(st, truth["R"], truth["p"], window_s=0.25, mode="causal")
    tz = estimate_trajectory(st, truth["R"], truth["p"], window_s=0.25, mode="centered")
    common = np.intersect1d(tc.stamps_ns, tz.stamps_ns)
    ic = np.searchsorted(tc.stamps_ns, common)
    iz = np.searchsorted(tz.stamps_ns, common)
    it = np.searchsorted(st, common)
    assert _rmse(tz.accelerations[iz], truth["a"][it]) < 0.5 * _rmse(tc.accelerations[ic],
                                                                      truth["a"][it])
    assert _rmse(tz.velocities[iz], truth["v"][it]) < 0.5 * _rmse(tc.velocities[ic],
                                                                   truth["v"][it])


def test_not_enough_samples_and_lost_body_are_reported_not_extrapolated() -> None:
    k = KinematicsEstimator(window_s=0.25, degree=2)
    with pytest.raises(NotEnoughSamplesError, match="no poses yet"):
        k.estimate()
    k.add(0, np.eye(3), np.zeros(3))
    k.add(33_000_000, np.eye(3), np.zeros(3))
    with pytest.raises(NotEnoughSamplesError, match="2 poses in the window, 4 needed"):
        k.estimate()
    for j in range(2, 8):
        k.add(j * 33_000_000, np.eye(3), np.full(3, j * 0.01))
    assert k.estimate().n_samples == 8
    with pytest.raises(NotEnoughSamplesError, match="body lost"):
        k.estimate(7 * 33_000_000 + 200_000_000)
    with pytest.raises(InputError, match="not after the previous"):
        k.add(7 * 33_000_000, np.eye(3), np.zeros(3))
    with pytest.raises(InputError, match="rotation matrix"):
        k.add(10**9, 2 * np.eye(3), np.zeros(3))
    with pytest.raises(InputError, match="degree must be 2 or 3"):
        KinematicsEstimator(degree=1)
    with pytest.raises(InputError, match="mode must be"):
        estimate_trajectory([0, 1], np.tile(np.eye(3), (2, 1, 1)), np.zeros((2, 3)),
                            mode="future")
    traj = estimate_trajectory([0, 10**9, 2 * 10**9], np.tile(np.eye(3), (3, 1, 1)),
                               np.zeros((3, 3)), window_s=0.25)
    assert len(traj.stamps_ns) == 0 and len(traj.skipped) == 3


def test_history_ring_buffer_keeps_what_a_bounded_deque_keeps() -> None:
    """The estimator's preallocated history (appends in place, compaction when full, the
    max_samples bound and the 4-window horizon) holds the poses a bounded deque would."""
    from collections import deque

    rng = np.random.default_rng(9)
    est = KinematicsEstimator(window_s=0.25, max_samples=7)
    ref: deque[tuple[int, np.ndarray]] = deque(maxlen=7)
    stamp = 0
    for i in range(60):
        stamp += int(rng.choice([10**7, 3 * 10**8]))  # gaps beyond 4 windows now and then
        t = rng.normal(size=3)
        est.add(stamp, np.eye(3), t)
        ref.append((stamp, t))
        while ref[0][0] < stamp - 10**9:
            ref.popleft()
        assert est._stamps.tolist() == [s for s, _ in ref], i
        assert np.array_equal(est._t, np.array([v for _, v in ref]))
    est.clear()
    assert len(est) == 0


@pytest.mark.parametrize("mode", ["causal", "centered"])
def test_stage_of_joint_histories_gives_each_body_its_own_estimate(mode: str) -> None:
    """The kinematics stage (joint histories appended and fitted at once while the bodies
    are tracked in the same frames, one by one otherwise: append_all, estimate_many) gives
    every body what its own estimator gives it: bodies lost for a frame, a covariance
    missing or not finite, time going back, equal stamps, histories that fill up."""
    from calib_ros.tracking.frames import BodyResult, TrackerOptions
    from calib_ros.tracking.stage import KinematicsStage

    rng = np.random.default_rng(23)
    n_bodies, window_s = 3, 0.25
    stage = KinematicsStage(n_bodies, TrackerOptions(mode=mode, window_s=window_s))
    refs = [KinematicsEstimator(window_s=window_s, mode=mode) for _ in range(n_bodies)]
    frames: deque[int] = deque(maxlen=1024)
    stamp, n_joint, n_full = 0, 0, 0
    # (past the histories' 1024 columns after the last loss, which lines them up at the
    # front, and before time goes back, which clears them: they fill up and move)
    for i in range(1550):
        step = 33_333_333 if i != 1450 else -2 * 10**9  # time goes back once
        stamp = stamp + step if i != 1500 else stamp  # and a stamp repeats once
        if frames and stamp < frames[-1]:
            frames.clear()
        frames.append(stamp)
        t = stamp * 1e-9
        fits = []
        for k in range(n_bodies):
            lost = (i < 400 and i % 97 == k * 5) or (k == 2 and 200 <= i < 230)
            R = rotvec_to_matrix([0.4 * np.sin(t + k), 0.2 * t, -0.3 + 0.1 * k])
            pos = np.array([np.cos(t + k), np.sin(2 * t), 0.1 * k * t]) + \
                rng.normal(0, 1e-4, 3)
            cov = np.diag(rng.uniform(1e-9, 2e-8, 6))
            if i % 131 == k:
                cov = None
            elif i % 149 == k:
                cov[4, 4] = np.inf
            fits.append(BodyResult(f"b{k}", "lost" if lost else "tracked", "",
                                   None if lost else R, None if lost else pos, cov, 4))
        n_full += any(e._history._b == len(e._history._st) for e in stage._estimators)
        out = stage.step(stamp, fits)
        joint = stage._estimators[0]._history.joint
        n_joint += joint is not None and joint.in_step
        # what each body's own estimator gives
        query = stamp if mode == "causal" else next(
            (s for s in reversed(frames) if s <= stamp - int(5e8 * window_s)), None)
        for k, (r, res) in enumerate(zip(fits, out, strict=True)):
            e = refs[k]
            if r.tracked:
                if len(e) and stamp <= e._stamps[-1]:
                    e.clear()
                e.add(stamp, r.R_world_body, r.t_world_body, r.covariance
                      if r.covariance is not None and np.isfinite(r.covariance).all()
                      else None)
                if r.covariance is not None and not np.isfinite(r.covariance).all():
                    e._history._var[e._history._b - 1] = np.diagonal(r.covariance)
            kin = res.kinematics
            if (mode == "causal" and not r.tracked) or query is None:
                assert kin is None
                continue
            try:
                want = e.estimate(query)
            except NotEnoughSamplesError as err:
                assert kin is None and res.kinematics_reason == str(err), (i, k)
                continue
            assert kin is not None, (i, k, res.kinematics_reason)
            for name in ("position", "R", "quaternion", "velocity", "acceleration",
                         "angular_velocity", "angular_acceleration", "variances",
                         "residual_variances"):
                assert np.array_equal(getattr(kin, name), getattr(want, name),
                                      equal_nan=True), (i, k, name)
            assert (kin.stamp_ns, kin.n_samples) == (want.stamp_ns, want.n_samples)
    assert n_joint > 300  # (the joint path did many frames)
    assert n_full > 0  # (and histories filled up)


def test_fast_constructions_equal_the_dataclass_constructors() -> None:
    """The stage's results built through the slots' setters (kinematics._kinematics,
    stage._with_kinematics) are what the frozen dataclasses' constructors build, and stay
    frozen (neither class has a __post_init__ those would skip)."""
    from dataclasses import FrozenInstanceError, fields

    from calib_ros.tracking.frames import BodyResult
    from calib_ros.tracking.kinematics import BodyKinematics, _kinematics
    from calib_ros.tracking.stage import _with_kinematics

    a = [np.full(3, float(i)) for i in range(10)]
    values = (7, a[0], np.eye(3), a[1], a[2], a[3], a[4], a[5], 9, "causal", a[6], a[7])
    fast, slow = _kinematics(*values), BodyKinematics(*values)
    r = BodyResult("b", "tracked", "", np.eye(3), a[8], np.eye(6), 4, (2,), 1e-4, 3.5,
                   None, "", True)
    copy, want = _with_kinematics(r, fast, "why"), BodyResult(
        r.name, r.status, r.reason, r.R_world_body, r.t_world_body, r.covariance,
        r.n_points, r.rejected_ids, r.rms_m, r.chi2, fast, "why", r.single_camera)
    for got, ref in ((fast, slow), (copy, want)):
        assert not hasattr(type(got), "__post_init__")
        for f in fields(got):
            assert getattr(got, f.name) is getattr(ref, f.name), f.name
        with pytest.raises(FrozenInstanceError):
            setattr(got, fields(got)[0].name, None)


def test_live_estimates_start_when_the_pilot_bounds_their_bias() -> None:
    """METHODS.md eq. 21b at a causal start: no derivatives the pilot cannot bound.

    A quartic motion, noise-free poses of zero variance: every estimate the causal
    estimator gives errs by its truncation bias alone, which its sigma must hold. With 4
    or 5 poses the pilot (degree p + 2 = 4, one residual degree of freedom) is not
    determined; the bias was then taken as zero and the acceleration sigma was 0 against
    an error of c4 tau^2 terms. Now the first estimate comes with the sixth pose.
    """
    c3, c4, dt = 0.4, -2.0, 1.0 / 30.0
    k = KinematicsEstimator(window_s=0.25, degree=2, mode="causal")
    first = None
    for j in range(12):
        tj = j * dt
        k.add(round(tj * 1e9), np.eye(3), np.array([c3 * tj**3 + c4 * tj**4, 0.0, 0.0]),
              covariance=np.zeros((6, 6)))
        try:
            est = k.estimate()
        except NotEnoughSamplesError as e:
            assert first is None, f"estimate refused after one was given: {e}"
            continue
        first = j if first is None else first
        sig = np.sqrt(est.variances)
        err_v = est.velocity[0] - (3 * c3 * tj**2 + 4 * c4 * tj**3)
        err_a = est.acceleration[0] - (6 * c3 * tj + 12 * c4 * tj**2)
        assert abs(err_v) <= sig[2, 0] * (1 + 1e-6) + 1e-12, (j, err_v, sig[2, 0])
        assert abs(err_a) <= sig[3, 0] * (1 + 1e-6) + 1e-12, (j, err_a, sig[3, 0])
    assert first == 5


def test_unwrap_after_a_nan_row_keeps_the_first_candidate_as_min_did() -> None:
    """so3._unwrap_kernel: a NaN predecessor compares with no candidate; 6edf102's min()
    then kept the first one (k = -1), never a zero rotation vector passing for identity."""
    from calib_ros.tracking.so3 import _unwrap_kernel

    phi = np.array([[np.nan, 0.0, 0.0], [0.0, 0.0, 3.0]])
    _unwrap_kernel(phi, 0, 1)
    np.testing.assert_allclose(phi[1], [0.0, 0.0, 3.0 - 2.0 * np.pi])
