"""The report's figures as plotly.js specifications (``{"data": [...], "layout": {...}}``).

Nothing is rasterized here: the specifications are plain JSON-able dicts of rounded
numbers, drawn by the browser with plotly.js (shipped inside the ``plotly`` wheel and
copied beside the report), so every figure can be zoomed and hovered; the 3-D view of
the rig and the board poses can be turned. Images
(the rectified pair, thumbnails of the worst views) are drawn with OpenCV in
:mod:`calib_ros.calibration.report.images`.

Image axes follow the image: u to the right, v downwards, one pixel as long on both axes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib_ros.calibration.report.measures import (
    OUTLIER_VIEW_FACTOR,
    distortion_displacement,
    nice,
    outlier_views,
)
from calib_ros.calibration.uncertainty import ProjectionSigma
from calib_ros.core.camera import CameraModel
from calib_ros.core.observations import Detection
from calib_ros.core.results import MonoCalibration, StereoCalibration
from calib_ros.core.rotation import rotvec_to_matrix
from calib_ros.core.targets import Target

FloatArray = NDArray[np.float64]
Spec = dict[str, Any]

#: Height of every 2-D figure in the page (CSS px); 3-D views are taller.
FIG_HEIGHT_PX = 400
#: Decimals kept for pixel coordinates and residuals in the specifications.
DECIMALS = 3


def values(a: object, decimals: int = DECIMALS) -> list[Any]:
    """Convert an array to nested lists of rounded floats, None where not finite (JSON null).

    Args:
        a: anything ``np.asarray(a, float)`` accepts.
        decimals: decimals kept.

    Returns:
        The nested lists (a float or None for a 0-d input).
    """
    arr = np.round(np.asarray(a, float), decimals)
    out = arr.astype(object)
    out[~np.isfinite(arr)] = None
    return out.tolist()


def _layout(title: str, **extra: Any) -> dict[str, Any]:
    """The common plotly layout (title, height, margins, no legend), updated by ``extra``."""
    base: dict[str, Any] = {"title": {"text": title, "font": {"size": 13}, "x": 0.01,
                                      "xanchor": "left"},
                            "height": FIG_HEIGHT_PX, "margin": {"l": 60, "r": 20, "t": 40,
                                                                "b": 50},
                            "showlegend": False}
    base.update(extra)
    return base


def _image_layout(title: str, size: tuple[int, int], **extra: Any) -> dict[str, Any]:
    """A layout of image axes for a (width, height) image: v downwards, square pixels, framed."""
    w, h = size
    frame = {"type": "rect", "x0": -0.5, "y0": -0.5, "x1": w - 0.5, "y1": h - 0.5,
             "line": {"color": "black", "width": 1.5}}
    lay = _layout(title, xaxis={"title": {"text": "u (px)"}, "range": [-0.04 * w, 1.04 * w],
                                "constrain": "domain"},
                  yaxis={"title": {"text": "v (px)"}, "range": [1.04 * h, -0.04 * h],
                         "scaleanchor": "x", "scaleratio": 1, "constrain": "domain"},
                  shapes=[frame], **extra)
    return lay


def coverage(name: str, detections: Sequence[Detection]) -> tuple[Spec, str]:
    """Plot the 2-D histogram of the detected corners over the image, the 8 x 6 grid dotted.

    Args:
        name: the camera's name in the title.
        detections: the camera's detections (at least one), all of one image size.

    Returns:
        The plotly spec and its caption.
    """
    w, h = detections[0].image_size
    uv = np.concatenate([d.image_points for d in detections])
    hist, ye, xe = np.histogram2d(uv[:, 1], uv[:, 0], bins=(24, 32), range=((0, h), (0, w)))
    z = np.where(hist > 0, hist, np.nan)
    hit = float((hist > 0).mean())
    lay = _image_layout(f"{name}: {len(uv)} corners in {len(detections)} views "
                        f"({100 * hit:.0f}% of cells hit)", (w, h))
    for k in range(1, 8):
        lay["shapes"].append({"type": "line", "x0": k * w / 8 - 0.5, "x1": k * w / 8 - 0.5,
                              "y0": -0.5, "y1": h - 0.5,
                              "line": {"color": "#999", "width": 1, "dash": "dot"}})
    for k in range(1, 6):
        lay["shapes"].append({"type": "line", "y0": k * h / 6 - 0.5, "y1": k * h / 6 - 0.5,
                              "x0": -0.5, "x1": w - 0.5,
                              "line": {"color": "#999", "width": 1, "dash": "dot"}})
    data = [{"type": "heatmap", "x": values(0.5 * (xe[1:] + xe[:-1]), 1),
             "y": values(0.5 * (ye[1:] + ye[:-1]), 1), "z": values(z, 0),
             "colorscale": "Viridis", "colorbar": {"title": {"text": "corners"}},
             "hovertemplate": "u %{x} v %{y}: %{z} corners<extra></extra>"}]
    caption = ("Detected corners per image cell (dotted: the 8x6 grid of the coverage "
               "measure; white: no corner).")
    return {"data": data, "layout": lay}, caption


def residual_vectors(name: str, detections: Sequence[Detection],
                     residuals: Sequence[FloatArray]) -> tuple[Spec, str]:
    """Plot the residual vectors at the corner positions, magnified by a 1-2-5 factor.

    Args:
        name: the camera's name in the title.
        detections: the camera's detections (at least one), in the residuals' order.
        residuals: per detection, (N_v, 2) observed - projected, px.

    Returns:
        The plotly spec and its caption.
    """
    size = detections[0].image_size
    uv = np.concatenate([d.image_points for d in detections])
    r = np.concatenate(residuals)
    mag = np.linalg.norm(r, axis=1)
    p90 = float(np.percentile(mag, 90)) if len(mag) else 1.0
    key = nice(p90) if p90 > 0 else 1.0
    scale = nice(0.03 * size[0] / key)  # a typical residual spans ~3% of the width
    ends = uv + scale * r
    seg = np.full((len(uv), 3, 2), np.nan)
    seg[:, 0], seg[:, 1] = uv, ends
    data = [{"type": "scatter", "mode": "lines", "x": values(seg[:, :, 0].ravel(), 2),
             "y": values(seg[:, :, 1].ravel(), 2), "line": {"color": "#888", "width": 1},
             "hoverinfo": "skip"},
            {"type": "scatter", "mode": "markers", "x": values(ends[:, 0], 2),
             "y": values(ends[:, 1], 2),
             "marker": {"size": 3, "color": values(np.minimum(mag, 4 * key)),
                        "colorscale": "Plasma", "colorbar": {"title": {"text": "|r| px"}}},
             "customdata": values(mag), "hovertemplate": "|r| %{customdata} px<extra></extra>"}]
    lay = _image_layout(f"{name}: residuals, arrows x{scale:g} (dot at the tip)", size)
    caption = (f"Reprojection residuals (observed - projected) of all detected corners, "
               f"drawn {scale:g} times longer than they are; colour: |residual| (px).")
    return {"data": data, "layout": lay}, caption


def residual_histogram(name: str, residuals: Sequence[FloatArray],
                       rms_px: float) -> tuple[Spec, str]:
    """Plot the histogram of the residual components du, dv (end bins hold what lies beyond).

    Args:
        name: the camera's name in the title.
        residuals: per view, (N_v, 2) observed - projected, px.
        rms_px: the calibration's RMS reprojection error (inliers), px.

    Returns:
        The plotly spec and its caption.
    """
    r = np.concatenate(residuals)
    lim = max(4.0 * rms_px, float(np.percentile(np.abs(r), 99.5)) if len(r) else 1.0, 1e-3)
    edges = np.linspace(-lim, lim, 61)
    centres = 0.5 * (edges[1:] + edges[:-1])
    data = []
    for k, label in enumerate(("du", "dv")):
        counts, _ = np.histogram(np.clip(r[:, k], -lim, lim), bins=edges)
        data.append({"type": "scatter", "mode": "lines", "line": {"shape": "hvh"},
                     "name": label, "x": values(centres, 5), "y": counts.tolist()})
    n_out = int((np.abs(r) > lim).sum())
    xlabel = "residual (px)" + (f"; {n_out} values beyond +-{lim:.2g} px in the end bins"
                                if n_out else "")
    lay = _layout(f"{name}: residual histogram, RMS {rms_px:.4f} px (inliers)",
                  xaxis={"title": {"text": xlabel}}, yaxis={"title": {"text": "points"}},
                  showlegend=True)
    return {"data": data, "layout": lay}, "Residual components over all detected corners."


def per_view(title: str, vals: FloatArray, ylabel: str) -> tuple[Spec, int]:
    """Plot one bar per view, views above :data:`OUTLIER_VIEW_FACTOR` x the median in red.

    Args:
        title: the figure's title (the outlier count is appended).
        vals: (V,) the per-view measure, px.
        ylabel: the y axis label.

    Returns:
        The plotly spec and the number of highlighted views.
    """
    vals = np.asarray(vals, float)
    bad = outlier_views(vals)
    med = float(np.nanmedian(vals)) if np.isfinite(vals).any() else 0.0
    n = max(len(vals), 1)
    data = [{"type": "bar", "x": list(range(len(vals))), "y": values(vals, 5),
             "marker": {"color": ["#d62728" if b else "#1f77b4" for b in bad]},
             "hovertemplate": "view %{x}: %{y} px<extra></extra>"}]
    lines = [{"type": "line", "x0": -1, "x1": n, "y0": med, "y1": med,
              "line": {"color": "black", "width": 1}},
             {"type": "line", "x0": -1, "x1": n, "y0": OUTLIER_VIEW_FACTOR * med,
              "y1": OUTLIER_VIEW_FACTOR * med, "line": {"color": "#d62728", "width": 1,
                                                        "dash": "dash"}}]
    lay = _layout(f"{title}: {int(bad.sum())} outlier view(s) of {len(vals)} "
                  f"(median {med:.3f} px: black; {OUTLIER_VIEW_FACTOR:g} x median: dashed)",
                  xaxis={"title": {"text": "view (order given to the solver)"},
                         "range": [-1, n]},
                  yaxis={"title": {"text": ylabel}}, shapes=lines)
    return {"data": data, "layout": lay}, int(bad.sum())


def cross_validation(per_fold: Mapping[str, Sequence[float]],
                     in_sample: Mapping[str, float]) -> tuple[Spec, str]:
    """Out-of-sample figure per fold (bars) beside the in-sample one (dashed line).

    Args:
        per_fold: measure label -> its k-fold values (px), e.g. reprojection, epipolar.
        in_sample: measure label -> the in-sample value of the full fit (px).

    Returns:
        The plotly spec and its caption.
    """
    colors = ("#1f77b4", "#ff7f0e")
    data: list[dict[str, Any]] = []
    shapes = []
    n = max((len(v) for v in per_fold.values()), default=0)
    for (label, vals), color in zip(per_fold.items(), colors, strict=False):
        data.append({"type": "bar", "name": f"{label}: out of sample",
                     "x": [f"fold {i + 1}" for i in range(len(vals))],
                     "y": values(np.asarray(vals, float), 5), "marker": {"color": color}})
        if label in in_sample:
            y = float(in_sample[label])
            shapes.append({"type": "line", "xref": "paper", "x0": 0, "x1": 1, "y0": y, "y1": y,
                           "line": {"color": color, "width": 2, "dash": "dash"}})
    lay = _layout(f"k-fold cross-validation ({n} folds): held-out views (bars) vs the "
                  "in-sample figure of the full fit (dashed)",
                  barmode="group", showlegend=True, shapes=shapes,
                  yaxis={"title": {"text": "px"}})
    return ({"data": data, "layout": lay},
            "Out of sample: each fold is fitted without its views and scored on them "
            "(METHODS.md 9.1, 9.2). In sample (dashed): the full fit on the views it used, "
            "after outlier rejection; it always looks better than the calibration is.")


def halves(z: Mapping[str, float]) -> tuple[Spec, str]:
    """Plot the halves check: z = (a - b) / sqrt(sigma_a^2 + sigma_b^2) per quantity (eq. 9.3).

    Args:
        z: the z of each quantity by name.

    Returns:
        The plotly spec and its caption.
    """
    names = list(z)
    vals = np.asarray([z[k] for k in names], float)
    colors = ["#d62728" if abs(v) > 2 else "#1f77b4" for v in vals]
    data = [{"type": "bar", "x": names, "y": values(vals, 3), "marker": {"color": colors}}]
    shapes = [{"type": "line", "xref": "paper", "x0": 0, "x1": 1, "y0": y, "y1": y,
               "line": {"color": "#d62728", "width": 1, "dash": "dash"}} for y in (-2, 2)]
    lay = _layout("halves: even vs odd views, difference in combined sigmas",
                  shapes=shapes, yaxis={"title": {"text": "z"}})
    return ({"data": data, "layout": lay},
            "Two disjoint halves of the views calibrated apart (METHODS.md 9.3): with honest "
            "sigmas about 95 % of |z| are within 2 (dashed); red beyond.")


def distortion(name: str, camera: CameraModel) -> tuple[Spec, float]:
    """Plot contours of the lens displacement magnitude, with arrows (METHODS.md eq. 1).

    Args:
        name: the camera's name in the title.
        camera: the calibrated camera.

    Returns:
        The plotly spec and the largest displacement over the image, px.
    """
    u, v, d = distortion_displacement(camera)
    mag = np.linalg.norm(d, axis=-1)
    top = float(np.nanmax(mag)) if np.isfinite(mag).any() else 0.0
    data: list[dict[str, Any]] = []
    if top > 1e-9:
        data.append({"type": "contour", "x": values(u[0], 1), "y": values(v[:, 0], 1),
                     "z": values(mag, 3), "colorscale": "Blues",
                     "contours": {"showlabels": True}, "ncontours": 12,
                     "colorbar": {"title": {"text": "px"}}})
        s = slice(None, None, 2)
        scale = 1.0 if top >= 10 else nice(0.04 * camera.image_size[0] / top)
        base = np.stack([u[s, s], v[s, s]], axis=-1).reshape(-1, 2)
        tip = base + scale * d[s, s].reshape(-1, 2)
        seg = np.full((len(base), 3, 2), np.nan)
        seg[:, 0], seg[:, 1] = base, tip
        data.append({"type": "scatter", "mode": "lines", "x": values(seg[:, :, 0].ravel(), 1),
                     "y": values(seg[:, :, 1].ravel(), 1), "hoverinfo": "skip",
                     "line": {"color": "#1f77b4", "width": 1}})
        note = "true scale" if scale == 1.0 else f"x{scale:g}"
    else:
        note = "no distortion"
    data.append({"type": "scatter", "mode": "markers", "x": [camera.cx], "y": [camera.cy],
                 "marker": {"symbol": "cross-thin", "size": 14, "color": "green",
                            "line": {"width": 2, "color": "green"}},
                 "hovertemplate": "principal point<extra></extra>"})
    lay = _image_layout(f"{name}: lens displacement, max {top:.1f} px (arrows {note}, "
                        "+ principal point)", camera.image_size)
    return {"data": data, "layout": lay}, top


def uncertainty(name: str, camera: CameraModel, sig: ProjectionSigma, full: bool,
                detections: Sequence[Detection]) -> tuple[Spec, str]:
    """Map the projection sigma (METHODS.md eq. 11.1), with the detected corners as dots.

    Args:
        name: the camera's name in the title.
        camera: the calibrated camera.
        sig: its projection sigma over the image grid.
        full: whether ``sig`` used the full intrinsics covariance (else the diagonal).
        detections: the camera's detections (at least one).

    Returns:
        The plotly spec and its caption.
    """
    data: list[dict[str, Any]] = [
        {"type": "heatmap", "x": values(sig.u, 1), "y": values(sig.v, 1),
         "z": values(sig.sigma_px, 4), "colorscale": "YlOrRd", "reversescale": True,
         "zsmooth": "best",
         "colorbar": {"title": {"text": "sigma px"}},
         "hovertemplate": "u %{x} v %{y}: sigma %{z} px<extra></extra>"},
        {"type": "contour", "x": values(sig.u, 1), "y": values(sig.v, 1),
         "z": values(sig.sigma_px, 4), "contours": {"coloring": "none", "showlabels": True},
         "line": {"color": "black", "width": 0.7}, "ncontours": 8, "showscale": False,
         "hoverinfo": "skip"}]
    uv = np.concatenate([d.image_points for d in detections])
    step = max(1, len(uv) // 1500)  # enough dots to see where the board was
    data.append({"type": "scatter", "mode": "markers", "x": values(uv[::step, 0], 1),
                 "y": values(uv[::step, 1], 1), "hoverinfo": "skip",
                 "marker": {"size": 2, "color": "rgba(0,0,160,0.35)"}})
    lay = _image_layout(f"{name}: projection uncertainty, median {sig.median_px:.3f} px, "
                        f"worst {sig.worst_px:.3f} px", camera.image_size)
    how = ("the full intrinsics covariance" if full else
           "the per-parameter sigmas (diagonal covariance: correlations ignored)")
    caption = ("Standard deviation, in its worst direction, of where a pixel projects when "
               f"the intrinsics vary within their uncertainty ({how}; METHODS.md eq. 11.1); "
               "blue dots: detected corners. Large values far from the dots: add views there.")
    return {"data": data, "layout": lay}, caption


def _face_outlines(target: Target) -> list[FloatArray]:
    """(5, 3) closed outline of each face's corners in the target frame (m)."""
    out = []
    for f in target.faces:
        p = np.asarray(f.pattern.points_2d, float)
        (a0, b0), (a1, b1) = p.min(axis=0), p.max(axis=0)
        loop = np.array([[a0, b0, 0], [a1, b0, 0], [a1, b1, 0], [a0, b1, 0], [a0, b0, 0]])
        out.append(loop @ np.asarray(f.R_target_face).T + np.asarray(f.t_target_face))
    return out


def _frustum(R_ref_cam: FloatArray, c_ref: FloatArray, size_m: float,
             camera: CameraModel) -> FloatArray:
    """Line strips (with NaN breaks) of a camera's pyramid in the reference frame (m)."""
    w, h = camera.image_size
    corners = camera.pixels_to_normalized(np.array([[0, 0], [w, 0], [w, h], [0, h]], float))
    pts = np.column_stack([corners, np.ones(4)]) * size_m
    world = pts @ R_ref_cam.T + c_ref
    nan = np.full(3, np.nan)
    strips = [c_ref, world[0], world[1], world[2], world[3], world[0], nan]
    for k in (1, 2, 3):
        strips += [c_ref, world[k], nan]
    return np.array(strips)


def poses_3d(result: StereoCalibration | MonoCalibration, target: Target) -> tuple[Spec, str]:
    """Plot every board pose and the camera(s) in 3-D, in the (left) camera frame (m).

    Args:
        result: the calibration (its poses; the rig for stereo).
        target: the target whose face outlines are drawn.

    Returns:
        The plotly spec and its caption.
    """
    cal = result.left if isinstance(result, StereoCalibration) else result
    outlines = _face_outlines(target)
    nan = np.full((1, 3), np.nan)
    strips = []
    for rv, tv in zip(cal.rvecs, cal.tvecs, strict=True):
        R = rotvec_to_matrix(rv)
        for loop in outlines:
            strips += [loop @ R.T + tv, nan]
    boards = np.concatenate(strips) if strips else np.zeros((0, 3))
    depth = float(np.median(np.asarray(cal.tvecs, float)[:, 2])) if len(cal.tvecs) else 1.0
    size = 0.15 * max(depth, 0.1)

    def trace(p: FloatArray, name: str, color: str, width: float) -> dict[str, Any]:
        """A 3-D line trace of the (N, 3) points ``p`` (NaN rows break the line)."""
        return {"type": "scatter3d", "mode": "lines", "name": name, "x": values(p[:, 0], 4),
                "y": values(p[:, 1], 4), "z": values(p[:, 2], 4),
                "line": {"color": color, "width": width}}

    data = [trace(boards, f"board poses ({len(cal.rvecs)} views)", "#1f77b4", 2),
            trace(_frustum(np.eye(3), np.zeros(3), size, cal.camera),
                  "left camera" if isinstance(result, StereoCalibration) else "camera",
                  "#2ca02c", 4)]
    title = f"{len(cal.rvecs)} board poses in the camera frame (m)"
    if isinstance(result, StereoCalibration):
        R = np.asarray(result.R, float)
        c_right = -R.T @ np.asarray(result.T, float)  # right centre in the left frame
        data.append(trace(_frustum(R.T, c_right, size, result.right.camera), "right camera",
                          "#d62728", 4))
        title = (f"rig (baseline {1000 * result.baseline_m:.1f} mm) and "
                 f"{len(cal.rvecs)} board poses in the left camera frame (m)")
    lay = _layout(title, height=560, showlegend=True, margin={"l": 0, "r": 0, "t": 40, "b": 0},
                  scene={"aspectmode": "data",
                         "xaxis": {"title": {"text": "x (m)"}},
                         "yaxis": {"title": {"text": "y (m, down)"}},
                         "zaxis": {"title": {"text": "z (m, optical axis)"}},
                         "camera": {"up": {"x": 0, "y": -1, "z": 0},
                                    "eye": {"x": -1.2, "y": -1.0, "z": -1.6}}})
    caption = ("Board outlines at each view's estimated pose and the camera pyramids "
               "(drag to turn, scroll to zoom). Poses should spread in depth and tilt.")
    return {"data": data, "layout": lay}, caption


__all__ = [
    "DECIMALS",
    "FIG_HEIGHT_PX",
    "coverage",
    "distortion",
    "per_view",
    "poses_3d",
    "residual_histogram",
    "residual_vectors",
    "uncertainty",
    "values",
]
