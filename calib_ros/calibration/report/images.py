"""The report's raster images, drawn with OpenCV: the rectified pair and view thumbnails."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import InputError
from calib_ros.core.observations import Detection
from calib_ros.core.results import StereoCalibration

FloatArray = NDArray[np.float64]

#: Spacing of the horizontal lines drawn on the rectified pair (px).
RECTIFIED_LINE_STEP_PX = 40
#: Width of a view thumbnail (px); the height keeps the image's aspect ratio.
THUMBNAIL_WIDTH_PX = 320
#: JPEG quality of the thumbnails and the rectified pair.
JPEG_QUALITY = 85


def _bgr8(img: NDArray[Any], camera: CameraModel | None = None) -> NDArray[np.uint8]:
    img = np.asarray(img)
    if camera is not None and img.shape[1::-1] != camera.image_size:
        raise InputError(f"sample image of {img.shape[1]}x{img.shape[0]} px for a camera "
                         f"of {camera.image_size[0]}x{camera.image_size[1]} px; pass frames of "
                         "the calibrated cameras")
    if img.dtype != np.uint8:
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    return img


def _write(path: Path, img: NDArray[np.uint8]) -> None:
    ext = path.suffix.lower()
    params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY] if ext in (".jpg", ".jpeg") else \
        [cv2.IMWRITE_PNG_COMPRESSION, 1]
    ok, buf = cv2.imencode(ext, img, params)
    if not ok:
        raise InputError(f"{path.name} could not be encoded")
    path.write_bytes(buf.tobytes())


def rectified_pair(result: StereoCalibration,
                   images: tuple[NDArray[Any], NDArray[Any]]) -> NDArray[np.uint8]:
    """Both images rectified with R1/P1 and R2/P2, side by side, lines every 40 px (BGR)."""
    out = []
    for img, cam, Rr, Pr in ((images[0], result.left.camera, result.R1, result.P1),
                             (images[1], result.right.camera, result.R2, result.P2)):
        img = _bgr8(img, cam)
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
    return pair


def write_rectified_pair(path: Path, result: StereoCalibration,
                         images: tuple[NDArray[Any], NDArray[Any]]) -> None:
    """:func:`rectified_pair` written to ``path`` (PNG or JPEG by its suffix)."""
    _write(Path(path), rectified_pair(result, images))


def thumbnail(image: NDArray[Any], detection: Detection,
              projected: FloatArray | None = None) -> NDArray[np.uint8]:
    """A small copy of a view's image with its detected corners (green rings) and, when
    given, the calibration's reprojections of them (red dots), at true position (BGR)."""
    img = _bgr8(image)
    s = THUMBNAIL_WIDTH_PX / img.shape[1]
    small = cv2.resize(img, (THUMBNAIL_WIDTH_PX, max(1, round(img.shape[0] * s))),
                       interpolation=cv2.INTER_AREA)
    # detected: green rings (radius 3 px); reprojected: red dots inside them
    for pts, color, radius, thick in ((detection.image_points, (0, 210, 0), 3, 1),
                                      (projected, (0, 0, 230), 1, -1)):
        if pts is None:
            continue
        for u, v in np.asarray(pts, float):
            if np.isfinite(u) and np.isfinite(v):
                cv2.circle(small, (round((u + 0.5) * s - 0.5), round((v + 0.5) * s - 0.5)),
                           radius, color, thick, cv2.LINE_AA)
    return small


def write_thumbnail(path: Path, image: NDArray[Any], detection: Detection,
                    projected: FloatArray | None = None) -> None:
    """:func:`thumbnail` written to ``path`` (JPEG or PNG by its suffix)."""
    _write(Path(path), thumbnail(image, detection, projected))


__all__ = [
    "JPEG_QUALITY",
    "RECTIFIED_LINE_STEP_PX",
    "THUMBNAIL_WIDTH_PX",
    "rectified_pair",
    "thumbnail",
    "write_rectified_pair",
    "write_thumbnail",
]
