"""One-image calibration from a trihedral target (METHODS.md section 4)."""

from __future__ import annotations

import numpy as np
import pytest

from calib_ros.calibration.trihedral import (
    PLANES,
    calibrate_trihedral,
    fit_plane_homographies,
    merge_poses,
    pose_from_plane,
    refine_single_image,
)
from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import DegenerateGeometryError, InputError, NotEnoughPointsError
from calib_ros.core.rotation import rotation_angle

K_TRUE = np.array([[820.0, 0.0, 318.0], [0.0, 805.0, 243.0], [0.0, 0.0, 1.0]])
SIZE = (640, 480)


def look_at(position: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera pose of a camera at ``position`` looking at ``target``, world Z up."""
    up = np.array([0.0, 0.0, 1.0])
    z = target - position
    z /= np.linalg.norm(z)
    y = -up + (up @ z) * z
    y /= np.linalg.norm(y)
    R = np.vstack([np.cross(y, z), y, z])
    return R, -R @ position


def trihedral_points(n: int = 7, square: float = 0.03, start: float = 0.03
                     ) -> tuple[np.ndarray, list[str]]:
    """n x n grid points on each of the planes XY, XZ, YZ (m)."""
    g = start + square * np.arange(n)
    a, b = (m.ravel() for m in np.meshgrid(g, g))
    z = np.zeros_like(a)
    pts = np.concatenate([np.column_stack([a, b, z]), np.column_stack([a, z, b]),
                          np.column_stack([z, a, b])])
    return pts, ["XY"] * len(a) + ["XZ"] * len(a) + ["YZ"] * len(a)


def scene(seed: int = 0, noise: float = 0.5, *, K: np.ndarray = K_TRUE,
          D: np.ndarray | None = None, n: int = 7):
    """True camera, pose, points, labels, exact and 'hand-clicked' pixels (noise + rounding)."""
    camera = CameraModel(SIZE, K, np.zeros(5) if D is None else D)
    R, t = look_at(np.array([0.75, 0.62, 0.55]), np.array([0.1, 0.1, 0.1]))
    obj, labels = trihedral_points(n)
    uv = camera.project_world(R, t, obj)
    clicked = np.round(uv + np.random.default_rng(seed).normal(0.0, noise, uv.shape))
    return camera, R, t, obj, labels, uv, clicked


def test_closed_form_is_exact_on_noise_free_points() -> None:
    _, R, t, obj, labels, uv, _ = scene()
    res = calibrate_trihedral(obj, uv, labels, image_size=SIZE, refine=False)
    assert np.abs(res.K - K_TRUE).max() < 1e-6
    assert rotation_angle(res.R.T @ R) < 1e-9
    assert np.abs(res.t - t).max() < 1e-9
    assert res.rms_px < 1e-8


def test_each_plane_axis_rule_gives_the_true_pose() -> None:
    _, R, t, obj, labels, uv, _ = scene()
    fits = fit_plane_homographies(obj, uv, labels)
    assert [f.plane for f in fits] == list(PLANES)
    for f in fits:
        Rp, tp = pose_from_plane(K_TRUE, f.homography.H, f.plane)
        assert rotation_angle(Rp.T @ R) < 1e-9, f.plane  # YZ: i = j x k (printed typo)
        assert np.abs(tp - t).max() < 1e-9, f.plane
        assert np.linalg.det(Rp) == pytest.approx(1.0)


def test_trihedral_recovers_intrinsics_within_three_sigma_from_clicked_points() -> None:
    camera, R, t, obj, labels, _, clicked = scene(seed=0)
    res = calibrate_trihedral(obj, clicked, labels, image_size=SIZE)
    for name, true in [("fx", 820.0), ("fy", 805.0), ("cx", 318.0), ("cy", 243.0),
                       ("skew", 0.0)]:
        est = {"fx": res.K[0, 0], "fy": res.K[1, 1], "cx": res.K[0, 2], "cy": res.K[1, 2],
               "skew": res.K[0, 1]}[name]
        assert abs(est - true) < 3 * res.sigma[name], (name, est, res.sigma[name])
    # Noise per coordinate: 0.5 px Gaussian + rounding (1/12 px^2): the RMS of a point
    # is about sqrt(2 (0.25 + 1/12)) = 0.82 px; the refinement started from the truth
    # reaches the same minimum.
    from_truth = refine_single_image(camera, obj, clicked, R, t, method="truth")
    assert abs(res.rms_px - from_truth.rms_px) <= 0.05 * from_truth.rms_px
    assert 0.6 < res.rms_px < 1.0
    assert set(res.per_plane_rms_px) == set(PLANES)
    # Camera position (paper: r_cam) against the truth, within 3 sigma per axis.
    r_true = -R.T @ t
    err = res.r_cam - r_true
    for k, axis in enumerate("xyz"):
        assert abs(err[k]) < 3 * res.sigma[f"r_cam_{axis}"]
    assert np.linalg.norm(err) < 0.01  # metres, at about 1.1 m
    assert np.allclose(res.M_ext, np.column_stack([res.A_cam.T, -res.A_cam.T @ res.r_cam]))
    assert np.allclose(res.P, res.K @ res.M_ext)


def test_gibbs_and_quaternion_merges_agree_after_refinement() -> None:
    _, _, _, obj, labels, _, clicked = scene(seed=1)
    q = calibrate_trihedral(obj, clicked, labels, image_size=SIZE, merge="quaternion")
    g = calibrate_trihedral(obj, clicked, labels, image_size=SIZE, merge="gibbs")
    assert np.abs(q.K - g.K).max() < 1e-4
    assert rotation_angle(q.R_initial.T @ g.R_initial) < 1e-2
    R0, _ = merge_poses([q.R_initial, q.R_initial], [q.t, q.t], method="gibbs")
    assert rotation_angle(R0.T @ q.R_initial) < 1e-12
    with pytest.raises(InputError, match="unknown pose merge method 'mean'"):
        merge_poses([q.R], [q.t], method="mean")


def test_fix_skew_holds_gamma_at_zero_and_allows_two_planes() -> None:
    _, _, _, obj, labels, _, clicked = scene(seed=2)
    res = calibrate_trihedral(obj, clicked, labels, image_size=SIZE, fix_skew=True)
    assert res.K[0, 1] == 0.0 and "skew" not in res.sigma
    keep = np.array([lab != "YZ" for lab in labels])
    two = calibrate_trihedral(obj[keep], clicked[keep], [lab for lab in labels if lab != "YZ"],
                              image_size=SIZE, fix_skew=True)
    assert abs(two.K[0, 0] - 820.0) < 3 * two.sigma["fx"]
    with pytest.raises(DegenerateGeometryError, match=r"only with zero skew.*YZ"):
        calibrate_trihedral(obj[keep], clicked[keep], [lab for lab in labels if lab != "YZ"],
                            image_size=SIZE)


def test_free_distortion_recovers_k1() -> None:
    D = np.array([-0.25, 0.0, 0.0, 0.0, 0.0])
    _, _, _, obj, labels, _, clicked = scene(seed=3, noise=0.3, D=D, n=9)
    res = calibrate_trihedral(obj, clicked, labels, image_size=SIZE, fix_skew=True,
                              free_distortion=("k1",))
    assert abs(res.camera.D[0] + 0.25) < 3 * res.sigma["k1"]
    assert res.rms_px < 0.7
    with pytest.raises(NotEnoughPointsError, match="too few to free distortion"):
        few = np.concatenate([off + np.arange(0, 27, 3) for off in (0, 81, 162)])
        calibrate_trihedral(obj[few], clicked[few], [labels[i] for i in few],
                            image_size=SIZE, fix_skew=True, free_distortion=("k1",))
    with pytest.raises(InputError, match="unknown distortion coefficient"):
        calibrate_trihedral(obj, clicked, labels, free_distortion=("k9",))


def test_all_points_on_one_plane_is_refused() -> None:
    _, _, _, obj, labels, _, clicked = scene()
    xy = np.array([lab == "XY" for lab in labels])
    with pytest.raises(DegenerateGeometryError, match=r"all 49 points are on plane XY.*Zhang"):
        calibrate_trihedral(obj[xy], clicked[xy], ["XY"] * 49)


def test_bad_inputs_name_the_plane_or_the_point() -> None:
    _, _, _, obj, labels, _, clicked = scene()
    labels = list(labels)
    few = [i for i, lab in enumerate(labels) if lab != "XZ"] + [49, 50, 51]
    with pytest.raises(NotEnoughPointsError, match="plane XZ has 3 points"):
        calibrate_trihedral(obj[few], clicked[few], [labels[i] for i in few])
    bad = labels.copy()
    bad[5] = "XW"
    with pytest.raises(InputError, match="unknown plane label 'XW' \\(point 5\\)"):
        calibrate_trihedral(obj, clicked, bad)
    off = obj.copy()
    off[60, 1] = 0.05
    with pytest.raises(InputError, match=r"point 60 is labelled XZ but has Y = 0\.05"):
        calibrate_trihedral(off, clicked, labels)
    line = obj.copy()
    line[49:98, 0] = line[49:98, 2]  # the XZ points moved onto the line X = Z
    with pytest.raises(DegenerateGeometryError, match="49 points of plane XZ are collinear"):
        calibrate_trihedral(line, clicked, labels)
    with pytest.raises(InputError, match="must be shaped"):
        calibrate_trihedral(obj[:, :2], clicked, labels)
