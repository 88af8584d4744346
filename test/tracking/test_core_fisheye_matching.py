"""Dot matching along epipolar curves of a fisheye (equidistant) stereo pair, against truth."""

from __future__ import annotations

import numpy as np

from calib_ros.core.triangulate import triangulate_stereo
from calib_ros.synth.rig import default_rig, fisheye_rig
from calib_ros.tracking.markers import EpipolarMatcher


def _points(rng: np.random.Generator, n: int, max_angle_deg: float) -> np.ndarray:
    """(n, 3) points 0.5-2 m from the left camera, up to max_angle_deg off its axis."""
    theta = np.radians(rng.uniform(0, max_angle_deg, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    d = np.column_stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                         np.cos(theta)])
    return d * rng.uniform(0.5, 2.0, (n, 1))


def test_fisheye_dots_match_along_epipolar_curves_up_to_the_edge_of_the_field() -> None:
    rig = fisheye_rig(190)
    rng = np.random.default_rng(4)
    X = _points(rng, 40, 88.0)
    uv_l = rig.left.project(X)
    uv_r = rig.right.project(X @ rig.R.T + rig.T)
    w, h = rig.left.image_size
    inside = np.all((uv_l >= 0) & (uv_l <= [w - 1, h - 1]) & (uv_r >= 0)
                    & (uv_r <= [w - 1, h - 1]), axis=1)
    X, uv_l, uv_r = X[inside], uv_l[inside], uv_r[inside]
    off_axis = np.degrees(np.arccos(X[:, 2] / np.linalg.norm(X, axis=1)))
    assert len(X) >= 20 and off_axis.max() > 70  # beyond a rectified pinhole's 65 degrees
    noisy_l = uv_l + rng.normal(0, 0.2, uv_l.shape)
    noisy_r = uv_r + rng.normal(0, 0.2, uv_r.shape)
    matcher = EpipolarMatcher(rig.left, rig.right, rig.R, rig.T, tol_px=1.5)
    assert matcher.on_rays
    cand = matcher.candidates(noisy_l, noisy_r)
    pairs = set(zip(cand.left.tolist(), cand.right.tolist(), strict=True))
    # every true pair is found, on its curve and in front of the rig
    assert all((i, i) in pairs for i in range(len(X)))
    true = cand.left == cand.right
    assert np.abs(cand.dy_px[true]).max() < 1.5 and (cand.disparity_px[true] > 0).all()
    # the same pairs on the rectified pinhole rows of the pinhole path: rays near or beyond
    # its 90 degrees are lost or stretched (tan) far beyond the tolerance
    rl, rr = matcher.rectified(noisy_l, noisy_r)
    rows_ok = np.abs(rl[:, 1] - rr[:, 1]) <= 1.5
    assert rows_ok.sum() <= len(X) - 3  # 6 of the 35 true pairs here
    # the parallax is f * (angle between the two rays): f B / Z at the axis
    near_axis = off_axis < 10
    if near_axis.any():
        expect = rig.right.fx * np.linalg.norm(rig.T) / X[near_axis, 2]
        got = cand.disparity_px[true][near_axis[cand.left[true]]]
        np.testing.assert_allclose(got, expect, rtol=0.1)
    # the matched pairs triangulate onto the true points
    tri = triangulate_stereo(rig.left, rig.right, rig.R, rig.T, noisy_l[cand.left[true]],
                             noisy_r[cand.right[true]], sigma_px=0.2)
    Xt = X[cand.left[true][tri.indices]]
    err = np.linalg.norm(tri.points - Xt, axis=1)
    # range error from the parallax noise: |X|^2 * sigma_angle / (baseline across the ray),
    # sigma_angle = sqrt(2) * 0.2 px / f
    r = np.linalg.norm(Xt, axis=1)
    across = np.linalg.norm(np.cross(rig.T, Xt / r[:, None]), axis=1)
    expected = r**2 * np.sqrt(2) * 0.2 / rig.left.fx / across
    assert np.median(err / expected) < 1.5 and (err / expected).max() < 5


def test_wrong_pairs_are_off_the_curve() -> None:
    rig = fisheye_rig(150)
    rng = np.random.default_rng(5)
    X = _points(rng, 30, 60.0)
    uv_l = rig.left.project(X)
    uv_r = rig.right.project(X @ rig.R.T + rig.T)
    dy, disp = EpipolarMatcher(rig.left, rig.right, rig.R, rig.T).ray_offsets(uv_l, uv_r)
    assert dy.shape == disp.shape == (30, 30)
    assert np.abs(np.diag(dy)).max() < 1e-6 and (np.diag(disp) > 0).all()
    off = ~np.eye(30, dtype=bool)
    # a point's own ray is on its curve; the others mostly are not (random scene)
    assert np.mean(np.abs(dy[off]) > 2.0) > 0.8


def test_pinhole_pairs_keep_the_rectified_row_test() -> None:
    rig = default_rig()
    assert not EpipolarMatcher(rig.left, rig.right, rig.R, rig.T).on_rays


def test_single_camera_fisheye_pose_against_truth_with_honest_covariance() -> None:
    from calib_ros.core.rotation import matrix_to_rotvec, rotvec_to_matrix
    from calib_ros.tracking.pnp import pose_from_points

    cam = fisheye_rig(190).left
    body = np.array([[0, 0, 0], [0.08, 0, 0], [0.08, 0.06, 0], [0, 0.06, 0],
                     [0.04, 0.03, 0.03], [0.02, 0.05, 0.01]], float)
    rng = np.random.default_rng(6)
    for off_axis_deg in (0.0, 60.0, 85.0):
        a = np.radians(off_axis_deg)
        t = 0.6 * np.array([np.sin(a), 0.0, np.cos(a)])
        R = rotvec_to_matrix(np.array([0.3, -0.4 - a, 0.2]))  # facing the camera
        uv = cam.project(body @ R.T + t)
        assert np.isfinite(uv).all()
        chi2 = []
        for _ in range(40):
            pose = pose_from_points(cam, body, uv + rng.normal(0, 0.3, uv.shape),
                                    sigma_px=0.3)
            d = np.r_[pose.t_cam_body - t, matrix_to_rotvec(pose.R_cam_body @ R.T)]
            assert np.linalg.norm(pose.t_cam_body - t) < 0.03, off_axis_deg
            chi2.append(d @ np.linalg.solve(pose.covariance, d))
        # 6 degrees of freedom: mean chi-square 6 when the covariance is honest
        assert 3.0 < np.mean(chi2) < 10.0, (off_axis_deg, np.mean(chi2))


def test_stereo_reprojection_pose_of_a_body_through_fisheye_cameras() -> None:
    """The ML pose fit (tracking/reprojection.py) projects fisheye cameras through
    CameraModel: a body 70 degrees off the axis, against truth and its covariance."""
    from calib_ros.core.rotation import matrix_to_rotvec, rotvec_to_matrix
    from calib_ros.tracking.reprojection import StereoObservations, StereoReprojection

    rig = fisheye_rig(190)
    body = np.array([[0, 0, 0], [0.08, 0, 0], [0.08, 0.06, 0], [0, 0.06, 0],
                     [0.04, 0.03, 0.03], [0.02, 0.05, 0.01]], float)
    a = np.radians(70.0)
    t = 0.8 * np.array([np.sin(a), 0.1, np.cos(a)])
    R = rotvec_to_matrix(np.array([0.2, -0.3 - a, 0.1]))
    Xl = body @ R.T + t
    uvl, uvr = rig.left.project(Xl), rig.right.project(Xl @ rig.R.T + rig.T)
    assert np.isfinite(uvl).all() and np.isfinite(uvr).all()
    fit = StereoReprojection(rig.left, rig.right, rig.R, rig.T)
    rng = np.random.default_rng(8)
    chi2 = []
    for _ in range(30):
        obs = StereoObservations(body, uvl + rng.normal(0, 0.3, uvl.shape),
                                 body, uvr + rng.normal(0, 0.3, uvr.shape))
        pose = fit.fit(obs, R, t + np.array([0.01, -0.01, 0.02]), sigma_px=0.3)
        assert len(pose.inliers_left) + len(pose.inliers_right) >= 10
        d = np.r_[pose.t - t, matrix_to_rotvec(pose.R @ R.T)]
        assert np.linalg.norm(pose.t - t) < 0.03
        chi2.append(d @ np.linalg.solve(pose.covariance, d))
    assert 3.0 < np.mean(chi2) < 10.0, np.mean(chi2)


def test_fiducial_centres_through_a_fisheye_are_the_image_of_the_marker_centre() -> None:
    from calib_ros.core.rotation import rotvec_to_matrix
    from calib_ros.tracking.markers import FiducialDetections

    cam = fisheye_rig(190).left
    rng = np.random.default_rng(8)
    half = 0.0225 * np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
    corners, centres = [], []
    for c in _points(rng, 30, 85.0):
        R = rotvec_to_matrix(rng.normal(0, 0.4, 3))
        corners.append(cam.project(c + half @ R.T))
        centres.append(cam.project(c[None])[0])
    det = FiducialDetections(np.arange(30), np.array(corners))
    truth = np.array(centres)
    np.testing.assert_allclose(det.centers_for(cam), truth, atol=1e-7)
    # the image diagonals' intersection is not the centre's image on a fisheye
    assert np.max(np.linalg.norm(det.centers - truth, axis=1)) > 0.05
    # pinhole models: the projective intersection, unchanged
    pin = default_rig().left
    assert np.array_equal(det.centers_for(pin), det.centers)


def test_fisheye_pnp_jacobian_is_the_derivative_of_its_residuals() -> None:
    from calib_ros.core.rotation import rotvec_to_matrix
    from calib_ros.tracking.pnp import _fisheye_pnp

    cam = fisheye_rig(190).left
    body = np.array([[0, 0, 0], [0.08, 0, 0], [0.08, 0.06, 0], [0, 0.06, 0],
                     [0.04, 0.03, 0.03]], float)
    a = np.radians(70.0)
    t = 0.6 * np.array([np.sin(a), 0.05, np.cos(a)])
    R = rotvec_to_matrix(np.array([0.2, -0.3 - a, 0.1]))
    uv = cam.project(body @ R.T + t) + np.random.default_rng(3).normal(0, 0.3, (5, 2))
    rvec, tvec, res, J = _fisheye_pnp(cam, body, uv)
    p0, h = np.r_[rvec, tvec], 1e-6
    num = np.empty_like(J)
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        f = [(cam.project(body @ rotvec_to_matrix(p[:3]).T + p[3:]) - uv).ravel()
             for p in (p0 + d, p0 - d)]
        num[:, k] = (f[0] - f[1]) / (2 * h)
    np.testing.assert_allclose(J, num, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(res.ravel(), (cam.project(body @ rotvec_to_matrix(rvec).T
                                                         + tvec) - uv).ravel(), atol=1e-9)


def test_fisheye_fiducial_corners_refined_in_the_marker_frame_beat_square_windows() -> None:
    from calib_ros.synth.tracking import FISHEYE_DISTANCE_M, FISHEYE_SPREAD, tracking_scene
    from calib_ros.tracking.markers import detect_fiducials, diagonal_centers

    rig = fisheye_rig(150)
    scene = tracking_scene(markers="aruco", n_frames=3, n_bodies=4, rig=rig, seed=5,
                           distance_m=FISHEYE_DISTANCE_M, spread=FISHEYE_SPREAD)
    err: dict[bool, list[np.ndarray]] = {False: [], True: []}
    diagonal: list[np.ndarray] = []  # the framed corners' diagonals' crossing (before 20g)
    for i, c in ((0, 0), (0, 1), (2, 0), (2, 1)):
        img, cam = scene.render_frame(i)[c], (rig.left, rig.right)[c]
        Rc, Tc = (np.eye(3), np.zeros(3)) if c == 0 else (rig.R, rig.T)
        for framed in (False, True):
            det = detect_fiducials(img, "DICT_4X4_50", camera=cam if framed else None)
            centres = det.centers_for(cam)
            crossing = diagonal_centers(det.corners, cam)
            for k, b in enumerate(scene.bodies):  # (centre points: one per marker)
                s = scene.state(i, k)
                uv = cam.project((b.points @ s.R.T + s.position) @ Rc.T + Tc)
                for j, mid in enumerate(b.marker_ids):
                    w = np.flatnonzero(det.ids == mid)
                    if len(w):
                        err[framed].append(centres[w[0]] - uv[j])
                        if framed:
                            diagonal.append(crossing[w[0]] - uv[j])
    rms_raw, rms_framed, rms_crossing = (np.sqrt(np.mean(np.square(e)))
                                         for e in (err[False], err[True], diagonal))
    assert len(err[True]) == len(err[False]) >= 30
    # measured with the diagonals' crossing: 0.163 px with OpenCV's square windows, 0.128 px
    # in the marker's frame; there 0.071 px with the fitted square's centre (eq. 20g)
    assert rms_framed < 0.15 and rms_framed < 0.85 * rms_raw, (rms_raw, rms_framed)
    assert rms_framed < 0.75 * rms_crossing, (rms_crossing, rms_framed)
    # pinhole cameras: OpenCV's corners, unchanged
    img, _ = scene.render_frame(0)
    plain = detect_fiducials(img, "DICT_4X4_50")
    assert np.array_equal(detect_fiducials(img, "DICT_4X4_50",
                                           camera=default_rig().left).corners, plain.corners)


def _square_images(cam, n: int, seed: int, size: float = 0.045):  # type: ignore[no-untyped-def]
    """(n, 4, 2) images of squares of side ``size`` (m) up to 80 degrees off the axis, any
    turn, and (n, 2) their centres' images."""
    from calib_ros.core.rotation import rotvec_to_matrix

    rng = np.random.default_rng(seed)
    half = 0.5 * size * np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
    corners, centres = [], []
    for c in _points(rng, n, 80.0):
        R = rotvec_to_matrix(rng.normal(0, 0.4, 3))
        corners.append(cam.project(c + half @ R.T))
        centres.append(cam.project(c[None])[0])
    return np.array(corners), np.array(centres)


def test_square_centres_are_exact_on_squares_and_follow_a_corner_slide_less() -> None:
    from calib_ros.tracking.markers import diagonal_centers, square_centers

    cam = fisheye_rig(190).left
    corners, centres = _square_images(cam, 40, 11)
    # the image of a square, or of a smaller one (the refined corners' inset): its centre
    for quad in (corners, _square_images(cam, 40, 11, size=0.040)[0]):
        np.testing.assert_allclose(square_centers(quad, cam), centres, atol=1e-6)
    # one corner slid 0.7 px along an edge (a neighbouring face hiding part of it, METHODS.md
    # eq. 20g), or every corner off by 0.1 px: the fitted square's centre errs less than the
    # diagonals' intersection (measured: 0.178 against 0.287 px rms, 0.068 against 0.097)
    edge = corners[:, 2] - corners[:, 1]
    slid = corners.copy()
    slid[:, 1] += 0.7 * edge / np.linalg.norm(edge, axis=1, keepdims=True)
    noisy = corners + np.random.default_rng(1).normal(0, 0.1, corners.shape)
    for quad, gain in ((slid, 0.7), (noisy, 0.8)):
        diag, fit = (np.sqrt(np.mean(np.square(f(quad, cam) - centres)))
                     for f in (diagonal_centers, square_centers))
        assert fit < gain * diag, (diag, fit)
    assert square_centers(np.zeros((0, 4, 2)), cam).shape == (0, 2)


def test_a_degenerate_quad_does_not_change_the_other_markers_square_centres() -> None:
    """A quad with repeated corners makes its homography's system singular; the other
    markers of the image keep their fitted squares (METHODS.md eq. 20g), not the
    diagonals' crossing."""
    from calib_ros.tracking.markers import square_centers

    cam = fisheye_rig(190).left
    corners, _ = _square_images(cam, 5, 11)
    noisy = corners + np.random.default_rng(1).normal(0, 0.1, corners.shape)
    alone = square_centers(noisy, cam)
    bad = noisy.copy()
    bad[0, 1], bad[0, 3] = bad[0, 0], bad[0, 2]  # two pairs of equal corners
    np.testing.assert_allclose(square_centers(bad, cam)[1:], alone[1:], atol=1e-9)
