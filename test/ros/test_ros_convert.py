"""Round trips between rclpy messages and calib_ros types (calib_ros.ros.convert)."""

from __future__ import annotations

import numpy as np
import pytest

from calib_ros.core.errors import ImageFormatError, InputError
from calib_ros.core.results import CameraInfoData
from calib_ros.core.rotation import rotvec_to_matrix
from calib_ros.ros.convert import (
    array_to_compressed_msg,
    array_to_image_msg,
    camera_info_from_msg,
    camera_info_to_msg,
    compressed_msg_to_array,
    extrinsics_to_transform,
    image_msg_to_array,
    ns_to_time,
    time_to_ns,
    transform_to_extrinsics,
)


def _info() -> CameraInfoData:
    K = np.array([[600.0, 0.0, 320.5], [0.0, 601.0, 240.25], [0.0, 0.0, 1.0]])
    P = np.hstack([K, np.array([[-600.0 * 0.12], [0.0], [0.0]])])
    return CameraInfoData(
        width=640,
        height=480,
        distortion_model="plumb_bob",
        D=np.array([-0.2, 0.05, 1e-3, -2e-4, 0.01]),
        K=K,
        R=rotvec_to_matrix(np.array([0.01, -0.02, 0.003])),
        P=P,
        camera_name="right",
    )


def test_stamp_round_trip_keeps_nanoseconds() -> None:
    for ns in (0, 1, 999_999_999, 1_700_000_000_123_456_789):
        t = ns_to_time(ns)
        assert 0 <= t.nanosec < 1_000_000_000
        assert time_to_ns(t) == ns
    with pytest.raises(InputError, match="negative"):
        ns_to_time(-5)


@pytest.mark.parametrize(
    ("encoding", "shape", "dtype"),
    [
        ("mono8", (48, 64), np.uint8),
        ("bgr8", (48, 64, 3), np.uint8),
        ("mono16", (48, 64), np.uint16),
    ],
)
def test_image_round_trip_is_exact(encoding: str, shape: tuple[int, ...], dtype: type) -> None:
    rng = np.random.default_rng(3)
    arr = rng.integers(0, np.iinfo(dtype).max, size=shape, dtype=dtype)
    msg = array_to_image_msg(arr, encoding, stamp_ns=1_234_567_890_123, frame_id="cam")
    assert isinstance(msg.data, (bytes, bytearray)) or len(msg.data) == arr.nbytes
    assert msg.header.frame_id == "cam" and time_to_ns(msg.header.stamp) == 1_234_567_890_123
    back = image_msg_to_array(msg)
    assert back.dtype == dtype and back.shape == shape
    np.testing.assert_array_equal(back, arr)


def test_compressed_png_round_trip_is_lossless() -> None:
    arr = np.random.default_rng(4).integers(0, 255, size=(30, 40), dtype=np.uint8)
    msg = array_to_compressed_msg(arr, "mono8", fmt="png", stamp_ns=7)
    np.testing.assert_array_equal(compressed_msg_to_array(msg), arr)


def test_image_with_bad_encoding_raises() -> None:
    msg = array_to_image_msg(np.zeros((4, 4), np.uint8), "mono8")
    msg.encoding = "yuv422_weird"
    with pytest.raises(ImageFormatError, match="unsupported image encoding"):
        image_msg_to_array(msg)


def test_camera_info_round_trip() -> None:
    info = _info()
    msg = camera_info_to_msg(info, frame_id="right_optical", stamp_ns=42)
    assert msg.header.frame_id == "right_optical"
    assert msg.p[3] == pytest.approx(-72.0)
    back = camera_info_from_msg(msg, camera_name="right")
    assert (back.width, back.height, back.distortion_model) == (640, 480, "plumb_bob")
    for name in ("D", "K", "R", "P"):
        np.testing.assert_array_equal(getattr(back, name), getattr(info, name))


@pytest.mark.parametrize("field", ["k", "d", "p", "r"])
def test_camera_info_with_nan_is_refused(field: str) -> None:
    msg = camera_info_to_msg(_info(), frame_id="f")
    values = list(getattr(msg, field))
    values[0] = float("nan") if field != "r" else float("inf")
    setattr(msg, field, values)
    with pytest.raises(InputError, match=f"CameraInfo.{field} holds NaN or Inf"):
        camera_info_from_msg(msg)


def test_uncalibrated_camera_info_is_refused() -> None:
    msg = camera_info_to_msg(_info(), frame_id="f")
    msg.k = np.zeros(9)
    with pytest.raises(InputError, match="focal lengths"):
        camera_info_from_msg(msg)


def test_extrinsics_transform_is_pose_of_right_in_left() -> None:
    R = rotvec_to_matrix(np.array([0.02, -0.05, 0.01]))
    T = np.array([-0.12, 0.003, -0.001])  # right camera 12 cm along +x of the left
    msg = extrinsics_to_transform(
        R, T, parent_frame="left_opt", child_frame="right_opt", stamp_ns=5
    )
    assert (msg.header.frame_id, msg.child_frame_id) == ("left_opt", "right_opt")
    # The right camera's origin in left coordinates: x_left = -R^T T.
    t = msg.transform.translation
    np.testing.assert_allclose([t.x, t.y, t.z], -R.T @ T, atol=1e-12)
    assert t.x == pytest.approx(0.12, abs=2e-3)
    R2, T2 = transform_to_extrinsics(msg)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(T2, T, atol=1e-12)
