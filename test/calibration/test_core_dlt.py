"""DLT of P and RQ decomposition for general non-coplanar targets (METHODS.md section 4)."""

from __future__ import annotations

import numpy as np
import pytest
from test_core_trihedral import SIZE, scene

from calib_ros.calibration.dlt import calibrate_dlt, decompose_projection, dlt_projection
from calib_ros.calibration.trihedral import calibrate_trihedral
from calib_ros.core.errors import DegenerateGeometryError, NotEnoughPointsError
from calib_ros.core.rotation import rotation_angle, rotvec_to_matrix

K = np.array([[900.0, 1.5, 310.0], [0.0, 880.0, 250.0], [0.0, 0.0, 1.0]])


def random_target(n: int = 40, seed: int = 0):
    rng = np.random.default_rng(seed)
    obj = rng.uniform(-0.3, 0.3, (n, 3))
    R = rotvec_to_matrix(np.array([0.3, -0.5, 0.2]))
    t = np.array([0.05, -0.02, 1.5])
    p = (obj @ R.T + t) @ K.T
    return obj, p[:, :2] / p[:, 2:], R, t


def test_dlt_and_rq_recover_k_r_t_exactly() -> None:
    obj, uv, R, t = random_target()
    P = dlt_projection(obj, uv)
    K_est, R_est, t_est = decompose_projection(P)
    assert np.abs(K_est - K).max() < 1e-7
    assert rotation_angle(R_est.T @ R) < 1e-10
    assert np.abs(t_est - t).max() < 1e-10


@pytest.mark.parametrize("scale", [-3.0, -1e-3, 2.0])
def test_decomposition_fixes_signs_for_any_scale_of_p(scale: float) -> None:
    _, _, R, t = random_target()
    P = scale * K @ np.column_stack([R, t])
    K_est, R_est, t_est = decompose_projection(P)
    assert K_est[0, 0] > 0 and K_est[1, 1] > 0 and np.linalg.det(R_est) == pytest.approx(1)
    assert np.abs(K_est - K).max() < 1e-9
    assert np.abs(R_est - R).max() < 1e-12
    assert np.abs(t_est - t).max() < 1e-12


def test_dlt_agrees_with_trihedral_on_the_same_clicked_points() -> None:
    _, _, _, obj, labels, _, clicked = scene(seed=4)
    tri = calibrate_trihedral(obj, clicked, labels, image_size=SIZE)
    dlt = calibrate_dlt(obj, clicked, image_size=SIZE, labels=labels)
    # Both refine the same 11 parameters from different starts: they reach the same
    # minimum (tolerance 1e-3 px on K, 1e-6 m on the camera position).
    assert np.abs(dlt.K - tri.K).max() < 1e-3
    assert np.linalg.norm(dlt.r_cam - tri.r_cam) < 1e-6
    assert dlt.rms_px == pytest.approx(tri.rms_px, rel=1e-6)
    assert dlt.per_plane_rms_px.keys() == tri.per_plane_rms_px.keys()
    # The unrefined DLT is already close to the truth.
    closed = calibrate_dlt(obj, clicked, image_size=SIZE, refine=False)
    assert np.abs(closed.K - tri.K).max() < 15.0


def test_coplanar_points_are_refused_with_the_remedy() -> None:
    obj, uv, _, _ = random_target()
    flat = obj.copy()
    flat[:, 2] = 0.0
    with pytest.raises(DegenerateGeometryError, match=r"coplanar.*trihedral or Zhang"):
        calibrate_dlt(flat, uv)


def test_too_few_points_are_refused() -> None:
    obj, uv, _, _ = random_target(n=5)
    with pytest.raises(NotEnoughPointsError, match=r"5 points are too few.*at least 6"):
        calibrate_dlt(obj, uv)
