"""Round trips of the rotation parametrizations (METHODS.md section 4): Gibbs, rotation
vector, quaternion, to 1e-12, including rotations near 180 degrees."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calib_ros.core.errors import DegenerateGeometryError
from calib_ros.core.rotation import (
    GIBBS_MAX_ANGLE_RAD,
    average_rotations,
    average_rotations_gibbs,
    gibbs_to_matrix,
    matrix_to_gibbs,
    matrix_to_quaternion,
    matrix_to_rotvec,
    quaternion_to_matrix,
    rotation_angle,
    rotvec_to_matrix,
)

TOL = 1e-12


def _axes(n: int, seed: int) -> np.ndarray:
    a = np.random.default_rng(seed).normal(size=(n, 3))
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def _angles() -> np.ndarray:
    """From tiny to 180 degrees, dense near both ends."""
    return np.concatenate([[0.0, 1e-12, 1e-6, 1e-3], np.linspace(0.01, np.pi - 0.01, 25),
                           np.pi - np.array([1e-3, 1e-5, 1e-8, 0.0])])


def _same_rotvec(a: np.ndarray, b: np.ndarray) -> float:
    """Distance of rotation vectors; at exactly 180 degrees +-axis are the same rotation."""
    return min(np.abs(a - b).max(), np.abs(a + b).max()) if np.linalg.norm(a) > 3.14 \
        else np.abs(a - b).max()


@pytest.mark.parametrize("angle", _angles())
def test_rotvec_and_quaternion_round_trip_at_every_angle(angle: float) -> None:
    for axis in _axes(5, seed=int(angle * 1e6) % 1000):
        rv = axis * angle
        R = rotvec_to_matrix(rv)
        assert np.abs(R @ R.T - np.eye(3)).max() < TOL
        assert _same_rotvec(matrix_to_rotvec(R), rv) < TOL
        assert np.abs(rotvec_to_matrix(matrix_to_rotvec(R)) - R).max() < TOL
        q = matrix_to_quaternion(R)
        assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < TOL
        assert np.abs(quaternion_to_matrix(q) - R).max() < TOL
        q_expected = np.append(np.sin(angle / 2) * axis, np.cos(angle / 2))
        assert min(np.abs(q - q_expected).max(), np.abs(q + q_expected).max()) < TOL


def test_stacks_convert_as_single_rotations_and_as_scipy_does() -> None:
    """Stacks (numpy Rodrigues, quaternion-based inverse) against one-by-one and scipy."""
    from scipy.spatial.transform import Rotation

    angles = _angles()
    rv = (_axes(len(angles) * 4, seed=3).reshape(len(angles), 4, 3) * angles[:, None, None])
    R = rotvec_to_matrix(rv)
    assert R.shape == (len(angles), 4, 3, 3)
    flat = rv.reshape(-1, 3)
    np.testing.assert_allclose(R.reshape(-1, 3, 3), Rotation.from_rotvec(flat).as_matrix(),
                               rtol=0, atol=TOL)
    for r, m in zip(flat, R.reshape(-1, 3, 3), strict=True):
        assert np.abs(rotvec_to_matrix(r) - m).max() < TOL
    back = matrix_to_rotvec(R)
    assert back.shape == (len(angles), 4, 3)
    for got, want, m in zip(back.reshape(-1, 3), flat, R.reshape(-1, 3, 3), strict=True):
        assert _same_rotvec(got, want) < TOL
        if 0.01 < np.linalg.norm(want) < 2.0:  # OpenCV's Rodrigues, where it is exact
            assert np.abs(got - cv2.Rodrigues(m)[0].ravel()).max() < 1e-9
    # a slightly non-orthonormal matrix: the rotation of its normalized quaternion, as scipy
    noisy = R[10, 0] + 1e-9 * np.random.default_rng(0).normal(size=(3, 3))
    assert _same_rotvec(matrix_to_rotvec(noisy), Rotation.from_matrix(noisy).as_rotvec()) < 1e-8


def test_small_stacks_on_python_floats_give_the_numpy_stacks_values() -> None:
    """Stacks of up to 8 rows (the tracker's bodies) take Python floats: the same values."""
    # (to rounding: numpy's einsum may sum the squares in another order)
    from calib_ros.core import rotation

    angles = _angles()
    rv = _axes(len(angles), seed=5) * angles[:, None]
    for rows in (rv[:8], rv[-8:], rv[8:16], rv[:1]):
        small_R, small_phi = rotvec_to_matrix(rows), matrix_to_rotvec(rotvec_to_matrix(rows))
        assert small_R.shape == (len(rows), 3, 3) and small_phi.shape == (len(rows), 3)
        few, rotation._FEW_ROWS = rotation._FEW_ROWS, 0  # the numpy path
        try:
            np.testing.assert_allclose(small_R, rotvec_to_matrix(rows), rtol=0, atol=1e-14)
            np.testing.assert_allclose(small_phi, matrix_to_rotvec(rotvec_to_matrix(rows)),
                                       rtol=0, atol=1e-14)
        finally:
            rotation._FEW_ROWS = few


def test_small_stacks_with_a_non_finite_row_give_nan_as_the_numpy_stacks() -> None:
    """A diverged rotation vector in a small stack: NaN in its row, as in the numpy path
    (the Python floats' math.sin would raise on an infinite angle)."""
    rows = np.array([[0.1, 0.2, 0.3], [np.inf, 0.0, 0.0], [np.nan, 0.0, 0.0]])
    with np.errstate(invalid="ignore"):
        R = rotvec_to_matrix(rows)
    assert R.shape == (3, 3, 3) and np.isnan(R[1:]).any(axis=(1, 2)).all()
    np.testing.assert_allclose(R[0], rotvec_to_matrix(rows[0]), atol=1e-15)


@pytest.mark.parametrize("angle", [a for a in _angles() if a < np.radians(170)])
def test_gibbs_round_trips_and_equals_tan_half_angle(angle: float) -> None:
    for axis in _axes(5, seed=7):
        R = rotvec_to_matrix(axis * angle)
        g = matrix_to_gibbs(R)
        # g = tan(theta / 2) e: the corrected inverse vex(A - A^T) / (1 + trace A).
        assert np.abs(g - np.tan(angle / 2) * axis).max() < TOL * max(1.0, np.linalg.norm(g))
        assert np.abs(gibbs_to_matrix(g) - R).max() < TOL
        assert np.abs(matrix_to_gibbs(gibbs_to_matrix(g)) - g).max() < TOL * max(
            1.0, np.linalg.norm(g) ** 2)


def test_gibbs_matrix_round_trip_holds_up_to_the_refusal_limit() -> None:
    for angle in (np.radians(179.0), np.pi - 1e-2, np.pi - 1e-3):
        for axis in _axes(5, seed=3):
            R = rotvec_to_matrix(axis * angle)
            g = matrix_to_gibbs(R)
            assert np.isfinite(g).all()
            assert np.abs(gibbs_to_matrix(g) - R).max() < TOL


def test_printed_gibbs_inverse_dividing_by_trace_alone_is_wrong() -> None:
    R = rotvec_to_matrix(np.array([0.3, -0.2, 0.5]))
    S = R - R.T
    printed = np.array([S[2, 1], S[0, 2], S[1, 0]]) / np.trace(R)
    assert np.abs(gibbs_to_matrix(printed) - R).max() > 1e-3
    assert np.abs(gibbs_to_matrix(matrix_to_gibbs(R)) - R).max() < TOL


@pytest.mark.parametrize("delta", [0.0, 1e-12, 1e-8, 1e-5, 1.9e-4])
def test_gibbs_refuses_near_180_degrees_with_a_clear_error_never_nan(delta: float) -> None:
    assert np.pi - delta > GIBBS_MAX_ANGLE_RAD
    for axis in _axes(3, seed=11):
        R = rotvec_to_matrix(axis * (np.pi - delta))
        with pytest.raises(DegenerateGeometryError, match=r"too close to 180 deg.*quaternions"):
            matrix_to_gibbs(R)


def test_rotation_angle_and_averages_of_nearby_rotations_agree() -> None:
    rng = np.random.default_rng(5)
    base = rotvec_to_matrix(np.array([0.4, 1.0, -0.7]))
    Rs = np.array([base @ rotvec_to_matrix(rng.normal(0, 0.01, 3)) for _ in range(3)])
    Rq = average_rotations(Rs)
    Rg = average_rotations_gibbs(Rs)
    # Both are consistent means; for a 0.01 rad spread they differ at second order only.
    assert rotation_angle(Rq.T @ Rg) < 5e-4
    assert rotation_angle(Rq.T @ base) < 0.02
    assert abs(rotation_angle(rotvec_to_matrix(np.array([0, 0, 2.5]))) - 2.5) < TOL


def test_quaternion_near_the_previous_one_is_continuous_through_180_degrees() -> None:
    # w >= 0 flips the sign where the angle passes 180 degrees; near= keeps the sign of
    # the previous quaternion (the kinematics' continuous quaternion), the same rotation
    axis = _axes(1, seed=7)[0]
    prev = None
    for angle in np.linspace(0.0, 2.0 * np.pi, 73):
        R = rotvec_to_matrix(axis * angle)
        q = matrix_to_quaternion(R, near=prev)
        canonical = matrix_to_quaternion(R)
        assert canonical[3] >= 0
        assert np.allclose(q, canonical, atol=1e-15) or np.allclose(q, -canonical, atol=1e-15)
        if prev is not None:
            assert np.linalg.norm(q - prev) < 0.05  # 5 deg steps: |dq| = 2 sin(1.25 deg)
        prev = q
    assert prev is not None and prev[3] < 0  # a full turn: -q of the start
