"""Coverage measures of known poses (projected corners, no images) and progress hints."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib_ros.calibration.coverage import Coverage, coverage, outer_corners, view_measures
from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import InputError
from calib_ros.core.observations import Detection
from calib_ros.core.targets import charuco, chessboard

CAM = CameraModel((640, 480), np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]]))
BOARD = chessboard(9, 6, 0.03)


def view(target, *, distance=0.8, offset=(0.0, 0.0), tilt_deg=0.0, axis=(0, 1, 0)):
    """Detection of the board centred at (offset, distance), tilted about ``axis``."""
    R = Rotation.from_rotvec(np.deg2rad(tilt_deg) * np.asarray(axis, float)).as_matrix()
    P = target.object_points
    centre = 0.5 * (P.min(axis=0) + P.max(axis=0))
    t = np.array([*offset, distance]) - R @ centre
    uv = CAM.project_world(R, t, P)
    return Detection(uv, target.point_ids, CAM.image_size)


def test_centred_fronto_parallel_board():
    m = view_measures(view(BOARD), BOARD)
    assert m.x == pytest.approx(0.5, abs=0.01)
    assert m.y == pytest.approx(0.5, abs=0.01)
    assert m.skew < 0.01
    # outer corners span 8 x 5 squares of 0.03 m at 0.8 m, f = 600 px
    side_u, side_v = 600 * 8 * 0.03 / 0.8, 600 * 5 * 0.03 / 0.8
    assert m.size == pytest.approx(np.sqrt(side_u * side_v / (640 * 480)), rel=1e-6)


def test_board_at_left_edge_and_bottom():
    m = view_measures(view(BOARD, offset=(-0.42, 0.3)), BOARD)
    assert m.x < 0.05
    assert m.y > 0.95


def test_tilt_raises_skew():
    flat = view_measures(view(BOARD), BOARD)
    tilted = view_measures(view(BOARD, tilt_deg=35, axis=(1, 1, 0)), BOARD)
    assert tilted.skew > 0.3 > flat.skew


def test_partial_charuco_uses_largest_rectangle_of_detected_ids():
    target = charuco(7, 5, 0.04)
    full = view(target)
    keep = (full.point_ids % 7) < 4  # left four columns only
    part = full.subset(keep)
    q = outer_corners(part, target)
    ids = {0: 0, 1: 3, 2: 31, 3: 28}  # ul, ur, dr, dl of columns 0..3, rows 0..4
    for k, pid in ids.items():
        assert np.allclose(q[k], full.image_points[pid])
    m = view_measures(part, target)
    assert m.x < view_measures(full, target).x


def test_unknown_ids_and_tiny_views_raise():
    d = view(BOARD)
    with pytest.raises(InputError, match="is not on target"):
        view_measures(Detection(d.image_points, d.point_ids + 100, d.image_size), BOARD)
    with pytest.raises(InputError, match="cannot be measured"):
        view_measures(d.subset(np.arange(len(d)) < 2), BOARD)


def test_progress_of_a_sweep_and_hints_name_the_weak_axes():
    # positions sweep the whole image, same distance, no tilt
    views = [view(BOARD, offset=(x, y)) for x in (-0.4, 0.0, 0.4) for y in (-0.25, 0.0, 0.25)]
    cov = coverage(views, BOARD)
    px, py, psize, pskew = cov.progress
    assert px == 1.0 and py == 1.0
    # ROS's scoring: size and skew by their maximum (a small board is not rewarded)
    assert psize == pytest.approx(cov.high[2] / 0.4) and psize < 0.9
    assert pskew < 0.05
    hints = cov.hints()
    assert any("tilt" in h for h in hints)
    assert any("closer" in h for h in hints)
    assert not any("edge" in h for h in hints)
    assert not cov.complete


def test_one_sided_views_ask_for_the_empty_edge():
    views = [view(BOARD, offset=(0.3, y), distance=d, tilt_deg=a)
             for y in (-0.2, 0.2) for d in (0.5, 1.2) for a in (0, 40)]
    cov = coverage(views, BOARD)
    assert cov.cells[:, 0].sum() == 0  # left column empty
    assert cov.cell_fraction < 0.6
    hints = cov.hints(max_hints=5)
    assert any("left" in h for h in hints)


def test_empty_set_and_bad_spans():
    assert coverage([], BOARD).hints() == ("show the board to the camera",)
    with pytest.raises(InputError, match="spans"):
        Coverage.from_parts(np.zeros((1, 4)), np.zeros((6, 8), bool), spans=(1, 1, 1))
