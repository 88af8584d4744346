"""sensor_msgs Image / CompressedImage fields <-> numpy arrays.

Hand-written because cv_bridge is not available as a wheel here (docs/ROS_FACTS.md).
Works on any object with the Image fields (``height, width, encoding,
is_bigendian, step, data``): a rosbags message, an rclpy message or a small
dataclass. Reading is a zero-copy ``np.frombuffer`` view where the layout allows
it (little-endian or 8-bit data); rows padded beyond ``width * channels``
(``step`` larger than needed) are honoured.

Array conventions: (H, W) for one channel, (H, W, C) otherwise; channel order as
the encoding says (bgr8 is B, G, R); mono16 is native-endian uint16.

The one image intake of the package (nodes, bags, image files): :func:`decode_grey`
(an Image or CompressedImage message) and :func:`read_image_file` decode with one size
limit, :data:`MAX_PIXELS` (``CALIB_ROS_MAX_PIXELS`` in the environment), checked before
any pixel buffer is allocated (raw Image: ``width * height`` and ``height * step``;
PNG/JPEG: the size in the header, read before ``cv2.imdecode``); :func:`to_gray8` is the
one grey rule for every encoding.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, cast

import cv2
import numpy as np
from numpy.typing import NDArray

from calib_ros.core.errors import ImageFormatError, InputError
from calib_ros.io.paths import check_regular_file

#: Default largest image accepted, pixels (64 Mpx: an 8K camera is 33 Mpx).
DEFAULT_MAX_PIXELS = 64 * 2**20


def max_pixels() -> int:
    """The pixel-count limit of every image path.

    ``CALIB_ROS_MAX_PIXELS`` from the environment (read at each call, so worker processes
    inherit it), else :data:`DEFAULT_MAX_PIXELS`.

    Returns:
        The limit, pixels.

    Raises:
        InputError: the variable is set but not an integer.
    """
    text = os.environ.get("CALIB_ROS_MAX_PIXELS", "")
    try:
        value = int(text) if text else DEFAULT_MAX_PIXELS
    except ValueError:
        raise InputError(f"CALIB_ROS_MAX_PIXELS={text!r} is not an integer; set a pixel "
                         "count such as 67108864") from None
    return value if value > 0 else DEFAULT_MAX_PIXELS


def check_pixels(width: int, height: int, *, what: str = "image") -> None:
    """Refuse an image of more than :func:`max_pixels` pixels (before it is allocated).

    Raises:
        ImageFormatError: naming the size, the limit and how to raise it.
    """
    limit = max_pixels()
    if int(width) * int(height) > limit:
        raise ImageFormatError(
            f"{what} of {int(width)}x{int(height)} = {int(width) * int(height)} px exceeds the "
            f"limit of {limit} px; the data are hostile or corrupt (a larger camera: set "
            "CALIB_ROS_MAX_PIXELS)")


def encoded_size(data: bytes | memoryview | NDArray[np.uint8]) -> tuple[int, int] | None:
    """(width, height) from a PNG or JPEG header, without decoding; None for other data.

    Hand-written: OpenCV offers no header-only read. PNG: the IHDR chunk (bytes 16..24);
    JPEG: the first SOFn marker segment, found by walking the marker segments.
    """
    if isinstance(data, bytes):
        mv = memoryview(data)
    else:  # an array's buffer: ndarray.data (numpy's stubs give it no buffer protocol)
        mv = (data.data if isinstance(data, np.ndarray) else data).cast("B")
    buf = bytes(mv[:16])
    if buf.startswith(b"\x89PNG\r\n\x1a\n") and len(mv) >= 24:
        return struct.unpack(">II", bytes(mv[16:24]))
    if buf.startswith(b"\xff\xd8"):
        i, n = 2, len(mv)
        while i + 4 <= n:
            if mv[i] != 0xFF:
                return None
            marker = mv[i + 1]
            if marker == 0xFF:  # fill byte
                i += 1
                continue
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                i += 2
                continue
            (length,) = struct.unpack(">H", bytes(mv[i + 2:i + 4]))
            if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB,
                          0xCD, 0xCE, 0xCF):
                if i + 9 > n:
                    return None
                h, w = struct.unpack(">HH", bytes(mv[i + 5:i + 9]))
                return int(w), int(h)
            if marker == 0xDA or length < 2:  # scan data before any frame header
                return None
            i += 2 + length
    return None


@dataclass(frozen=True, slots=True)
class EncodingInfo:
    """Layout of one ROS image encoding.

    Attributes:
        dtype: numpy scalar type of one channel value.
        channels: values per pixel.
    """

    dtype: type[np.generic]
    channels: int


#: Supported encodings (sensor_msgs/image_encodings.hpp names) and their layout.
ENCODINGS: dict[str, EncodingInfo] = {
    "mono8": EncodingInfo(np.uint8, 1),
    "mono16": EncodingInfo(np.uint16, 1),
    "bgr8": EncodingInfo(np.uint8, 3),
    "rgb8": EncodingInfo(np.uint8, 3),
    "bgra8": EncodingInfo(np.uint8, 4),
    "rgba8": EncodingInfo(np.uint8, 4),
    "8UC1": EncodingInfo(np.uint8, 1),
    "8UC3": EncodingInfo(np.uint8, 3),
    "8UC4": EncodingInfo(np.uint8, 4),
    "16UC1": EncodingInfo(np.uint16, 1),
    "bayer_rggb8": EncodingInfo(np.uint8, 1),
    "bayer_bggr8": EncodingInfo(np.uint8, 1),
    "bayer_gbrg8": EncodingInfo(np.uint8, 1),
    "bayer_grbg8": EncodingInfo(np.uint8, 1),
}

# Colour encodings -> cv2 conversion to gray. OpenCV names Bayer patterns after the
# second row's first two pixels, so ROS "rggb" is OpenCV "BG" (as cv_bridge maps it).
_TO_GRAY: dict[str, int] = {
    "bgr8": cv2.COLOR_BGR2GRAY,
    "8UC3": cv2.COLOR_BGR2GRAY,
    "rgb8": cv2.COLOR_RGB2GRAY,
    "bgra8": cv2.COLOR_BGRA2GRAY,
    "8UC4": cv2.COLOR_BGRA2GRAY,
    "rgba8": cv2.COLOR_RGBA2GRAY,
    "bayer_rggb8": cv2.COLOR_BayerBG2GRAY,
    "bayer_bggr8": cv2.COLOR_BayerRG2GRAY,
    "bayer_gbrg8": cv2.COLOR_BayerGR2GRAY,
    "bayer_grbg8": cv2.COLOR_BayerGB2GRAY,
}


class ImageFields(Protocol):
    """Anything shaped like sensor_msgs/msg/Image."""

    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data: Any


class CompressedFields(Protocol):
    """Anything shaped like sensor_msgs/msg/CompressedImage."""

    format: str
    data: Any


def encoding_info(encoding: str) -> EncodingInfo:
    """Layout of ``encoding``.

    Raises:
        ImageFormatError: the encoding is not in :data:`ENCODINGS`.
    """
    try:
        return ENCODINGS[encoding]
    except KeyError:
        raise ImageFormatError(
            f"unsupported image encoding {encoding!r}; supported: {', '.join(ENCODINGS)}; "
            "convert the images (e.g. republish as mono8 or bgr8)") from None


def _as_uint8(data: Any) -> NDArray[np.uint8]:
    """A flat uint8 view of a message's data field (bytes, array.array, ndarray, list)."""
    if isinstance(data, np.ndarray):
        return data.reshape(-1).view(np.uint8) if data.dtype.itemsize == 1 else \
            np.ascontiguousarray(data).reshape(-1).view(np.uint8)
    try:
        return np.frombuffer(data, dtype=np.uint8)
    except TypeError:  # a plain list (rclpy with some settings)
        return np.asarray(data, dtype=np.uint8)


def image_to_array(msg: ImageFields) -> NDArray[Any]:
    """The pixels of an Image message as an array.

    A zero-copy, possibly read-only view of ``msg.data`` except for big-endian
    16-bit data, which is converted to native byte order.

    Args:
        msg: an object with the sensor_msgs/msg/Image fields.

    Returns:
        (H, W) for one-channel encodings, (H, W, C) otherwise; uint8 or uint16.

    Raises:
        ImageFormatError: unsupported encoding, zero size, more than
            :func:`max_pixels` pixels, ``step`` shorter than a row, or ``data``
            length not ``height * step``.
    """
    info = encoding_info(str(msg.encoding))
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    itemsize = np.dtype(info.dtype).itemsize
    row_bytes = width * info.channels * itemsize
    if height <= 0 or width <= 0:
        raise ImageFormatError(
            f"image of zero size ({width}x{height}); the publisher sent an empty image")
    check_pixels(width, height)
    if height * step > max_pixels() * 8:  # 8 bytes: the widest pixel (16-bit, 4 channels)
        raise ImageFormatError(
            f"image step {step} x height {height} = {height * step} bytes exceeds the limit of "
            f"{max_pixels() * 8} bytes; fix the publisher's step field")
    if step < row_bytes:
        raise ImageFormatError(
            f"image step {step} is shorter than a row of {width} px {msg.encoding} "
            f"({row_bytes} bytes); fix the publisher's step field")
    buf = _as_uint8(msg.data)
    if buf.size != height * step:
        raise ImageFormatError(
            f"image data holds {buf.size} bytes but height*step = {height}*{step} = "
            f"{height * step}; the message is truncated or its step is wrong")
    rows = buf.reshape(height, step)[:, :row_bytes]
    if itemsize == 1:
        values = rows
    else:
        big = bool(msg.is_bigendian)
        dt = np.dtype(info.dtype).newbyteorder(">" if big else "<")
        values = rows.view(dt)  # the last axis is contiguous, so this is a view
        if not dt.isnative:
            values = values.astype(info.dtype)  # to native order (a copy)
    if info.channels == 1:
        return values.reshape(height, width)
    return values.reshape(height, width, info.channels)


def array_to_image_fields(array: NDArray[Any], encoding: str) -> dict[str, Any]:
    """Image message fields for ``array`` (little-endian, rows unpadded).

    Args:
        array: (H, W) or (H, W, 1) for one-channel encodings, (H, W, C) otherwise,
            of the encoding's dtype (uint8 or uint16).
        encoding: one of :data:`ENCODINGS`.

    Returns:
        dict with ``height, width, encoding, is_bigendian, step, data``; ``data``
        is ``bytes`` (``arr.tobytes()``, the fast way to fill an rclpy message).

    Raises:
        ImageFormatError: unsupported encoding, or shape/dtype not matching it.
    """
    info = encoding_info(encoding)
    arr = np.asarray(array)
    if info.channels == 1 and arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    expected_ndim = 2 if info.channels == 1 else 3
    if arr.ndim != expected_ndim or (expected_ndim == 3 and arr.shape[2] != info.channels):
        want = "(H, W)" if info.channels == 1 else f"(H, W, {info.channels})"
        raise ImageFormatError(
            f"array of shape {arr.shape} does not fit encoding {encoding!r}, which needs {want}; "
            "pass the matching encoding")
    if arr.dtype.kind != "u" or arr.dtype.itemsize != np.dtype(info.dtype).itemsize:
        raise ImageFormatError(
            f"array of dtype {arr.dtype} does not fit encoding {encoding!r}, which needs "
            f"{np.dtype(info.dtype).name}; convert the array (e.g. .astype(np.uint8))")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ImageFormatError(f"array of zero size {arr.shape}; pass a non-empty image")
    arr = np.ascontiguousarray(arr, dtype=np.dtype(info.dtype).newbyteorder("<"))
    height, width = arr.shape[:2]
    return {
        "height": int(height),
        "width": int(width),
        "encoding": encoding,
        "is_bigendian": 0,
        "step": int(width * info.channels * arr.dtype.itemsize),
        "data": arr.tobytes(),
    }


def compressed_to_array(msg: CompressedFields) -> NDArray[Any]:
    """Decode a CompressedImage (``format`` "jpeg", "png", "mono8; jpeg compressed mono8" ...).

    Returns:
        The decoded image as cv2 gives it: (H, W) mono (uint8, or uint16 for 16-bit
        PNG) or (H, W, 3|4) in B, G, R(, A) order; see :func:`compressed_encoding`.
        When ``format`` says the original encoding was rgb8/rgba8 the channels are
        put back in that order.

    Raises:
        ImageFormatError: empty or undecodable data, not PNG/JPEG, or a header size
            beyond :func:`max_pixels` (refused before decoding).
    """
    buf = _as_uint8(msg.data)
    fmt = str(msg.format)
    if buf.size == 0:
        raise ImageFormatError(f"compressed image (format {fmt!r}) holds no data")
    size = encoded_size(buf)
    if size is None:
        raise ImageFormatError(
            f"cannot decode compressed image (format {fmt!r}, {buf.size} bytes): neither PNG "
            "nor JPEG (or its header is damaged); publish png or jpeg compression")
    check_pixels(*size, what="compressed image")
    try:
        image = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    except cv2.error as err:
        raise ImageFormatError(
            f"cannot decode compressed image (format {fmt!r}): {err}") from err
    if image is None:
        raise ImageFormatError(
            f"cannot decode compressed image (format {fmt!r}, {buf.size} bytes): not a "
            "valid JPEG/PNG; check the publisher's compression settings")
    original = fmt.split(";")[0].strip() if ";" in fmt else ""
    if image.ndim == 3 and original == "rgb8" and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    elif image.ndim == 3 and original == "rgba8" and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGBA)
    return image


def compressed_encoding(array: NDArray[Any], fmt: str = "") -> str:
    """The encoding name of an array returned by :func:`compressed_to_array`."""
    original = fmt.split(";")[0].strip() if ";" in fmt else ""
    if array.ndim == 2:
        return "mono16" if array.dtype == np.uint16 else "mono8"
    if array.shape[2] == 3:
        return "rgb8" if original == "rgb8" else "bgr8"
    return "rgba8" if original == "rgba8" else "bgra8"


def array_to_compressed_fields(array: NDArray[Any], encoding: str, *,
                               fmt: str = "png", jpeg_quality: int = 95) -> dict[str, Any]:
    """CompressedImage fields (``format``, ``data``) for ``array`` (cv2.imencode).

    Args:
        array: as for :func:`array_to_image_fields`.
        encoding: its encoding; rgb8/rgba8 are converted to cv2's BGR order first.
        fmt: "png" (lossless) or "jpeg".
        jpeg_quality: 0..100, for jpeg only.

    Raises:
        ImageFormatError: unknown ``fmt`` or an array cv2 cannot encode.
    """
    if fmt not in ("png", "jpeg"):
        raise ImageFormatError(f"unknown compression format {fmt!r}; use 'png' or 'jpeg'")
    fields = array_to_image_fields(array, encoding)  # validates shape and dtype
    del fields
    img = np.asarray(array)
    if encoding == "rgb8":
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    elif encoding == "rgba8":
        img = cv2.cvtColor(img, cv2.COLOR_RGBA2BGRA)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if fmt == "jpeg" else []
    ok, encoded = cv2.imencode(".png" if fmt == "png" else ".jpg", img, params)
    if not ok:
        raise ImageFormatError(f"cv2 cannot encode a {encoding} image as {fmt}")
    kind = "png" if fmt == "png" else "jpeg"
    return {"format": f"{encoding}; {kind} compressed {encoding}", "data": encoded.tobytes()}


def to_gray8(array: NDArray[Any], encoding: str, *, shift: int | None = None) -> NDArray[np.uint8]:
    """An 8-bit gray image for detection.

    Colour encodings are converted with the right channel order (ITU-R 601 weights,
    as cv2.cvtColor). 16-bit mono images are divided by a power of two:
    ``value >> shift`` with, by default, ``shift = max(0, bit_length(max) - 8)``
    where ``max`` is the image's own largest value; so full-range 16-bit data get
    ``>> 8``, 12-bit data ``>> 4``, and data already within 0..255 are kept.
    Scaling by a power of two keeps the image linear (no clipping, no offset).

    Args:
        array: (H, W) or (H, W, C) image of ``encoding``.
        encoding: one of :data:`ENCODINGS`.
        shift: fixed right shift for 16-bit data (e.g. 4 for a 12-bit camera),
            instead of one chosen per image.

    Returns:
        (H, W) uint8, C-contiguous.

    Raises:
        ImageFormatError: unsupported encoding or an array not of that encoding.
    """
    info = encoding_info(encoding)
    arr = np.asarray(array)
    if info.channels == 1 and arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if (info.channels == 1 and arr.ndim != 2) or (
            info.channels > 1 and (arr.ndim != 3 or arr.shape[2] != info.channels)):
        raise ImageFormatError(
            f"array of shape {arr.shape} is not a {encoding} image; pass its real encoding")
    if np.dtype(info.dtype).itemsize == 2:
        values = arr.astype(np.uint16, copy=False)
        if shift is None:
            peak = int(values.max()) if values.size else 0
            shift = max(0, peak.bit_length() - 8)
        return np.ascontiguousarray((values >> np.uint16(shift)).astype(np.uint8))
    if encoding in _TO_GRAY:
        return np.asarray(cv2.cvtColor(np.ascontiguousarray(arr), _TO_GRAY[encoding]),
                          dtype=np.uint8)
    return np.ascontiguousarray(arr, dtype=np.uint8)


def stamp_to_ns(sec: int, nanosec: int) -> int:
    """A header stamp as ns since the epoch, refusing ``nanosec`` outside 0..999999999.

    Raises:
        ImageFormatError: a nanosec field that no clock produces.
    """
    if not 0 <= int(nanosec) < 1_000_000_000:
        raise ImageFormatError(f"header stamp nanosec = {int(nanosec)} is not in 0..999999999; "
                               "fix the publisher's clock conversion")
    return int(sec) * 1_000_000_000 + int(nanosec)


def cdr_image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) of a CDR-serialized sensor_msgs/msg/Image, read without deserializing.

    Hand-written (no library reads one field of a CDR message): the layout is the 4-byte
    encapsulation header, ``int32 sec, uint32 nanosec``, ``string frame_id`` (uint32 length
    with its NUL, the bytes, padding to 4), then ``uint32 height, uint32 width``. Little-
    and big-endian CDR are read; None when the bytes are too short to hold the fields.
    """
    if len(data) < 16:
        return None
    endian = "<" if data[1] & 1 else ">"
    (n,) = struct.unpack_from(endian + "I", data, 12)
    at = 16 + n
    at += (-at + 4) % 4  # CDR alignment is relative to the byte after the 4-byte header
    if at + 8 > len(data):
        return None
    height, width = struct.unpack_from(endian + "II", data, at)
    return int(width), int(height)


def decode_grey(msg: ImageFields | CompressedFields) -> NDArray[np.uint8]:
    """The one intake of an image message: decoded, size-checked, converted to grey.

    An object with a ``format`` field is a CompressedImage (:func:`compressed_to_array`),
    anything else an Image (:func:`image_to_array`); the grey rule is :func:`to_gray8`.

    Returns:
        (H, W) uint8.

    Raises:
        ImageFormatError: as :func:`image_to_array` / :func:`compressed_to_array`.
    """
    if hasattr(msg, "format"):
        compressed = cast(CompressedFields, msg)  # the test above is the type's definition
        array = compressed_to_array(compressed)
        return to_gray8(array, compressed_encoding(array, str(compressed.format)))
    return to_gray8(image_to_array(msg), str(msg.encoding))


def read_image_file(path: Path | str) -> NDArray[np.uint8]:
    """Read an image file (PNG or JPEG) as grey, with the limits of every other image path.

    The path must be a regular file (a FIFO or device would block or never end); the
    size in its header is checked against :func:`max_pixels` before decoding, and the
    grey rule is :func:`to_gray8`, as for messages.

    Returns:
        (H, W) uint8.

    Raises:
        InputError: missing, not a regular file, unreadable, not PNG/JPEG, too large,
            or undecodable (the message names the file).
    """
    p = Path(path)
    check_regular_file(p, what="image")
    try:
        data = p.read_bytes()
    except OSError as err:
        raise InputError(f"cannot read image {p}: {err.strerror or err}") from None
    try:
        return decode_grey(_FileImage(data))
    except ImageFormatError as err:
        raise InputError(f"image {p}: {err}") from None


@dataclass(slots=True)
class _FileImage:
    """The bytes of an image file seen as a CompressedImage (fields settable, as a message's)."""

    data: bytes
    format: str = "file"


__all__ = [
    "DEFAULT_MAX_PIXELS",
    "ENCODINGS",
    "CompressedFields",
    "EncodingInfo",
    "ImageFields",
    "array_to_compressed_fields",
    "array_to_image_fields",
    "cdr_image_size",
    "check_pixels",
    "compressed_encoding",
    "compressed_to_array",
    "decode_grey",
    "encoded_size",
    "encoding_info",
    "image_to_array",
    "max_pixels",
    "read_image_file",
    "stamp_to_ns",
    "to_gray8",
]
