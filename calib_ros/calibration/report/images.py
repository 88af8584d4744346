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
    """Convert an image to 8-bit BGR (other dtypes are min-max normalized to 0..255).

    Args:
        img: (H, W) gray or (H, W, 3) BGR image, any dtype.
        camera: when given, the camera the image must come from (its image size).

    Returns:
        (H, W, 3) uint8 BGR image.

    Raises:
        InputError: the image's size is not the camera's.
    """
    arr = np.asarray(img)
    if camera is not None and arr.shape[1::-1] != camera.image_size:
        raise InputError(f"sample image of {arr.shape[1]}x{arr.shape[0]} px for a camera "
                         f"of {camera.image_size[0]}x{camera.image_size[1]} px; pass frames of "
                         "the calibrated cameras")
    if arr.dtype != np.uint8:
        arr = cv2.normalize(arr, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    if arr.ndim == 2:
        arr = cv2.cvtColor(arr, cv2.COLOR_GRAY2BGR)
    return np.asarray(arr, dtype=np.uint8)


def _write(path: Path, img: NDArray[np.uint8]) -> None:
    """Encode ``img`` by the suffix of ``path`` (JPEG or PNG) and write it there.

    Args:
        path: the file to write; its suffix picks the format.
        img: the 8-bit image.

    Raises:
        InputError: OpenCV cannot encode the image in that format.
    """
    ext = path.suffix.lower()
    params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY] if ext in (".jpg", ".jpeg") else \
        [cv2.IMWRITE_PNG_COMPRESSION, 1]
    ok, buf = cv2.imencode(ext, img, params)
    if not ok:
        raise InputError(f"{path.name} could not be encoded")
    path.write_bytes(buf.tobytes())


def rectified_pair(result: StereoCalibration,
                   images: tuple[NDArray[Any], NDArray[Any]]) -> NDArray[np.uint8]:
    """Rectify both images with R1/P1 and R2/P2 and put them side by side (BGR).

    Horizontal lines are drawn every :data:`RECTIFIED_LINE_STEP_PX` px.

    Args:
        result: the stereo calibration (cameras and rectification).
        images: (left, right) images of the calibrated cameras' sizes (gray or BGR).

    Returns:
        (H, 2 W, 3) uint8 BGR image.

    Raises:
        InputError: an image is not of its camera's size.
    """
    out: list[NDArray[np.uint8]] = []
    for img, cam, Rr, Pr in ((images[0], result.left.camera, result.R1, result.P1),
                             (images[1], result.right.camera, result.R2, result.P2)):
        img = _bgr8(img, cam)
        if cam.is_fisheye:  # (OpenCV's map would read D as plumb_bob)
            from calib_ros.core.stereo import rectify_map

            mx, my = rectify_map(cam, Rr, Pr)
            out.append(np.asarray(cv2.remap(img, mx, my, cv2.INTER_LINEAR), dtype=np.uint8))
            continue
        # OpenCV's map ignores the skew term of K (held at 0 by default: ParameterMask).
        m1, m2 = cv2.initUndistortRectifyMap(cam.K, cam.D, Rr, Pr, cam.image_size, cv2.CV_16SC2)
        out.append(np.asarray(cv2.remap(img, m1, m2, cv2.INTER_LINEAR), dtype=np.uint8))
    pair = np.hstack(out)
    for y in range(RECTIFIED_LINE_STEP_PX, pair.shape[0], RECTIFIED_LINE_STEP_PX):
        cv2.line(pair, (0, y), (pair.shape[1] - 1, y), (0, 200, 0), 1)
    return pair


def write_rectified_pair(path: Path, result: StereoCalibration,
                         images: tuple[NDArray[Any], NDArray[Any]]) -> None:
    """Write :func:`rectified_pair` to ``path`` (PNG or JPEG by its suffix).

    Args:
        path: the image file to write.
        result: the stereo calibration.
        images: (left, right) images of the calibrated cameras' sizes.

    Raises:
        InputError: an image is not of its camera's size, or cannot be encoded.
    """
    _write(Path(path), rectified_pair(result, images))


def thumbnail(image: NDArray[Any], detection: Detection,
              projected: FloatArray | None = None) -> NDArray[np.uint8]:
    """Draw a small copy of a view's image with its corners (BGR).

    Detected corners are green rings and, when given, the calibration's reprojections of
    them red dots, both at their true (scaled) position.

    Args:
        image: the view's image (gray or BGR, any dtype; normalized to 8 bits).
        detection: the view's detected corners, px.
        projected: (N, 2) reprojected corners, px, or None.

    Returns:
        (h, THUMBNAIL_WIDTH_PX, 3) uint8 BGR image.
    """
    img = _bgr8(image)
    s = THUMBNAIL_WIDTH_PX / img.shape[1]
    small = np.asarray(cv2.resize(img, (THUMBNAIL_WIDTH_PX, max(1, round(img.shape[0] * s))),
                                  interpolation=cv2.INTER_AREA), dtype=np.uint8)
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
    """Write :func:`thumbnail` to ``path`` (JPEG or PNG by its suffix).

    Args:
        path: the image file to write.
        image: the view's image.
        detection: the view's detected corners, px.
        projected: (N, 2) reprojected corners, px, or None.

    Raises:
        InputError: the image cannot be encoded.
    """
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
