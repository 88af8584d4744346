"""The quality gate and the sigmas on the real stereo set (test/data/real/stereo_usb_640x480).

Every pair where ``detect`` finds both boards is calibrated with the library directly
(``calibrate_stereo``), so that the gate and the sigmas are judged on the full set.
Published result (PROVENANCE.txt): baseline 49.30 mm, OpenCV stereo RMS 0.236 px.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib_ros.calibration.calibrate import (
    CalibrationOptions,
    QualityGate,
    calibrate_stereo,
    gate_measures,
)
from calib_ros.calibration.detection import detect
from calib_ros.core.observations import Detection
from calib_ros.core.targets import chessboard

REAL = Path(__file__).resolve().parents[1] / "data" / "real" / "stereo_usb_640x480" / "images"
BOARD = chessboard(8, 11, 0.012)
PUBLISHED_BASELINE_M = 0.04930


@cache
def real_pairs() -> tuple[tuple[Detection, Detection], ...]:
    pairs = []
    for k in range(1, 31):
        dl = detect(cv2.imread(str(REAL / f"leftPic{k:02d}.jpg")), BOARD)
        dr = detect(cv2.imread(str(REAL / f"rightPic{k:02d}.jpg")), BOARD)
        if dl is not None and dr is not None:
            pairs.append((dl, dr))
    return tuple(pairs)


@cache
def full_calibration():  # type: ignore[no-untyped-def]
    return calibrate_stereo(list(real_pairs()), BOARD)  # the default gate: must not refuse


def test_real_set_passes_the_default_gate_with_its_measures_beside_the_limits() -> None:
    pairs = real_pairs()
    assert len(pairs) >= 29  # OpenCV finds 29 complete pairs of 30
    st = full_calibration()
    m = gate_measures(st, [[a for a, _ in pairs], [b for _, b in pairs]], BOARD)
    gate = QualityGate()
    for side in ("left", "right"):
        worst = m[f"{side}_projection_sigma_worst_px"]
        median = m[f"{side}_projection_sigma_median_px"]
        limits = gate.limits(m)
        assert limits[f"{side}_projection_sigma_worst_px"] == {
            "limit": gate.max_projection_sigma_px, "kind": "max"}
        assert 0 < median < worst < gate.max_projection_sigma_px / 2, (side, median, worst)
    assert m["rel_sigma_baseline"] < gate.max_rel_sigma_baseline / 10
    assert m["sigma_rotation_deg"] < gate.max_sigma_rotation_deg / 5
    assert st.rms_px < 0.3


def test_real_set_sigmas_exceed_white_noise_and_cover_the_published_baseline() -> None:
    st = full_calibration()
    for cal in (st.left, st.right):
        for p in ("fx", "fy", "cx", "cy"):
            # real residuals are correlated within views: the honest sigma is larger
            assert cal.sigma[p] > 2 * cal.sigma_model[p], (p, cal.sigma, cal.sigma_model)
    assert st.sigma_baseline_m > st.sigma_baseline_model_m
    z = (st.baseline_m - PUBLISHED_BASELINE_M) / st.sigma_baseline_m
    # The published figure is OpenCV's estimate from the same images with another
    # detector, not the truth; bench/bench_uncertainty.py prints z.
    assert abs(z) <= 2.0, (st.baseline_m, st.sigma_baseline_m)
    assert abs(st.baseline_m - PUBLISHED_BASELINE_M) < 0.001 * PUBLISHED_BASELINE_M


def test_outlier_rule_keeps_every_real_corner_and_drops_a_planted_gross_error() -> None:
    # Real residuals are heteroscedastic (views 0.10-0.35 px RMS, the board's first column
    # twice the RMS of the middle ones in both cameras: the board is not flat). One global
    # MAD scale cut 36 + 29 real corners of up to 1.05 px, biasing the baseline by +0.8
    # sigma; the scale of each corner's own view and board point (METHODS.md eq. 12.1)
    # keeps them all.
    st = full_calibration()
    assert st.left.outliers == st.right.outliers == 0
    pairs = list(real_pairs())
    left, right = pairs[4]
    uv = right.image_points.copy()
    uv[40] += [2.5, -2.0]
    pairs[4] = (left, Detection(uv, right.point_ids, right.image_size))
    planted = calibrate_stereo(pairs, BOARD, options=CalibrationOptions(
        gate=QualityGate(enabled=False)))
    # the planted corner goes (it alone would raise the right RMS by 5 %), and at most one
    # real corner with it (the robust pass re-solves with a soft-L1 loss first)
    assert 1 <= planted.right.outliers <= 2 and planted.left.outliers == 0
    assert planted.right.rms_px < 1.01 * st.right.rms_px
    assert abs(planted.baseline_m - st.baseline_m) < 0.1 * st.sigma_baseline_m


@pytest.mark.slow
def test_disjoint_halves_of_the_real_set_agree_within_their_sigmas() -> None:
    """Random disjoint halves: |z| <= 2 for >= 85 % of fx, fy, cx, cy (both) and baseline."""
    pairs = list(real_pairs())
    no_gate = CalibrationOptions(gate=QualityGate(enabled=False))
    rng = np.random.default_rng(0)
    z_new, z_model = [], []
    for _ in range(4):
        perm = rng.permutation(len(pairs))
        halves = [calibrate_stereo([pairs[i] for i in sorted(idx)], BOARD, options=no_gate)
                  for idx in (perm[: len(pairs) // 2], perm[len(pairs) // 2:])]
        vals, sig, sig_m = [], [], []
        for st in halves:
            v, s, sm = [st.baseline_m], [st.sigma_baseline_m], [st.sigma_baseline_model_m]
            for cal in (st.left, st.right):
                cam = {"fx": cal.camera.fx, "fy": cal.camera.fy, "cx": cal.camera.cx,
                       "cy": cal.camera.cy}
                for p in ("fx", "fy", "cx", "cy"):
                    v.append(cam[p])
                    s.append(cal.sigma[p])
                    sm.append(cal.sigma_model[p])
            vals.append(np.array(v))
            sig.append(np.array(s))
            sig_m.append(np.array(sm))
        z_new.append((vals[0] - vals[1]) / np.hypot(sig[0], sig[1]))
        z_model.append((vals[0] - vals[1]) / np.hypot(sig_m[0], sig_m[1]))
    z = np.abs(np.concatenate(z_new))
    assert np.mean(z <= 2) >= 0.85 and z.max() <= 3.5, np.round(z, 2)
    # white pixel noise alone does not explain the disagreement of real halves
    assert np.mean(np.abs(np.concatenate(z_model)) <= 2) < 0.7
