"""The HTML calibration report: real plots of a real calibration, verdicts in words, atomicity."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib_ros.calibration.calibrate import (
    CalibrationOptions,
    QualityGate,
    calibrate_mono,
    calibrate_stereo,
    gate_measures,
)
from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import InputError, QualityGateError
from calib_ros.core.observations import Detection
from calib_ros.core.results import StereoCalibration
from calib_ros.core.rotation import rotvec_to_matrix
from calib_ros.core.targets import chessboard
from calib_ros.io import report
from calib_ros.io.report import distortion_displacement, view_residuals, write_report

SIZE = (640, 480)
TARGET = chessboard(9, 6, 0.03)
PLOT_SHAPE = (round(report.FIG_SIZE_IN[1] * report.DPI), round(report.FIG_SIZE_IN[0] * report.DPI))
LEFT = CameraModel(SIZE, [[600, 0, 320], [0, 605, 240], [0, 0, 1]], [-0.2, 0.05, 0.001, -0.001, 0])
RIGHT = CameraModel(SIZE, [[610, 0, 315], [0, 612, 245], [0, 0, 1]], [-0.18, 0.04, 0, 0.001, 0])
R_RIG = rotvec_to_matrix(np.array([0.01, -0.02, 0.005]))
T_RIG = np.array([-0.1, 0.002, 0.001])
Pairs = list[tuple[Detection, Detection | None]]


def _pairs(n: int, *, seed: int, noise_px: float = 0.1) -> Pairs:
    """n stereo views of TARGET at varied poses (tilts up to ~30 deg), corners inside both."""
    rng = np.random.default_rng(seed)
    obj, ids = TARGET.object_points, TARGET.point_ids
    out: Pairs = []
    while len(out) < n:
        Rb = rotvec_to_matrix(np.array([*rng.uniform(-0.5, 0.5, 2), rng.uniform(-0.3, 0.3)]))
        z = rng.uniform(0.45, 0.8)
        t = np.array([rng.uniform(-0.12, 0.12) * z / 0.6, rng.uniform(-0.08, 0.08) * z / 0.6, z])
        t = t - Rb @ obj.mean(axis=0)
        dets = []
        for cam, Rc, Tc in ((LEFT, np.eye(3), np.zeros(3)), (RIGHT, R_RIG, T_RIG)):
            uv = cam.project_world(Rc @ Rb, Rc @ t + Tc, obj) + rng.normal(0, noise_px, (54, 2))
            if not (np.isfinite(uv).all() and (uv > 1).all() and (uv[:, 0] < SIZE[0] - 2).all()
                    and (uv[:, 1] < SIZE[1] - 2).all()):
                break
            dets.append(Detection(uv, ids, SIZE, 50.0, 10**18 + 33_333_333 * len(out)))
        if len(dets) == 2:
            out.append((dets[0], dets[1]))
    return out


@pytest.fixture(scope="module")
def calibrated() -> tuple[StereoCalibration, Pairs]:
    pairs = _pairs(15, seed=0)
    result = calibrate_stereo(pairs, TARGET,  # type: ignore[arg-type]
                              options=CalibrationOptions(gate=QualityGate(enabled=False)))
    return result, pairs


def _gate(result: StereoCalibration, pairs: Pairs, verdict: str = "accepted",
          reasons: tuple[str, ...] = ()) -> dict:
    dets = [[p[0] for p in pairs], [p[1] for p in pairs]]
    return {"measures": gate_measures(result, dets, TARGET), "verdict": verdict,  # type: ignore[arg-type]
            "reasons": list(reasons)}


def _blob_images(pairs: Pairs) -> tuple[np.ndarray, np.ndarray]:
    """Black frames with one white disc at corner 0 of view 0 in each camera."""
    imgs = []
    for det in pairs[0]:
        assert det is not None
        img = np.zeros(SIZE[::-1], np.uint8)
        u, v = det.image_points[0]
        cv2.circle(img, (round(u), round(v)), 4, 255, -1)
        imgs.append(img)
    return imgs[0], imgs[1]


def _img_sources(html: str) -> list[str]:
    return re.findall(r'<img src="([^"]+)"', html)


def test_report_has_real_plots_and_states_the_numbers(
        calibrated: tuple[StereoCalibration, Pairs], tmp_path: Path) -> None:
    result, pairs = calibrated
    out = tmp_path / "report"
    page = write_report(out, result, pairs=pairs, target=TARGET, gate=_gate(result, pairs),
                        summary={"timings": {"detect_s": 1.25}, "counts": {"blurred": 7}},
                        sample_images=_blob_images(pairs))
    assert page == out / "report.html" and page.is_file()
    html = page.read_text(encoding="utf-8")
    sources = _img_sources(html)
    expected = {f"{kind}_{cam}.png" for cam in ("left", "right")
                for kind in ("coverage", "residuals", "residual_hist", "view_rms", "distortion")}
    assert set(sources) == expected | {"epipolar.png", "rectified.png"}
    for src in sources:
        png = out / src
        assert png.is_file() and png.stat().st_size > 1000, src
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", src
        img = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
        shape = (SIZE[1], 2 * SIZE[0]) if src == "rectified.png" else PLOT_SHAPE
        assert img.shape == shape, src
        assert float(img.std()) > (8.0 if src != "rectified.png" else 2.0), f"{src} is blank"
    assert sorted(p.name for p in out.iterdir()) == sorted([*sources, "report.html"])
    assert "ACCEPTED" in html and "REFUSED" not in html
    assert f"{result.rms_px:.4f} px" in html
    assert f"{result.left.rms_px:.4f} px" in html and f"{result.right.rms_px:.4f} px" in html
    assert f"{result.epipolar_px:.4f} px" in html
    assert f"{1000 * result.baseline_m:.4f} mm" in html
    assert f"± {1000 * result.sigma_baseline_m:.3g} mm (1σ)" in html
    assert f"± {result.left.sigma['fx']:.3g} px (1σ)" in html
    assert "detect_s" in html and "blurred" in html
    assert not list(tmp_path.glob(".report.*"))  # no temporary left next to it


def test_rectified_pair_puts_one_point_on_one_row(
        calibrated: tuple[StereoCalibration, Pairs], tmp_path: Path) -> None:
    result, pairs = calibrated
    write_report(tmp_path / "r", result, pairs=pairs, target=TARGET, gate=_gate(result, pairs),
                 summary={}, sample_images=_blob_images(pairs))
    pair = cv2.imread(str(tmp_path / "r" / "rectified.png"))
    step = report.RECTIFIED_LINE_STEP_PX
    assert (pair[step, :, 1] == 200).all() and (pair[step, :, 2] == 0).all()  # green lines
    rows = []
    for half in (pair[:, : SIZE[0]], pair[:, SIZE[0]:]):
        v, _u = np.nonzero(half[:, :, 2] > 128)  # the white disc (red channel; lines have none)
        assert len(v) > 20
        rows.append(v.mean())
    assert abs(rows[0] - rows[1]) < 1.0  # the same board corner lands on the same row


def test_residuals_are_recomputed_for_each_camera_in_view_order(
        calibrated: tuple[StereoCalibration, Pairs]) -> None:
    result, pairs = calibrated
    assert result.left.outliers == 0 and result.right.outliers == 0  # clean synthetic data
    for cal, dets in ((result.left, [p[0] for p in pairs]), (result.right, [p[1] for p in pairs])):
        res = view_residuals(cal.camera, cal.rvecs, cal.tvecs, dets, TARGET)  # type: ignore[arg-type]
        rms = np.sqrt(np.mean(np.sum(np.concatenate(res) ** 2, axis=1)))
        assert rms == pytest.approx(cal.rms_px, rel=1e-6)
        per_view = [np.sqrt(np.mean(np.sum(r**2, axis=1))) for r in res]
        np.testing.assert_allclose(per_view, cal.per_view_rms_px, rtol=1e-6)
    with pytest.raises(InputError, match="15 poses for 14 views"):
        view_residuals(result.left.camera, result.left.rvecs, result.left.tvecs,
                       [p[0] for p in pairs[1:]], TARGET)


def test_distortion_field_matches_the_radial_model() -> None:
    cam = CameraModel(SIZE, [[500, 0, 320], [0, 500, 240], [0, 0, 1]], [-0.1, 0, 0, 0, 0])
    u, v, d = distortion_displacement(cam)
    x, y = (u - 320) / 500, (v - 240) / 500
    r2 = x**2 + y**2
    np.testing.assert_allclose(d[..., 0], 500 * x * (-0.1 * r2), atol=1e-9)
    np.testing.assert_allclose(d[..., 1], 500 * y * (-0.1 * r2), atol=1e-9)
    _, _, d0 = distortion_displacement(cam.with_params(D=np.zeros(5)))
    np.testing.assert_allclose(d0, 0.0, atol=1e-10)  # K^-1 then K: rounding only


def test_refused_calibration_gets_a_refused_report(tmp_path: Path) -> None:
    pairs = _pairs(8, seed=3)
    with pytest.raises(QualityGateError) as info:
        calibrate_stereo(pairs, TARGET,  # type: ignore[arg-type]
                         options=CalibrationOptions(gate=QualityGate(max_rms_px=0.05)))
    err = info.value
    assert isinstance(err.result, StereoCalibration)
    gate = {"measures": err.measures, "verdict": "refused", "reasons": list(err.reasons)}
    page = write_report(tmp_path / "refused", err.result, pairs=pairs, target=TARGET, gate=gate,
                        summary={"counts": {"kept": 8}})
    html = page.read_text(encoding="utf-8")
    assert "<b>REFUSED</b>" in html and "ACCEPTED" not in html
    assert "exceeds 0.05 px" in html  # the reason, in words
    assert "Remedy:" in html and "--session" in html
    assert "No sample images were given" in html
    for src in _img_sources(html):
        assert (tmp_path / "refused" / src).stat().st_size > 1000


def test_mono_result_and_no_result(calibrated: tuple[StereoCalibration, Pairs],
                                   tmp_path: Path) -> None:
    _, pairs = calibrated
    mono = [(p[0], None) for p in pairs[:8]]
    cal = calibrate_mono([p[0] for p in mono], TARGET,
                         options=CalibrationOptions(gate=QualityGate(enabled=False)))
    html = write_report(tmp_path / "mono", cal, pairs=mono, target=TARGET,
                        gate={"verdict": "accepted"}, summary={}).read_text(encoding="utf-8")
    assert set(_img_sources(html)) == {f"{k}_camera.png" for k in
                                       ("coverage", "residuals", "residual_hist", "view_rms",
                                        "distortion")}
    assert f"{cal.rms_px:.4f} px" in html
    none = write_report(tmp_path / "none", None, pairs=pairs, target=TARGET,
                        gate={"verdict": "refused", "reasons": ["only 2 views (need 8)"]},
                        summary={}).read_text(encoding="utf-8")
    assert "<b>FAILED</b>" in none and "only 2 views (need 8)" in none
    assert set(_img_sources(none)) == {"coverage_left.png", "coverage_right.png"}


def test_failure_while_plotting_leaves_no_partial_output(
        calibrated: tuple[StereoCalibration, Pairs], tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    result, pairs = calibrated

    def boom(*_args: object, **_kwargs: object) -> float:
        raise RuntimeError("plotting failed")

    monkeypatch.setattr(report, "plot_distortion", boom)
    with pytest.raises(RuntimeError, match="plotting failed"):
        write_report(tmp_path / "rep", result, pairs=pairs, target=TARGET,
                     gate=_gate(result, pairs), summary={})
    assert list(tmp_path.iterdir()) == []  # neither the folder nor a temporary


def test_failed_rewrite_keeps_the_previous_report(
        calibrated: tuple[StereoCalibration, Pairs], tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    result, pairs = calibrated
    page = write_report(tmp_path / "rep", result, pairs=pairs, target=TARGET,
                        gate={"verdict": "accepted"}, summary={})
    before = page.read_text()
    monkeypatch.setattr(report, "plot_per_view", lambda *a, **k: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        write_report(tmp_path / "rep", result, pairs=pairs, target=TARGET,
                     gate={"verdict": "accepted"}, summary={})
    assert page.read_text() == before
    assert [p.name for p in tmp_path.iterdir()] == ["rep"]


def test_an_unrelated_existing_folder_is_not_replaced(
        calibrated: tuple[StereoCalibration, Pairs], tmp_path: Path) -> None:
    result, pairs = calibrated
    keep = tmp_path / "home"
    keep.mkdir()
    (keep / "thesis.tex").write_text("precious")
    # The report is merged into the folder; the user's files stay (issue 18).
    page = write_report(keep, result, pairs=pairs, target=TARGET, gate={}, summary={})
    assert page == keep / "report.html" and page.is_file()
    assert (keep / "thesis.tex").read_text() == "precious"
    with pytest.raises(InputError, match="no views to report"):
        write_report(tmp_path / "x", result, pairs=[], target=TARGET, gate={}, summary={})
