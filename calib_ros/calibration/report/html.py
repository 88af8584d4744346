"""The HTML of the calibration report: tables, sections and the page around the figures."""

from __future__ import annotations

import html
import json
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib_ros import __version__
from calib_ros.calibration.report.measures import (
    gate_passes,
    outlier_views,
)
from calib_ros.core.camera import INTRINSIC_NAMES, distortion_names
from calib_ros.core.observations import Detection
from calib_ros.core.results import MonoCalibration, StereoCalibration
from calib_ros.core.rotation import matrix_to_rotvec
from calib_ros.core.targets import Target

Pair = tuple[Detection, Detection | None]
#: Reads the (left, right) images of view i again (right None for mono), or None.
ViewImages = Callable[[int], tuple[NDArray[Any], NDArray[Any] | None] | None]


#: The plotly.js bundle copied beside report.html.
PLOTLY_JS = "plotly.min.js"


def _e(x: object) -> str:
    return html.escape(str(x))


def _fmt(x: object) -> str:
    if isinstance(x, bool) or x is None:
        return str(x)
    if isinstance(x, (float, np.floating)):
        return f"{float(x):.6g}"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if isinstance(x, np.ndarray):
        return "[" + ", ".join(_fmt(v) for v in x.ravel()) + "]"
    if isinstance(x, (list, tuple)):
        return "[" + ", ".join(_fmt(v) for v in x) + "]"
    return str(x)


def _table(rows: Sequence[Sequence[object]], head: Sequence[str] | None = None,
           classes: Sequence[str] | None = None) -> str:
    out = ["<table>"]
    if head:
        out.append("<tr>" + "".join(f"<th>{_e(h)}</th>" for h in head) + "</tr>")
    for k, row in enumerate(rows):
        cls = f' class="{classes[k]}"' if classes and classes[k] else ""
        out.append(f"<tr{cls}>" + "".join(f"<td>{_e(c)}</td>" for c in row) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


#: Words for the counters of a run (CollectedViews.stats and the selector's drops).
STAT_WORDS = {
    "frames": "images read", "pairs": "image pairs formed", "unmatched_frames":
    "images without a partner", "detected": "pairs run through the detector",
    "boards_found": "pairs with the board found", "skipped_interval":
    "skipped: within the detection interval", "skipped_moving":
    "skipped: board moving (seen on thumbnails)", "skipped_similar":
    "skipped: same as the previous view", "kept": "views kept by the selector",
    "used": "views used by the solve",
}


def _stat_label(key: str) -> str:
    if key in STAT_WORDS:
        return STAT_WORDS[key]
    if key.startswith("dropped_"):
        return "dropped: " + key[len("dropped_"):].replace("_", " ")
    return key.replace("_", " ")


def _summary_html(summary: Mapping[str, Any]) -> str:
    """The run summary in words: counters, timings, errors against truth, anything else."""
    out = []
    for section, value in summary.items():
        if value is None or (isinstance(value, Mapping) and not value):
            continue
        title = {"stats": "What happened to the frames", "timing_s": "Time (s)",
                 "truth_errors": "Errors against the ground truth",
                 "source": "Input"}.get(section, section.replace("_", " "))
        if isinstance(value, Mapping):
            rows = [(_stat_label(k) if section == "stats" else str(k).replace("_", " "),
                     _fmt(v)) for k, v in _flat(value)]
            out.append(f"<h3>{_e(title)}</h3>" + _table(rows))
        else:
            out.append(f"<p><b>{_e(title)}</b>: {_e(_fmt(value))}</p>")
    return "\n".join(out)


def _flat(d: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    rows: list[tuple[str, Any]] = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            rows += _flat(v, f"{key} / ")
        else:
            rows.append((key, v))
    return rows


def _measures_html(measures: Mapping[str, Any], thresholds: Mapping[str, str]) -> str:
    rows, classes = [], []
    for k, v in measures.items():
        thr = thresholds.get(k, "")
        ok = gate_passes(v, thr) if thr else None
        rows.append((k.replace("_", " "), _fmt(v), thr or "not judged",
                     "" if ok is None else ("pass" if ok else "FAIL")))
        classes.append("" if ok is None else ("pass" if ok else "fail"))
    return _table(rows, ("measure", "value", "gate limit", ""), classes)


def _camera_rows(cal: MonoCalibration) -> list[tuple[str, str, str]]:
    cam = cal.camera
    vals = dict(zip(INTRINSIC_NAMES, (cam.fx, cam.fy, cam.cx, cam.cy, cam.skew), strict=True))
    vals.update(zip(distortion_names(cam.distortion_model), (float(v) for v in cam.D),
                    strict=False))
    rows = []
    for key, val in vals.items():
        unit = " px" if key in INTRINSIC_NAMES else ""
        sig = cal.sigma.get(key)
        sig_text = f"± {sig:.3g}{unit} (1σ)" if sig else "fixed"
        rows.append((key, f"{val:.6g}{unit}", sig_text))
    return rows


def _camera_html(name: str, cal: MonoCalibration) -> str:
    head = (f"<p><b>{_e(name)}</b> ({_e(cal.camera.distortion_model)}, "
            f"{cal.camera.image_size[0]}x{cal.camera.image_size[1]} px): "
            f"RMS reprojection error <b>{cal.rms_px:.4f} px</b> over {cal.n_points} points in "
            f"{cal.n_views} views; {cal.outliers} outlier corners rejected; "
            f"initialized by {_e(cal.init_method)}.</p>")
    return head + _table(_camera_rows(cal), ("parameter", "value", "uncertainty"))


def _stereo_html(r: StereoCalibration) -> str:
    angle = float(np.degrees(np.linalg.norm(matrix_to_rotvec(np.asarray(r.R, float)))))
    sig_rot = np.degrees(np.asarray(r.sigma_rotation_rad, float))
    rows = [
        ("baseline |T|", f"{1000 * r.baseline_m:.4f} mm",
         f"± {1000 * r.sigma_baseline_m:.3g} mm (1σ)"),
        ("T (x, y, z)", ", ".join(f"{1000 * t:.4f}" for t in r.T) + " mm",
         "± " + ", ".join(f"{1000 * s:.3g}" for s in r.sigma_T_m) + " mm (1σ)"),
        ("rotation angle", f"{angle:.4f} deg",
         "± " + ", ".join(f"{s:.3g}" for s in sig_rot) + " deg per axis (1σ)"),
        ("RMS reprojection (both cameras)", f"{r.rms_px:.4f} px", ""),
        ("epipolar error (mean of per-view RMS)", f"{r.epipolar_px:.4f} px", ""),
        ("epipolar error (RMS over points)", f"{r.epipolar_rms_px:.4f} px", ""),
        ("rectified fx' ", f"{r.P1[0, 0]:.6g} px", ""),
    ]
    return _table(rows, ("rig", "value", "uncertainty"))


def _verdict_html(result: object, gate: Mapping[str, Any]) -> tuple[str, str]:
    verdict = str(gate.get("verdict", "")).strip().lower()
    reasons = [str(r) for r in gate.get("reasons", ()) or ()]
    if result is None:
        word, cls = "FAILED", "refused"
        text = "no calibration could be computed from these detections."
    elif verdict == "accepted":
        word, cls = "ACCEPTED", "accepted"
        text = "the calibration passed the quality gate and was written."
    elif verdict == "refused":
        word, cls = "REFUSED", "refused"
        text = ("the calibration was computed but failed the quality gate; it was not "
                "written. The numbers below are shown for diagnosis only.")
    else:
        word, cls = (verdict.upper() or "NOT CHECKED"), "neutral"
        text = "the quality gate was not applied to this calibration."
    out = [f'<div class="verdict {cls}"><b>{_e(word)}</b>: {_e(text)}</div>']
    if reasons:
        out.append("<p>Reasons:</p><ul>" + "".join(f"<li>{_e(r)}</li>" for r in reasons)
                   + "</ul>")
    if word in ("REFUSED", "FAILED"):
        remedy = gate.get("remedy") or (
            "record more views following the hints above (cover the whole image, near and far, "
            "tilted 20-45 degrees left/right and up/down, sharp and still), or re-solve the "
            "saved detections with other options: calib-ros calibrate --session FILE")
        out.append(f"<p><b>Remedy:</b> {_e(remedy)}</p>")
    return word, "\n".join(out)


_CSS = """
body { font-family: sans-serif; max-width: 1250px; margin: 1em auto; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0; }
td, th { border: 1px solid #bbb; padding: 2px 8px; text-align: left; vertical-align: top; }
th { background: #eee; }
tr.pass td:last-child { color: #176317; } tr.fail td { background: #f8d0d0; }
.verdict { font-size: 1.3em; padding: 0.6em; border-radius: 6px; margin: 1em 0; }
.accepted { background: #d9f2d9; } .refused { background: #f8d0d0; }
.neutral { background: #eee; }
figure { display: inline-block; margin: 0.4em; vertical-align: top; width: 600px; }
figure.wide { width: 1220px; }
figcaption { font-size: 0.85em; }
.plot { width: 100%; min-height: 100px; }
img { border: 1px solid #ccc; max-width: 100%; }
.thumbs figure { width: auto; }
"""


#: Draws every figure of the page from its embedded JSON specification.
_DRAW_JS = """
const FIGS = JSON.parse(document.getElementById('figure-data').textContent);
for (const [name, spec] of Object.entries(FIGS)) {
  const div = document.getElementById('fig-' + name);
  if (window.Plotly === undefined) { div.textContent = 'plotly.min.js did not load'; continue; }
  Plotly.newPlot(div, spec.data, spec.layout, {displaylogo: false, responsive: true})
    .then(() => div.setAttribute('data-drawn', '1'));
}
"""


def _plot_html(name: str, caption: str, wide: bool = False) -> str:
    cls = ' class="wide"' if wide else ""
    return (f'<figure{cls}><div class="plot" id="fig-{_e(name)}" data-figure="{_e(name)}">'
            f"</div><figcaption>{_e(caption)}</figcaption></figure>")


def _img_html(src: str, caption: str) -> str:
    return (f'<figure class="wide"><img src="{_e(src)}" alt="{_e(caption)}">'
            f"<figcaption>{_e(caption)}</figcaption></figure>")


def _views_table(cams: Sequence[tuple[str, MonoCalibration | None, list[Detection]]],
                 result: object, view_files: Sequence[Sequence[str | None]] | None) -> str:
    n = len(cams[0][2])
    head = ["view", "stamp (ns)"]
    cols: list[list[str]] = [[str(i) for i in range(n)], [str(d.stamp_ns) for d in cams[0][2]]]
    if view_files is not None and len(view_files) == n:
        for k, (name, _, _) in enumerate(cams):
            head.append(f"{name} file")
            cols.append([str(f[k]) if len(f) > k and f[k] else "" for f in view_files])
    for name, cal, dets in cams:
        head.append(f"{name} corners")
        cols.append([str(len(d)) for d in dets])
        if cal is not None and len(cal.per_view_rms_px) == n:
            bad = outlier_views(np.asarray(cal.per_view_rms_px, float))
            head.append(f"{name} RMS (px)")
            cols.append([f"{v:.4f}" + (" (outlier view)" if b else "")
                         for v, b in zip(cal.per_view_rms_px, bad, strict=True)])
    if isinstance(result, StereoCalibration) and len(result.per_view_epipolar_px) == n:
        head.append("epipolar (px)")
        cols.append([f"{v:.4f}" for v in result.per_view_epipolar_px])
    return _table(list(zip(*cols, strict=True)), head)


def _in_sample(result: StereoCalibration | MonoCalibration) -> dict[str, float]:
    """The full fit's own figures on the views it used (px)."""
    out = {"reprojection": float(result.rms_px)}
    if isinstance(result, StereoCalibration):
        out["epipolar"] = float(result.epipolar_px)
    return out


def _cv_series(cv: Mapping[str, Any], result: StereoCalibration | MonoCalibration
               ) -> tuple[dict[str, list[float]], dict[str, float]]:
    """(per-fold values by measure, in-sample values by measure) for the plot."""
    per_fold = {"reprojection": [float(v) for v in cv.get("per_fold_reprojection_px", [])]}
    if cv.get("per_fold_epipolar_px"):
        per_fold["epipolar"] = [float(v) for v in cv["per_fold_epipolar_px"]]
    return per_fold, _in_sample(result)


def out_of_sample_measures(cv: Mapping[str, Any]) -> dict[str, float]:
    """The measures-table rows of a run's cross-validation (not judged by the gate).

    Args:
        cv: ``CrossValidation.to_json()`` of the run.

    Returns:
        Measure name -> value; names say ``out_of_sample`` (k-fold) or ``halves``.
    """
    out = {"out_of_sample_reprojection_px": float(cv["reprojection_px"])}
    if cv.get("epipolar_px") is not None:
        out["out_of_sample_epipolar_px"] = float(cv["epipolar_px"])
    h = cv.get("halves")
    if h:
        out["halves_fraction_abs_z_within_2"] = float(h["fraction_within_2"])
        out["halves_max_abs_z"] = float(h["max_abs_z"])
    return out


def _cv_html(cv: Mapping[str, Any] | None,
             result: StereoCalibration | MonoCalibration | None) -> str:
    """The in-sample vs out-of-sample table and the halves check, in words."""
    if not cv or result is None:
        return ""
    k = int(cv.get("folds", 0))
    ins = _in_sample(result)
    rows = [("RMS reprojection error", f"{ins['reprojection']:.4f} px",
             f"{float(cv['reprojection_px']):.4f} px")]
    if "epipolar" in ins and cv.get("epipolar_px") is not None:
        rows.append(("epipolar error (mean of per-view RMS)", f"{ins['epipolar']:.4f} px",
                     f"{float(cv['epipolar_px']):.4f} px"))
    words = (f"<p>In sample: the full fit measured on the views it used, after outlier "
             f"rejection; it always looks better than the calibration is. Out of sample: "
             f"{k}-fold cross-validation, each fold fitted without its views and scored on "
             "them (board poses refitted with the fold's cameras; METHODS.md 9). The "
             "out-of-sample figures are what to expect on new images.</p>")
    out = [words, _table(rows, ("measure", "in sample", f"out of sample ({k}-fold)"))]
    h = cv.get("halves")
    if h:
        views = h.get("views", ("?", "?"))
        frac = 100 * float(h["fraction_within_2"])
        verdict = ("the reported uncertainties are consistent with the data" if frac >= 85
                   and float(h["max_abs_z"]) <= 3.5 else
                   "the halves disagree more than the reported uncertainties allow: add views, "
                   "check the board is flat and the cameras fixed")
        out.append(f"<p>Halves check: the even and odd views ({views[0]} + {views[1]}) "
                   f"calibrated apart agree within 2 combined sigmas for {frac:.0f} % of the "
                   f"parameters (largest |z| {float(h['max_abs_z']):.2f}): {_e(verdict)}.</p>")
    return "\n".join(out)


def _page(word: str, verdict: str,
          cams: Sequence[tuple[str, MonoCalibration | None, list[Detection]]],
          result: object, pairs: Sequence[Pair], target: Target, gate: Mapping[str, Any],
          summary: Mapping[str, Any], body: Sequence[str], notes: Sequence[str],
          specs: Mapping[str, Any], view_files: Sequence[Sequence[str | None]] | None,
          out_of_sample: str = "") -> str:
    board = ", ".join(f"{k}={v}" for k, v in target.describe().items())
    data = json.dumps(specs, separators=(",", ":"), allow_nan=False).replace("</", "<\\/")
    parts = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        f"<title>calib_ros calibration report: {_e(word)}</title>",
        f"<style>{_CSS}</style>", f'<script src="{PLOTLY_JS}"></script></head><body>',
        f"<h1>Calibration report: {_e(word)}</h1>",
        f"<p>calib_ros {_e(__version__)}; board {_e(board)}; {len(pairs)} views used "
        f"({'stereo' if len(cams) == 2 else 'mono'}).</p>",
        "<h2>Quality gate</h2>", verdict,
    ]
    measures = gate.get("measures") or {}
    if measures:
        parts.append(_measures_html(measures, gate.get("thresholds") or {}))
    parts.append("<h2>Results</h2>")
    if isinstance(result, StereoCalibration):
        parts.append(_stereo_html(result))
    for name, cal, _dets in cams:
        if cal is not None:
            parts.append(_camera_html(name, cal))
    if result is None:
        parts.append("<p>No calibration result.</p>")
    if out_of_sample:
        parts += ["<h2>In sample and out of sample</h2>", out_of_sample]
    if summary:
        parts += ["<h2>Run summary</h2>", _summary_html(summary)]
    parts += ["<h2>Plots</h2>", "<noscript>The plots need JavaScript.</noscript>", *body]
    parts += [f"<p><i>{_e(n)}</i></p>" for n in notes]
    parts += ["<h2>Views used</h2>", _views_table(cams, result, view_files),
              f'<script id="figure-data" type="application/json">{data}</script>',
              f"<script>{_DRAW_JS}</script>", "</body></html>", ""]
    return "\n".join(parts)
