"""The batched ML pose of many bodies (tracking.batch_pose): the same estimate as the
per-body fit, the corner inset recovered, honest covariance, outliers rejected, and the
tracker's batched path on rendered frames."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import InputError
from calib_ros.core.pinhole_kernels import _lens_pixel_kernel
from calib_ros.synth.rig import default_rig
from calib_ros.synth.tracking import tracking_scene
from calib_ros.tracking.batch_pose import BatchReprojection, cayley_batch, kabsch_batch
from calib_ros.tracking.bodies import marker_corners
from calib_ros.tracking.reprojection import StereoObservations, StereoReprojection
from calib_ros.tracking.rigid import fit_rigid
from calib_ros.tracking.tracker import Tracker

RIG = default_rig()
#: 3 markers of 45 mm, corners in the body frame (m): (3, 4, 3)
CENTRES = np.array([[-0.04, -0.03, 0.0], [0.04, -0.03, -0.01], [0.0, 0.04, 0.0]])
CORNERS = CENTRES[:, None, :] + marker_corners(0.045)[None]


def _poses(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    R = Rotation.from_rotvec(rng.normal(0, 0.3, (n, 3))).as_matrix()
    t = np.column_stack([rng.uniform(-0.15, 0.15, n), rng.uniform(-0.1, 0.1, n),
                         rng.uniform(0.8, 1.2, n)])
    return R, t


def _observe(R: np.ndarray, t: np.ndarray, rng: np.random.Generator, sigma: float,
             inset: float, twist: float = 0.0) -> tuple[np.ndarray, ...]:
    """Corner observations of B bodies in both cameras, left rows first, with each corner
    moved ``inset`` px towards its marker's centre, ``twist`` px across (that direction
    turned +90 degrees) and Gaussian noise ``sigma`` px."""
    models, uvs, dirs, bodies, right = [], [], [], [], []
    for cam in (0, 1):
        camera = RIG.left if cam == 0 else RIG.right
        for b in range(len(R)):
            x = CORNERS.reshape(-1, 3) @ R[b].T + t[b]
            c = CENTRES @ R[b].T + t[b]
            if cam == 1:
                x, c = x @ RIG.R.T + RIG.T, c @ RIG.R.T + RIG.T
            uv = camera.project(x).reshape(3, 4, 2)
            uc = camera.project(c)
            d = uc[:, None, :] - uv
            d /= np.linalg.norm(d, axis=2, keepdims=True)
            turn = np.stack([-d[..., 1], d[..., 0]], axis=-1)
            obs = uv + inset * d + twist * turn + rng.normal(0, sigma, uv.shape)
            models.append(CORNERS.reshape(-1, 3))
            uvs.append(obs.reshape(-1, 2))
            dirs.append(d.reshape(-1, 2))
            bodies.append(np.full(12, b))
            right.append(np.full(12, cam == 1))
    return (np.concatenate(models), np.concatenate(uvs), np.concatenate(dirs),
            np.concatenate(bodies), int(12 * len(R)))


def _start(R: np.ndarray, t: np.ndarray, rng: np.random.Generator
           ) -> tuple[np.ndarray, np.ndarray]:
    """Starting poses a few mm and about a degree off."""
    dR = Rotation.from_rotvec(rng.normal(0, 0.015, (len(R), 3))).as_matrix()
    return dR @ R, t + rng.normal(0, 0.004, t.shape)


def test_kabsch_batch_is_the_rigid_fit_of_each_body() -> None:
    rng = np.random.default_rng(21)
    R, t = _poses(rng, 5)
    n = [3, 4, 7, 3, 5]
    model = [rng.normal(0, 0.05, (k, 3)) for k in n]
    meas = [m @ R[b].T + t[b] + rng.normal(0, 1e-3, m.shape) for b, m in enumerate(model)]
    starts = np.concatenate([[0], np.cumsum(n)[:-1]])
    Rb, tb, ok = kabsch_batch(np.concatenate(model), np.concatenate(meas), starts)
    assert ok.all()
    for b in range(5):
        ref = fit_rigid(model[b], meas[b])
        np.testing.assert_allclose(Rb[b], ref.R_world_body, atol=1e-10)
        np.testing.assert_allclose(tb[b], ref.t_world_body, atol=1e-10)
    # collinear model points: flagged, never a rotation about their line
    line = np.outer(np.arange(4.0), [0.01, 0.02, 0.0])
    _, _, ok = kabsch_batch(line, line + 0.1, np.array([0]))
    assert not ok[0]


def test_kabsch_batch_matches_scipy_with_weights_and_near_reflections() -> None:
    """Each body's R is scipy's weighted Kabsch (align_vectors) of the centred points, a
    proper rotation even where the best orthogonal fit is a reflection (mirrored data);
    unit weights and no weights give the same bits (the spread test is cached)."""
    rng = np.random.default_rng(23)
    n = [4, 3, 6, 5]
    model = [rng.normal(0, 0.05, (k, 3)) for k in n]
    R, t = _poses(rng, len(n))
    mirror = np.diag([1.0, 1.0, -1.0])
    meas = [m @ (mirror if b % 2 else np.eye(3)) @ R[b].T + t[b]
            + rng.normal(0, 2e-3, m.shape) for b, m in enumerate(model)]
    starts = np.concatenate([[0], np.cumsum(n)[:-1]])
    X, Y = np.concatenate(model), np.concatenate(meas)
    w = rng.uniform(0.5, 2.0, len(X))
    for weights in (None, w):
        Rb, tb, ok = kabsch_batch(X, Y, starts, weights)
        assert ok.all()
        for b in range(len(n)):
            sl = slice(starts[b], starts[b] + n[b])
            wb = np.ones(n[b]) if weights is None else weights[sl]
            x0 = np.average(X[sl], axis=0, weights=wb)
            y0 = np.average(Y[sl], axis=0, weights=wb)
            ref, _ = Rotation.align_vectors(Y[sl] - y0, X[sl] - x0, weights=wb)
            np.testing.assert_allclose(Rb[b], ref.as_matrix(), atol=1e-9)
            assert np.isclose(np.linalg.det(Rb[b]), 1.0)
            np.testing.assert_allclose(tb[b], y0 - Rb[b] @ x0, atol=1e-12)
    for a, b in zip(kabsch_batch(X, Y, starts), kabsch_batch(X, Y, starts, np.ones(len(X))),
                    strict=True):
        assert np.array_equal(a, b)


def test_cayley_retraction_is_a_rotation_equal_to_exp_to_second_order() -> None:
    rng = np.random.default_rng(22)
    for scale in (1e-2, 1e-3):
        w = rng.normal(0, scale, (50, 3))
        C = cayley_batch(w)
        np.testing.assert_allclose(C @ C.transpose(0, 2, 1), np.broadcast_to(np.eye(3), C.shape),
                                   atol=1e-12)
        assert np.allclose(np.linalg.det(C), 1.0)
        err = np.abs(C - Rotation.from_rotvec(w).as_matrix()).max()
        assert err < 0.2 * (np.sqrt(3) * 3 * scale) ** 3  # third order in |w|


def test_batch_fit_recovers_pose_and_inset_with_an_honest_covariance() -> None:
    rng = np.random.default_rng(23)
    B, sigma, inset = 300, 0.1, 0.2
    R, t = _poses(rng, B)
    model, uv, dirs, body, n_left = _observe(R, t, rng, sigma, inset)
    R0, t0 = _start(R, t, rng)
    fit = BatchReprojection(RIG.left, RIG.right, RIG.R, RIG.T).fit(
        model, uv, dirs, body, n_left, R0, t0, s2=np.full(B, sigma**2), r2_unit=30.0)
    assert fit.consistent.all() and fit.inliers.all()
    assert np.all(fit.dof == 2 * 24 - 8)  # 6 pose parameters, the inset and the twist
    # the inset is estimated (unbiased over the bodies), not absorbed into the depth
    assert abs(np.mean(fit.inset_px) - inset) < 0.01
    dR = fit.R @ R.transpose(0, 2, 1)
    e = np.concatenate([fit.t - t, Rotation.from_matrix(dR).as_rotvec()], axis=1)
    nees = np.einsum("bi,bi->b", e, np.linalg.solve(fit.covariance, e[:, :, None])[:, :, 0])
    # 6 degrees of freedom: mean NEES 6 (+- 3 standard errors of B samples)
    assert abs(np.mean(nees) - 6.0) < 3 * np.sqrt(12 / B)
    # chi-square of the residuals: mean dof
    assert abs(np.mean(fit.chi2) / 40 - 1.0) < 3 * np.sqrt(2 / (40 * B))


def test_a_common_twist_of_the_corners_is_estimated_not_a_turn_of_the_body() -> None:
    """Every corner turned 0.1 px about its marker's centre (METHODS.md eq. 20f, the turn
    the pendulum's corners share): gamma recovers it and the rotation stays honest (its
    NEES near 3); the pose without gamma turns instead, its rotation NEES many times 3."""
    rng = np.random.default_rng(26)
    B, sigma, twist = 200, 0.05, 0.1
    R, t = _poses(rng, B)
    model, uv, dirs, body, n_left = _observe(R, t, rng, sigma, 0.2, twist)
    R0, t0 = _start(R, t, rng)
    batch = BatchReprojection(RIG.left, RIG.right, RIG.R, RIG.T)
    fit = batch.fit(model, uv, dirs, body, n_left, R0, t0, s2=np.full(B, sigma**2),
                    r2_unit=30.0)
    assert fit.consistent.all()
    assert abs(np.mean(fit.twist_px) - twist) < 0.01
    w = Rotation.from_matrix(fit.R @ R.transpose(0, 2, 1)).as_rotvec()
    nees = np.einsum("bi,bi->b", w, np.linalg.solve(fit.covariance[:, 3:, 3:],
                                                     w[:, :, None])[:, :, 0])
    assert abs(np.mean(nees) - 3.0) < 3 * np.sqrt(6 / B)
    # the model without inset and twist (both pinned: no inward directions) on corners
    # turned alike but not inset: the fitted body turns instead
    model, uv, dirs, body, n_left = _observe(R, t, rng, sigma, 0.0, twist)
    stiff = batch.fit(model, uv, np.zeros_like(dirs), body, n_left, R0, t0,
                      s2=np.full(B, sigma**2), r2_unit=30.0)
    w = Rotation.from_matrix(stiff.R @ R.transpose(0, 2, 1)).as_rotvec()
    nees = np.einsum("bi,bi->b", w, np.linalg.solve(stiff.covariance[:, 3:, 3:],
                                                     w[:, :, None])[:, :, 0])
    assert np.mean(nees) > 10.0


def test_one_marker_the_twist_prior_holds_gamma() -> None:
    """A body seen by one marker (METHODS.md eq. 20f): its twist and its turn about the
    marker's normal are one, and the prior N(0, 0.2^2 px^2) decides. The fit converges to
    that posterior's optimum: the same twist however many steps it may take (a prior that
    only damped the steps let gamma drift along the turn, step after step, and the fit
    not converge)."""
    rng = np.random.default_rng(5)
    B, sigma = 50, 0.05
    R, t = _poses(rng, B)
    model, uv, dirs, body, n_left = _observe(R, t, rng, sigma, 0.2)
    keep = np.arange(len(uv)) % 12 < 4  # the first marker's corners alone
    n_one = int(np.count_nonzero(keep[:n_left]))
    R0, t0 = _start(R, t, rng)
    batch = BatchReprojection(RIG.left, RIG.right, RIG.R, RIG.T)
    fits = [batch.fit(model[keep], uv[keep], dirs[keep], body[keep], n_one, R0, t0,
                      s2=np.full(B, sigma**2), r2_unit=30.0, iterations=it)
            for it in (6, 30)]
    assert all(f.consistent.all() for f in fits)
    assert np.allclose(fits[0].twist_px, fits[1].twist_px, atol=1e-6)
    # the true twist is 0: the prior's shrinkage keeps the estimates within it
    assert np.sqrt(np.mean(fits[0].twist_px**2)) < 0.2


def test_one_marker_the_chi_square_has_one_more_degree_of_freedom() -> None:
    """With one marker the prior, not the data, fixes twist-or-turn (METHODS.md eq. 20f):
    the residuals keep 2N - 7 degrees of freedom (mean chi-square), with two 2N - 8."""
    rng = np.random.default_rng(7)
    B, sigma = 400, 0.05
    R, t = _poses(rng, B)
    model, uv, dirs, body, n_left = _observe(R, t, rng, sigma, 0.2)
    R0, t0 = _start(R, t, rng)
    batch = BatchReprojection(RIG.left, RIG.right, RIG.R, RIG.T)
    for markers, dof in ((1, 2 * 8 - 7), (2, 2 * 16 - 8)):
        keep = np.arange(len(uv)) % 12 < 4 * markers
        fit = batch.fit(model[keep], uv[keep], dirs[keep], body[keep],
                        int(np.count_nonzero(keep[:n_left])), R0, t0,
                        s2=np.full(B, sigma**2), r2_unit=30.0)
        assert fit.consistent.all() and np.all(fit.dof == dof)
        assert abs(np.mean(fit.chi2) / dof - 1.0) < 3 * np.sqrt(2 / (dof * B))


def test_without_inset_the_batch_fit_is_the_per_body_fit() -> None:
    rng = np.random.default_rng(24)
    R, t = _poses(rng, 4)
    model, uv, dirs, body, n_left = _observe(R, t, rng, 0.2, 0.0)
    R0, t0 = _start(R, t, rng)
    fit = BatchReprojection(RIG.left, RIG.right, RIG.R, RIG.T).fit(
        model, uv, np.zeros_like(dirs), body, n_left, R0, t0, s2=np.full(4, 0.04),
        r2_unit=30.0)
    single = StereoReprojection(RIG.left, RIG.right, RIG.R, RIG.T)
    for b in range(4):
        left = np.flatnonzero(body[:n_left] == b)
        rgt = n_left + np.flatnonzero(body[n_left:] == b)
        ref = single.fit(StereoObservations(model[left], uv[left], model[rgt], uv[rgt]),
                         R0[b], t0[b], sigma_px=0.2, k_sigma=5.0)
        # the same minimum, to the solvers' tolerances (0.01 standard deviations)
        dR = Rotation.from_matrix(fit.R[b] @ ref.R.T).as_rotvec()
        e = np.concatenate([fit.t[b] - ref.t, dR])
        assert e @ np.linalg.solve(ref.covariance, e) < 0.05**2
        # compared as correlations and sigmas (H is taken before the last, tiny step)
        d = 1.0 / np.sqrt(np.diag(ref.covariance))
        np.testing.assert_allclose(d[:, None] * fit.covariance[b] * d, d[:, None] *
                                   ref.covariance * d, atol=3e-2)
        assert fit.dof[b] == ref.dof and fit.inset_px[b] == pytest.approx(0.0, abs=1e-6)


def test_an_outlying_corner_is_rejected_and_a_mislabelled_marker_is_refused() -> None:
    rng = np.random.default_rng(25)
    R, t = _poses(rng, 3)
    model, uv, dirs, body, n_left = _observe(R, t, rng, 0.1, 0.2)
    uv[5] += [4.0, -3.0]  # body 0, one corner off by 5 px
    # body 2, left: all corners of its marker 1 shifted as a mislabelled marker would be,
    # and its marker 2 too: a third of the body's observations
    rows = np.flatnonzero(body[:n_left] == 2)[4:12]
    uv[rows] += [25.0, 10.0]
    R0, t0 = _start(R, t, rng)
    fit = BatchReprojection(RIG.left, RIG.right, RIG.R, RIG.T).fit(
        model, uv, dirs, body, n_left, R0, t0, s2=np.full(3, 0.01), r2_unit=13.8)
    assert not fit.inliers[5] and fit.inliers[body == 1].all()
    assert fit.consistent[0] and fit.consistent[1] and not fit.consistent[2]
    assert np.linalg.norm(fit.t[0] - t[0]) < 1e-3


@pytest.fixture(scope="module")
def rendered() -> tuple:
    scene = tracking_scene(n_frames=6, seed=77, n_bodies=2)
    return scene, [scene.render_frame(i) for i in range(len(scene))]


def test_tracker_poses_every_body_in_one_batch_from_its_corners(rendered: tuple) -> None:
    scene, frames = rendered
    rig = scene.rig
    tracker = Tracker(rig.left, rig.right, rig.R, rig.T, scene.bodies)
    calls = []
    fit = tracker._batch.fit  # type: ignore[union-attr]

    def counting(*a: object, **k: object):
        out = fit(*a, **k)
        calls.append(out)
        return out

    tracker._batch.fit = counting  # type: ignore[union-attr,method-assign]
    for i, (left, right) in enumerate(frames):
        r = tracker.process(int(scene.left_stamps_ns[i]), left, right)
        for k, b in enumerate(r.bodies):
            assert b.tracked and not b.single_camera
            # every corner of the body's 4 markers in both images (a few may be rejected)
            assert b.n_points >= 28
            assert np.linalg.norm(b.t_world_body - scene.state(i, k).position) < 1.5e-3
    # one batched fit per frame for both bodies, with the refined corners' inward bias
    assert len(calls) == len(frames) and all(len(c.R) == 2 for c in calls)
    assert 0.05 < np.median([c.inset_px for c in calls]) < 0.5
    assert r.timings.gate_ms >= 0 and r.timings.total_ms >= r.timings.fitting_ms


def test_epipolar_error_is_the_triangulation_residual_without_triangulating() -> None:
    # eq. 3b: the first-order ML error of a stereo pair, 2 rms^2 of the refined point
    from calib_ros.core.triangulate import triangulate_stereo

    rng = np.random.default_rng(7)
    X = np.column_stack([rng.uniform(-0.4, 0.4, 60), rng.uniform(-0.3, 0.3, 60),
                         rng.uniform(0.6, 1.5, 60)])
    uv_l = RIG.left.project(X) + rng.normal(0, 0.3, (60, 2))
    uv_r = RIG.right.project(X @ RIG.R.T + RIG.T) + rng.normal(0, 0.3, (60, 2))
    sse = BatchReprojection(RIG.left, RIG.right, RIG.R, RIG.T).epipolar_sse(uv_l, uv_r)
    tri = triangulate_stereo(RIG.left, RIG.right, RIG.R, RIG.T, uv_l, uv_r, sigma_px=1.0)
    np.testing.assert_allclose(sse, 2.0 * tri.reprojection_rms_px**2, rtol=1e-3, atol=1e-9)


def test_tracker_triangulates_on_demand_what_the_eager_path_gives(rendered: tuple) -> None:
    # warm-started bodies need no triangulated point: the frame's cloud is triangulated
    # when read, the same points as a tracker that needs them (dot-free, pinhole rig)
    scene, frames = rendered
    rig = scene.rig
    tracker = Tracker(rig.left, rig.right, rig.R, rig.T, scene.bodies)
    results = [tracker.process(int(scene.left_stamps_ns[i]), *f) for i, f in enumerate(frames)]
    last = results[-1]
    assert not last.cloud.ready  # not triangulated yet (warm starts)
    X, C = last.points, last.point_covariances
    assert len(X) == len(last.point_body) > 0
    # the eager path: a tracker that triangulates inside every frame (Kabsch starts asked)
    eager = Tracker(rig.left, rig.right, rig.R, rig.T, scene.bodies)
    eager._kabsch_bodies = lambda has, body_of: np.zeros(len(has), bool)  # type: ignore[method-assign]
    ref = [eager.process(int(scene.left_stamps_ns[i]), *f) for i, f in enumerate(frames)][-1]
    assert ref.cloud.ready  # triangulated in the frame
    np.testing.assert_array_equal(X, ref.points)
    np.testing.assert_array_equal(C, ref.point_covariances)
    np.testing.assert_array_equal(last.point_body, ref.point_body)
    np.testing.assert_array_equal(last.point_ids, ref.point_ids)
    for k, b in enumerate(last.bodies):
        sel = last.point_body == k
        # the triangulated centres lie on the fitted pose's model points (within noise)
        R, t = b.pose()
        rows = [list(scene.bodies[k].point_ids).index(p) for p in last.point_ids[sel]]
        model = scene.bodies[k].points[rows] @ R.T + t
        d = np.linalg.norm(X[sel] - model, axis=1)
        assert d.max() < 5 * np.sqrt(np.trace(C[sel], axis1=1, axis2=2)).max()


def test_a_body_out_of_view_triangulates_nothing(rendered: tuple) -> None:
    # A configured fiducial body that is never seen has no predicted start and no points
    # for a Kabsch one: it must not make the tracker triangulate every frame.
    from calib_ros.tracking.bodies import FiducialMarker, make_fiducial_body

    scene, frames = rendered
    rig = scene.rig
    b0 = scene.bodies[0]
    ghost = make_fiducial_body(
        "ghost", [FiducialMarker(40 + i, m.position, m.R_body_marker)
                  for i, m in enumerate(b0.markers)],
        dictionary=b0.dictionary, marker_size_m=b0.marker_size_m)
    tracker = Tracker(rig.left, rig.right, rig.R, rig.T, (*scene.bodies, ghost))
    calls = []
    triangulate = tracker._triangulator

    def counting(*a: object, **k: object):
        calls.append(1)
        return triangulate(*a, **k)  # type: ignore[arg-type]

    tracker._triangulator = counting  # type: ignore[method-assign,assignment]
    results = [tracker.process(int(scene.left_stamps_ns[i]), *f) for i, f in enumerate(frames)]
    assert [b.tracked for b in results[-1].bodies] == [True, True, False]
    assert len(calls) == 1  # the first frame's Kabsch starts only
    # the result's cloud says whether the frame triangulated its points
    assert results[0].cloud.ready and not results[-1].cloud.ready


def test_each_body_is_fitted_on_its_own() -> None:
    """The batch is a loop over bodies (batch_pose's kernel): a body's pose, covariance,
    inliers and verdict do not depend on the other bodies of the frame, bit for bit."""
    rng = np.random.default_rng(27)
    B = 5
    R, t = _poses(rng, B)
    model, uv, dirs, body, n_left = _observe(R, t, rng, 0.1, 0.2)
    uv[7] += [3.0, 2.0]  # (one body refits after a rejection, the others need not)
    R0, t0 = _start(R, t, rng)
    batch = BatchReprojection(RIG.left, RIG.right, RIG.R, RIG.T)
    s2 = np.full(B, 0.01)
    fit = batch.fit(model, uv, dirs, body, n_left, R0, t0, s2=s2, r2_unit=13.8)
    assert not fit.inliers[7] and fit.consistent.all()
    for b in range(B):
        rows = np.flatnonzero(body == b)
        one = batch.fit(model[rows], uv[rows], dirs[rows], np.zeros(len(rows), np.int64),
                        int(np.count_nonzero(rows < n_left)), R0[b:b + 1], t0[b:b + 1],
                        s2=s2[b:b + 1], r2_unit=13.8)
        for name in ("R", "t", "covariance", "chi2", "n_obs", "dof", "consistent", "rms_px",
                     "inset_px", "twist_px"):
            np.testing.assert_array_equal(getattr(one, name)[0], getattr(fit, name)[b])
        np.testing.assert_array_equal(one.inliers, fit.inliers[rows])


def test_an_undetermined_body_is_refused_without_its_neighbours() -> None:
    """A body whose observations do not determine its pose (every model point the same:
    its turn about that point is free) is left to the robust path, with a NaN covariance;
    the other bodies of the batch are posed as without it."""
    rng = np.random.default_rng(28)
    R, t = _poses(rng, 3)
    model, uv, dirs, body, n_left = _observe(R, t, rng, 0.1, 0.0)
    same = body == 1
    model[same] = CORNERS[0, 0]
    for cam, camera in ((0, RIG.left), (1, RIG.right)):
        rows = np.flatnonzero(same & ((np.arange(len(uv)) >= n_left) == bool(cam)))
        x = CORNERS[0, 0] @ R[1].T + t[1]
        x = x @ RIG.R.T + RIG.T if cam else x
        uv[rows] = camera.project(x[None]) + rng.normal(0, 0.1, (len(rows), 2))
    R0, t0 = _start(R, t, rng)
    batch = BatchReprojection(RIG.left, RIG.right, RIG.R, RIG.T)
    zero = np.zeros_like(dirs)
    fit = batch.fit(model, uv, zero, body, n_left, R0, t0, s2=np.full(3, 0.01), r2_unit=13.8)
    assert fit.consistent.tolist() == [True, False, True]
    assert np.isnan(fit.covariance[1]).all() and np.isfinite(fit.covariance[[0, 2]]).all()
    keep = ~same
    others = batch.fit(model[keep], uv[keep], zero[keep], np.where(body[keep] == 2, 1, 0),
                       int(np.count_nonzero(keep[:n_left])), R0[[0, 2]], t0[[0, 2]],
                       s2=np.full(2, 0.01), r2_unit=13.8)
    np.testing.assert_array_equal(others.t, fit.t[[0, 2]])
    np.testing.assert_array_equal(others.covariance, fit.covariance[[0, 2]])


def test_determinacy_the_norms_leave_open_is_decided_by_the_eigenvalues(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """One-marker bodies at a tiny noise: the twist prior (s^2 / 0.2^2) is H's smallest
    eigenvalue, the bound ||H||_F ||H^-1||_F < 1e10 does not certify determined's answer,
    and the fit asks core.information.determined itself (its answer kept, with the
    covariance)."""
    from calib_ros.core.information import determined
    from calib_ros.tracking import batch_pose

    rng = np.random.default_rng(29)
    B, s2 = 6, 1e-6
    R, t = _poses(rng, B)
    model, uv, dirs, body, n_left = _observe(R, t, rng, 1e-5, 0.2)
    keep = np.arange(len(uv)) % 12 < 4  # the first marker's corners alone
    R0, t0 = _start(R, t, rng)
    kernel_out = []
    kernel = batch_pose._fit_kernel

    def spying(*a: object):
        out = kernel(*a)
        kernel_out.append(out)
        return out

    monkeypatch.setattr(batch_pose, "_fit_kernel", spying)
    fit = BatchReprojection(RIG.left, RIG.right, RIG.R, RIG.T).fit(
        model[keep], uv[keep], dirs[keep], body[keep], int(np.count_nonzero(keep[:n_left])),
        R0, t0, s2=np.full(B, s2), r2_unit=30.0, iterations=30)
    H, doubt = kernel_out[0][-2:]
    assert doubt.any()
    np.testing.assert_array_equal(fit.consistent[doubt], determined(H[doubt]))
    assert fit.consistent.all() and np.isfinite(fit.covariance).all()


def test_a_body_index_beyond_the_starts_is_an_error() -> None:
    rng = np.random.default_rng(30)
    R, t = _poses(rng, 2)
    model, uv, dirs, body, n_left = _observe(R, t, rng, 0.1, 0.2)
    with pytest.raises(ValueError, match="body index"):
        BatchReprojection(RIG.left, RIG.right, RIG.R, RIG.T).fit(
            model, uv, dirs, body, n_left, R[:1], t[:1], s2=np.full(1, 0.01), r2_unit=13.8)
def _cv2_observations(K: np.ndarray, D: np.ndarray, uv: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The reference of the hand-written lens model: cv2.undistortPoints (its default
    criteria), cv2.projectPoints there (pixel and d u / d (x, y)) and one Newton step."""
    xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, D).reshape(-1, 2)
    X1 = np.column_stack([xy, np.ones(len(xy))])
    proj, jac = cv2.projectPoints(X1, np.zeros(3), np.zeros(3), K, D)
    A = jac[:, 3:5].reshape(-1, 2, 2)
    d = uv - proj.reshape(-1, 2)
    n = xy + np.linalg.solve(A, d[:, :, None])[:, :, 0]
    return n, A, proj.reshape(-1, 2)


@pytest.mark.parametrize("model", ["plumb_bob", "rational_polynomial"])
def test_the_hand_written_lens_model_is_opencvs_over_the_image(model: str) -> None:
    """The compiled lens model (core.camera's kernels, batch_pose._undistort_kernel) against
    cv2.projectPoints and cv2.undistortPoints over the whole image: pixels, Jacobians and
    undistorted points to 1e-9 px, on the default rig and a strong rational lens."""
    cams = [RIG.left, RIG.right]
    if model == "rational_polynomial":
        cams = [CameraModel(c.image_size, c.K, [-0.35, 0.15, 6e-4, -4e-4, -0.02, 0.05, 0.01,
                                                0.002], "rational_polynomial")
                for c in cams]
    batch = BatchReprojection(cams[0], cams[1], RIG.R, RIG.T)
    w, h = cams[0].image_size
    u, v = np.meshgrid(np.linspace(0, w, 33), np.linspace(0, h, 25))
    uv = np.column_stack([u.ravel(), v.ravel()])
    n, A = batch.observations(np.concatenate([uv, uv[::-1]]), len(uv))
    for c, rows, pix in ((0, slice(0, len(uv)), uv), (1, slice(len(uv), None), uv[::-1])):
        K, D = np.asarray(cams[c].K, float), np.asarray(cams[c].D, float)
        n_cv, A_cv, _ = _cv2_observations(K, D, pix)
        fx = K[0, 0]
        assert np.abs(n[rows] - n_cv).max() * fx < 1e-9
        assert np.abs(A[rows] - A_cv).max() < 1e-9
        # the model itself, at the undistorted points: cv2.projectPoints' pixels
        X1 = np.column_stack([n[rows], np.ones(len(uv))])
        proj, jac = cv2.projectPoints(X1, np.zeros(3), np.zeros(3), K, D)
        mine = np.array([_lens_pixel_kernel(x, y, *batch.lens[c], batch.distortion[c])
                         for x, y in n[rows]])
        assert np.abs(mine[:, :2] - proj.reshape(-1, 2)).max() < 1e-9
        assert np.abs(mine[:, 2:].reshape(-1, 2, 2) - jac[:, 3:5].reshape(-1, 2, 2)).max() \
            < 1e-9


def test_a_degenerate_marker_is_an_input_error_not_a_division_by_zero(
        rendered: tuple, monkeypatch: pytest.MonkeyPatch) -> None:
    """A detected quad with its four corners at one pixel (a bad refinement): its centre is
    0/0 and the frame is refused with InputError, as the numpy version did; the kernels
    divide as numpy does (error_model="numpy": inf/NaN, never ZeroDivisionError)."""
    from calib_ros.tracking import tracker as tracker_module
    from calib_ros.tracking.markers import FiducialDetections, _centers_kernel

    scene, frames = rendered
    rig = scene.rig
    real = tracker_module.detect_fiducials

    def collapsed(*a: object, **k: object) -> FiducialDetections:
        det = real(*a, **k)  # type: ignore[arg-type]
        corners = det.corners.copy()
        corners[0] = corners[0, 0]
        return FiducialDetections(det.ids, corners, det.duplicates)

    monkeypatch.setattr(tracker_module, "detect_fiducials", collapsed)
    tracker = Tracker(rig.left, rig.right, rig.R, rig.T, scene.bodies)
    with pytest.raises(InputError, match="not finite"):
        tracker.process(int(scene.left_stamps_ns[0]), *frames[0])
    assert np.isnan(_centers_kernel(np.ones((1, 4, 2)))).all()


def test_arrays_that_disagree_with_the_rows_or_bodies_are_an_error() -> None:
    """The kernels index by row and body without bounds checks: fit, observations and
    epipolar_sse refuse shapes that do not agree (before, a short t0 or model was read
    past its end and n_left > P written past n's)."""
    rng = np.random.default_rng(31)
    R, t = _poses(rng, 2)
    model, uv, dirs, body, n_left = _observe(R, t, rng, 0.1, 0.2)
    batch = BatchReprojection(RIG.left, RIG.right, RIG.R, RIG.T)
    kw = {"s2": np.full(2, 0.01), "r2_unit": 13.8}
    good = batch.fit(model, uv, dirs, body, n_left, R, t, **kw)
    assert good.consistent.all()
    for bad in ({"t0": t[:1]}, {"model": model[:-1]}, {"inward": dirs[:-3]},
                {"n_left": len(uv) + 1}, {"iterations": 0}):
        args = {"model": model, "uv": uv, "inward": dirs, "body": body, "n_left": n_left,
                "R0": R, "t0": t} | bad
        with pytest.raises(ValueError):
            batch.fit(**args, **kw)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="n_left"):
        batch.observations(uv, len(uv) + 1)
    with pytest.raises(ValueError):
        batch.epipolar_sse(uv[:4], uv[4:8], undistorted=batch.observations(uv[:6], 3))
