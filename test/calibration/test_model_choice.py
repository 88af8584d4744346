"""``model="auto"`` (calib_ros.calibration.model_choice) against lenses of known model:
rendered-geometry fisheye views (150 and 190 degrees) choose equidistant from their field,
a normal lens plumb_bob from the held-out comparison; through the library API and the
calibrator node's collector. The CLI on the fisheye sample bag: test_cli_fisheye.py."""

from __future__ import annotations

import numpy as np
import pytest
from _scenes import stereo_views
from test_core_fisheye import BOARD, _stereo_pairs, fisheye_views

from calib_ros.calibration.api import SolveSettings, run_json, solve
from calib_ros.calibration.calibrate import QualityGate, calibrate_mono
from calib_ros.calibration.collector import ViewCollector
from calib_ros.calibration.model_choice import choose_model
from calib_ros.calibration.run import CollectedInput
from calib_ros.calibration.views import CollectedViews
from calib_ros.core.errors import InputError
from calib_ros.synth.rig import fisheye_camera, fisheye_rig


@pytest.mark.parametrize("fov", [150.0, 190.0])
def test_a_fisheye_chooses_equidistant_from_its_field_of_view(fov: float) -> None:
    choice = choose_model([fisheye_views(fisheye_camera(fov), 4, n=10)], BOARD)
    assert choice.model == "equidistant", choice
    assert abs(2 * choice.half_field_deg - fov) < 3.0  # the lens's field across the width
    assert choice.held_out_px == {} and "fisheye" in choice.reason  # no comparison needed


def test_a_normal_lens_chooses_plumb_bob_through_the_api_and_records_why() -> None:
    left = [a for a, _ in stereo_views(7, n=12)]  # 640 x 480, f 620: ~55 deg across
    views = CollectedViews(tuple((d, None) for d in left), {}, left[0].image_size, None,
                           0.0, 0, None, len(left))
    run = solve(CollectedInput(views=views, target=BOARD, source={}),
                SolveSettings(model="auto", gate=QualityGate(enabled=False),
                              cross_validation=False))
    choice = run.model_choice
    assert choice is not None and choice.model == "plumb_bob", choice
    assert run.settings.model == "plumb_bob"
    assert run.result.camera.distortion_model == "plumb_bob"  # type: ignore[union-attr]
    assert 40.0 < 2 * choice.half_field_deg < 70.0
    assert choice.folds == 5 and set(choice.held_out_px) == {
        "plumb_bob", "equidistant", "rational_polynomial"}
    assert all(np.isfinite(v) and v < 0.2 for v in choice.held_out_px.values())  # 0.1 px noise
    assert run_json(run)["model_choice"]["model"] == "plumb_bob"
    assert "model_choice" in run.timing_s
    with pytest.raises(InputError, match="auto"):
        SolveSettings(model="auto").options()  # never solved unresolved


def test_every_candidate_is_fitted_with_the_users_settings(monkeypatch) -> None:
    """--model auto --fix p1 p2 --equal-focal: the comparison fits each model as the final
    solve would (held coefficients, one focal length), with the quality gate off."""
    import calib_ros.calibration.model_choice as mc

    seen: list[tuple[str, tuple[str, ...], bool, bool]] = []

    def record(fit):
        def wrapped(*args, options, **kw):
            seen.append((options.model, options.mask.fix_distortion, options.mask.equal_focal,
                         options.gate.enabled))
            return fit(*args, options=options, **kw)
        return wrapped

    monkeypatch.setattr(mc, "calibrate_mono", record(mc.calibrate_mono))
    monkeypatch.setattr(mc, "cross_validate_mono", record(mc.cross_validate_mono))
    left = [a for a, _ in stereo_views(7, n=12)]
    views = CollectedViews(tuple((d, None) for d in left), {}, left[0].image_size, None,
                           0.0, 0, None, len(left))
    run = solve(CollectedInput(views=views, target=BOARD, source={}),
                SolveSettings(model="auto", fix=("p1", "p2"), equal_focal=True,
                              cross_validation=False))
    assert {m for m, *_ in seen} == {"plumb_bob", "equidistant", "rational_polynomial"}
    assert all(tuple(rest) == (("p1", "p2"), True, False) for _, *rest in seen), seen
    camera = run.result.camera  # type: ignore[union-attr]
    assert camera.fx == camera.fy and camera.D[2] == camera.D[3] == 0.0


def test_the_calibrator_node_accepts_auto_and_its_collector_chooses_at_each_solve() -> None:
    from calib_ros.ros.calibrator_config import CalibratorConfig

    assert CalibratorConfig(model="auto").model == "auto"
    collector = ViewCollector(BOARD, detector=SolveSettings(model="auto").detector(stills=False),
                              calibration=ViewCollector.options_from(
                                  model="auto", robust=True, gate=QualityGate(enabled=False)),
                              min_views=5, max_views=20)
    assert collector.detector.method == "sb" and collector.detector.subpix_curvature
    result = collector.solve(_stereo_pairs(fisheye_rig(170.0), 5, n=10))
    assert collector.model_choice is not None and collector.model_choice.model == "equidistant"
    assert result.left.camera.distortion_model == "equidistant"
    assert len(result.left.camera.D) == 4


def test_held_out_views_of_a_fisheye_are_scored_through_its_own_model() -> None:
    """cv2.solvePnP read an equidistant camera's k1..k4 as plumb_bob's k1, k2, p1, p2 (25 px
    held-out on bags/fisheye_chessboard); the fisheye pose fit gives the noise level."""
    from calib_ros.calibration.crossval import cross_validate_mono
    from calib_ros.calibration.model_choice import candidate_options

    views = fisheye_views(fisheye_camera(170.0), 6, n=10)  # 0.1 px noise per coordinate
    options = candidate_options("equidistant")
    full = calibrate_mono(views, BOARD, options=options)
    cv = cross_validate_mono(views, BOARD, full, options=options, folds=5, halves=False)
    assert 0.1 < cv.reprojection_px < 0.25, cv


def test_a_rig_camera_without_a_field_does_not_hide_the_other_ones(monkeypatch) -> None:
    # field_of gives NaN where the equidistant fit cannot invert the edge rays (its
    # polynomial past the corners): the rig's field is then the other camera's.
    from calib_ros.calibration import model_choice

    views = fisheye_views(fisheye_camera(150.0), 4, n=10)
    real = model_choice.field_of
    calls: list[int] = []

    def first_unknown(camera, detections):  # type: ignore[no-untyped-def]
        calls.append(1)
        return (float("nan"), float("nan")) if len(calls) == 1 else real(camera, detections)

    monkeypatch.setattr(model_choice, "field_of", first_unknown)
    choice = choose_model([views, views], BOARD)
    assert choice.model == "equidistant" and choice.held_out_px == {}, choice
    assert abs(2 * choice.half_field_deg - 150.0) < 3.0
