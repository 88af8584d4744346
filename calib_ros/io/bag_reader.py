"""Read rosbag2 folders, bare .mcap files and sqlite3 (.db3) bags.

Reading uses rosbags' ``AnyReader``; (de)serialization the Jazzy typestore
:func:`jazzy_typestore`, so :func:`decode_image` also works in worker processes that only
receive raw CDR bytes (:func:`iter_raw`). Building that store of every Jazzy message costs
about 40 ms (``python -X importtime``), so it is built on first use: images decode with a
store of the four types they need (:data:`IMAGE_MSG_DEFINITIONS`, checked against Jazzy's
hashes by the tests), and a bag is opened with the message definitions it carries (the full
store only for bags without them). Every failure of the bag libraries, including those on
corrupt data, becomes one :class:`~calib_ros.core.errors.BagError` naming the file and the
remedy; the checks on hostile files are in :mod:`calib_ros.io.bag_integrity`.
Re-exported by :mod:`calib_ros.io.bags`.
"""

from __future__ import annotations

import itertools
from collections.abc import Collection, Iterator, Mapping
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from calib_ros.core.errors import BagError, CalibError, ImageFormatError
from calib_ros.io.bag_integrity import (
    _check_chunk_index,
    _mismatch,
    find_corrupt_chunk,
    verify_mcap_crcs,
)
from calib_ros.io.images import (
    cdr_image_size,
    check_pixels,
    compressed_encoding,
    compressed_to_array,
    image_to_array,
    stamp_to_ns,
    to_gray8,
)
from calib_ros.io.pairing import PairingStats, StereoSynchronizer, default_slop_ns
from calib_ros.io.paths import check_regular_file
from calib_ros.io.yaml_util import load_yaml_file

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
IMAGE_TYPES = (IMAGE_TYPE, COMPRESSED_TYPE)

#: The ROS 2 Jazzy definitions of the image messages and the types they use.
IMAGE_MSG_DEFINITIONS: dict[str, str] = {
    "builtin_interfaces/msg/Time": "int32 sec\nuint32 nanosec\n",
    "std_msgs/msg/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    IMAGE_TYPE: ("std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
                 "uint8 is_bigendian\nuint32 step\nuint8[] data\n"),
    COMPRESSED_TYPE: "std_msgs/Header header\nstring format\nuint8[] data\n",
}


def _image_typestore() -> Typestore:
    store = get_typestore(Stores.EMPTY)
    for name, text in IMAGE_MSG_DEFINITIONS.items():
        store.register(get_types_from_msg(text, name))
    return store


_IMAGE_STORE = _image_typestore()
@cache
def jazzy_typestore() -> Typestore:
    """Every ROS 2 Jazzy message type (built on the first call, ~40 ms)."""
    return get_typestore(Stores.ROS2_JAZZY)


# ----------------------------------------------------------------------------- records


@dataclass(frozen=True, slots=True)
class TopicInfo:
    """One topic of a bag: message type and number of messages."""

    msgtype: str
    count: int


@dataclass(frozen=True, slots=True)
class BagInfo:
    """What a bag holds.

    Attributes:
        path: the path given to :func:`open_bag`.
        storage: "mcap" or "sqlite3".
        topics: topic name -> (msgtype, count).
        start_ns, end_ns: log time of the first and last message (0 when empty), ns.
    """

    path: Path
    storage: str
    topics: dict[str, TopicInfo]
    start_ns: int
    end_ns: int

    @property
    def duration_ns(self) -> int:
        """``end_ns - start_ns``."""
        return self.end_ns - self.start_ns

    @property
    def image_topics(self) -> list[str]:
        """Topics of type sensor_msgs/msg/Image or CompressedImage, sorted."""
        return sorted(t for t, info in self.topics.items() if info.msgtype in IMAGE_TYPES)


@dataclass(frozen=True, slots=True)
class RawMessage:
    """One message as stored: CDR bytes, not decoded.

    Attributes:
        topic: topic name.
        msgtype: e.g. "sensor_msgs/msg/Image".
        log_time_ns: the bag's log (receive) time, ns since epoch.
        data: serialized message (CDR, with the 4-byte encapsulation header).
    """

    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes


@dataclass(frozen=True, slots=True, eq=False)
class DecodedImage:
    """An image message turned into an array.

    Attributes:
        stamp_ns: header stamp, ns since epoch.
        frame_id: header frame id.
        encoding: encoding of ``array`` (for CompressedImage: of the decoded array).
        array: (H, W) or (H, W, C), uint8 or uint16 (see ``calib_ros.io.images``);
            may be a read-only view of the message bytes.
    """

    stamp_ns: int
    frame_id: str
    encoding: str
    array: NDArray[Any]

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height), px."""
        return (int(self.array.shape[1]), int(self.array.shape[0]))

    def grey(self) -> NDArray[np.uint8]:
        """The image as (H, W) uint8 grey.

        By the one rule of every image path (:func:`calib_ros.io.images.to_gray8`).
        """
        return to_gray8(self.array, self.encoding)


@dataclass(frozen=True, slots=True, eq=False)
class StereoFrame:
    """A left and a right image paired by header stamp.

    Attributes:
        left, right: the two images.
    """

    left: DecodedImage
    right: DecodedImage

    @property
    def stamp_ns(self) -> int:
        """The left image's header stamp, ns."""
        return self.left.stamp_ns


@dataclass(frozen=True, slots=True, eq=False)
class ImageRecord:
    """One image to write.

    Attributes:
        topic: topic name, e.g. "/stereo/left/image_raw".
        stamp_ns: header stamp and log time, ns since epoch (>= 0).
        frame_id: header frame id.
        image: (H, W) or (H, W, C) array matching ``encoding``.
        encoding: one of ``calib_ros.io.images.ENCODINGS``.
        compressed: None for sensor_msgs/msg/Image; "png" or "jpeg" to write a
            sensor_msgs/msg/CompressedImage on ``topic`` instead.
    """

    topic: str
    stamp_ns: int
    frame_id: str
    image: NDArray[Any]
    encoding: str
    compressed: str | None = None


# ----------------------------------------------------------------------------- opening


def _resolve(path: Path | str) -> Path:
    """The path AnyReader should open: a rosbag2 folder or a bare .mcap file."""
    p = Path(path)
    if not p.exists():
        raise BagError(f"bag {p} does not exist; check the path")
    if p.is_dir():
        meta = p / "metadata.yaml"
        if meta.exists():
            check_regular_file(meta, what="bag metadata", error=BagError)
            mcaps = sorted(p.glob("*.mcap"))
            if len(mcaps) == 1:
                # The MCAP's own index (counts, time range) is read, never metadata.yaml's
                # copy of it: a wrong duration or count there silently dropped frames.
                return _resolve(mcaps[0])
            load_yaml_file(meta, error=BagError)  # checked with the one safe YAML loader
            return p
        mcaps = sorted(p.glob("*.mcap"))
        if len(mcaps) == 1:
            return mcaps[0]
        if len(mcaps) > 1:
            raise BagError(f"folder {p} holds {len(mcaps)} .mcap files and no metadata.yaml; "
                           "pass one .mcap file")
        raise BagError(f"folder {p} holds no bag (no metadata.yaml, .mcap or .db3 with "
                       "metadata); pass a rosbag2 folder or an .mcap file")
    if p.suffix == ".mcap":
        _check_readable(p)
        if p.stat().st_size == 0:
            raise BagError(f"bag {p} is an empty (zero-byte) file; re-record or re-copy it")
        return p
    if p.name == "metadata.yaml" or p.suffix == ".db3":
        if (p.parent / "metadata.yaml").is_file():
            return p.parent
        raise BagError(f"{p} has no metadata.yaml beside it; pass the rosbag2 folder")
    raise BagError(f"{p} is not a bag (expected a rosbag2 folder, an .mcap or a .db3 file)")


def _corrupt(path: Path, err: BaseException) -> BagError:
    if "checksum mismatch" in str(err).lower() or "chunk size mismatch" in str(err).lower() or \
            "decompress" in str(err).lower() or "zstd" in str(err).lower():
        for file in _storage_files(path):
            offset = find_corrupt_chunk(file) if file.suffix == ".mcap" else None
            if offset is not None:
                return _mismatch(path, f"chunk at offset {offset} of {file.name}")
    text = str(err).strip()
    detail = text.splitlines()[0].rstrip(".") if text else type(err).__name__
    return BagError(f"cannot read bag {path}: {detail}; the file is truncated or corrupt "
                    "(re-record or re-copy it)")


class _Reader:
    """AnyReader opened on a resolved path, with errors turned into BagError."""

    def __init__(self, path: Path | str, *, verify_crcs: bool = True,
                 reuse_index_check: bool = False) -> None:
        self.given = Path(path)
        self.resolved = _resolve(path)
        starts: list[int] = []
        for file in _storage_files(self.resolved):
            if file.suffix == ".mcap":
                starts += _check_chunk_index(file, reuse=reuse_index_check)
                if verify_crcs:
                    verify_mcap_crcs(file)
        self.chunk_starts_ns = tuple(sorted(starts))
        self.reader = self._any_reader(None)

    def _any_reader(self, default: Typestore | None) -> AnyReader:
        try:
            return AnyReader([self.resolved], default_typestore=default)
        except Exception as err:
            raise _corrupt(self.given, err) from err

    def __enter__(self) -> AnyReader:
        try:
            try:
                self.reader.open()
            except AnyReaderError as err:
                if "no type definitions" not in str(err):
                    raise
                # An old bag without message definitions: Jazzy's (built now, once).
                self.reader = self._any_reader(jazzy_typestore())
                self.reader.open()
        except CalibError:
            raise
        except Exception as err:
            raise _corrupt(self.given, err) from err
        return self.reader

    def __exit__(self, *exc: object) -> None:
        try:
            self.reader.close()
        except Exception:  # closing a broken reader must not mask the real error
            pass


def _info(reader: AnyReader, path: Path) -> BagInfo:
    topics: dict[str, TopicInfo] = {}
    for conn in reader.connections:
        old = topics.get(conn.topic)
        count = int(conn.msgcount) + (old.count if old else 0)
        topics[conn.topic] = TopicInfo(msgtype=conn.msgtype, count=count)
    total = sum(t.count for t in topics.values())
    # rosbags reports end_time one past the last message.
    start, end = (int(reader.start_time), int(reader.end_time) - 1) if total else (0, 0)
    storage = "sqlite3" if any(Path(p).suffix == ".db3" for p in _storage_files(path)) \
        else "mcap"
    return BagInfo(path=path, storage=storage, topics=topics, start_ns=start, end_ns=end)


def _storage_files(path: Path) -> list[Path]:
    p = _resolve(path)
    files = [p] if not p.is_dir() else sorted(p.glob("*.db3")) + sorted(p.glob("*.mcap"))
    for file in files:
        _check_readable(file)
    return files


def _check_readable(file: Path) -> None:
    """Refuse a storage file that is not a regular, readable file, before it is opened.

    A FIFO would block the reader forever; an unreadable file would end in a traceback.
    """
    check_regular_file(file, what="bag file", error=BagError)
    try:
        with open(file, "rb"):
            pass
    except OSError as err:
        raise BagError(f"cannot read bag {file}: {err.strerror or err}; check its permissions "
                       "(chmod +r) or copy it") from None


def open_bag(path: Path | str) -> BagInfo:
    """Read a bag's summary (topics, counts, time range) and close it.

    Args:
        path: a rosbag2 folder (metadata.yaml + .mcap or .db3), a bare .mcap file,
            or a folder holding exactly one .mcap file.

    Raises:
        BagError: missing path, no bag there, or an unreadable/corrupt file.
    """
    with BagWindows(path) as bag:
        return bag.info


def _describe(topics: Mapping[str, TopicInfo], *, images_only: bool) -> str:
    names = [t for t, i in sorted(topics.items()) if not images_only or i.msgtype in IMAGE_TYPES]
    kind = "image topics" if images_only else "topics"
    return f"the bag has {kind}: {', '.join(names)}" if names else f"the bag has no {kind}"


def _check_topics(info: BagInfo, topics: Collection[str], *, images: bool) -> None:
    for topic in topics:
        if topic not in info.topics:
            raise BagError(f"topic {topic!r} is not in bag {info.path}; "
                           f"{_describe(info.topics, images_only=images)}")
        if images and info.topics[topic].msgtype not in IMAGE_TYPES:
            raise BagError(f"topic {topic!r} in bag {info.path} is of type "
                           f"{info.topics[topic].msgtype}, not an image; "
                           f"{_describe(info.topics, images_only=True)}")


# ----------------------------------------------------------------------------- reading


class BagWindows:
    """One open bag read in many log-time windows (a worker's segments, with jumps).

    Opening a bag (metadata, chunk index, message definitions) costs a few ms; a worker that
    reads several windows, or skips ahead within one (``messages`` again from a later
    start), pays it once. Use as a context manager, or call :meth:`close`. ``info`` is the
    bag's summary (as :func:`open_bag` returns it); ``chunk_starts_ns`` the log time of the
    first message of each MCAP chunk, sorted (empty for sqlite3 bags): a reader that skips
    ahead can start where a chunk starts and decompress one chunk fewer.

    Args:
        path: the bag (see :func:`open_bag`).
        topics: topics to read (all when None).
        verify_crcs: check the whole-file data CRC on opening (a window read of a bag
            that :func:`open_bag` verified skips it; chunk CRCs are always checked).
        reuse_index_check: take this process's earlier check of the chunk index of an
            unchanged file (a forked worker's copy of its parent's check) instead of
            parsing the summary again.

    Raises:
        BagError: bad path, a topic not in the bag, or corrupt data.
    """

    def __init__(self, path: Path | str, topics: Collection[str] | None = None, *,
                 verify_crcs: bool = True, reuse_index_check: bool = False) -> None:
        self.path = Path(path)
        self._opened = _Reader(path, verify_crcs=verify_crcs,
                               reuse_index_check=reuse_index_check)
        self._reader = self._opened.__enter__()
        self.chunk_starts_ns = self._opened.chunk_starts_ns
        try:
            self.info = info = _info(self._reader, self.path)
            if topics is not None:
                _check_topics(info, topics, images=False)
                self._conns = [c for c in self._reader.connections if c.topic in set(topics)]
            else:
                self._conns = list(self._reader.connections)
        except BaseException:
            self.close()
            raise

    def messages(self, start_ns: int | None = None, stop_ns: int | None = None, *,
                 topics: Collection[str] | None = None) -> Iterator[RawMessage]:
        """Messages with ``start_ns <= log time < stop_ns`` in log-time order, undecoded.

        The reader seeks through the chunk index: chunks wholly outside the window are
        neither read nor decompressed. ``topics`` narrows the topics given on opening.
        """
        conns = self._conns if topics is None else [c for c in self._conns
                                                     if c.topic in set(topics)]
        if not conns:
            return
        messages = self._reader.messages(connections=conns, start=start_ns, stop=stop_ns)
        while True:
            try:
                conn, log_time, data = next(messages)
            except StopIteration:
                return
            except CalibError:
                raise
            except Exception as err:
                raise _corrupt(self.path, err) from err
            yield RawMessage(conn.topic, conn.msgtype, int(log_time),
                             data if isinstance(data, bytes) else bytes(data))

    def close(self) -> None:
        """Close the file (idempotent)."""
        self._opened.__exit__(None, None, None)

    def __enter__(self) -> BagWindows:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def iter_raw(path: Path | str, topics: Collection[str] | None = None, *,
             start_ns: int | None = None, stop_ns: int | None = None) -> Iterator[RawMessage]:
    """The stored messages of ``topics`` (all when None) in log-time order, undecoded.

    Raw bytes are what crosses process boundaries (the bag player, the process
    pool of the offline calibrator); decode them with :func:`decode_image`.
    ``start_ns`` (inclusive) and ``stop_ns`` (exclusive) select a log-time window
    (see :class:`BagWindows` to read many windows of one bag).

    Raises:
        BagError: bad path, a topic not in the bag (the message lists the
            topics), or corrupt data met while reading.
    """
    # A window read (a worker's segment) skips the whole-file data CRC: the caller's
    # open_bag verified it; chunk CRCs are still checked as each chunk is decompressed.
    whole = start_ns is None and stop_ns is None
    with BagWindows(path, topics, verify_crcs=whole) as bag:
        yield from bag.messages(start_ns, stop_ns)


def decode_image(data: bytes, msgtype: str) -> DecodedImage:
    """Deserialize an Image or CompressedImage message and convert it to an array.

    Args:
        data: CDR bytes as stored in a bag or received raw from rclpy.
        msgtype: "sensor_msgs/msg/Image" or "sensor_msgs/msg/CompressedImage".

    Raises:
        BagError: another message type, or bytes that do not deserialize.
        ImageFormatError: unsupported encoding, inconsistent sizes, undecodable data.
    """
    if msgtype not in IMAGE_TYPES:
        raise BagError(f"message type {msgtype} is not an image; pass an Image or "
                       "CompressedImage topic")
    if msgtype == IMAGE_TYPE:
        size = cdr_image_size(data)  # refused before the pixels are copied
        if size is not None:
            check_pixels(*size)
    try:
        msg: Any = _IMAGE_STORE.deserialize_cdr(data, msgtype)
    except Exception as err:
        raise BagError(f"cannot deserialize a {msgtype} message ({len(data)} bytes): {err}; "
                       "the bag is corrupt") from err
    stamp = stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec)
    if msgtype == IMAGE_TYPE:
        return DecodedImage(stamp, str(msg.header.frame_id), str(msg.encoding),
                            image_to_array(msg))
    array = compressed_to_array(msg)
    return DecodedImage(stamp, str(msg.header.frame_id),
                        compressed_encoding(array, str(msg.format)), array)


def _decode_checked(raw: RawMessage, path: Path) -> DecodedImage:
    try:
        return decode_image(raw.data, raw.msgtype)
    except ImageFormatError as err:
        raise BagError(f"topic {raw.topic!r} in bag {path}: {err}") from err


class _SizeCheck:
    """Refuses images whose size or encoding changes mid-stream or differs between topics."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.first: dict[str, tuple[tuple[int, int], str]] = {}

    def __call__(self, topic: str, image: DecodedImage) -> None:
        seen = self.first.setdefault(topic, (image.image_size, image.encoding))
        w, h = image.image_size
        if seen[0] != image.image_size:
            raise BagError(f"topic {topic!r} in bag {self.path} changes image size from "
                           f"{seen[0][0]}x{seen[0][1]} to {w}x{h} at stamp {image.stamp_ns}; "
                           "split the bag where the camera settings changed")
        for other, (size, _enc) in self.first.items():
            if other != topic and size != image.image_size:
                raise BagError(f"topics {other!r} ({size[0]}x{size[1]}) and {topic!r} "
                               f"({w}x{h}) in bag {self.path} have different image sizes; "
                               "both cameras of a stereo pair must use one resolution")


def read_images(path: Path | str, topic: str) -> Iterator[DecodedImage]:
    """The images of one topic, decoded, in log-time order.

    Raises:
        BagError: bad bag, topic missing (the message lists the image topics) or
            not an image type, unsupported encoding, size change mid-stream.
    """
    given = Path(path)
    _check_topics(open_bag(path), [topic], images=True)
    check = _SizeCheck(given)
    for raw in iter_raw(path, [topic]):
        image = _decode_checked(raw, given)
        check(topic, image)
        yield image


class StereoStream(Iterator[StereoFrame]):
    """Iterator of :class:`StereoFrame`; :attr:`stats` tells how pairing went.

    Built by :func:`read_stereo`. Pairs come in the order the synchronizer
    completes them (by stamp).
    """

    def __init__(self, path: Path, left_topic: str, right_topic: str,
                 slop_ns: int | None) -> None:
        self.path = path
        self.left_topic = left_topic
        self.right_topic = right_topic
        info = open_bag(path)
        _check_topics(info, [left_topic, right_topic], images=True)
        if slop_ns is None:
            # Frame period from the first log times of the left topic (cheap: no decoding).
            first = [m.log_time_ns for m in itertools.islice(iter_raw(path, [left_topic]), 16)]
            slop_ns = default_slop_ns(first)
        self.slop_ns = int(slop_ns)
        self._sync: StereoSynchronizer[DecodedImage] = StereoSynchronizer(slop_ns=self.slop_ns)
        self._frames = self._generate()

    def _generate(self) -> Iterator[StereoFrame]:
        check = _SizeCheck(self.path)
        for raw in iter_raw(self.path, [self.left_topic, self.right_topic]):
            image = _decode_checked(raw, self.path)
            check(raw.topic, image)
            if raw.topic == self.left_topic:
                pairs = self._sync.add_left(image.stamp_ns, image)
            else:
                pairs = self._sync.add_right(image.stamp_ns, image)
            for pair in pairs:
                yield StereoFrame(pair.left, pair.right)
        for pair in self._sync.flush():
            yield StereoFrame(pair.left, pair.right)

    def __iter__(self) -> StereoStream:
        return self

    def __next__(self) -> StereoFrame:
        return next(self._frames)

    @property
    def stats(self) -> PairingStats:
        """Counts so far (final once the iterator is exhausted)."""
        return self._sync.stats


def read_stereo(path: Path | str, *, left_topic: str = "/stereo/left/image_raw",
                right_topic: str = "/stereo/right/image_raw",
                slop_ns: int | None = None) -> StereoStream:
    """Stereo pairs of a bag, matched by header stamp (``calib_ros.io.pairing``).

    Exact stamp matches pair first; otherwise the nearest within ``slop_ns``.

    Args:
        path: the bag (see :func:`open_bag`).
        left_topic: the left camera's Image or CompressedImage topic.
        right_topic: the right camera's Image or CompressedImage topic.
        slop_ns: largest stamp difference of a pair, ns; default half the frame
            period of the left topic.

    Returns:
        An iterator of :class:`StereoFrame` with ``.stats`` (matched, unmatched,
        dropped counts) once exhausted.

    Raises:
        BagError: as :func:`read_images`, and when the two topics' image sizes differ.
    """
    return StereoStream(Path(path), left_topic, right_topic, slop_ns)


__all__ = [
    "COMPRESSED_TYPE",
    "IMAGE_MSG_DEFINITIONS",
    "IMAGE_TYPE",
    "IMAGE_TYPES",
    "BagInfo",
    "BagWindows",
    "DecodedImage",
    "ImageRecord",
    "RawMessage",
    "StereoFrame",
    "StereoStream",
    "TopicInfo",
    "decode_image",
    "iter_raw",
    "jazzy_typestore",
    "open_bag",
    "read_images",
    "read_stereo",
]
