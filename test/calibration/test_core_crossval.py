"""Cross-validation and the halves check on projected corners with known noise."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib_ros.calibration.calibrate import (
    CalibrationOptions,
    QualityGate,
    calibrate_mono,
    calibrate_stereo,
)
from calib_ros.calibration.crossval import (
    cross_validate_mono,
    cross_validate_stereo,
    default_folds,
    fold_indices,
    held_out_epipolar,
)
from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import InputError
from calib_ros.core.observations import Detection
from calib_ros.core.targets import chessboard

BOARD = chessboard(9, 6, 0.03)
SIZE = (640, 480)
LEFT = CameraModel(SIZE, np.array([[600.0, 0, 322.0], [0, 602.0, 238.0], [0, 0, 1]]),
                   np.array([-0.12, 0.05, 0.001, -0.0005, 0.0]))
RIGHT = CameraModel(SIZE, np.array([[598.0, 0, 318.0], [0, 599.0, 241.0], [0, 0, 1]]),
                    np.array([-0.10, 0.04, -0.0008, 0.0004, 0.0]))
R_RIG = Rotation.from_euler("xyz", [0.3, -1.0, 0.2], degrees=True).as_matrix()
T_RIG = np.array([-0.10, 0.001, 0.002])
SIGMA = 0.2  # px per coordinate
OPTIONS = CalibrationOptions(gate=QualityGate(enabled=False))


def stereo_views(n: int, seed: int, *, sigma: float = SIGMA, t_rig=T_RIG):
    rng = np.random.default_rng(seed)
    P = BOARD.object_points
    pairs = []
    while len(pairs) < n:
        R = Rotation.from_euler("xyz", [*rng.uniform(-35, 35, 2), rng.uniform(-20, 20)],
                                degrees=True).as_matrix()
        centre = np.array([rng.uniform(-0.12, 0.08), rng.uniform(-0.08, 0.08),
                           rng.uniform(0.45, 0.9)])
        t = centre - R @ P.mean(axis=0)
        uv_l = LEFT.project_world(R, t, P)
        uv_r = RIGHT.project_world(R_RIG @ R, R_RIG @ t + t_rig, P)
        inside = all(np.isfinite(uv).all() and (uv >= 5).all() and (uv[:, 0] < 635).all()
                     and (uv[:, 1] < 475).all() for uv in (uv_l, uv_r))
        if not inside:
            continue
        k = len(pairs)
        pairs.append(tuple(Detection(uv + rng.normal(0, sigma, uv.shape), BOARD.point_ids,
                                     SIZE, stamp_ns=k) for uv in (uv_l, uv_r)))
    return pairs


@pytest.fixture(scope="module")
def stereo_fit():
    pairs = stereo_views(16, seed=4)
    return pairs, calibrate_stereo(pairs, BOARD, options=OPTIONS)


def test_held_out_errors_match_the_corner_noise(stereo_fit) -> None:
    pairs, full = stereo_fit
    cv = cross_validate_stereo(pairs, BOARD, full, options=OPTIONS, folds=4, halves=False)
    # White noise of SIGMA per coordinate: a 2-D residual of RMS sqrt(2) SIGMA, a little
    # less after refitting each held-out pose (6 of 108 coordinates), and a rectified
    # y-difference of two independent noisy corners of about sqrt(2) SIGMA.
    expected = np.sqrt(2) * SIGMA
    assert 0.85 * expected < cv.reprojection_px < 1.15 * expected
    assert cv.epipolar_px is not None and 0.85 * expected < cv.epipolar_px < 1.15 * expected
    assert cv.folds == 4 and len(cv.per_fold_epipolar_px) == 4
    assert full.epipolar_px < cv.epipolar_px  # in-sample looks better than out-of-sample


def test_warm_started_folds_reach_the_cold_fit_of_the_training_views(stereo_fit) -> None:
    pairs, full = stereo_fit
    plain = CalibrationOptions(robust=False, gate=QualityGate(enabled=False))
    cv = cross_validate_stereo(pairs, BOARD, full, options=plain, folds=4, halves=False)
    for f, test in enumerate(fold_indices(len(pairs), 4)):
        train = [pairs[i] for i in range(len(pairs)) if i not in set(test)]
        cold = calibrate_stereo(train, BOARD, options=plain)
        epi = held_out_epipolar(cold.left.camera, cold.right.camera, cold.R, cold.T,
                                [pairs[i] for i in test])
        assert cv.per_fold_epipolar_px[f] == pytest.approx(float(np.mean(epi)), rel=1e-3)


def test_held_out_views_are_scored_on_the_judge_corners(stereo_fit) -> None:
    pairs, full = stereo_fit
    # a judge whose right corners sit 0.5 px lower: the epipolar error must show it
    down = np.array([0.0, 0.5])
    judge = [(a, Detection(b.image_points + down, b.point_ids, SIZE)) for a, b in pairs]
    cv = cross_validate_stereo(pairs, BOARD, full, options=OPTIONS, folds=4, judge=judge,
                               halves=False)
    assert cv.epipolar_px > 0.5
    with pytest.raises(InputError, match="judge"):
        cross_validate_stereo(pairs, BOARD, full, options=OPTIONS, judge=judge[:-1])


def test_halves_agree_within_their_sigmas_and_expose_a_changed_camera(stereo_fit) -> None:
    pairs, full = stereo_fit
    cv = cross_validate_stereo(pairs, BOARD, full, options=OPTIONS, folds=4)
    h = cv.halves
    assert h is not None and h.views == (8, 8)
    assert set(h.z) == {f"{s}_{p}" for s in ("left", "right")
                        for p in ("fx", "fy", "cx", "cy")} | {"baseline"}
    assert h.max_abs_z < 3.5, h.z
    # the odd views from a rig whose baseline is 2 % longer: the baseline's |z| is large
    longer = stereo_views(16, seed=4, t_rig=1.02 * T_RIG)
    mixed = [longer[k] if k % 2 else pairs[k] for k in range(len(pairs))]
    refit = calibrate_stereo(mixed, BOARD, options=OPTIONS)
    h2 = cross_validate_stereo(mixed, BOARD, refit, options=OPTIONS, folds=4).halves
    assert h2 is not None and h2.z["baseline"] < -5, h2.z


def test_mono_cross_validation_and_fold_rules() -> None:
    dets = [a for a, _ in stereo_views(12, seed=9)]
    full = calibrate_mono(dets, BOARD, options=OPTIONS)
    cv = cross_validate_mono(dets, BOARD, full, options=OPTIONS, folds=3)
    assert cv.epipolar_px is None and cv.halves is not None
    assert 0.85 * np.sqrt(2) * SIGMA < cv.reprojection_px < 1.15 * np.sqrt(2) * SIGMA
    assert set(cv.to_json()) >= {"folds", "reprojection_px", "epipolar_px", "halves"}
    assert default_folds(9) == 0 and default_folds(10) == 5
    assert [list(f) for f in fold_indices(7, 3)] == [[0, 3, 6], [1, 4], [2, 5]]
    with pytest.raises(InputError, match="at least 2 folds"):
        fold_indices(10, 1)
    with pytest.raises(InputError, match="cannot be cross-validated"):
        fold_indices(4, 3)
    with pytest.raises(InputError, match="views"):
        cross_validate_mono(dets[:-1], BOARD, full, options=OPTIONS)
