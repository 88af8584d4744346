"""Vanishing points, Caprile & Torre intrinsics, pose and stereo (METHODS.md 5, 6)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from calib_ros.calibration.vanishing import (
    board_vanishing_points,
    fit_line,
    focal_from_orthogonal_pair,
    grid_families,
    intrinsics_from_vanishing,
    orthocenter,
    pose_from_vanishing,
    refine_stereo_adjacent,
    stereo_from_poses,
    vanishing_point,
)
from calib_ros.core.errors import DegenerateGeometryError, NotEnoughPointsError
from calib_ros.core.rotation import rotation_angle, rotvec_to_matrix

K = np.array([[800.0, 0.0, 330.0], [0.0, 800.0, 235.0], [0.0, 0.0, 1.0]])
SIZE = (640, 480)
SQUARE = 0.03


def board_grid(R: np.ndarray, t: np.ndarray, *, rows: int = 7, cols: int = 9,
               K: np.ndarray = K, noise: float = 0.0, rng=None) -> np.ndarray:
    j, i = np.meshgrid(np.arange(cols), np.arange(rows))
    B = np.column_stack([j.ravel() * SQUARE, i.ravel() * SQUARE, np.zeros(rows * cols)])
    p = (B @ R.T + t) @ K.T
    uv = p[:, :2] / p[:, 2:]
    if noise:
        uv = uv + rng.normal(0.0, noise, uv.shape)
    return uv.reshape(rows, cols, 2)


def centred_pose(rvec, distance: float = 0.6, *, rows: int = 7, cols: int = 9):
    R = rotvec_to_matrix(np.asarray(rvec, float))
    centre = np.array([(cols - 1) * SQUARE / 2, (rows - 1) * SQUARE / 2, 0.0])
    return R, np.array([0.0, 0.0, distance]) - R @ centre


def true_vp(d: np.ndarray) -> np.ndarray:
    v = K @ d
    return v / np.linalg.norm(v) * np.sign(v[2] if v[2] else 1.0)


def same_direction(a: np.ndarray, b: np.ndarray) -> float:
    return float(min(np.linalg.norm(a - b), np.linalg.norm(a + b)))


def test_tls_line_handles_vertical_and_horizontal_points() -> None:
    vertical = np.column_stack([np.full(5, 123.5), np.arange(5) * 40.0])
    line = fit_line(vertical)
    assert np.allclose(line.line, [1.0, 0.0, -123.5]) and line.rms_px < 1e-12
    horizontal = np.column_stack([np.arange(5) * 40.0, np.full(5, 7.0)])
    assert np.allclose(fit_line(horizontal).line, [0.0, 1.0, -7.0])
    with pytest.raises(NotEnoughPointsError, match="at least 2 points"):
        fit_line(vertical[:1])


def test_grid_families_split_rows_columns_and_diagonals() -> None:
    fam = grid_families(np.zeros((4, 5, 2)) + np.arange(20).reshape(4, 5, 1), min_points=3)
    assert len(fam.rows) == 4 and len(fam.columns) == 5
    # i - j = const of length >= 3 in a 4 x 5 grid: offsets -1, 0, 1, 2; same for i + j.
    assert len(fam.diagonals) == 4 and len(fam.antidiagonals) == 4
    # Corner id = 5 i + j: a diagonal steps by 6 ids, an anti-diagonal by 4.
    assert all(np.all(np.diff(d[:, 0]) == 6) for d in fam.diagonals)
    assert all(np.all(np.diff(d[:, 0]) == 4) for d in fam.antidiagonals)
    assert all(np.all(np.diff(c[:, 0]) == 5) for c in fam.columns)


def test_exact_corners_reproduce_the_true_vanishing_points() -> None:
    R, t = centred_pose([0.5, -0.3, 0.1])
    bv = board_vanishing_points(board_grid(R, t))
    for name, d in [("rows", R[:, 0]), ("columns", R[:, 1]), ("diagonals", R[:, 0] + R[:, 1]),
                    ("antidiagonals", R[:, 1] - R[:, 0])]:
        v = getattr(bv, name)
        truth = true_vp(d)
        assert same_direction(v.homogeneous, truth) < 1e-9
        p_true = truth[:2] / truth[2]
        assert np.linalg.norm(v.point_px - p_true) / np.linalg.norm(p_true) < 1e-6, name


@pytest.mark.parametrize("tilt_rad", [4e-3, 4e-4])
def test_near_parallel_family_far_outside_the_image(tilt_rad: float) -> None:
    R, t = centred_pose([0.2, tilt_rad, 0.0])
    v = board_vanishing_points(board_grid(R, t)).rows
    truth = true_vp(R[:, 0])
    p_true = truth[:2] / truth[2]
    assert np.linalg.norm(p_true) > 1e5  # 2e5 px and 2e6 px
    assert np.linalg.norm(v.point_px - p_true) / np.linalg.norm(p_true) < 1e-6
    assert not v.at_infinity


def test_parallel_family_gives_a_point_at_infinity() -> None:
    R, t = centred_pose([0.3, 0.0, 0.0])
    v = board_vanishing_points(board_grid(R, t)).rows
    assert v.at_infinity and same_direction(v.homogeneous, [1.0, 0.0, 0.0]) < 1e-12
    with pytest.raises(DegenerateGeometryError, match="at infinity"):
        _ = v.point_px


def test_near_vertical_lines_are_handled() -> None:
    # Tilt about the image x axis only: every column is (near) vertical in the image and
    # the middle one is exactly vertical; v = a u + b could not represent it.
    R, t = centred_pose([0.4, 0.0, 0.0], rows=7, cols=9)
    g = board_grid(R, t)
    middle = g[:, 4]
    assert np.ptp(middle[:, 0]) < 1e-9
    v = board_vanishing_points(g).columns
    truth = true_vp(R[:, 1])
    assert np.linalg.norm(v.point_px - truth[:2] / truth[2]) < 1e-6 * np.linalg.norm(
        truth[:2] / truth[2])


def test_noisy_refinement_beats_the_linear_start_in_its_own_objective() -> None:
    rng = np.random.default_rng(0)
    R, t = centred_pose([0.5, -0.3, 0.1])
    g = board_grid(R, t, noise=0.5, rng=rng)
    lines = grid_families(g).rows
    lin = vanishing_point(lines, refine=False)
    opt = vanishing_point(lines)
    assert opt.rms_px <= lin.rms_px
    assert 0.2 < opt.rms_px < 0.6  # the corner noise level (0.5 px, minus fitted dof)


def test_caprile_torre_orthocenter_of_a_cube() -> None:
    R = rotvec_to_matrix(np.array([0.6, -0.7, 0.3]))
    v = [true_vp(R[:, k]) for k in range(3)]
    p = [x[:2] / x[2] for x in v]
    c = orthocenter(*p)
    assert np.abs(c - K[:2, 2]).max() < 1e-8
    assert focal_from_orthogonal_pair(p[0], p[1], c) == pytest.approx(800.0, rel=1e-10)
    with pytest.raises(DegenerateGeometryError, match="collinear"):
        orthocenter(p[0], p[1], (p[0] + p[1]) / 2)


def _board_views(rng, n: int = 6, noise: float = 0.3):
    grids = []
    for _ in range(n):
        axis = rng.normal(size=3) * np.array([1.0, 1.0, 0.2])
        axis /= np.linalg.norm(axis)
        R, t = centred_pose(axis * rng.uniform(0.5, 0.8), rng.uniform(0.45, 0.7))
        grids.append(board_grid(R, t, noise=noise, rng=rng))
    return grids


def test_caprile_torre_intrinsics_from_noisy_boards() -> None:
    rng = np.random.default_rng(2)
    res = intrinsics_from_vanishing(_board_views(rng), SIZE)
    assert abs(res.f_px - 800.0) < 0.02 * 800.0
    assert np.linalg.norm(res.principal_point - K[:2, 2]) < 5.0
    assert res.n_constraints == 12 and not res.fixed_principal_point
    assert res.camera.K[0, 0] == res.f_px
    # One image: principal point held at the image centre, f from two constraints.
    one = intrinsics_from_vanishing(_board_views(rng, n=1), SIZE)
    assert one.fixed_principal_point and abs(one.f_px - 800.0) < 0.05 * 800.0


def test_fronto_parallel_boards_are_refused() -> None:
    R, t = centred_pose([0.0, 0.0, 0.2])
    with pytest.raises(DegenerateGeometryError, match=r"at infinity.*tilt"):
        intrinsics_from_vanishing([board_grid(R, t)], SIZE)
    with pytest.raises(NotEnoughPointsError, match="use a larger board"):
        board_vanishing_points(board_grid(R, t, rows=2, cols=2))


def test_pose_from_vanishing_points_and_square_size() -> None:
    R, t = centred_pose([0.5, -0.3, 2.0], 0.7)
    R_est, t_est = pose_from_vanishing(K, board_grid(R, t), SQUARE)
    assert rotation_angle(R_est.T @ R) < 1e-9
    assert np.abs(t_est - t).max() < 1e-9


def _stereo_views(noise: float, seed: int = 4):
    rng = np.random.default_rng(seed)
    R_B = rotvec_to_matrix(np.array([0.01, -0.06, 0.005]))
    T_B = np.array([-0.12, 0.002, 0.004])
    left, right = [], []
    for _ in range(4):
        axis = rng.normal(size=3) * np.array([1.0, 1.0, 0.2])
        R, t = centred_pose(axis / np.linalg.norm(axis) * rng.uniform(0.4, 0.7), 0.6)
        left.append(board_grid(R, t, noise=noise, rng=rng))
        right.append(board_grid(R_B @ R, R_B @ t + T_B, noise=noise, rng=rng))
    return R_B, T_B, left, right


def test_stereo_refinement_is_exact_on_exact_corners() -> None:
    R_B, T_B, left, right = _stereo_views(0.0)
    Rl, tl = pose_from_vanishing(K, left[0], SQUARE)
    Rr, tr = pose_from_vanishing(K, right[0], SQUARE)
    _, T0 = stereo_from_poses(Rl, tl, Rr, tr)
    assert np.abs(T0 - T_B).max() < 1e-9  # R_B = R_r R_l^T, T_B = T_r - R_B T_l
    start = rotvec_to_matrix(np.array([0.01, -0.01, 0.005])) @ R_B
    ref = refine_stereo_adjacent(K, K, left, right, SQUARE, start, T_B + 0.01)
    assert np.abs(ref.T - T_B).max() < 1e-9 and rotation_angle(ref.R.T @ R_B) < 1e-9


def test_stereo_from_vanishing_and_adjacent_corner_refinement() -> None:
    R_B, T_B, left, right = _stereo_views(0.2)
    Rl, tl = pose_from_vanishing(K, left[0], SQUARE)
    Rr, tr = pose_from_vanishing(K, right[0], SQUARE)
    R0, T0 = stereo_from_poses(Rl, tl, Rr, tr)
    assert np.linalg.norm(T0 - T_B) < 5e-3 and rotation_angle(R0.T @ R_B) < np.radians(0.5)
    ref = refine_stereo_adjacent(K, K, left, right, SQUARE, R0, T0)
    # Noise-limited (0.2 px, 4 boards): about 1 mm and 0.1 degree.
    assert np.linalg.norm(ref.T - T_B) < 2.5e-3
    assert rotation_angle(ref.R.T @ R_B) < np.radians(0.15)
    assert ref.rms_px < 0.5 and ref.rms_distance < 1.5e-3
    # From a start 2 cm and 1 degree off it reaches the same rig.
    far = refine_stereo_adjacent(K, K, left, right, SQUARE,
                                 rotvec_to_matrix(np.radians([0.6, -0.6, 0.5])) @ R_B,
                                 T_B + np.array([0.015, -0.01, 0.008]))
    assert np.abs(far.T - ref.T).max() < 1e-6


def test_bench_adaptive_lm_reaches_lowest_objective_in_fewest_iterations() -> None:
    path = Path(__file__).resolve().parents[2] / "bench" / "bench_vanishing.py"
    spec = importlib.util.spec_from_file_location("bench_vanishing", path)
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = bench  # dataclasses look their module up while executing it
    spec.loader.exec_module(bench)
    runs = bench.run_benchmark(seed=0, noise_px=0.5)
    assert bench.adaptive_wins(runs)
    fixed = [r for r in runs if r.solver.startswith("fixed")]
    assert all(r.iterations > 1000 for r in fixed)
