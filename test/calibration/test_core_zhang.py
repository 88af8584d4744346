"""Homographies (METHODS.md 2) and Zhang's closed form (METHODS.md 3)."""

from __future__ import annotations

import numpy as np
import pytest

from calib_ros.calibration.homography import dlt_homography, fit_homography
from calib_ros.calibration.zhang import (
    extrinsics_from_homography,
    intrinsics_from_b,
    intrinsics_from_homographies,
)
from calib_ros.core.errors import DegenerateGeometryError, NotEnoughViewsError
from calib_ros.core.rotation import rotvec_to_matrix

K_TRUE = np.array([[620.0, 1.5, 330.0], [0.0, 610.0, 235.0], [0.0, 0.0, 1.0]])


def _homographies(n: int, seed: int = 0, K: np.ndarray = K_TRUE):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        R = rotvec_to_matrix(rng.normal(0, 0.5, 3))
        t = np.array([rng.normal(0, 0.1), rng.normal(0, 0.1), rng.uniform(0.5, 1.5)])
        H = K @ np.column_stack([R[:, 0], R[:, 1], t])
        out.append((H * rng.choice([-1, 1]) * rng.uniform(0.1, 10), R, t))
    return out


@pytest.mark.parametrize("n", [3, 5, 12])
def test_zhang_recovers_intrinsics_from_exact_homographies(n: int) -> None:
    hs = _homographies(n)
    K = intrinsics_from_homographies([h for h, _, _ in hs], image_size=(640, 480),
                                     zero_skew=False)
    assert np.abs(K - K_TRUE).max() / K_TRUE[0, 0] < 1e-9


def test_zhang_two_views_with_zero_skew() -> None:
    K0 = K_TRUE.copy()
    K0[0, 1] = 0.0
    hs = _homographies(2, seed=4, K=K0)
    K = intrinsics_from_homographies([h for h, _, _ in hs], image_size=(640, 480))
    assert np.abs(K - K0).max() / K0[0, 0] < 1e-9


def test_zhang_formulas_use_corrected_errata() -> None:
    """u0 = gamma v0 / beta - B13 alpha^2 / lambda; gamma = -B12 alpha^2 beta / lambda."""
    Kinv = np.linalg.inv(K_TRUE)
    B = Kinv.T @ Kinv * 3.7
    b = np.array([B[0, 0], B[0, 1], B[1, 1], B[0, 2], B[1, 2], B[2, 2]])
    assert np.allclose(intrinsics_from_b(b), K_TRUE, rtol=1e-12, atol=1e-9)
    assert np.allclose(intrinsics_from_b(-b), K_TRUE, rtol=1e-12, atol=1e-9)  # B11 < 0 flipped


def test_extrinsics_choose_the_sign_that_puts_the_target_in_front() -> None:
    for H, R, t in _homographies(6, seed=2):
        R_est, t_est = extrinsics_from_homography(K_TRUE, H)
        assert np.allclose(R_est, R, atol=1e-9) and np.allclose(t_est, t, atol=1e-9)
        assert abs(np.linalg.det(R_est) - 1) < 1e-12


def test_homography_dlt_is_exact_and_refinement_reduces_noise_error() -> None:
    rng = np.random.default_rng(1)
    H, _, _ = _homographies(1, seed=7)[0]
    xy = rng.uniform(0, 0.25, (40, 2))
    p = np.column_stack([xy, np.ones(40)]) @ H.T
    uv = p[:, :2] / p[:, 2:]
    H_est = dlt_homography(xy, uv)
    assert np.allclose(H_est / H_est[2, 2], H / H[2, 2], rtol=1e-9)
    noisy = uv + rng.normal(0, 0.5, uv.shape)
    plain = fit_homography(xy, noisy, refine=False)
    refined = fit_homography(xy, noisy)
    assert refined.rms_px <= plain.rms_px + 1e-12


def test_degenerate_inputs_raise_clear_errors() -> None:
    with pytest.raises(NotEnoughViewsError, match="at least 4"):
        dlt_homography(np.zeros((3, 2)), np.zeros((3, 2)))
    line = np.column_stack([np.linspace(0, 1, 10), np.zeros(10)])
    with pytest.raises(DegenerateGeometryError, match="collinear"):
        dlt_homography(line, line * 100)
    hs = _homographies(1)
    with pytest.raises(NotEnoughViewsError, match="at least 3 views"):
        intrinsics_from_homographies([hs[0][0]], zero_skew=False)
    # Parallel planes (the same orientation twice): K is undetermined.
    H = hs[0][0]
    with pytest.raises(DegenerateGeometryError):
        intrinsics_from_homographies([H, H * 2, H * 3], zero_skew=False)
