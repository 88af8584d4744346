"""The one image intake of the nodes: Image / CompressedImage in, stereo pairs out.

Both the calibrator and the tracker node subscribe through :class:`StereoIngest`: it
counts what arrives, refuses empty, unsupported or malformed messages (counted and logged
once per kind in a :class:`~calib_ros.ros.calibrator_status.BadMessageLog`), pairs left
and right by stamp (:class:`~calib_ros.io.pairing.StereoSynchronizer`), optionally checks
that both cameras stream one resolution (:class:`SizeGuard`), and hands each pair to the
node's worker. Compressed images are decoded later, on the worker (:meth:`decoded`), so
the executor's callbacks stay microseconds long. Grey conversion is the worker's, through
:func:`calib_ros.io.images.to_gray8`, the same rule as the offline paths.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from numpy.typing import NDArray
from sensor_msgs.msg import CompressedImage, Image

from calib_ros.core.errors import ImageFormatError
from calib_ros.io.images import ENCODINGS, compressed_encoding, image_to_array
from calib_ros.io.pairing import Pair, StereoSynchronizer
from calib_ros.ros.calibrator_status import BadMessageLog
from calib_ros.ros.convert import compressed_msg_to_array, time_to_ns

SIDES = ("left", "right")

#: Pairs of one new image size that replace the size fixed by the first pair, while the
#: node may still change resolution (:class:`SizeGuard`).
SIZE_CONFIRM_PAIRS = 3


@dataclass(slots=True, eq=False)
class Frame:
    """One received image, validated but not yet converted to grey.

    Attributes:
        stamp_ns: header stamp, ns.
        array: (H, W[, C]) pixel view of a raw Image; None for a CompressedImage.
        encoding: the Image encoding ("" for compressed).
        compressed: the CompressedImage message, decoded on the worker.
        frame_id: header frame id.
    """

    stamp_ns: int
    array: NDArray[Any] | None
    encoding: str
    compressed: CompressedImage | None = None
    frame_id: str = ""


class SizeGuard:
    """One resolution per run: the first good pair fixes it.

    A different size is refused (``size_change``), except while ``may_replace()`` holds
    (e.g. nothing was collected yet): then a new size that persists for
    :data:`SIZE_CONFIRM_PAIRS` pairs replaces the old one, so one stray pair from anyone on
    the domain cannot fix the size of a run. Left and right of different sizes are refused
    (``mismatched_sizes``, or ``size_change`` when one side keeps the known size).
    """

    def __init__(self, bad: BadMessageLog, *, may_replace: Callable[[], bool]) -> None:
        """Start with no size fixed.

        Args:
            bad: where refusals are counted.
            may_replace: whether a persistent new size may replace the fixed one now.
        """
        self._bad = bad
        self._may_replace = may_replace
        self._lock = threading.Lock()
        self._size: tuple[int, int] | None = None
        self._other_sizes: dict[tuple[int, int], int] = {}

    def reset(self) -> None:
        """Forget the fixed size (a ``reset`` of the node)."""
        with self._lock:
            self._size = None
            self._other_sizes.clear()

    def _check_size(self, size: tuple[int, int]) -> bool:
        with self._lock:
            if self._size is None:
                self._size = size
                return True
            known = self._size
            if known != size and self._may_replace():
                seen = self._other_sizes
                seen[size] = seen.get(size, 0) + 1
                if len(seen) > 8:
                    seen.clear()
                if seen.get(size, 0) >= SIZE_CONFIRM_PAIRS:
                    self._size = size
                    seen.clear()
                    return True
        if known != size:
            self._bad.report("size_change", f"images are {size[0]}x{size[1]} but the stream "
                             f"started at {known[0]}x{known[1]}; call reset after changing the "
                             "camera resolution")
            return False
        return True

    def check_pair(self, left_size: tuple[int, int], right_size: tuple[int, int]) -> bool:
        """Whether a pair of (width, height) sizes is accepted (refusals are counted).

        Args:
            left_size: left image (width, height).
            right_size: right image (width, height).

        Returns:
            True when both sizes equal the run's size (or fix it).
        """
        if left_size != right_size:
            known = self._size
            if known is not None and (left_size == known) != (right_size == known):
                side, size = ("right", right_size) if left_size == known else ("left", left_size)
                self._bad.report("size_change", f"{side} image is {size[0]}x{size[1]} but the "
                                 f"stream started at {known[0]}x{known[1]}; call reset after "
                                 "changing the camera resolution")
            else:
                self._bad.report("mismatched_sizes",
                                 f"left image is {left_size[0]}x{left_size[1]} but right is "
                                 f"{right_size[0]}x{right_size[1]}; both cameras must stream "
                                 "the same resolution")
            return False
        return self._check_size(left_size)


class StereoIngest:
    """Validate, count and pair the images of two topics; submit each pair to a worker.

    Attributes:
        images_received: messages received on either topic (bad ones included).
        pairs: stereo pairs submitted to the worker.
    """

    def __init__(self, *, bad: BadMessageLog, slop_ns: int, max_pending: int,
                 submit: Callable[[Pair[Frame]], None],
                 size_guard: SizeGuard | None = None) -> None:
        """Set up the pairing.

        Args:
            bad: where bad messages are counted and logged.
            slop_ns: largest left/right stamp difference of a pair, ns.
            max_pending: unpaired images kept per side.
            submit: called with each pair (from the executor thread).
            size_guard: resolution checks of raw pairs (None: none here).
        """
        self._bad = bad
        self._slop_ns = slop_ns
        self._max_pending = max_pending
        self._submit = submit
        self._size_guard = size_guard
        self._sync: StereoSynchronizer[Frame] = StereoSynchronizer(
            slop_ns=slop_ns, max_pending=max_pending)
        self.images_received = 0
        self.pairs = 0

    @property
    def synchronizer(self) -> StereoSynchronizer[Frame]:
        """The pairing in use (its counts of unmatched images feed the status)."""
        return self._sync

    def reset(self) -> None:
        """Drop unpaired images and the fixed resolution."""
        self._sync = StereoSynchronizer(slop_ns=self._slop_ns, max_pending=self._max_pending)
        if self._size_guard is not None:
            self._size_guard.reset()

    def on_image(self, side: int, msg: Image) -> None:
        """A raw Image of camera ``side`` (0 left, 1 right)."""
        self.images_received += 1
        if len(msg.data) == 0 or msg.width == 0 or msg.height == 0:
            self._bad.report("empty", f"{SIDES[side]} image {msg.width}x{msg.height} has "
                             f"{len(msg.data)} bytes of data")
            return
        if msg.encoding not in ENCODINGS:
            self._bad.report("encoding", f"{SIDES[side]} image encoding {msg.encoding!r} is "
                             f"not supported (use one of {', '.join(ENCODINGS)})")
            return
        try:
            array = image_to_array(msg)  # a zero-copy view: microseconds
        except ImageFormatError as err:
            self._bad.report("malformed", f"{SIDES[side]} image: {err}")
            return
        self._add(side, Frame(time_to_ns(msg.header.stamp), array, str(msg.encoding),
                              frame_id=str(msg.header.frame_id)))

    def on_compressed(self, side: int, msg: CompressedImage) -> None:
        """A CompressedImage of camera ``side`` (decoded later, on the worker)."""
        self.images_received += 1
        if len(msg.data) == 0:
            self._bad.report("empty", f"{SIDES[side]} compressed image holds no data")
            return
        self._add(side, Frame(time_to_ns(msg.header.stamp), None, "", msg,
                              frame_id=str(msg.header.frame_id)))

    def _add(self, side: int, frame: Frame) -> None:
        add = self._sync.add_left if side == 0 else self._sync.add_right
        for pair in add(frame.stamp_ns, frame):
            left, right = pair.left.array, pair.right.array
            if (self._size_guard is not None and left is not None and right is not None
                    and not self._size_guard.check_pair((left.shape[1], left.shape[0]),
                                                        (right.shape[1], right.shape[0]))):
                continue
            self.pairs += 1
            self._submit(pair)

    def decoded(self, side: int, frame: Frame) -> tuple[NDArray[Any], str] | None:
        """The frame's pixels and encoding (a compressed one decoded now).

        Args:
            side: 0 left, 1 right (for the message of a failure).
            frame: the frame.

        Returns:
            (pixels, encoding), or None when it cannot be decoded (counted as ``decode``).
        """
        if frame.compressed is None:
            return (frame.array, frame.encoding) if frame.array is not None else None
        try:
            array = compressed_msg_to_array(frame.compressed)
        except ImageFormatError as err:
            self._bad.report("decode", f"{SIDES[side]} compressed image: {err}")
            return None
        return array, compressed_encoding(array, frame.compressed.format)


__all__ = ["SIDES", "SIZE_CONFIRM_PAIRS", "Frame", "SizeGuard", "StereoIngest"]
