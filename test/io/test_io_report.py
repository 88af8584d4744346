"""The HTML calibration report: real plots of a real calibration, verdicts in words, atomicity."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib_ros.calibration import report
from calib_ros.calibration.calibrate import (
    CalibrationOptions,
    QualityGate,
    calibrate_mono,
    calibrate_stereo,
    gate_measures,
)
from calib_ros.calibration.report import distortion_displacement, view_residuals, write_report
from calib_ros.calibration.report.images import THUMBNAIL_WIDTH_PX
from calib_ros.calibration.report.measures import gate_thresholds
from calib_ros.calibration.uncertainty import projection_sigma_grid
from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import InputError, QualityGateError
from calib_ros.core.observations import Detection
from calib_ros.core.results import StereoCalibration
from calib_ros.core.rotation import rotvec_to_matrix
from calib_ros.core.targets import chessboard

SIZE = (640, 480)
TARGET = chessboard(9, 6, 0.03)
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
    measures = gate_measures(result, dets, TARGET)  # type: ignore[arg-type]
    return {"measures": measures, "verdict": verdict, "reasons": list(reasons),
            "thresholds": gate_thresholds(measures, QualityGate())}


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


def check_report(page: Path) -> dict[str, dict]:
    """The pure-Python check of a report page: every <img> and script resolves to a real
    file, every figure placeholder has a specification with data and vice versa.

    Returns:
        The figure specifications by name.
    """
    folder = page.parent
    html = page.read_text(encoding="utf-8")
    for src in _img_sources(html):
        img = cv2.imread(str(folder / src))
        assert img is not None and img.size > 0 and float(img.std()) > 2.0, f"{src} is blank"
    for src in re.findall(r'<script src="([^"]+)"', html):
        assert (folder / src).stat().st_size > 1_000_000, src  # the plotly.js bundle
    placed = re.findall(r'<div class="plot" id="fig-([^"]+)" data-figure="\1">', html)
    data = re.search(r'<script id="figure-data" type="application/json">(.*?)</script>', html,
                     re.S)
    assert data is not None
    specs = json.loads(data.group(1))
    assert sorted(placed) == sorted(specs) and len(placed) == len(set(placed))
    for name, spec in specs.items():
        assert spec["data"] and spec["layout"]["title"]["text"], name
        assert any(len(t.get("x") or t.get("z") or []) > 0 for t in spec["data"]), name
    return specs


def _trace(spec: dict, kind: str, k: int = 0) -> dict:
    return [t for t in spec["data"] if t["type"] == kind][k]


def test_report_has_real_figures_and_states_the_numbers(
        calibrated: tuple[StereoCalibration, Pairs], tmp_path: Path) -> None:
    result, pairs = calibrated
    out = tmp_path / "report"
    gate = _gate(result, pairs)
    page = write_report(out, result, pairs=pairs, target=TARGET, gate=gate,
                        summary={"timing_s": {"detect": 1.25},
                                 "stats": {"frames": 40, "dropped_blurred": 7}},
                        sample_images=_blob_images(pairs))
    assert page == out / "report.html" and page.is_file()
    specs = check_report(page)
    expected = {f"{kind}_{cam}" for cam in ("left", "right")
                for kind in ("coverage", "residuals", "residual_hist", "view_rms", "distortion",
                             "uncertainty")}
    assert set(specs) == expected | {"epipolar", "poses_3d"}
    html = page.read_text(encoding="utf-8")
    assert _img_sources(html) == ["rectified.jpg"]
    assert sorted(p.name for p in out.iterdir()) == ["plotly.min.js", "rectified.jpg",
                                                     "report.html"]
    for cam, cal, dets in (("left", result.left, [p[0] for p in pairs]),
                           ("right", result.right, [p[1] for p in pairs])):
        # coverage: every detected corner counted once
        z = np.array(_trace(specs[f"coverage_{cam}"], "heatmap")["z"], dtype=float)
        assert np.nansum(z) == sum(len(d) for d in dets)  # type: ignore[arg-type]
        # residual arrows: from each corner, scale x its recomputed residual
        res = np.concatenate(view_residuals(cal.camera, cal.rvecs, cal.tvecs, dets, TARGET))  # type: ignore[arg-type]
        lines = _trace(specs[f"residuals_{cam}"], "scatter")
        xy = np.array([lines["x"], lines["y"]], dtype=float).T.reshape(-1, 3, 2)
        uv = np.concatenate([d.image_points for d in dets])  # type: ignore[union-attr]
        np.testing.assert_allclose(xy[:, 0], uv, atol=0.006)
        scale = float(re.search(r"arrows x([0-9.e+]+)", specs[f"residuals_{cam}"]["layout"]
                                ["title"]["text"]).group(1))  # type: ignore[union-attr]
        np.testing.assert_allclose((xy[:, 1] - xy[:, 0]) / scale, res, atol=0.011 / scale)
        # per-view bars are the result's per-view RMS
        bars = _trace(specs[f"view_rms_{cam}"], "bar")["y"]
        np.testing.assert_allclose(bars, cal.per_view_rms_px, atol=1e-5)
        # the uncertainty map is the propagation of eq. 11.1 from the sigmas
        sig = np.array(_trace(specs[f"uncertainty_{cam}"], "heatmap")["z"], dtype=float)
        if getattr(cal, "covariance", None) is not None:  # the full intrinsics covariance
            names, cov = list(cal.covariance_names), np.asarray(cal.covariance)
        else:
            names = [n for n in ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")
                     if cal.sigma.get(n)]
            cov = np.diag([cal.sigma[n] ** 2 for n in names])
        want = projection_sigma_grid(cal.camera, cov, names, grid=(33, 25))
        np.testing.assert_allclose(sig, want.sigma_px, atol=1e-4)
        assert f"median {want.median_px:.3f} px" in specs[f"uncertainty_{cam}"]["layout"][
            "title"]["text"]
    # 3-D view: one outline per view, the right camera at -R^T T
    rig = specs["poses_3d"]["data"]
    boards = np.array([rig[0]["x"], rig[0]["y"], rig[0]["z"]], dtype=float).T
    assert int(np.isnan(boards[:, 0]).sum()) == len(pairs)
    np.testing.assert_allclose(boards[0], result.left.tvecs[0] + rotvec_to_matrix(
        result.left.rvecs[0]) @ TARGET.object_points.min(axis=0), atol=2e-4)
    right = np.array([rig[2]["x"][0], rig[2]["y"][0], rig[2]["z"][0]], dtype=float)
    np.testing.assert_allclose(right, -np.asarray(result.R).T @ result.T, atol=1e-4)
    assert "ACCEPTED" in html and "REFUSED" not in html
    assert f"{result.rms_px:.4f} px" in html
    assert f"{result.left.rms_px:.4f} px" in html and f"{result.right.rms_px:.4f} px" in html
    assert f"{result.epipolar_px:.4f} px" in html
    assert f"{1000 * result.baseline_m:.4f} mm" in html
    assert f"± {1000 * result.sigma_baseline_m:.3g} mm (1σ)" in html
    assert f"± {result.left.sigma['fx']:.3g} px (1σ)" in html
    # the gate's limits beside the measures, and the run summary in words
    rms = f"{gate['measures']['left_rms_px']:.6g}"
    assert f"<td>left rms px</td><td>{rms}</td><td>&lt;= 1 px</td><td>pass</td>" in html
    assert "<td>views</td>" not in html and "&gt;= 8</td>" in html
    assert "<td>dropped: blurred</td><td>7</td>" in html and "<td>images read</td>" in html
    assert not list(tmp_path.glob(".report.*"))  # no temporary left next to it


def test_a_failing_measure_is_marked_beside_its_limit(
        calibrated: tuple[StereoCalibration, Pairs], tmp_path: Path) -> None:
    result, pairs = calibrated
    gate = _gate(result, pairs, "refused", ("too strict",))
    gate["thresholds"] = gate_thresholds(gate["measures"], QualityGate(max_rms_px=0.01))
    html = write_report(tmp_path / "r", result, pairs=pairs, target=TARGET, gate=gate,
                        summary={}).read_text(encoding="utf-8")
    assert re.search(r'<tr class="fail"><td>left rms px</td><td>[0-9.e-]+</td>'
                     r"<td>&lt;= 0.01 px</td><td>FAIL</td>", html)


def test_worst_views_get_thumbnails_with_their_detections(
        calibrated: tuple[StereoCalibration, Pairs], tmp_path: Path) -> None:
    result, pairs = calibrated
    worst = int(np.argmax(np.maximum(result.left.per_view_rms_px, result.right.per_view_rms_px)))
    asked: list[int] = []

    def images(i: int) -> tuple[np.ndarray, np.ndarray]:
        asked.append(i)
        return np.full(SIZE[::-1], 90, np.uint8), np.full(SIZE[::-1], 90, np.uint8)

    files = [(f"left{i:02d}.png", f"right{i:02d}.png") for i in range(len(pairs))]
    page = write_report(tmp_path / "r", result, pairs=pairs, target=TARGET,
                        gate=_gate(result, pairs), summary={}, view_files=files,
                        view_images=images)
    check_report(page)
    html = page.read_text(encoding="utf-8")
    assert asked[0] == worst and len(asked) == report.N_WORST_VIEWS
    thumb = cv2.imread(str(tmp_path / "r" / f"view{worst:03d}_left.jpg"))
    s = THUMBNAIL_WIDTH_PX / SIZE[0]
    assert thumb.shape[:2] == (round(SIZE[1] * s), THUMBNAIL_WIDTH_PX)
    for u, v in pairs[worst][0].image_points:  # a green ring drawn around every corner
        x, y = round((u + 0.5) * s - 0.5), round((v + 0.5) * s - 0.5)
        ring = thumb[max(0, y - 4):y + 5, max(0, x - 4):x + 5].astype(int)
        assert (ring[:, :, 1] - ring[:, :, 0] > 40).any(), (u, v)
        assert (ring[:, :, 2] - ring[:, :, 1] > 40).any(), (u, v)  # and the red dot
    assert f"left{worst:02d}.png" in html and "right file" in html  # file names shown


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(_chromium() is None, reason="chromium is not installed (./dev test installs "
                    "Debian's package when run as root; otherwise apt-get install chromium)")
@pytest.mark.timeout(180)
def test_report_draws_every_figure_in_a_headless_browser(
        calibrated: tuple[StereoCalibration, Pairs], tmp_path: Path) -> None:
    result, pairs = calibrated
    page = write_report(tmp_path / "r", result, pairs=pairs, target=TARGET,
                        gate=_gate(result, pairs), summary={},
                        sample_images=_blob_images(pairs))
    specs = check_report(page)
    cmd = [str(_chromium()), "--headless", "--no-sandbox", "--disable-dev-shm-usage",
           "--enable-unsafe-swiftshader", "--use-angle=swiftshader", f"--user-data-dir="
           f"{tmp_path / 'profile'}", "--virtual-time-budget=30000", "--dump-dom",
           page.as_uri()]
    env = {**os.environ, "HOME": str(tmp_path)}
    dom = subprocess.run(cmd, capture_output=True, text=True, timeout=150, env=env,
                         check=True).stdout
    drawn = set(re.findall(r'data-figure="([^"]+)"[^>]*data-drawn="1"', dom))
    assert drawn == set(specs), f"not drawn: {sorted(set(specs) - drawn)}"
    assert dom.count('class="main-svg"') >= len(specs)  # plotly's rendered SVG layers
    assert "gl-container" in dom  # the 3-D view got a WebGL canvas
    assert "WebGL is not supported" not in dom


def test_rectified_pair_puts_one_point_on_one_row(
        calibrated: tuple[StereoCalibration, Pairs]) -> None:
    result, pairs = calibrated
    pair = report.images.rectified_pair(result, _blob_images(pairs))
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
    check_report(page)


def test_mono_result_and_no_result(calibrated: tuple[StereoCalibration, Pairs],
                                   tmp_path: Path) -> None:
    _, pairs = calibrated
    mono = [(p[0], None) for p in pairs[:8]]
    cal = calibrate_mono([p[0] for p in mono], TARGET,
                         options=CalibrationOptions(gate=QualityGate(enabled=False)))
    html = write_report(tmp_path / "mono", cal, pairs=mono, target=TARGET,
                        gate={"verdict": "accepted"}, summary={}).read_text(encoding="utf-8")
    assert set(check_report(tmp_path / "mono" / "report.html")) == {
        f"{k}_camera" for k in ("coverage", "residuals", "residual_hist", "view_rms",
                                "distortion", "uncertainty")} | {"poses_3d"}
    assert f"{cal.rms_px:.4f} px" in html
    page = write_report(tmp_path / "none", None, pairs=pairs, target=TARGET,
                        gate={"verdict": "refused", "reasons": ["only 2 views (need 8)"]},
                        summary={})
    none = page.read_text(encoding="utf-8")
    assert "<b>FAILED</b>" in none and "only 2 views (need 8)" in none
    assert set(check_report(page)) == {"coverage_left", "coverage_right"}


def test_failure_while_plotting_leaves_no_partial_output(
        calibrated: tuple[StereoCalibration, Pairs], tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    result, pairs = calibrated

    def boom(*_args: object, **_kwargs: object) -> float:
        raise RuntimeError("plotting failed")

    monkeypatch.setattr(report.F, "distortion", boom)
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
    monkeypatch.setattr(report.F, "per_view", lambda *a, **k: 1 / 0)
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


def test_cross_validation_figures_appear_beside_the_in_sample_ones(
        calibrated: tuple[StereoCalibration, Pairs], tmp_path: Path) -> None:
    from calib_ros.calibration.crossval import cross_validate_stereo

    result, pairs = calibrated
    options = CalibrationOptions(gate=QualityGate(enabled=False))
    cv = cross_validate_stereo(pairs, TARGET, result, options=options,  # type: ignore[arg-type]
                               folds=5).to_json()
    assert cv["halves"] is not None
    page = write_report(tmp_path / "r", result, pairs=pairs, target=TARGET,
                        gate=_gate(result, pairs), summary={}, cross_validation=cv)
    specs = check_report(page)
    html = page.read_text(encoding="utf-8")
    # the plots: per-fold bars of both figures, the in-sample ones as dashed lines
    bars = [t for t in specs["cross_validation"]["data"] if t["type"] == "bar"]
    assert [t["name"] for t in bars] == ["reprojection: out of sample", "epipolar: out of sample"]
    np.testing.assert_allclose(bars[0]["y"], cv["per_fold_reprojection_px"], atol=1e-5)
    np.testing.assert_allclose(bars[1]["y"], cv["per_fold_epipolar_px"], atol=1e-5)
    lines = [s["y0"] for s in specs["cross_validation"]["layout"]["shapes"]]
    np.testing.assert_allclose(lines, [result.rms_px, result.epipolar_px], rtol=1e-9)
    halves = _trace(specs["halves"], "bar")
    assert halves["x"] == list(cv["halves"]["z"])
    np.testing.assert_allclose(halves["y"], list(cv["halves"]["z"].values()), atol=1e-3)
    # in words and in the table, labelled in sample vs out of sample
    assert "<th>in sample</th><th>out of sample (5-fold)</th>" in html
    assert (f"<td>RMS reprojection error</td><td>{result.rms_px:.4f} px</td>"
            f"<td>{cv['reprojection_px']:.4f} px</td>") in html
    assert f"<td>{result.epipolar_px:.4f} px</td><td>{cv['epipolar_px']:.4f} px</td>" in html
    assert "Halves check" in html and f"{100 * cv['halves']['fraction_within_2']:.0f} %" in html
    # the measures table: out-of-sample rows, not judged by the gate
    value = f"{cv['reprojection_px']:.6g}"
    assert (f"<td>out of sample reprojection px</td><td>{value}</td><td>not judged</td>"
            in html)
    assert "<td>halves max abs z</td>" in html
