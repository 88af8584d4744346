"""Image / CompressedImage fields <-> numpy: layouts, padding, byte order, gray conversion."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import pytest

from calib_ros.core.errors import ImageFormatError
from calib_ros.io.images import (
    ENCODINGS,
    array_to_compressed_fields,
    array_to_image_fields,
    compressed_encoding,
    compressed_to_array,
    image_to_array,
    to_gray8,
)


@dataclass
class Msg:
    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data: Any


@dataclass
class CMsg:
    format: str
    data: Any


def random_image(encoding: str, rng: np.random.Generator, h: int = 7, w: int = 11) -> np.ndarray:
    info = ENCODINGS[encoding]
    shape = (h, w) if info.channels == 1 else (h, w, info.channels)
    return rng.integers(0, np.iinfo(info.dtype).max, shape, dtype=info.dtype, endpoint=True)


@pytest.mark.parametrize("encoding", sorted(ENCODINGS))
def test_fields_round_trip_is_exact_for_every_encoding(encoding: str) -> None:
    rng = np.random.default_rng(1)
    img = random_image(encoding, rng)
    fields = array_to_image_fields(img, encoding)
    assert isinstance(fields["data"], bytes)
    assert fields["step"] == img.shape[1] * ENCODINGS[encoding].channels * img.itemsize
    back = image_to_array(Msg(**fields))
    assert back.dtype == img.dtype and back.shape == img.shape
    np.testing.assert_array_equal(back, img)


def test_reading_is_a_zero_copy_view_of_the_message_data() -> None:
    img = random_image("bgr8", np.random.default_rng(2))
    fields = array_to_image_fields(img, "bgr8")
    fields["data"] = np.frombuffer(fields["data"], np.uint8)
    back = image_to_array(Msg(**fields))
    assert np.shares_memory(back, fields["data"])


@pytest.mark.parametrize("encoding", ["mono8", "bgr8", "rgba8", "mono16"])
def test_step_padding_is_skipped(encoding: str) -> None:
    rng = np.random.default_rng(3)
    img = random_image(encoding, rng, h=5, w=6)
    row = img.reshape(5, -1).view(np.uint8).reshape(5, -1)
    pad = 10  # even, so 16-bit rows stay aligned; pad bytes are garbage
    padded = np.concatenate([row, rng.integers(0, 255, (5, pad), dtype=np.uint8)], axis=1)
    msg = Msg(5, 6, encoding, 0, row.shape[1] + pad, padded.tobytes())
    np.testing.assert_array_equal(image_to_array(msg), img)


@pytest.mark.parametrize("big", [False, True])
def test_mono16_byte_order_is_honoured(big: bool) -> None:
    img = np.array([[1, 256, 4095], [65535, 2, 513]], dtype=np.uint16)
    data = img.astype(">u2" if big else "<u2").tobytes()
    back = image_to_array(Msg(2, 3, "mono16", int(big), 6, data))
    assert back.dtype == np.uint16 and back.dtype.isnative
    np.testing.assert_array_equal(back, img)


def test_big_endian_input_array_is_written_little_endian() -> None:
    img = np.array([[1, 258]], dtype=">u2")
    fields = array_to_image_fields(img, "mono16")
    assert fields["is_bigendian"] == 0 and fields["data"] == b"\x01\x00\x02\x01"


def test_list_and_bytearray_data_are_accepted() -> None:
    back = image_to_array(Msg(1, 3, "mono8", 0, 3, [1, 2, 3]))
    np.testing.assert_array_equal(back, [[1, 2, 3]])
    back = image_to_array(Msg(1, 3, "mono8", 0, 3, bytearray(b"\x04\x05\x06")))
    np.testing.assert_array_equal(back, [[4, 5, 6]])


@pytest.mark.parametrize(("msg", "match"), [
    (Msg(2, 2, "yuv422", 0, 4, bytes(8)), r"unsupported image encoding 'yuv422'.*mono8"),
    (Msg(2, 2, "mono8", 0, 2, bytes(3)), r"holds 3 bytes but height\*step = 2\*2 = 4"),
    (Msg(2, 2, "bgr8", 0, 5, bytes(10)), r"step 5 is shorter than a row .* \(6 bytes\)"),
    (Msg(0, 2, "mono8", 0, 2, b""), r"zero size \(2x0\)"),
    (Msg(2, 2, "mono16", 0, 3, bytes(6)), r"step 3 is shorter"),
])
def test_bad_messages_raise_clear_errors(msg: Msg, match: str) -> None:
    with pytest.raises(ImageFormatError, match=match):
        image_to_array(msg)


@pytest.mark.parametrize(("array", "encoding", "match"), [
    (np.zeros((2, 2), np.uint8), "bgr8", r"shape \(2, 2\) does not fit encoding 'bgr8'"),
    (np.zeros((2, 2), np.float32), "mono8", r"dtype float32 does not fit"),
    (np.zeros((2, 2), np.uint8), "mono16", r"dtype uint8 does not fit encoding 'mono16'"),
    (np.zeros((0, 2), np.uint8), "mono8", r"zero size"),
    (np.zeros((2, 2), np.uint8), "nv12", r"unsupported image encoding 'nv12'"),
])
def test_bad_arrays_raise_clear_errors(array: np.ndarray, encoding: str, match: str) -> None:
    with pytest.raises(ImageFormatError, match=match):
        array_to_image_fields(array, encoding)


@pytest.mark.parametrize(("encoding", "shape", "dtype"), [
    ("mono8", (9, 8), np.uint8), ("bgr8", (9, 8, 3), np.uint8), ("rgb8", (9, 8, 3), np.uint8),
    ("bgra8", (9, 8, 4), np.uint8), ("mono16", (9, 8), np.uint16),
])
def test_png_compressed_round_trip_is_exact(encoding: str, shape: tuple[int, ...],
                                            dtype: type) -> None:
    rng = np.random.default_rng(4)
    img = rng.integers(0, np.iinfo(dtype).max, shape, dtype=dtype, endpoint=True)
    fields = array_to_compressed_fields(img, encoding, fmt="png")
    back = compressed_to_array(CMsg(**fields))
    assert compressed_encoding(back, fields["format"]) == encoding
    np.testing.assert_array_equal(back, img)


def test_jpeg_compressed_round_trip_is_close() -> None:
    img = np.tile(np.linspace(0, 255, 64).astype(np.uint8), (48, 1))
    back = compressed_to_array(CMsg(**array_to_compressed_fields(img, "mono8", fmt="jpeg")))
    assert back.shape == img.shape
    assert np.abs(back.astype(int) - img).max() <= 4


def test_undecodable_compressed_data_raise() -> None:
    with pytest.raises(ImageFormatError, match=r"cannot decode compressed image \(format 'jpeg'"):
        compressed_to_array(CMsg("jpeg", b"not a jpeg at all"))
    with pytest.raises(ImageFormatError, match="holds no data"):
        compressed_to_array(CMsg("png", b""))


def test_to_gray8_respects_channel_order() -> None:
    red = np.zeros((2, 2, 3), np.uint8)
    red[..., 2] = 255  # red in BGR order
    assert to_gray8(red, "bgr8")[0, 0] == 76  # 0.299 * 255
    assert to_gray8(red, "rgb8")[0, 0] == 29  # the same bytes read as blue: 0.114 * 255
    rgba = np.zeros((2, 2, 4), np.uint8)
    rgba[..., 0] = 255
    assert to_gray8(rgba, "rgba8")[0, 0] == 76
    mono = np.arange(6, dtype=np.uint8).reshape(2, 3)
    np.testing.assert_array_equal(to_gray8(mono, "mono8"), mono)


@pytest.mark.parametrize(("peak", "shift"), [(65535, 8), (4095, 4), (1023, 2), (200, 0)])
def test_to_gray8_scales_mono16_by_a_power_of_two_of_its_range(peak: int, shift: int) -> None:
    img = np.array([[0, peak // 2, peak]], dtype=np.uint16)
    gray = to_gray8(img, "mono16")
    assert gray.dtype == np.uint8
    np.testing.assert_array_equal(gray, img >> shift)
    np.testing.assert_array_equal(to_gray8(img, "mono16", shift=8), img >> 8)


def test_to_gray8_demosaics_bayer() -> None:
    # A uniform gray scene seen through an RGGB mosaic stays uniform gray.
    bayer = np.full((8, 8), 100, np.uint8)
    gray = to_gray8(bayer, "bayer_rggb8")
    assert gray.shape == (8, 8)
    assert np.abs(gray.astype(int) - 100).max() <= 1
    ref = cv2.cvtColor(bayer, cv2.COLOR_BayerBG2GRAY)
    np.testing.assert_array_equal(gray, ref)
