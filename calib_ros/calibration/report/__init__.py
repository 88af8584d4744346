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
import importlib.util
import logging
import os
import shutil
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib_ros.calibration.report import figures as F
from calib_ros.calibration.report.html import (
    PLOTLY_JS,
    _cv_html,
    _cv_series,
    _e,
    _img_html,
    _page,
    _plot_html,
    _verdict_html,
    out_of_sample_measures,
)
from calib_ros.calibration.report.images import (
    RECTIFIED_LINE_STEP_PX,
    write_rectified_pair,
    write_thumbnail,
)
from calib_ros.calibration.report.measures import (
    OUTLIER_VIEW_FACTOR,
    distortion_displacement,
    projection_sigma,
    view_residuals,
    worst_views,
)
from calib_ros.core.errors import InputError
from calib_ros.core.observations import Detection
from calib_ros.core.results import MonoCalibration, StereoCalibration
from calib_ros.core.rotation import rotvec_to_matrix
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
