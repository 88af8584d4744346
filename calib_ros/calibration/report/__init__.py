"""A self-contained HTML calibration report.

:func:`write_report` writes ``report.html`` into a folder with ``plotly.min.js`` (copied
from the ``plotly`` wheel: the page works offline) and a few OpenCV-drawn images,
atomically: the folder is built under a temporary name next to its destination and
renamed into place only when complete, so a failure never leaves a half report.

The figures (:mod:`calib_ros.calibration.report.figures`) are embedded as plotly.js
specifications and drawn by the browser when the page is opened (nothing is rasterized
in Python). Per camera: the
coverage of the image by detected corners, the reprojection residual vectors and their
histogram, the per-view RMS (views above twice the median highlighted), the distortion
field of the lens model (METHODS.md eq. 1) and the projection-uncertainty map (eq. 11.1).
For the rig (or the camera): a 3-D view of every board pose; for a stereo rig the epipolar
error per view and, when sample images are given, the rectified pair with horizontal lines
every 40 px; when the views' images can be read again (image inputs), thumbnails of the
worst views with their detections. Measures are shown beside the quality gate's limits;
the run summary is a table in words.
"""

from __future__ import annotations

import contextlib
import html
import importlib.util
import json
import logging
import os
import shutil
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib_ros import __version__
from calib_ros.calibration.report import figures as F
from calib_ros.calibration.report.images import (
    RECTIFIED_LINE_STEP_PX,
    write_rectified_pair,
    write_thumbnail,
)
from calib_ros.calibration.report.measures import (
    OUTLIER_VIEW_FACTOR,
    distortion_displacement,
    gate_passes,
    outlier_views,
    projection_sigma,
    view_residuals,
    worst_views,
)
from calib_ros.core.camera import INTRINSIC_NAMES, distortion_names
from calib_ros.core.errors import InputError
from calib_ros.core.observations import Detection
from calib_ros.core.results import MonoCalibration, StereoCalibration
from calib_ros.core.rotation import matrix_to_rotvec, rotvec_to_matrix
from calib_ros.core.targets import Target
from calib_ros.io.atomic import (
    atomic_directory,
    atomic_merge,
    atomic_write_text,
    check_replaceable_folder,
    umask_mode,
)

Pair = tuple[Detection, Detection | None]
#: Reads the (left, right) images of view i again (right None for mono), or None.
ViewImages = Callable[[int], tuple[NDArray[Any], NDArray[Any] | None] | None]

#: Worst views shown as thumbnails.
N_WORST_VIEWS = 4
#: The plotly.js bundle copied beside report.html.
PLOTLY_JS = "plotly.min.js"

_log = logging.getLogger(__name__)


def plotly_js_path() -> Path:
    """Find the plotly.js bundle shipped inside the ``plotly`` wheel (without importing it).

    Returns:
        The path of ``plotly.min.js``.

    Raises:
        InputError: plotly is not installed.
    """
    spec = importlib.util.find_spec("plotly")
    for root in (spec.submodule_search_locations or []) if spec else []:
        path = Path(root) / "package_data" / PLOTLY_JS
        if path.is_file():
            return path
    raise InputError("the report needs plotly.js from the plotly package: pip install plotly "
                     "(or pass --no-report)")


# ----------------------------------------------------------------------------- HTML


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


# ---------------------------------------------------------------------------- entry


def _cameras(result: StereoCalibration | MonoCalibration | None, pairs: Sequence[Pair]
             ) -> list[tuple[str, MonoCalibration | None, list[Detection]]]:
    stereo = isinstance(result, StereoCalibration) or (
        result is None and bool(pairs) and pairs[0][1] is not None)
    left = [p[0] for p in pairs]
    if not stereo:
        cal = result if isinstance(result, MonoCalibration) else None
        return [("camera", cal, left)]
    right = [p[1] for p in pairs if p[1] is not None]
    if len(right) != len(left):
        raise InputError("a stereo report needs a right detection in every pair")
    if isinstance(result, StereoCalibration):
        return [("left", result.left, left), ("right", result.right, right)]
    return [("left", None, left), ("right", None, right)]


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


def _thumbnails(tmp: Path, cams: Sequence[tuple[str, MonoCalibration | None, list[Detection]]],
                target: Target, view_images: ViewImages,
                view_files: Sequence[Sequence[str | None]] | None) -> list[str]:
    """Thumbnails of the worst views (by the largest per-view RMS of any camera)."""
    rms = [np.asarray(cal.per_view_rms_px, float) for _, cal, _ in cams if cal is not None]
    if not rms or any(len(r) != len(cams[0][2]) for r in rms):
        return []
    out = []
    for i in worst_views(np.nanmax(np.vstack(rms), axis=0), N_WORST_VIEWS):
        images = view_images(i)
        if images is None:
            continue
        for k, (name, cal, dets) in enumerate(cams):
            img = images[k] if k < len(images) else None
            if img is None or cal is None:
                continue
            det = dets[i]
            proj = cal.camera.project_world(rotvec_to_matrix(cal.rvecs[i]), cal.tvecs[i],
                                            target.points_for_ids(det.point_ids))
            fname = f"view{i:03d}_{name}.jpg"
            write_thumbnail(tmp / fname, img, det, proj)
            file = ""
            if view_files is not None and i < len(view_files) and len(view_files[i]) > k:
                file = f" ({view_files[i][k]})"
            out.append(f'<figure><img src="{_e(fname)}" alt="view {i} {_e(name)}">'
                       f"<figcaption>view {i} {_e(name)}{_e(file)}: RMS "
                       f"{cal.per_view_rms_px[i]:.3f} px</figcaption></figure>")
    return out


def write_report(out_dir: Path | str, result: StereoCalibration | MonoCalibration | None, *,
                 pairs: Sequence[Pair], target: Target, gate: Mapping[str, Any],
                 summary: Mapping[str, Any],
                 sample_images: tuple[NDArray[Any], NDArray[Any]] | None = None,
                 view_files: Sequence[Sequence[str | None]] | None = None,
                 view_images: ViewImages | None = None,
                 overwrite: bool = False,
                 cross_validation: Mapping[str, Any] | None = None) -> Path:
    """Write ``report.html``, ``plotly.min.js`` and the images into ``out_dir``, atomically.

    Args:
        out_dir: the report folder (created; built under a temporary name and renamed).
        result: the calibration (also a refused one, ``QualityGateError.result``), or
            None when no calibration could be computed (only coverage is plotted).
        pairs: the views given to the solver, in that order: (left, right) detections,
            right None for a mono calibration.
        target: the target detected.
        gate: ``measures`` (dict name -> value), ``thresholds`` (dict name -> limit text,
            :func:`~calib_ros.calibration.report.measures.gate_thresholds`), ``verdict``
            (``accepted``/``refused``; anything else is shown as given) and ``reasons``
            (sentences with the remedy); an optional ``remedy`` overrides the advice.
        summary: nested mapping shown as tables in words (``stats``: the run's counters,
            ``timing_s``, ``truth_errors``, ``source``, anything else as given).
        sample_images: one (left, right) frame pair (grey or BGR) to show rectified.
        view_files: per view, the (left, right) file names of image inputs.
        view_images: reads view i's images again, for thumbnails of the worst views.
        overwrite: replace any existing ``out_dir``; without it only an empty folder or
            an earlier report (a folder holding ``report.html``) is replaced, anything
            else is an error.
        cross_validation: the out-of-sample figures of the run
            (:meth:`calib_ros.calibration.crossval.CrossValidation.to_json`: ``folds``,
            ``reprojection_px``, ``epipolar_px``, per-fold lists, optional ``halves``),
            shown beside the in-sample ones in words, in the measures table and as plots.

    Returns:
        The path of ``report.html`` inside ``out_dir``.

    Raises:
        InputError: no views, poses not matching the views, sample images of another
            size, plotly missing, or the folder cannot be written (nothing is left behind).
    """
    if not pairs:
        raise InputError("no views to report; the board was never detected")
    out_dir = Path(out_dir)
    plotly_js = plotly_js_path()
    cams = _cameras(result, pairs)
    specs: dict[str, Any] = {}
    body: list[str] = []
    notes: list[str] = []
    with _report_folder(out_dir, overwrite=overwrite) as tmp:
        try:  # a hard link when on the same filesystem: the bundle is 4.8 MB
            os.link(plotly_js, tmp / PLOTLY_JS)
        except OSError:
            shutil.copyfile(plotly_js, tmp / PLOTLY_JS)
        for name, cal, dets in cams:
            body.append(f"<h3>{_e(name)} camera</h3>")
            specs[f"coverage_{name}"], cap = F.coverage(name, dets)
            body.append(_plot_html(f"coverage_{name}", cap))
            if cal is None:
                continue
            res = view_residuals(cal.camera, cal.rvecs, cal.tvecs, dets, target)
            specs[f"residuals_{name}"], cap = F.residual_vectors(name, dets, res)
            body.append(_plot_html(f"residuals_{name}", cap))
            specs[f"residual_hist_{name}"], cap = F.residual_histogram(name, res, cal.rms_px)
            body.append(_plot_html(f"residual_hist_{name}", cap))
            specs[f"view_rms_{name}"], n_bad = F.per_view(
                f"{name}: per-view RMS", np.asarray(cal.per_view_rms_px, float), "RMS (px)")
            body.append(_plot_html(f"view_rms_{name}",
                                   f"RMS reprojection error per view; {n_bad} view(s) above "
                                   f"{OUTLIER_VIEW_FACTOR:g} x the median in red."))
            specs[f"distortion_{name}"], top = F.distortion(name, cal.camera)
            body.append(_plot_html(f"distortion_{name}",
                                   f"Where the lens moves an ideal pixel (up to {top:.1f} px)."))
            sig = projection_sigma(cal)
            if sig is not None:
                specs[f"uncertainty_{name}"], cap = F.uncertainty(name, cal.camera, *sig, dets)
                body.append(_plot_html(f"uncertainty_{name}", cap))
            else:
                notes.append(f"{name}: no parameter uncertainty, no projection-uncertainty map.")
        if result is not None:
            body.append("<h3>board poses</h3>")
            specs["poses_3d"], cap = F.poses_3d(result, target)
            body.append(_plot_html("poses_3d", cap, wide=True))
        if isinstance(result, StereoCalibration):
            body.append("<h3>stereo</h3>")
            specs["epipolar"], n_bad = F.per_view(
                "epipolar error per view", np.asarray(result.per_view_epipolar_px, float),
                "RMS of y_left - y_right (px)")
            body.append(_plot_html("epipolar", f"Vertical disparity after rectification per "
                                   f"view; {n_bad} view(s) above {OUTLIER_VIEW_FACTOR:g} x the "
                                   "median in red."))
            if sample_images is not None:
                write_rectified_pair(tmp / "rectified.jpg", result, sample_images)
                body.append(_img_html("rectified.jpg", "A sample pair rectified; green lines "
                                      f"every {RECTIFIED_LINE_STEP_PX} px should cross the "
                                      "same features."))
            else:
                notes.append("No sample images were given: the rectified pair is not shown.")
        if cross_validation and result is not None:
            body.append("<h3>out of sample</h3>")
            specs["cross_validation"], cap = F.cross_validation(
                *_cv_series(cross_validation, result))
            body.append(_plot_html("cross_validation", cap, wide=True))
            h = cross_validation.get("halves")
            if h and h.get("z"):
                specs["halves"], cap = F.halves(h["z"])
                body.append(_plot_html("halves", cap, wide=True))
        if view_images is not None and result is not None:
            thumbs = _thumbnails(tmp, cams, target, view_images, view_files)
            if thumbs:
                body += ["<h3>worst views</h3>", "<p>Detected corners green, the calibration's "
                         "reprojection of them red.</p>", '<div class="thumbs">', *thumbs,
                         "</div>"]
        else:
            notes.append("Thumbnails of the worst views need the images again: shown for "
                         "image-file inputs.")
        word, verdict = _verdict_html(result, gate)
        if cross_validation and result is not None:
            gate = {**gate, "measures": {**(gate.get("measures") or {}),
                                         **out_of_sample_measures(cross_validation)}}
        text = _page(word, verdict, cams, result, pairs, target, gate, summary, body, notes,
                     specs, view_files, _cv_html(cross_validation, result))
        names = sorted(p.name for p in tmp.iterdir())
        atomic_write_text(tmp / "report.html", text + _owned_line(names))
    return out_dir / "report.html"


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


_OWNED = "<!-- calib_ros report files: "


def _owned_line(names: Sequence[str]) -> str:
    """The comment naming the files a report wrote (read back by :func:`_owned_files`)."""
    return f"{_OWNED}{' '.join(names)} -->\n"


def _owned_files(folder: Path) -> set[str] | None:
    """The files an earlier report in ``folder`` wrote (with report.html), or None."""
    page = folder / "report.html"
    try:
        if not page.is_file() or page.stat().st_size > 64 * 2**20:
            return None
        tail = page.read_bytes()[-65536:].decode("utf-8", "replace")
    except OSError:
        return None
    at = tail.rfind(_OWNED)
    if at < 0:
        return None
    names = tail[at + len(_OWNED):].split("-->")[0].split()
    return {n for n in names if "/" not in n and n not in (".", "..")} | {"report.html"}


@contextlib.contextmanager
def _report_folder(out_dir: Path, *, overwrite: bool) -> Iterator[Path]:
    """Yield the folder a report is built in, and put it in place at ``out_dir`` on exit.

    The folder is replaced whole when it is new, empty or holds only an earlier report's
    files; otherwise the report's files are merged into it and nothing else there is
    touched (so ``--report .`` or a folder of the user's keeps its files).

    Args:
        out_dir: the report folder asked for.
        overwrite: when merging, also replace same-named files no earlier report wrote.

    Yields:
        The temporary folder to write the report's files into.

    Raises:
        InputError: a merge would replace a file calib_ros did not write (without
            ``overwrite``), or a write fails.
    """
    ours = _owned_files(out_dir) if out_dir.is_dir() else None
    if out_dir.is_dir() and not out_dir.is_symlink():
        entries = {e.name for e in os.scandir(out_dir)}
        whole = not entries or (ours is not None and entries <= ours)
        if whole:
            try:
                check_replaceable_folder(out_dir)
            except InputError:
                whole = False
    else:
        whole = True
    if whole:
        with atomic_directory(out_dir, overwrite=True) as tmp:
            tmp.chmod(umask_mode(0o777))  # mkdtemp makes it private; a report is shared
            yield tmp
    else:
        with atomic_merge(out_dir, ours=ours or (), overwrite=overwrite,
                          last="report.html") as tmp:
            yield tmp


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


__all__ = [
    "N_WORST_VIEWS",
    "OUTLIER_VIEW_FACTOR",
    "PLOTLY_JS",
    "RECTIFIED_LINE_STEP_PX",
    "distortion_displacement",
    "out_of_sample_measures",
    "plotly_js_path",
    "view_residuals",
    "write_rectified_pair",
    "write_report",
]
