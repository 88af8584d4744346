"""ROS messages <-> calib_ros types: images, CameraInfo, stereo extrinsics, stamps.

The pixel work is in :mod:`calib_ros.io.images` (no cv_bridge here); this module
only builds and reads rclpy message objects. ``Image.data`` is filled with
``bytes`` (``arr.tobytes()``): assigning a numpy array or a memoryview makes rclpy
copy element by element (15 to 185 ms per frame, docs/ROS_FACTS.md).

Frames: a ``geometry_msgs/TransformStamped`` with ``header.frame_id = parent`` and
``child_frame_id = child`` holds the pose of the child in the parent, i.e. it maps
child coordinates to parent coordinates (x_parent = R_pc x_child + t_pc, tf2's
convention). The stereo extrinsics of calib_ros are x_right = R x_left + T, so
with parent = left and child = right the transform is R_pc = R^T, t_pc = -R^T T.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import TransformStamped
from numpy.typing import NDArray
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from calib_ros.core.errors import ImageFormatError, InputError
from calib_ros.core.results import CameraInfoData
from calib_ros.core.rotation import matrix_to_quaternion, quaternion_to_matrix
from calib_ros.io.camera_yaml import check_baseline, check_camera_info
from calib_ros.io.images import (
    array_to_compressed_fields,
    array_to_image_fields,
    compressed_to_array,
    image_to_array,
    stamp_to_ns,
)

FloatArray = NDArray[np.float64]

_NS_PER_S = 1_000_000_000


def ns_to_time(stamp_ns: int) -> Time:
    """Nanoseconds since the epoch to ``builtin_interfaces/Time``.

    Raises:
        InputError: a negative stamp (Time holds non-negative seconds here).
    """
    stamp_ns = int(stamp_ns)
    if stamp_ns < 0:
        raise InputError(f"stamp {stamp_ns} ns is negative; stamps are ns since the epoch")
    return Time(sec=stamp_ns // _NS_PER_S, nanosec=stamp_ns % _NS_PER_S)


def time_to_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time`` (or anything with ``sec``, ``nanosec``) to ns.

    Raises:
        ImageFormatError: ``nanosec`` outside 0..999999999 (:func:`stamp_to_ns`).
    """
    return stamp_to_ns(stamp.sec, stamp.nanosec)


def image_msg_to_array(msg: Image) -> NDArray[Any]:
    """Pixels of a ``sensor_msgs/Image``: (H, W) or (H, W, C), a zero-copy view.

    Raises:
        ImageFormatError: see :func:`calib_ros.io.images.image_to_array`.
    """
    return image_to_array(msg)


def compressed_msg_to_array(msg: CompressedImage) -> NDArray[Any]:
    """Decoded pixels of a ``sensor_msgs/CompressedImage`` (cv2 order, see io.images)."""
    return compressed_to_array(msg)


def array_to_image_msg(array: NDArray[Any], encoding: str, *, stamp_ns: int = 0,
                       frame_id: str = "") -> Image:
    """A ``sensor_msgs/Image`` holding ``array``.

    Args:
        array: (H, W) or (H, W, C) of the encoding's dtype.
        encoding: ROS encoding name (``mono8``, ``bgr8``, ...).
        stamp_ns: header stamp, ns since the epoch.
        frame_id: header frame id (the camera's optical frame).

    Raises:
        ImageFormatError: the array does not fit the encoding.
    """
    msg = Image(**array_to_image_fields(array, encoding))
    msg.header.stamp = ns_to_time(stamp_ns)
    msg.header.frame_id = frame_id
    return msg


def array_to_compressed_msg(array: NDArray[Any], encoding: str, *, fmt: str = "png",
                            stamp_ns: int = 0, frame_id: str = "") -> CompressedImage:
    """A ``sensor_msgs/CompressedImage`` holding ``array`` encoded as PNG or JPEG."""
    msg = CompressedImage(**array_to_compressed_fields(array, encoding, fmt=fmt))
    msg.header.stamp = ns_to_time(stamp_ns)
    msg.header.frame_id = frame_id
    return msg


def camera_info_to_msg(info: CameraInfoData, *, frame_id: str, stamp_ns: int = 0) -> CameraInfo:
    """``CameraInfoData`` to ``sensor_msgs/CameraInfo`` (REP 104 fields, row-major).

    Args:
        info: the calibrated camera.
        frame_id: the camera's optical frame (header.frame_id).
        stamp_ns: header stamp, ns since the epoch.
    """
    msg = CameraInfo()
    msg.header.stamp = ns_to_time(stamp_ns)
    msg.header.frame_id = frame_id
    msg.width = int(info.width)
    msg.height = int(info.height)
    msg.distortion_model = str(info.distortion_model)
    msg.d = [float(v) for v in np.asarray(info.D, float).ravel()]
    msg.k = np.asarray(info.K, float).reshape(9)
    msg.r = np.asarray(info.R, float).reshape(9)
    msg.p = np.asarray(info.P, float).reshape(12)
    return msg


def camera_info_from_msg(msg: CameraInfo, *, camera_name: str = "camera") -> CameraInfoData:
    """``sensor_msgs/CameraInfo`` to ``CameraInfoData``, refusing unusable content.

    Raises:
        InputError: NaN or Inf anywhere in D, K, R, P; a zero image size; a K with
            a non-positive focal length; an unknown distortion model.
    """
    D = np.asarray(msg.d, float).ravel()
    K = np.asarray(msg.k, float).reshape(3, 3)
    R = np.asarray(msg.r, float).reshape(3, 3)
    P = np.asarray(msg.p, float).reshape(3, 4)
    for name, value in (("D", D), ("K", K), ("R", R), ("P", P)):
        if not np.isfinite(value).all():
            raise InputError(f"CameraInfo.{name.lower()} holds NaN or Inf "
                             f"({value.ravel().tolist()}); send a finite calibration")
    if int(msg.width) <= 0 or int(msg.height) <= 0:
        raise InputError(f"CameraInfo image size {msg.width}x{msg.height} is empty; "
                         "set width and height")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"CameraInfo.k has focal lengths fx={K[0, 0]}, fy={K[1, 1]}; "
                         "they must be positive (an uncalibrated camera sends zeros)")
    model = str(msg.distortion_model) or "plumb_bob"
    if model not in ("plumb_bob", "rational_polynomial", "equidistant"):
        raise InputError(f"CameraInfo distortion model {model!r} is not supported; "
                         "use plumb_bob, rational_polynomial or equidistant")
    if model == "equidistant" and len(D) != 4:
        raise InputError(f"CameraInfo distortion model equidistant needs exactly 4 "
                         f"coefficients (k1..k4), got {len(D)}")
    return check_camera_info(  # the rules of files and CameraModel
        CameraInfoData(
            width=int(msg.width),
            height=int(msg.height),
            distortion_model=model,
            D=D,
            K=K,
            R=R,
            P=P,
            camera_name=camera_name,
        ),
        source="CameraInfo",
    )


def extrinsics_to_transform(
    R: FloatArray, T: FloatArray, *, parent_frame: str, child_frame: str, stamp_ns: int = 0
) -> TransformStamped:
    """Stereo extrinsics x_right = R x_left + T as the pose of right in left.

    Args:
        R: (3, 3) rotation right-from-left.
        T: (3,) translation right-from-left, metres.
        parent_frame: the left camera's optical frame.
        child_frame: the right camera's optical frame.
        stamp_ns: header stamp, ns since the epoch.

    Returns:
        TransformStamped with rotation R^T and translation -R^T T (module docstring).
    """
    R = np.asarray(R, float).reshape(3, 3)
    T = np.asarray(T, float).reshape(3)
    if not (np.isfinite(R).all() and np.isfinite(T).all()):
        raise InputError("stereo extrinsics hold NaN or Inf; recalibrate")
    R_lr = R.T
    t_lr = -R.T @ T
    q = matrix_to_quaternion(R_lr)
    msg = TransformStamped()
    msg.header.stamp = ns_to_time(stamp_ns)
    msg.header.frame_id = parent_frame
    msg.child_frame_id = child_frame
    msg.transform.translation.x, msg.transform.translation.y, msg.transform.translation.z = (
        float(v) for v in t_lr
    )
    (
        msg.transform.rotation.x,
        msg.transform.rotation.y,
        msg.transform.rotation.z,
        msg.transform.rotation.w,
    ) = (float(v) for v in q)
    return msg


def transform_to_extrinsics(msg: TransformStamped) -> tuple[FloatArray, FloatArray]:
    """Inverse of :func:`extrinsics_to_transform`: (R, T) with x_child = R x_parent + T."""
    r = msg.transform.rotation
    t = msg.transform.translation
    q = np.array([r.x, r.y, r.z, r.w], float)
    if not np.isfinite(q).all() or np.linalg.norm(q) < 1e-9:
        raise InputError(f"transform rotation {q.tolist()} is not a unit quaternion")
    R_pc = quaternion_to_matrix(q / np.linalg.norm(q))
    t_pc = np.array([t.x, t.y, t.z], float)
    R = R_pc.T
    T = -R @ t_pc
    check_baseline(T, source="stereo extrinsics transform")  # the rule of stereo.yaml
    return R, T


__all__ = [
    "ImageFormatError",
    "array_to_compressed_msg",
    "array_to_image_msg",
    "camera_info_from_msg",
    "camera_info_to_msg",
    "compressed_msg_to_array",
    "extrinsics_to_transform",
    "image_msg_to_array",
    "ns_to_time",
    "time_to_ns",
    "transform_to_extrinsics",
]
