"""A self-contained HTML calibration report with PNG plots.

:func:`write_report` writes ``report.html`` and its plots into a folder, atomically: the
folder is built under a temporary name next to its destination and renamed into place
only when complete, so a failure never leaves a half report.

Plots (per camera): the coverage of the image by detected corners (2-D histogram), the
reprojection residual vectors (quiver, magnified, scale stated) and their histogram,
the per-view RMS (views above twice the median highlighted) and the distortion field of
the estimated lens model (METHODS.md eq. 1: where an ideal pixel is imaged). For a
stereo rig: the epipolar error per view and, when sample images are given, the rectified
pair with horizontal lines every 40 px.

Residuals are not stored in the result types: they are recomputed here from the
result's camera, its per-view poses (``rvecs``/``tvecs``, in the order of the views
passed to the solver) and the detections, over all detected points (including the
points the robust fit rejected as outliers, which the result's RMS excludes).

Figures are drawn on :class:`matplotlib.figure.Figure` objects rendered by the Agg
canvas directly, never through ``pyplot``: no global backend switch, no figure registry
to close, nothing that needs a display.
"""

from __future__ import annotations

import html
import logging
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from numpy.typing import NDArray

from calib_ros import __version__
from calib_ros.core.camera import INTRINSIC_NAMES, CameraModel, distort, distortion_names
from calib_ros.core.errors import InputError
from calib_ros.core.observations import Detection
from calib_ros.core.results import MonoCalibration, StereoCalibration
from calib_ros.core.rotation import matrix_to_rotvec, rotvec_to_matrix
from calib_ros.core.targets import Target
from calib_ros.io.atomic import atomic_directory, atomic_write_text

FloatArray = NDArray[np.float64]
Pair = tuple[Detection, Detection | None]

#: Rendering resolution (dots per inch) and size (inches) of every matplotlib plot.
DPI = 90
FIG_SIZE_IN = (6.4, 4.2)
#: Views whose RMS exceeds this multiple of the median are highlighted.
OUTLIER_VIEW_FACTOR = 2.0
#: Spacing of the horizontal lines drawn on the rectified pair (px).
RECTIFIED_LINE_STEP_PX = 40

_log = logging.getLogger(__name__)


# ------------------------------------------------------------------------- geometry


def view_residuals(camera: CameraModel, rvecs: FloatArray, tvecs: FloatArray,
                   detections: Sequence[Detection], target: Target) -> list[FloatArray]:
    """Reprojection residuals (observed - projected) of every detected point, per view.

    Args:
        camera: the calibrated camera.
        rvecs, tvecs: (V, 3) target poses in the camera (x_cam = R(rvec) x_target + tvec, m).
        detections: V detections, in the order of the poses.
        target: the target detected.

    Returns:
        V arrays of shape (N_v, 2), px.

    Raises:
        InputError: the number of poses and detections differ.
    """
    if len(rvecs) != len(detections) or len(tvecs) != len(detections):
        raise InputError(f"{len(rvecs)} poses for {len(detections)} views: pass the pairs in "
                         "the order given to the solver")
    out = []
    for rv, tv, det in zip(rvecs, tvecs, detections, strict=True):
        pts = target.points_for_ids(det.point_ids)
        out.append(det.image_points - camera.project_world(rotvec_to_matrix(rv), tv, pts))
    return out


def distortion_displacement(camera: CameraModel, *, step_px: float = 20.0
                            ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Displacement of ideal (distortion-free) pixels by the lens model, on a grid.

    An ideal pixel u = K x (x normalized) is imaged at K distort(x) (METHODS.md eq. 1);
    the displacement is the difference. For an ``equidistant`` (fisheye) camera the ideal
    lens is the pure equidistant one (theta_d = theta, METHODS.md eq. 1f): the field shows
    what k1..k4 add to it, not the (huge) difference from a pinhole.

    Returns:
        (u, v, d): (Gv, Gu) grids of pixel coordinates and (Gv, Gu, 2) displacement, px.
    """
    w, h = camera.image_size
    u, v = np.meshgrid(np.linspace(0, w - 1, max(2, int(w / step_px) + 1)),
                       np.linspace(0, h - 1, max(2, int(h / step_px) + 1)))
    uv = np.stack([u, v], axis=-1)
    if camera.is_fisheye:
        from calib_ros.core.camera import fisheye_distort, fisheye_unproject

        rays = fisheye_unproject(camera.pixels_to_normalized(uv).reshape(-1, 2), np.zeros(4))
        moved = camera.normalized_to_pixels(fisheye_distort(rays, camera.D)).reshape(uv.shape)
        return u, v, moved - uv
    moved = camera.normalized_to_pixels(distort(camera.pixels_to_normalized(uv), camera.D))
    return u, v, moved - uv


def _nice(x: float) -> float:
    """The 1-2-5 number nearest below ``x`` (> 0)."""
    if not (x > 0 and math.isfinite(x)):
        return 1.0
    e = math.floor(math.log10(x))
    m = x / 10**e
    return (5.0 if m >= 5 else 2.0 if m >= 2 else 1.0) * 10**e


# ---------------------------------------------------------------------------- plots


def _figure() -> tuple[Figure, Any]:
    fig = Figure(figsize=FIG_SIZE_IN, dpi=DPI)
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot()


def _save(fig: Figure, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=DPI, format="png")


def _image_axes(ax: Any, size: tuple[int, int]) -> None:
    w, h = size
    ax.add_patch(Rectangle((-0.5, -0.5), w, h, fill=False, edgecolor="black", linewidth=1.5))
    ax.set_xlim(-0.04 * w, 1.04 * w)
    ax.set_ylim(1.04 * h, -0.04 * h)  # v grows downwards as in the image
    ax.set_aspect("equal")
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")


def plot_coverage(path: Path, name: str, detections: Sequence[Detection]) -> None:
    """2-D histogram of the detected corners over the image, the image frame drawn."""
    size = detections[0].image_size
    w, h = size
    uv = np.concatenate([d.image_points for d in detections])
    fig, ax = _figure()
    hist, _, _ = np.histogram2d(uv[:, 1], uv[:, 0], bins=(24, 32), range=((0, h), (0, w)))
    masked = np.ma.masked_equal(hist, 0)
    im = ax.imshow(masked, extent=(-0.5, w - 0.5, h - 0.5, -0.5), cmap="viridis",
                   interpolation="nearest")
    fig.colorbar(im, ax=ax, label="corners per cell")
    for k in range(1, 8):  # the quality gate's 8 x 6 coverage grid
        ax.axvline(k * w / 8 - 0.5, color="0.7", linewidth=0.5, linestyle=":")
    for k in range(1, 6):
        ax.axhline(k * h / 6 - 0.5, color="0.7", linewidth=0.5, linestyle=":")
    _image_axes(ax, size)
    empty = float((hist == 0).mean())
    ax.set_title(f"{name}: {len(uv)} corners in {len(detections)} views "
                 f"({100 * (1 - empty):.0f}% of cells hit)", fontsize=10)
    _save(fig, path)


def plot_residual_vectors(path: Path, name: str, detections: Sequence[Detection],
                          residuals: Sequence[FloatArray]) -> float:
    """Residual vectors at the corner positions, magnified; returns the magnification."""
    size = detections[0].image_size
    uv = np.concatenate([d.image_points for d in detections])
    r = np.concatenate(residuals)
    mag = np.linalg.norm(r, axis=1)
    p90 = float(np.percentile(mag, 90)) if len(mag) else 1.0
    key = _nice(p90) if p90 > 0 else 1.0
    scale = _nice(0.03 * size[0] / key)  # a typical residual spans ~3% of the width
    fig, ax = _figure()
    q = ax.quiver(uv[:, 0], uv[:, 1], r[:, 0], -r[:, 1], np.minimum(mag, 4 * key),
                  angles="xy", scale_units="xy", scale=1.0 / scale, width=0.003, cmap="plasma")
    # quiver draws v upwards; the y axis is inverted, so -r_v points the right way.
    ax.quiverkey(q, 0.9, 1.035, key, f"key: {key:g} px", labelpos="W", coordinates="axes")
    fig.colorbar(q, ax=ax, label="|residual| (px)")
    _image_axes(ax, size)
    ax.set_title(f"{name}: residuals, arrows x{scale:g}", fontsize=10, loc="left")
    _save(fig, path)
    return scale


def plot_residual_histogram(path: Path, name: str, residuals: Sequence[FloatArray],
                            rms_px: float) -> None:
    """Histogram of the residual components du, dv."""
    r = np.concatenate(residuals)
    lim = max(4.0 * rms_px, float(np.percentile(np.abs(r), 99.5)) if len(r) else 1.0, 1e-3)
    fig, ax = _figure()
    bins = np.linspace(-lim, lim, 61)
    ax.hist(np.clip(r[:, 0], -lim, lim), bins=bins, histtype="step", linewidth=1.5, label="du")
    ax.hist(np.clip(r[:, 1], -lim, lim), bins=bins, histtype="step", linewidth=1.5, label="dv")
    n_out = int((np.abs(r) > lim).sum())
    ax.set_xlabel("residual (px)" + (f"; {n_out} values beyond +-{lim:.2g} px in the end bins"
                                      if n_out else ""))
    ax.set_ylabel("points")
    ax.legend()
    ax.set_title(f"{name}: residual histogram, RMS {rms_px:.4f} px (inliers)", fontsize=10)
    _save(fig, path)


def _outlier_views(values: FloatArray) -> NDArray[np.bool_]:
    finite = values[np.isfinite(values)]
    med = float(np.median(finite)) if len(finite) else 0.0
    return np.isfinite(values) & (values > OUTLIER_VIEW_FACTOR * med)


def plot_per_view(path: Path, title: str, values: FloatArray, ylabel: str) -> int:
    """Bars per view, views above twice the median in red; returns how many."""
    values = np.asarray(values, float)
    bad = _outlier_views(values)
    med = float(np.nanmedian(values)) if np.isfinite(values).any() else 0.0
    fig, ax = _figure()
    x = np.arange(len(values))
    ax.bar(x, np.nan_to_num(values), color=np.where(bad, "tab:red", "tab:blue"), width=0.8)
    ax.axhline(med, color="black", linewidth=1, label=f"median {med:.3f} px")
    ax.axhline(OUTLIER_VIEW_FACTOR * med, color="tab:red", linewidth=1, linestyle="--",
               label=f"{OUTLIER_VIEW_FACTOR:g} x median (outlier views in red)")
    ax.set_xlabel("view (order given to the solver)")
    ax.set_ylabel(ylabel)
    ax.set_xlim(-1, max(len(values), 1))
    ax.legend(fontsize=8)
    ax.set_title(f"{title}: {int(bad.sum())} outlier view(s) of {len(values)}", fontsize=10)
    _save(fig, path)
    return int(bad.sum())


def plot_distortion(path: Path, name: str, camera: CameraModel) -> float:
    """Contours of the lens displacement magnitude with arrows; returns the maximum (px)."""
    u, v, d = distortion_displacement(camera)
    mag = np.linalg.norm(d, axis=-1)
    top = float(np.nanmax(mag)) if np.isfinite(mag).any() else 0.0
    fig, ax = _figure()
    if top > 1e-9:
        cs = ax.contourf(u, v, mag, levels=12, cmap="magma_r")
        lines = ax.contour(u, v, mag, levels=cs.levels[1::2], colors="black", linewidths=0.5)
        ax.clabel(lines, fmt="%.3g", fontsize=7)
        fig.colorbar(cs, ax=ax, label="displacement (px)")
        s = slice(None, None, 2)
        scale = 1.0 if top >= 10 else _nice(0.04 * camera.image_size[0] / top)
        ax.quiver(u[s, s], v[s, s], d[s, s, 0], -d[s, s, 1], angles="xy", scale_units="xy",
                  scale=1.0 / scale, width=0.002, color="tab:blue")
        note = "true scale" if scale == 1.0 else f"x{scale:g}"
    else:
        note = "no distortion"
    ax.plot([camera.cx], [camera.cy], "+", color="tab:green", markersize=12, mew=2)
    _image_axes(ax, camera.image_size)
    ax.set_title(f"{name}: lens displacement, max {top:.1f} px (arrows {note}, "
                 "+ principal point)", fontsize=9)
    _save(fig, path)
    return top


def write_rectified_pair(path: Path, result: StereoCalibration,
                         images: tuple[NDArray[Any], NDArray[Any]]) -> None:
    """Both images rectified with R1/P1 and R2/P2, side by side, lines every 40 px."""
    out = []
    for img, cam, Rr, Pr in ((images[0], result.left.camera, result.R1, result.P1),
                             (images[1], result.right.camera, result.R2, result.P2)):
        img = np.asarray(img)
        if img.shape[1::-1] != cam.image_size:
            raise InputError(f"sample image of {img.shape[1]}x{img.shape[0]} px for a camera "
                             f"of {cam.image_size[0]}x{cam.image_size[1]} px; pass frames of "
                             "the calibrated cameras")
        if img.dtype != np.uint8:
            img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        if cam.is_fisheye:  # (OpenCV's map would read D as plumb_bob)
            from calib_ros.core.stereo import rectify_map

            mx, my = rectify_map(cam, Rr, Pr)
            out.append(cv2.remap(img, mx, my, cv2.INTER_LINEAR))
            continue
        # OpenCV's map ignores the skew term of K (held at 0 by default: ParameterMask).
        m1, m2 = cv2.initUndistortRectifyMap(cam.K, cam.D, Rr, Pr, cam.image_size, cv2.CV_16SC2)
        out.append(cv2.remap(img, m1, m2, cv2.INTER_LINEAR))
    pair = np.hstack(out)
    for y in range(RECTIFIED_LINE_STEP_PX, pair.shape[0], RECTIFIED_LINE_STEP_PX):
        cv2.line(pair, (0, y), (pair.shape[1] - 1, y), (0, 200, 0), 1)
    ok, buf = cv2.imencode(".png", pair)
    if not ok:
        raise InputError("the rectified pair could not be encoded as PNG")
    path.write_bytes(buf.tobytes())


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


def _table(rows: Sequence[Sequence[object]], head: Sequence[str] | None = None) -> str:
    out = ["<table>"]
    if head:
        out.append("<tr>" + "".join(f"<th>{_e(h)}</th>" for h in head) + "</tr>")
    for row in rows:
        out.append("<tr>" + "".join(f"<td>{_e(c)}</td>" for c in row) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def _mapping_html(d: Mapping[str, Any]) -> str:
    """Nested mapping as nested tables (summary: timings, counts, truth errors)."""
    rows = []
    for k, v in d.items():
        if isinstance(v, Mapping):
            rows.append(f"<tr><th>{_e(k)}</th><td>{_mapping_html(v)}</td></tr>")
        else:
            rows.append(f"<tr><th>{_e(k)}</th><td>{_e(_fmt(v))}</td></tr>")
    return "<table>\n" + "\n".join(rows) + "\n</table>"


def _camera_rows(cal: MonoCalibration) -> list[tuple[str, str, str]]:
    cam = cal.camera
    values = dict(zip(INTRINSIC_NAMES, (cam.fx, cam.fy, cam.cx, cam.cy, cam.skew),
                      strict=True))
    values.update(zip(distortion_names(cam.distortion_model), (float(v) for v in cam.D),
                      strict=False))
    rows = []
    for key, val in values.items():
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
.verdict { font-size: 1.3em; padding: 0.6em; border-radius: 6px; margin: 1em 0; }
.accepted { background: #d9f2d9; } .refused { background: #f8d0d0; }
.neutral { background: #eee; }
figure { display: inline-block; margin: 0.4em; vertical-align: top; }
figcaption { font-size: 0.85em; max-width: 576px; }
img { border: 1px solid #ccc; max-width: 100%; }
"""


def _figure_html(src: str, caption: str) -> str:
    return (f'<figure><img src="{_e(src)}" alt="{_e(caption)}">'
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
                 result: object) -> str:
    n = len(cams[0][2])
    head = ["view", "stamp (ns)"]
    cols: list[list[str]] = [[str(i) for i in range(n)], [str(d.stamp_ns) for d in cams[0][2]]]
    for name, cal, dets in cams:
        head.append(f"{name} corners")
        cols.append([str(len(d)) for d in dets])
        if cal is not None and len(cal.per_view_rms_px) == n:
            bad = _outlier_views(np.asarray(cal.per_view_rms_px, float))
            head.append(f"{name} RMS (px)")
            cols.append([f"{v:.4f}" + (" (outlier view)" if b else "")
                         for v, b in zip(cal.per_view_rms_px, bad, strict=True)])
    if isinstance(result, StereoCalibration) and len(result.per_view_epipolar_px) == n:
        head.append("epipolar (px)")
        cols.append([f"{v:.4f}" for v in result.per_view_epipolar_px])
    return _table(list(zip(*cols, strict=True)), head)


def write_report(out_dir: Path | str, result: StereoCalibration | MonoCalibration | None, *,
                 pairs: Sequence[Pair], target: Target, gate: Mapping[str, Any],
                 summary: Mapping[str, Any],
                 sample_images: tuple[NDArray[Any], NDArray[Any]] | None = None,
                 overwrite: bool = False) -> Path:
    """Write ``report.html`` and its PNG plots into ``out_dir``, atomically.

    Args:
        out_dir: the report folder (created; built under a temporary name and renamed).
        result: the calibration (also a refused one, ``QualityGateError.result``), or
            None when no calibration could be computed (only coverage is plotted).
        pairs: the views given to the solver, in that order: (left, right) detections,
            right None for a mono calibration.
        target: the target detected.
        gate: ``measures`` (dict name -> value), ``verdict`` (``accepted``/``refused``;
            anything else is shown as given) and ``reasons`` (sentences with the remedy);
            an optional ``remedy`` overrides the default advice.
        summary: free-form nested mapping shown as tables (timings, counts per drop
            reason, errors against ground truth, ...).
        sample_images: one (left, right) frame pair (grey or BGR) to show rectified.
        overwrite: replace any existing ``out_dir``; without it only an empty folder or
            an earlier report (a folder holding ``report.html``) is replaced, anything
            else is an error.

    Returns:
        The path of ``report.html`` inside ``out_dir``.

    Raises:
        InputError: no views, poses not matching the views, sample images of another
            size, or the folder cannot be written (nothing is left behind).
    """
    if not pairs:
        raise InputError("no views to report; the board was never detected")
    out_dir = Path(out_dir)
    if out_dir.is_dir() and not overwrite:
        overwrite = (out_dir / "report.html").is_file() or not any(out_dir.iterdir())
    cams = _cameras(result, pairs)
    figures: list[str] = []
    notes: list[str] = []
    with atomic_directory(out_dir, overwrite=overwrite) as tmp:
        tmp.chmod(0o755)  # mkdtemp makes it private; a report is meant to be shared
        for name, cal, dets in cams:
            figures.append(f"<h3>{_e(name)} camera</h3>")
            plot_coverage(tmp / f"coverage_{name}.png", name, dets)
            figures.append(_figure_html(f"coverage_{name}.png",
                                        "Detected corners per image cell (dotted: the 8x6 "
                                        "grid of the coverage measure; white: no corner)."))
            if cal is None:
                continue
            res = view_residuals(cal.camera, cal.rvecs, cal.tvecs, dets, target)
            scale = plot_residual_vectors(tmp / f"residuals_{name}.png", name, dets, res)
            figures.append(_figure_html(
                f"residuals_{name}.png",
                f"Reprojection residuals (observed - projected) of all detected corners, "
                f"drawn {scale:g} times longer than they are."))
            plot_residual_histogram(tmp / f"residual_hist_{name}.png", name, res, cal.rms_px)
            figures.append(_figure_html(f"residual_hist_{name}.png",
                                        "Residual components over all detected corners."))
            n_bad = plot_per_view(tmp / f"view_rms_{name}.png", f"{name}: per-view RMS",
                                  np.asarray(cal.per_view_rms_px, float), "RMS (px)")
            figures.append(_figure_html(
                f"view_rms_{name}.png",
                f"RMS reprojection error per view; {n_bad} view(s) above "
                f"{OUTLIER_VIEW_FACTOR:g} x the median in red."))
            top = plot_distortion(tmp / f"distortion_{name}.png", name, cal.camera)
            figures.append(_figure_html(
                f"distortion_{name}.png",
                f"Where the lens moves an ideal pixel (up to {top:.1f} px)."))
        if isinstance(result, StereoCalibration):
            figures.append("<h3>stereo</h3>")
            n_bad = plot_per_view(tmp / "epipolar.png", "epipolar error per view",
                                  np.asarray(result.per_view_epipolar_px, float),
                                  "RMS of y_left - y_right (px)")
            figures.append(_figure_html(
                "epipolar.png", f"Vertical disparity after rectification per view; "
                f"{n_bad} view(s) above {OUTLIER_VIEW_FACTOR:g} x the median in red."))
            if sample_images is not None:
                write_rectified_pair(tmp / "rectified.png", result, sample_images)
                figures.append(_figure_html(
                    "rectified.png", f"A sample pair rectified; green lines every "
                    f"{RECTIFIED_LINE_STEP_PX} px should cross the same features."))
            else:
                notes.append("No sample images were given: the rectified pair is not shown.")
        word, verdict = _verdict_html(result, gate)
        text = _page(word, verdict, cams, result, pairs, target, gate, summary, figures, notes)
        atomic_write_text(tmp / "report.html", text)
    return out_dir / "report.html"


def _page(word: str, verdict: str,
          cams: Sequence[tuple[str, MonoCalibration | None, list[Detection]]],
          result: object, pairs: Sequence[Pair], target: Target, gate: Mapping[str, Any],
          summary: Mapping[str, Any], figures: Sequence[str], notes: Sequence[str]) -> str:
    board = ", ".join(f"{k}={v}" for k, v in target.describe().items())
    parts = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        f"<title>calib_ros calibration report: {_e(word)}</title>",
        f"<style>{_CSS}</style></head><body>",
        f"<h1>Calibration report: {_e(word)}</h1>",
        f"<p>calib_ros {_e(__version__)}; board {_e(board)}; {len(pairs)} views used "
        f"({'stereo' if len(cams) == 2 else 'mono'}).</p>",
        "<h2>Quality gate</h2>", verdict,
    ]
    measures = gate.get("measures") or {}
    if measures:
        parts.append(_table([(k, _fmt(v)) for k, v in measures.items()], ("measure", "value")))
    parts.append("<h2>Results</h2>")
    if isinstance(result, StereoCalibration):
        parts.append(_stereo_html(result))
    for name, cal, _dets in cams:
        if cal is not None:
            parts.append(_camera_html(name, cal))
    if result is None:
        parts.append("<p>No calibration result.</p>")
    if summary:
        parts += ["<h2>Run summary</h2>", _mapping_html(summary)]
    parts += ["<h2>Plots</h2>", *figures]
    parts += [f"<p><i>{_e(n)}</i></p>" for n in notes]
    parts += ["<h2>Views used</h2>", _views_table(cams, result), "</body></html>", ""]
    return "\n".join(parts)


__all__ = [
    "DPI",
    "FIG_SIZE_IN",
    "OUTLIER_VIEW_FACTOR",
    "RECTIFIED_LINE_STEP_PX",
    "distortion_displacement",
    "plot_coverage",
    "plot_distortion",
    "plot_per_view",
    "plot_residual_histogram",
    "plot_residual_vectors",
    "view_residuals",
    "write_rectified_pair",
    "write_report",
]
