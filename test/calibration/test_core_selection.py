"""View selection on synthetic detection sequences (projected corners, no images)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib_ros.calibration.coverage import coverage
from calib_ros.calibration.selection import DropReason, ViewSelector, similar_to_previous, thumbnail
from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import InputError
from calib_ros.core.observations import Detection
from calib_ros.core.targets import chessboard

CAM = CameraModel((640, 480), np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]]))
BOARD = chessboard(9, 6, 0.03)
FRAME_NS = 33_333_333


def view(*, x=0.0, y=0.0, z=0.8, tilt=(0.0, 0.0), stamp_ns=0, sharp=0.4, baseline=0.0):
    R = Rotation.from_euler("xy", tilt, degrees=True).as_matrix()
    P = BOARD.object_points
    t = np.array([x - baseline, y, z]) - R @ P.mean(axis=0)
    uv = CAM.project_world(R, t, P)
    return Detection(uv, BOARD.point_ids, CAM.image_size, sharpness=sharp, stamp_ns=stamp_ns)


def test_drop_reasons_of_a_sequence():
    sel = ViewSelector(BOARD, stereo=True)
    v0 = view(stamp_ns=FRAME_NS)
    assert sel.offer(v0, view(baseline=0.1, stamp_ns=FRAME_NS)).kept
    # next frame, board barely moved: duplicate
    v1 = view(x=0.001, stamp_ns=2 * FRAME_NS)
    r = sel.offer(v1, view(x=0.001, baseline=0.1, stamp_ns=2 * FRAME_NS))
    assert r.reason is DropReason.DUPLICATE and r.motion_px < 1.0
    # a fast jump (4 cm in one frame, ~30 px): moving
    v2 = view(x=0.04, stamp_ns=3 * FRAME_NS)
    r = sel.offer(v2, view(x=0.04, baseline=0.1, stamp_ns=3 * FRAME_NS))
    assert r.reason is DropReason.MOVING and r.motion_px > 20
    # blurred right image
    r = sel.offer(view(x=0.2, stamp_ns=20 * FRAME_NS),
                  view(x=0.2, baseline=0.1, sharp=0.05, stamp_ns=20 * FRAME_NS))
    assert r.reason is DropReason.BLURRED
    assert sel.offer(view(), None).reason is DropReason.ONE_CAMERA_ONLY
    assert sel.offer(None, None).reason is DropReason.NOT_FOUND
    few = view(stamp_ns=21 * FRAME_NS).subset(np.arange(54) < 5)
    assert sel.offer(few, few).reason is DropReason.TOO_FEW_CORNERS
    # a new pose is kept
    r = sel.offer(view(x=-0.2, tilt=(30, 0), stamp_ns=60 * FRAME_NS),
                  view(x=-0.2, tilt=(30, 0), baseline=0.1, stamp_ns=60 * FRAME_NS))
    assert r.kept and r.index == 7
    counts = sel.counts()
    assert sel.n_kept == 2 and sel.n_offered == 8
    assert [counts[k] for k in DropReason] == [1, 1, 1, 1, 1, 1]
    assert sel.kept_indices() == [0, 7]


def test_motion_is_scaled_to_30_hz_by_stamps():
    sel = ViewSelector(BOARD, max_motion_px=2.0)
    sel.offer(view(stamp_ns=FRAME_NS))
    # same 1 cm step, but over 10 frames: 10x slower per frame
    r = sel.offer(view(x=0.01, stamp_ns=11 * FRAME_NS))
    assert r.motion_px == pytest.approx(7.5 / 10, rel=0.1)  # 600 px * 0.01 / 0.8 = 7.5 px


def test_select_spreads_the_views_better_than_the_first_k():
    rng = np.random.default_rng(3)
    sel = ViewSelector(BOARD, max_views=12, max_motion_px=1e9)  # motion not judged here
    views = []
    # a slow start near the centre, then a wider sweep with tilts and distances
    for i in range(300):
        if i < 150:
            kw = dict(x=rng.uniform(-0.05, 0.05), y=rng.uniform(-0.04, 0.04),
                      z=rng.uniform(0.75, 0.85), tilt=tuple(rng.uniform(-8, 8, 2)))
        else:
            kw = dict(x=rng.uniform(-0.35, 0.35), y=rng.uniform(-0.25, 0.25),
                      z=rng.uniform(0.45, 1.3), tilt=tuple(rng.uniform(-40, 40, 2)))
        v = view(**kw)
        views.append(v)
        sel.offer(v)
    kept = sel.kept_indices()
    assert 12 < len(kept) < 300
    chosen = sel.select()
    assert len(chosen) == 12 and set(chosen) <= set(kept)
    sel_cov = coverage([views[i] for i in chosen], BOARD)
    first_cov = coverage([views[i] for i in kept[:12]], BOARD)
    assert sum(sel_cov.progress) > sum(first_cov.progress) + 0.8
    assert sel_cov.cell_fraction > first_cov.cell_fraction
    assert min(sel_cov.progress) > 0.6 > min(first_cov.progress)


def test_pool_is_bounded():
    rng = np.random.default_rng(4)
    sel = ViewSelector(BOARD, max_views=5, max_pool=20, max_motion_px=1e9)
    for _ in range(100):
        sel.offer(view(x=rng.uniform(-0.3, 0.3), z=rng.uniform(0.5, 1.2)))
    assert sel.n_kept == 20


def test_mono_misuse_and_bad_config_raise():
    sel = ViewSelector(BOARD)
    with pytest.raises(InputError, match="stereo=True"):
        sel.offer(view(), view())
    with pytest.raises(InputError, match="max_pool"):
        ViewSelector(BOARD, max_views=10, max_pool=5)
    with pytest.raises(InputError, match="not a kept view"):
        sel.views([42])


def test_similar_to_previous_on_thumbnails():
    rng = np.random.default_rng(5)
    base = np.full((480, 640), 120.0)
    base[100:300, 200:400] = 30.0
    noisy = [np.clip(base + rng.normal(0, 2, base.shape), 0, 255).astype(np.uint8)
             for _ in range(2)]
    moved = np.roll(noisy[1], 12, axis=1)
    a, b, c = (thumbnail(im) for im in (*noisy, moved))
    assert a.shape == (60, 80)
    assert similar_to_previous(a, b)
    assert not similar_to_previous(a, c)
    with pytest.raises(InputError, match="cannot be compared"):
        similar_to_previous(a, a[:10])


def test_stills_are_never_dropped_as_moving() -> None:
    # Image files are numbered, not timed: consecutive stills whose boards sit 30-120 px
    # apart were dropped as "moving" when the file index served as a stamp.
    streams = ViewSelector(BOARD, max_motion_px=2.0)
    stills = ViewSelector(BOARD, max_motion_px=2.0, stills=True)
    for k, x in enumerate((0.0, 0.05, 0.10, 0.15)):  # ~37 px steps
        a = streams.offer(view(x=x, stamp_ns=(k + 1) * FRAME_NS))
        b = stills.offer(view(x=x, stamp_ns=k))
        assert b.kept and np.isnan(b.motion_px)
        assert k == 0 or a.reason is DropReason.MOVING
    assert stills.n_kept == 4 and stills.counts()[DropReason.MOVING] == 0


def test_the_motion_limit_is_for_640_px_wide_images_and_scales_with_width() -> None:
    from calib_ros.calibration.selection import motion_limit_px

    assert motion_limit_px(2.0, 640) == 2.0 and motion_limit_px(2.0, 320) == 2.0
    assert motion_limit_px(2.0, 1280) == 4.0 and motion_limit_px(2.0, 1920) == 6.0

    def moved(width: int, dx_px: float) -> DropReason | None:
        # the same corners in a wider image: a 3 px step between 30 Hz frames
        h = width * 3 // 4
        sel = ViewSelector(BOARD, max_motion_px=2.0)
        a = view(stamp_ns=FRAME_NS)
        pts = a.image_points * (width / 640)
        first = Detection(pts, a.point_ids, (width, h), sharpness=0.4, stamp_ns=FRAME_NS)
        second = Detection(pts + np.array([dx_px, 0.0]), a.point_ids, (width, h), sharpness=0.4,
                           stamp_ns=2 * FRAME_NS)
        sel.offer(first, None)
        return sel.offer(second, None).reason

    assert moved(640, 3.0) is DropReason.MOVING
    assert moved(1280, 3.0) is not DropReason.MOVING
    assert moved(1280, 5.0) is DropReason.MOVING
