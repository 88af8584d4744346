"""cornerSubPix's pull on curved grid lines (subpix_curvature) and its removal."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy.special import erf

from calib_ros.calibration.detection import (
    SUBPIX_CRITERIA,
    DetectorOptions,
    detect,
    refine_corners,
)
from calib_ros.calibration.fisheye import fisheye_detector
from calib_ros.calibration.subpix_curvature import curvature_bias
from calib_ros.core.targets import chessboard
from calib_ros.synth.render import RenderOptions, render_view, visible_corners
from calib_ros.synth.rig import fisheye_rig
from calib_ros.synth.scenes import calibration_scene, frame_rng


def _curved_grid(kappa: float, spacing: float = 20.0) -> np.ndarray:
    """(5, 5, 2) grid of a corner field whose rows are parabolas of curvature kappa."""
    c, r = np.meshgrid(np.arange(5) - 2.0, np.arange(5) - 2.0)
    u = 100.0 + spacing * c
    v = 100.0 + spacing * r + 0.5 * kappa * (spacing * c) ** 2
    return np.stack([u, v], axis=2)


def test_straight_lines_get_no_correction() -> None:
    c, r = np.meshgrid(np.arange(9.0), np.arange(6.0))
    A = np.array([[17.0, 3.0], [-2.5, 14.0]])
    grid = np.stack([c, r], axis=2) @ A.T + [101.3, 57.8]
    hw = np.full((6, 9), 6)
    assert np.array_equal(curvature_bias(grid, hw, SUBPIX_CRITERIA), np.zeros((6, 9, 2)))


def test_bias_is_the_curvatures_share_of_the_refinement_error() -> None:
    # An X-junction whose horizontal line is a parabola (curvature 1/150 px^-1, the order of
    # a fisheye board line) and whose vertical line is straight, at (100.3, 100.6); the same
    # junction with both lines straight has the same pixel-grid error.
    q = np.array([100.3, 100.6])
    v, u = np.mgrid[0:200, 0:200].astype(float)
    du, dv = u - q[0], v - q[1]

    def refined(kappa: float) -> np.ndarray:
        img = 127.5 * (1 + erf((dv - 0.5 * kappa * du**2) / 0.9) * erf(du / 0.9))
        return refine_corners(img.astype(np.uint8), q[None], 9)[0]

    pull = refined(1.0 / 150.0) - refined(0.0)
    assert pull[1] < -0.05  # to the convex side (up)
    grid = _curved_grid(1.0 / 150.0)
    grid += q - grid[2, 2]
    bias = curvature_bias(grid, np.full((5, 5), 9), SUBPIX_CRITERIA)[2, 2]
    assert np.abs(pull - bias).max() < 0.01


def test_fisheye_detections_lose_the_outward_radial_bias() -> None:
    rig = fisheye_rig(150.0)
    board = chessboard(9, 6, 0.03)
    opts = RenderOptions(noise_sigma=1.0, blur_sigma_px=0.6)
    scene = calibration_scene(rig, board, n_frames=6, rate_hz=1.0, seed=9, options=opts)
    cam = rig.left
    radial = {True: [], False: []}
    for i in range(6):
        (R, t), _ = scene.poses(i)
        img = render_view(cam, board, R, t, options=opts, rng=frame_rng(9, i, 0))
        truth = visible_corners(cam, board, R, t)
        ref = dict(zip(truth.ids.tolist(), truth.uv, strict=True))
        for on in (True, False):
            d = detect(img, board, options=replace(fisheye_detector(DetectorOptions()),
                                                   subpix_curvature=on))
            assert d is not None
            tr = np.array([ref[k] for k in d.point_ids.tolist()])
            out = tr - [cam.cx, cam.cy]
            out /= np.linalg.norm(out, axis=1, keepdims=True)
            radial[on] += np.sum((d.image_points - tr) * out, axis=1).tolist()
    # Measured on these 6 views: +0.0137 px without the correction, -0.0005 px with it.
    assert np.mean(radial[False]) > 0.01
    assert abs(np.mean(radial[True])) < 0.003
