"""calibrate_mono / calibrate_stereo against ground truth and against OpenCV."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from _scenes import BOARD, LEFT, R_RIG, RIGHT, T_RIG, stereo_views

from calib_ros.calibration.calibrate import (
    CalibrationOptions,
    QualityGate,
    calibrate_mono,
    calibrate_stereo,
    corner_scales,
    inlier_masks,
)
from calib_ros.core.errors import DegenerateGeometryError, NotEnoughViewsError, QualityGateError
from calib_ros.core.observations import Detection
from calib_ros.core.rotation import matrix_to_rotvec, rotvec_to_matrix

NO_GATE = CalibrationOptions(gate=QualityGate(enabled=False))


def _intrinsic_errors(K: np.ndarray, true_K: np.ndarray) -> np.ndarray:
    return np.abs(np.array([K[0, 0] - true_K[0, 0], K[1, 1] - true_K[1, 1],
                            K[0, 2] - true_K[0, 2], K[1, 2] - true_K[1, 2]]))


def _opencv_stereo(pairs: list[tuple[Detection, Detection]]):
    obj = [BOARD.points_for_ids(a.point_ids).astype(np.float32) for a, _ in pairs]
    il = [a.image_points.astype(np.float32) for a, _ in pairs]
    ir = [b.image_points.astype(np.float32) for _, b in pairs]
    flags = cv2.CALIB_FIX_K3
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    _, K1, D1, _, _ = cv2.calibrateCamera(obj, il, (640, 480), None, None, flags=flags,
                                          criteria=crit)
    _, K2, D2, _, _ = cv2.calibrateCamera(obj, ir, (640, 480), None, None, flags=flags,
                                          criteria=crit)
    out = cv2.stereoCalibrate(obj, il, ir, K1, D1, K2, D2, (640, 480),
                              flags=flags | cv2.CALIB_USE_INTRINSIC_GUESS, criteria=crit)
    _, K1, D1, K2, D2, R, T = out[:7]
    return K1, D1.ravel(), K2, D2.ravel(), R, T.ravel()


def test_stereo_recovers_truth_within_3_sigma_and_matches_opencv() -> None:
    pairs = stereo_views(seed=11, n=25, noise_px=0.2)
    st = calibrate_stereo(pairs, BOARD, options=NO_GATE)
    for cal, true in ((st.left, LEFT), (st.right, RIGHT)):
        cam = cal.camera
        for name, est, tv in (("fx", cam.fx, true.fx), ("fy", cam.fy, true.fy),
                              ("cx", cam.cx, true.cx), ("cy", cam.cy, true.cy),
                              ("k1", cam.D[0], true.D[0]), ("k2", cam.D[1], true.D[1])):
            assert abs(est - tv) < 3 * cal.sigma[name], (name, est, tv, cal.sigma[name])
    assert abs(st.baseline_m - np.linalg.norm(T_RIG)) < 3 * st.sigma_baseline_m
    rot_err = matrix_to_rotvec(st.R @ R_RIG.T)
    assert np.all(np.abs(rot_err) < 3 * st.sigma_rotation_rad + 1e-6), (rot_err,
                                                                         st.sigma_rotation_rad)
    assert 0.2 < st.rms_px < 0.35  # sqrt(2) * noise
    # The same corners through OpenCV's calibrateCamera x2 + stereoCalibrate (joint).
    K1, _, K2, _, _, T = _opencv_stereo(pairs)
    ours = _intrinsic_errors(st.left.camera.K, LEFT.K).sum() + _intrinsic_errors(
        st.right.camera.K, RIGHT.K).sum()
    theirs = _intrinsic_errors(K1, LEFT.K).sum() + _intrinsic_errors(K2, RIGHT.K).sum()
    assert ours <= 1.05 * theirs + 1e-3, (ours, theirs)
    assert abs(st.baseline_m - np.linalg.norm(T_RIG)) <= 1.05 * abs(
        np.linalg.norm(T) - np.linalg.norm(T_RIG)) + 2e-5


def test_rectified_projections_follow_rep_104() -> None:
    st = calibrate_stereo(stereo_views(seed=3, n=15), BOARD, options=NO_GATE)
    assert st.P1[0, 3] == 0.0
    assert st.P2[0, 3] == pytest.approx(-st.P2[0, 0] * st.baseline_m, rel=1e-6)
    info = st.camera_info("right")
    assert info.P[0, 3] < 0 and info.R.shape == (3, 3)
    assert st.epipolar_px < 0.2 and st.epipolar_rms_px < 0.2


def test_robust_mode_resists_outliers_that_bend_least_squares() -> None:
    clean = calibrate_stereo(stereo_views(seed=5, n=25, noise_px=0.15), BOARD, options=NO_GATE)
    dirty_pairs = stereo_views(seed=5, n=25, noise_px=0.15, outlier_fraction=0.03)
    robust = calibrate_stereo(dirty_pairs, BOARD, options=NO_GATE)
    plain = calibrate_stereo(dirty_pairs, BOARD, options=CalibrationOptions(
        robust=False, gate=QualityGate(enabled=False)))

    def err(st) -> float:
        return float(_intrinsic_errors(st.left.camera.K, LEFT.K).sum()
                     + _intrinsic_errors(st.right.camera.K, RIGHT.K).sum())

    assert err(robust) <= 1.5 * err(clean) + 0.05
    assert err(plain) > 3 * err(clean)
    # About 3% of 54 x 25 corners per camera were displaced: most must be reported.
    n_displaced = 0.03 * 54 * 25
    assert 0.6 * n_displaced < robust.left.outliers < 2 * n_displaced
    assert 0.6 * n_displaced < robust.right.outliers < 2 * n_displaced


def test_outlier_rule_keeps_a_noisy_view_and_a_biased_board_point_drops_gross_errors() -> None:
    # Real corners are heteroscedastic (test/calibration/test_real_uncertainty.py): views
    # differ in noise, and a board that is not flat biases one board point in every view.
    rng = np.random.default_rng(7)
    n_views, n_pts = 12, 54
    res = [rng.normal(0.0, 0.1, (n_pts, 2)) for _ in range(n_views)]
    res[3] = rng.normal(0.0, 0.25, (n_pts, 2))  # a blurred view
    for r in res:
        r[0] += rng.normal(0.0, 0.25, 2)  # board point 0: a bent corner of the board
    res[5][20] += [4.0, -3.0]  # gross errors: a mislabelled corner ...
    res[8] = rng.normal(0.0, 3.0, (n_pts, 2))  # ... and a whole view gone wrong
    ids = [np.arange(n_pts) for _ in range(n_views)]
    keep = inlier_masks(res, ids, CalibrationOptions())
    dropped = {(v, int(j)) for v, m in enumerate(keep) for j in np.flatnonzero(~m)}
    assert (5, 20) in dropped
    assert sum(v == 8 for v, _ in dropped) > 0.8 * n_pts  # the local scale is capped
    assert not {d for d in dropped if d[0] not in (5, 8)}, dropped
    # one global scale would cut the tails of the noisy view and of the biased point
    g = 1.4826 * np.median(np.abs(np.concatenate([r for i, r in enumerate(res) if i != 8])))
    assert any(np.linalg.norm(res[3], axis=1) > 5 * g)
    scales = corner_scales(np.concatenate(res), [n_pts] * n_views,
                           np.concatenate(ids)).reshape(n_views, n_pts)
    assert scales[3].min() > 2 * np.median(scales) and scales[:, 0].min() > np.median(scales)


@pytest.mark.timeout(240)
def test_uncertainty_is_honest_over_seeded_runs() -> None:
    hits = {"fx": 0, "cx": 0, "baseline": 0}
    runs = 20
    for seed in range(runs):
        st = calibrate_stereo(stereo_views(seed=100 + seed, n=12, noise_px=0.3), BOARD,
                              options=NO_GATE)
        hits["fx"] += abs(st.left.camera.fx - LEFT.fx) < 2 * st.left.sigma["fx"]
        hits["cx"] += abs(st.left.camera.cx - LEFT.cx) < 2 * st.left.sigma["cx"]
        hits["baseline"] += abs(st.baseline_m - np.linalg.norm(T_RIG)) < 2 * st.sigma_baseline_m
    for name, h in hits.items():
        assert h / runs >= 0.85, (name, h)


def test_mono_calibration_recovers_intrinsics() -> None:
    left = [a for a, _ in stereo_views(seed=21, n=20, noise_px=0.1)]
    cal = calibrate_mono(left, BOARD, options=NO_GATE)
    cam = cal.camera
    for name, est, tv in (("fx", cam.fx, LEFT.fx), ("fy", cam.fy, LEFT.fy),
                          ("cx", cam.cx, LEFT.cx), ("cy", cam.cy, LEFT.cy)):
        assert abs(est - tv) < 3 * cal.sigma[name], (name, est, tv, cal.sigma[name])
        assert cal.sigma[name] < 1.0
    assert cal.n_views == 20 and cal.init_method == "zhang"
    assert np.all(np.isfinite(cal.per_view_rms_px))


def _fronto_views(n: int) -> list[Detection]:
    rng = np.random.default_rng(0)
    out = []
    for _ in range(n):
        t = np.array([rng.uniform(-0.15, 0.0), rng.uniform(-0.1, 0.0), rng.uniform(0.5, 0.7)])
        R = rotvec_to_matrix(rng.normal(0, 0.01, 3))
        uv = LEFT.project_world(R, t, BOARD.object_points) + rng.normal(0, 0.1, (54, 2))
        out.append(Detection(uv, BOARD.point_ids, (640, 480)))
    return out


def test_quality_gate_refuses_fronto_parallel_views_with_a_remedy() -> None:
    with pytest.raises((QualityGateError, DegenerateGeometryError), match="tilt the board"):
        calibrate_mono(_fronto_views(15), BOARD)


def test_quality_gate_refuses_views_in_one_image_corner() -> None:
    rng = np.random.default_rng(2)
    views = []
    for _ in range(15):
        R = rotvec_to_matrix(rng.normal(0, 0.4, 3))
        t = np.array([-0.22 + rng.normal(0, 0.01), -0.16 + rng.normal(0, 0.01), 0.9])
        uv = LEFT.project_world(R, t, BOARD.object_points) + rng.normal(0, 0.1, (54, 2))
        views.append(Detection(uv, BOARD.point_ids, (640, 480)))
    # refused by the evidence (the projection is uncertain far from the views), with the
    # coverage hints as remedies
    with pytest.raises(QualityGateError, match="projection uncertainty") as info:
        calibrate_mono(views, BOARD)
    m = info.value.measures
    assert m["projection_sigma_worst_px"] > QualityGate().max_projection_sigma_px
    assert "right edge" in str(info.value)
    assert m["coverage_x"] < 0.5
    assert info.value.result is not None


def test_quality_gate_accepts_a_good_sequence() -> None:
    from calib_ros.calibration.calibrate import gate_measures

    pairs = stereo_views(seed=8, n=30)
    st = calibrate_stereo(pairs, BOARD)  # the default gate is on: this must not raise
    m = gate_measures(st, [[a for a, _ in pairs], [b for _, b in pairs]], BOARD)
    gate = QualityGate()
    for side in ("left", "right"):
        assert m[f"{side}_views"] == 30
        assert m[f"{side}_max_tilt_deg"] >= gate.min_tilt_deg
        for axis, thr in zip(("x", "y", "size", "skew"), gate.min_coverage, strict=True):
            assert m[f"{side}_coverage_{axis}"] >= thr
        assert m[f"{side}_rms_px"] <= gate.max_rms_px
    assert m["epipolar_px"] <= gate.max_epipolar_px


def test_too_few_views_is_a_clear_error() -> None:
    with pytest.raises(NotEnoughViewsError, match="at least 3"):
        calibrate_stereo(stereo_views(seed=1, n=2), BOARD)


def test_rational_polynomial_model_and_equal_focal_mask() -> None:
    from calib_ros.core.camera import ParameterMask

    pairs = stereo_views(seed=31, n=25, noise_px=0.1)
    left = [a for a, _ in pairs]
    rat = calibrate_mono(left, BOARD, options=CalibrationOptions(
        model="rational_polynomial", mask=ParameterMask(fix_distortion=("k4", "k5", "k6")),
        gate=QualityGate(enabled=False)))
    assert rat.camera.distortion_model == "rational_polynomial" and len(rat.camera.D) == 8
    assert abs(rat.camera.fx - LEFT.fx) < 3 * rat.sigma["fx"]
    assert "k3" in rat.sigma and "k4" not in rat.sigma
    assert np.all(rat.camera.D[5:] == 0.0)  # k4..k6 held at their value
    eq = calibrate_mono(left, BOARD, options=CalibrationOptions(
        mask=ParameterMask(equal_focal=True), gate=QualityGate(enabled=False)))
    assert eq.camera.fx == eq.camera.fy and eq.sigma["fy"] == eq.sigma["fx"]
    # The true fx and fy differ by 5 px: the tied model must fit visibly worse.
    free = calibrate_mono(left, BOARD, options=NO_GATE)
    assert eq.rms_px > 1.3 * free.rms_px  # measured 0.195 vs 0.137 px
