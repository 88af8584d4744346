"""Annotated images for people watching a node: what the calibrator and the tracker see.

ROS-free drawing on numpy images with OpenCV (the nodes publish the result as
sensor_msgs/Image ``bgr8``). Colours are BGR. The calibrator's overlay shows the
detected corners (green when the view was kept, red when dropped), the verdict and its
reason, and one coverage bar per axis (x, y, size, skew; 0..1, a tick at the
threshold). The tracker's overlay shows the detected markers with their ids and each
tracked body's axes (x red, y green, z blue) projected with the left camera.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

#: Colour of corners of a kept view, and of a dropped one (BGR).
KEPT_COLOUR = (0, 255, 0)
DROPPED_COLOUR = (0, 0, 255)
MARKER_COLOUR = (0, 255, 255)
_AXIS_COLOURS = ((0, 0, 255), (0, 255, 0), (255, 0, 0))
_TEXT = (255, 255, 255)
#: Radius of the disc drawn at each corner, px.
CORNER_RADIUS = 3


def to_bgr(gray: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """(H, W) mono8 or (H, W, 3) bgr8 -> a new (H, W, 3) bgr8 image to draw on."""
    img = np.asarray(gray)
    if img.ndim == 2:
        return np.asarray(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), dtype=np.uint8)
    return np.ascontiguousarray(img[:, :, :3]).copy()


def _label(img: NDArray[np.uint8], text: str, org: tuple[int, int], scale: float) -> None:
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, _TEXT, 1, cv2.LINE_AA)


def draw_calibration(gray: NDArray[np.uint8], corners: NDArray[np.float64] | None, *,
                     kept: bool, reason: str, coverage: Sequence[tuple[str, float, float]],
                     views: int) -> NDArray[np.uint8]:
    """The calibrator's view of one image.

    Args:
        gray: (H, W) mono8 image.
        corners: (N, 2) detected corners, px (u right, v down); None = no target found.
        kept: the view was kept.
        reason: why it was dropped ("" when kept).
        coverage: (name, progress 0..1, threshold 0..1) per coverage axis.
        views: views kept so far.

    Returns:
        (H, W, 3) bgr8 image.
    """
    img = to_bgr(gray)
    h, w = img.shape[:2]
    scale = max(0.4, min(1.0, w / 1280))
    if corners is None:
        verdict = "no target found"
    elif kept:
        verdict = f"kept (view {views})"
    else:
        verdict = f"dropped: {reason}" if reason else "dropped"
    _label(img, verdict, (8, int(24 * scale) + 4), scale * 0.7)
    # Coverage bars along the bottom edge.
    bar_h = max(6, int(14 * scale))
    gap = 4
    bar_w = max(20, (w - gap * (len(coverage) + 1)) // max(len(coverage), 1))
    y1 = h - gap
    y0 = y1 - bar_h
    for k, (name, value, threshold) in enumerate(coverage):
        x0 = gap + k * (bar_w + gap)
        x1 = x0 + bar_w
        cv2.rectangle(img, (x0, y0), (x1, y1), (64, 64, 64), -1)
        fill = x0 + round(np.clip(value, 0.0, 1.0) * bar_w)
        colour = KEPT_COLOUR if value >= threshold else (0, 165, 255)
        cv2.rectangle(img, (x0, y0), (fill, y1), colour, -1)
        tick = x0 + round(np.clip(threshold, 0.0, 1.0) * bar_w)
        cv2.line(img, (tick, y0 - 2), (tick, y1), _TEXT, 1)
        _label(img, f"{name} {value:.2f}", (x0 + 2, y0 - 4), scale * 0.45)
    # Corners last: nothing hides them.
    if corners is not None and len(corners):
        colour = KEPT_COLOUR if kept else DROPPED_COLOUR
        pts = np.rint(np.asarray(corners, float).reshape(-1, 2)).astype(int)
        for u, v in pts:
            cv2.circle(img, (int(u), int(v)), CORNER_RADIUS, colour, -1, cv2.LINE_8)
    return img


def draw_tracking(gray: NDArray[np.uint8], markers: NDArray[np.float64],
                  marker_ids: Sequence[str], axes: Sequence[tuple[str, NDArray[np.float64]]],
                  ) -> NDArray[np.uint8]:
    """The tracker's view of the left image.

    Args:
        gray: (H, W) mono8 left image.
        markers: (M, 2) detected marker centres, px.
        marker_ids: M labels drawn beside them (e.g. the body and marker id).
        axes: per tracked body, (name, (4, 2) pixels of its origin and of the tips of
            its x, y, z axes).

    Returns:
        (H, W, 3) bgr8 image.
    """
    img = to_bgr(gray)
    scale = max(0.35, min(0.8, img.shape[1] / 1600))
    pts = np.asarray(markers, float).reshape(-1, 2)
    for (u, v), label in zip(pts, marker_ids, strict=False):
        if not (np.isfinite(u) and np.isfinite(v)):
            continue
        c = (round(u), round(v))
        cv2.circle(img, c, 4, MARKER_COLOUR, 1, cv2.LINE_AA)
        if label:
            _label(img, label, (c[0] + 6, c[1] - 6), scale)
    for name, px in axes:
        px = np.asarray(px, float).reshape(4, 2)
        if not np.all(np.isfinite(px)):
            continue
        o = (round(px[0, 0]), round(px[0, 1]))
        for k in range(3):
            tip = (round(px[k + 1, 0]), round(px[k + 1, 1]))
            cv2.line(img, o, tip, _AXIS_COLOURS[k], 2, cv2.LINE_AA)
        _label(img, name, (o[0] + 6, o[1] + 14), scale)
    return img


__all__ = ["CORNER_RADIUS", "DROPPED_COLOUR", "KEPT_COLOUR", "MARKER_COLOUR",
           "draw_calibration", "draw_tracking", "to_bgr"]
