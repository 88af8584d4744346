"""Marker detection and stereo correspondence on rendered images against exact projections."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calib_ros.synth.render import RenderOptions
from calib_ros.synth.tracking import tracking_scene
from calib_ros.tracking.markers import EpipolarMatcher, detect_dots, detect_fiducials, label_dots


@pytest.fixture(scope="module")
def aruco_frame() -> tuple:
    scene = tracking_scene(markers="aruco", n_frames=12, n_bodies=2)
    return scene, 11, scene.render_frame(11)


@pytest.fixture(scope="module")
def dots_frame() -> tuple:
    scene = tracking_scene(markers="dots", n_frames=12, n_bodies=2)
    return scene, 11, scene.render_frame(11)


def _true_uv(scene, index: int, camera: int) -> list[tuple[int, np.ndarray]]:
    out = []
    for b, body in enumerate(scene.bodies):
        s = scene.state(index, b)
        X = body.points @ s.R.T + s.position
        if camera == 1:
            X = X @ scene.rig.R.T + scene.rig.T
        cam = scene.rig.left if camera == 0 else scene.rig.right
        out.append((b, cam.project(X)))
    return out


def test_fiducial_centres_match_exact_projections(aruco_frame) -> None:
    scene, i, (left, right) = aruco_frame
    for camera, img in ((0, left), (1, right)):
        det = detect_fiducials(img, "DICT_4X4_50")
        assert det.ids.tolist() == list(range(8))
        truth = np.concatenate([uv for _, uv in _true_uv(scene, i, camera)])
        err = det.centers - truth  # body b's centre points have ids 4b..4b+3, in id order
        # measured: about 0.05 px RMS with noise 1.5 grey levels and blur 0.6 px
        assert np.sqrt(np.mean(err**2)) < 0.15
        assert np.abs(err).max() < 0.4


def test_empty_and_noise_images_give_no_fiducials_or_dots() -> None:
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 256, (480, 640)).astype(np.uint8)
    for img in (np.zeros((480, 640), np.uint8), np.full((480, 640), 128, np.uint8), noise):
        assert len(detect_fiducials(img, "DICT_4X4_50")) == 0
    for img in (np.zeros((480, 640), np.uint8), np.full((480, 640), 128, np.uint8)):
        assert len(detect_dots(img)) == 0  # below min_contrast: no false dots
    # white noise: thousands of specks would make matching quadratic: flagged, none returned
    det = detect_dots(noise)
    assert len(det) == 0 and det.overflow


def test_dot_centroids_are_subpixel(dots_frame) -> None:
    scene, i, (left, _) = dots_frame
    det = detect_dots(left)
    truth = np.concatenate([uv for _, uv in _true_uv(scene, i, 0)])
    assert len(det) == len(truth) == 8
    d = np.linalg.norm(det.centers[:, None] - truth[None], axis=2).min(axis=1)
    assert d.max() < 0.2  # measured 0.01 to 0.08 px


def _disc_image(cx: float, cy: float, a: float, b: float, angle: float,
                slope: float) -> np.ndarray:
    """An anti-aliased ellipse (8 x 8 samples per pixel) on black, blurred, with a gain slope."""
    S, H, W = 8, 60, 80
    ys, xs = (np.mgrid[0:H * S, 0:W * S] + 0.5) / S - 0.5
    c, s = np.cos(angle), np.sin(angle)
    u, v = (xs - cx) * c + (ys - cy) * s, -(xs - cx) * s + (ys - cy) * c
    cover = ((u / a) ** 2 + (v / b) ** 2 <= 1).reshape(H, S, W, S).mean(axis=(1, 3))
    img = cv2.GaussianBlur(20.0 + 200.0 * cover, (0, 0), 0.6)
    yy, xx = np.mgrid[0:H, 0:W]
    img *= 1.0 + slope * (xx - cx) + 0.5 * slope * (yy - cy)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def test_dot_centres_hold_under_a_gain_slope_and_tilt() -> None:
    """Eq. 3e: discs and tilted discs (ellipses up to 2:1), with and without a gain slope of
    0.4 %/px (vignetting, uneven light), at random sub-pixel positions (the intensity-weighted
    centroid over the bounding box: 0.07 px RMS, 0.19 px at worst; eq. 3e 0.015 / 0.036)."""
    rng = np.random.default_rng(0)
    err = []
    for a, b, slope in ((4, 4, 0.0), (4, 4, 0.004), (8, 8, 0.004), (8, 4, 0.004),
                        (9, 4.5, 0.0), (3, 3, 0.004)):
        for _ in range(6):
            cx, cy = 40 + rng.random(), 30 + rng.random()
            det = detect_dots(_disc_image(cx, cy, a, b, rng.random() * np.pi, slope))
            assert len(det) == 1
            err.append(det.centers[0] - [cx, cy])
    assert np.sqrt(np.mean(np.square(err))) < 0.025
    assert np.abs(err).max() < 0.06


def test_dark_dots_are_found_with_dark_polarity() -> None:
    img = np.full((100, 120), 200, np.uint8)
    yy, xx = np.mgrid[0:100, 0:120]
    img[(xx - 40.3) ** 2 + (yy - 50.6) ** 2 < 25] = 20
    det = detect_dots(img, polarity="dark")
    assert len(det) == 1
    np.testing.assert_allclose(det.centers[0], [40.3, 50.6], atol=0.15)
    assert len(detect_dots(img, polarity="bright")) == 0


def test_epipolar_matching_and_labelling_recover_true_pairs(dots_frame) -> None:
    from calib_ros.core.triangulate import triangulate_stereo

    scene, _, (left, right) = dots_frame
    rig = scene.rig
    dl, dr = detect_dots(left), detect_dots(right)
    matcher = EpipolarMatcher(rig.left, rig.right, rig.R, rig.T, tol_px=2.0)
    cand = matcher.candidates(dl.centers, dr.centers)
    assert np.all(cand.disparity_px > 0) and np.all(np.abs(cand.dy_px) <= 2.0)
    tri = triangulate_stereo(rig.left, rig.right, rig.R, rig.T, dl.centers[cand.left],
                             dr.centers[cand.right], sigma_px=0.1, drop_degenerate=True)
    labs = label_dots(tri.points, [b.points for b in scene.bodies],
                      left=cand.left[tri.indices], right=cand.right[tri.indices], tol_m=0.004)
    assert [lab.body_index for lab in labs] == [0, 1]
    for lab in labs:
        assert sorted(lab.model_index.tolist()) == [0, 1, 2, 3]
        s = scene.state(11, lab.body_index)
        true = scene.bodies[lab.body_index].points[lab.model_index] @ s.R.T + s.position
        assert np.abs(tri.points[lab.point_index] - true).max() < 0.005


def test_labelling_refuses_points_that_fit_no_body() -> None:
    model = np.array([[0, 0, 0], [0.118, 0, 0], [-0.016, 0.078, 0], [0.023, 0.091, -0.033]])
    rng = np.random.default_rng(3)
    pts = rng.uniform(-0.5, 0.5, (6, 3)) + np.array([0.0, 0.0, 1.0])
    idx = np.arange(6)
    assert label_dots(pts, [model], left=idx, right=idx, tol_m=0.002) == []


def test_clean_render_corner_refinement_is_subpixel() -> None:
    scene = tracking_scene(markers="aruco", n_frames=1, n_bodies=1, options=RenderOptions())
    left, _ = scene.render_frame(0)
    det = detect_fiducials(left, "DICT_4X4_50")
    from calib_ros.tracking.bodies import marker_corners

    s = scene.state(0, 0)
    body = scene.bodies[0]
    for k, m in enumerate(body.markers):
        X = marker_corners(body.marker_size_m) @ m.R_body_marker.T + m.position
        uv = scene.rig.left.project((X - body.origin_offset_m) @ s.R.T + s.position)
        assert np.abs(det.corners[k] - uv).max() < 0.5  # refined corners, biased inwards


def test_disc_image_offset_is_the_pinhole_second_order_term() -> None:
    """eq. 3f on a distortion-free pinhole: a disc facing the camera at alpha off the axis,
    imaged with area A, has its image's centroid A sin(alpha) / (pi f) px outward (METHODS.md
    section 7a), and none on the axis; detect_dots(camera=) subtracts it."""
    from calib_ros.core.camera import CameraModel
    from calib_ros.tracking.markers import disc_image_offset

    f = 600.0
    cam = CameraModel((640, 480), [[f, 0, 320.0], [0, f, 240.0], [0, 0, 1]])
    alpha = np.radians([0.0, 10.0, 25.0])
    uv = np.column_stack([320.0 + f * np.tan(alpha), np.full(3, 240.0)])
    g = disc_image_offset(cam, uv, np.full(3, 150.0))
    np.testing.assert_allclose(g[:, 0], 150.0 * np.sin(alpha) / (np.pi * f), rtol=0.01,
                               atol=1e-9)
    np.testing.assert_allclose(g[:, 1], 0.0, atol=1e-9)
    img = np.full((480, 640), 40, np.uint8)
    cv2.circle(img, (560, 240), 7, 220, -1)
    plain, moved = detect_dots(img), detect_dots(img, camera=cam)
    np.testing.assert_allclose(plain.centers - moved.centers,
                               disc_image_offset(cam, plain.centers, plain.areas_px),
                               atol=1e-12)
    assert 0.02 < (plain.centers - moved.centers)[0, 0] < 0.04  # A sin(alpha) / (pi f), outward


def test_centres_of_corners_not_four_per_marker_are_an_error() -> None:
    """FiducialDetections.centers: the compiled crossing reads four corners per marker
    without bounds checks; three are refused (numpy's indexing raised, the kernel read
    past the array)."""
    from calib_ros.tracking.markers import FiducialDetections

    with pytest.raises(ValueError, match="4, 2"):
        _ = FiducialDetections(np.array([1, 2]), np.zeros((2, 3, 2))).centers
