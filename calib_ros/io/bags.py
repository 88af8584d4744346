"""Read rosbag2 folders, bare .mcap files and sqlite3 (.db3) bags; write MCAP rosbag2 folders.

Reading uses rosbags' ``AnyReader``; (de)serialization the module-level Jazzy
typestore :data:`TYPESTORE`, so :func:`decode_image` also works in worker
processes that only receive raw CDR bytes (:func:`iter_raw`). Every failure of
the bag libraries, including those on corrupt data, becomes one
:class:`~calib_ros.core.errors.BagError` naming the file and the remedy.

Writing uses rosbags' ``Writer(version=9, storage_plugin=MCAP)`` with zstd chunk
compression, inside :func:`~calib_ros.io.atomic.atomic_directory`, so a failure
never leaves a half bag. Note: rosbags writes MCAP CRCs as 0, so a flipped byte
in a file written here reads back as wrong data with no error (ROS_FACTS.md); a
later hardening step may switch to the mcap library's writer, which computes them.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Collection, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from calib_ros.core.errors import BagError, CalibError, ImageFormatError
from calib_ros.io.atomic import atomic_directory
from calib_ros.io.images import (
    array_to_compressed_fields,
    array_to_image_fields,
    compressed_encoding,
    compressed_to_array,
    image_to_array,
)
from calib_ros.io.pairing import PairingStats, StereoSynchronizer, default_slop_ns

#: Message definitions used to write and to decode raw bytes (sensor_msgs of Jazzy).
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
IMAGE_TYPES = (IMAGE_TYPE, COMPRESSED_TYPE)


# ----------------------------------------------------------------------------- records


class TopicInfo(NamedTuple):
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
        if (p / "metadata.yaml").is_file():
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
        if p.stat().st_size == 0:
            raise BagError(f"bag {p} is an empty (zero-byte) file; re-record or re-copy it")
        return p
    if p.name == "metadata.yaml" or p.suffix == ".db3":
        if (p.parent / "metadata.yaml").is_file():
            return p.parent
        raise BagError(f"{p} has no metadata.yaml beside it; pass the rosbag2 folder")
    raise BagError(f"{p} is not a bag (expected a rosbag2 folder, an .mcap or a .db3 file)")


def _corrupt(path: Path, err: BaseException) -> BagError:
    text = str(err).strip()
    detail = text.splitlines()[0].rstrip(".") if text else type(err).__name__
    return BagError(f"cannot read bag {path}: {detail}; the file is truncated or corrupt "
                    "(re-record or re-copy it)")


class _Reader:
    """AnyReader opened on a resolved path, with errors turned into BagError."""

    def __init__(self, path: Path | str) -> None:
        self.given = Path(path)
        self.resolved = _resolve(path)
        try:
            self.reader = AnyReader([self.resolved], default_typestore=TYPESTORE)
        except Exception as err:
            raise _corrupt(self.given, err) from err

    def __enter__(self) -> AnyReader:
        try:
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
        topics[conn.topic] = TopicInfo(conn.msgtype, count)
    total = sum(t.count for t in topics.values())
    # rosbags reports end_time one past the last message.
    start, end = (int(reader.start_time), int(reader.end_time) - 1) if total else (0, 0)
    storage = "sqlite3" if any(Path(p).suffix == ".db3" for p in _storage_files(path)) \
        else "mcap"
    return BagInfo(path=path, storage=storage, topics=topics, start_ns=start, end_ns=end)


def _storage_files(path: Path) -> list[Path]:
    p = _resolve(path)
    return [p] if p.is_file() else sorted(p.glob("*.db3")) + sorted(p.glob("*.mcap"))


def open_bag(path: Path | str) -> BagInfo:
    """Read a bag's summary (topics, counts, time range) and close it.

    Args:
        path: a rosbag2 folder (metadata.yaml + .mcap or .db3), a bare .mcap file,
            or a folder holding exactly one .mcap file.

    Raises:
        BagError: missing path, no bag there, or an unreadable/corrupt file.
    """
    with _Reader(path) as reader:
        return _info(reader, Path(path))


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


def iter_raw(path: Path | str, topics: Collection[str] | None = None, *,
             start_ns: int | None = None, stop_ns: int | None = None) -> Iterator[RawMessage]:
    """The stored messages of ``topics`` (all when None) in log-time order, undecoded.

    Raw bytes are what crosses process boundaries (the bag player, the process
    pool of the offline calibrator); decode them with :func:`decode_image`.
    ``start_ns`` (inclusive) and ``stop_ns`` (exclusive) select a log-time window;
    the reader seeks through the bag's chunk index, so workers can read disjoint
    windows of one bag in parallel.

    Raises:
        BagError: bad path, a topic not in the bag (the message lists the
            topics), or corrupt data met while reading.
    """
    given = Path(path)
    with _Reader(path) as reader:
        info = _info(reader, given)
        if topics is not None:
            _check_topics(info, topics, images=False)
            conns = [c for c in reader.connections if c.topic in set(topics)]
        else:
            conns = list(reader.connections)
        if not conns:
            return
        messages = reader.messages(connections=conns, start=start_ns, stop=stop_ns)
        while True:
            try:
                conn, log_time, data = next(messages)
            except StopIteration:
                return
            except CalibError:
                raise
            except Exception as err:
                raise _corrupt(given, err) from err
            yield RawMessage(conn.topic, conn.msgtype, int(log_time),
                             data if isinstance(data, bytes) else bytes(data))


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
    try:
        msg = TYPESTORE.deserialize_cdr(data, msgtype)
    except Exception as err:
        raise BagError(f"cannot deserialize a {msgtype} message ({len(data)} bytes): {err}; "
                       "the bag is corrupt") from err
    stamp = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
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
        left_topic, right_topic: Image or CompressedImage topics.
        slop_ns: largest stamp difference of a pair, ns; default half the frame
            period of the left topic.

    Returns:
        An iterator of :class:`StereoFrame` with ``.stats`` (matched, unmatched,
        dropped counts) once exhausted.

    Raises:
        BagError: as :func:`read_images`, and when the two topics' image sizes differ.
    """
    return StereoStream(Path(path), left_topic, right_topic, slop_ns)


# ----------------------------------------------------------------------------- writing


def _image_message(record: ImageRecord) -> RawMessage:
    if record.stamp_ns < 0:
        raise BagError(f"record stamp {record.stamp_ns} ns on {record.topic} is negative; "
                       "stamps are ns since the epoch")
    sec, nanosec = divmod(int(record.stamp_ns), 1_000_000_000)
    types = TYPESTORE.types
    header = types["std_msgs/msg/Header"](
        stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
        frame_id=record.frame_id)
    try:
        if record.compressed is None:
            fields = array_to_image_fields(record.image, record.encoding)
            fields["data"] = np.frombuffer(fields["data"], dtype=np.uint8)  # 1-D for rosbags
            msg = types[IMAGE_TYPE](header=header, **fields)
            msgtype = IMAGE_TYPE
        else:
            cfields = array_to_compressed_fields(record.image, record.encoding,
                                                 fmt=record.compressed)
            msg = types[COMPRESSED_TYPE](header=header, format=cfields["format"],
                                         data=np.frombuffer(cfields["data"], dtype=np.uint8))
            msgtype = COMPRESSED_TYPE
    except ImageFormatError as err:
        raise BagError(f"cannot write image on {record.topic}: {err}") from err
    return RawMessage(record.topic, msgtype, int(record.stamp_ns),
                      bytes(TYPESTORE.serialize_cdr(msg, msgtype)))


def write_messages_bag(out_dir: Path | str, messages: Iterable[RawMessage], *,
                       extra_files: Mapping[str, str | bytes] | None = None,
                       compression: str = "zstd", storage: str = "mcap",
                       overwrite: bool = False) -> Path:
    """Write already-serialized messages as a rosbag2 folder, atomically.

    The folder ``out_dir`` gets ``metadata.yaml`` and ``<out_dir.name>.mcap`` (or
    ``.db3``), plus ``extra_files`` (name -> text or bytes, e.g. "truth.yaml"),
    all written under a temporary name and renamed into place at the end: an
    exception leaves nothing. Messages are streamed (memory bounded). Message
    types must be known to :data:`TYPESTORE` (Jazzy standard messages).

    Args:
        out_dir: the bag folder to create.
        messages: in log-time order; ``data`` is CDR.
        extra_files: files to place inside the folder (plain names, no folders).
        compression: "zstd" (MCAP chunk compression) or "none".
        storage: "mcap" or "sqlite3".
        overwrite: replace an existing ``out_dir``.

    Returns:
        ``out_dir``.

    Raises:
        BagError: unknown option, message type, or a bad extra file name.
        InputError: ``out_dir`` exists (without ``overwrite``) or cannot be written.
    """
    out = Path(out_dir)
    if compression not in ("zstd", "none"):
        raise BagError(f"unknown bag compression {compression!r}; use 'zstd' or 'none'")
    if storage not in ("mcap", "sqlite3"):
        raise BagError(f"unknown bag storage {storage!r}; use 'mcap' or 'sqlite3'")
    extras = dict(extra_files or {})
    for name in extras:
        if not name or os.sep in name or name in (".", "..", "metadata.yaml") or \
                name.endswith((".mcap", ".db3")):
            raise BagError(f"extra file name {name!r} is not allowed in a bag folder; "
                           "use a plain file name such as truth.yaml")
    with atomic_directory(out, overwrite=overwrite) as tmp:
        inner = tmp / out.name  # rosbags names the storage file after its folder
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer(inner, version=9, storage_plugin=plugin)
        if compression == "zstd":
            mode = CompressionMode.STORAGE if storage == "mcap" else CompressionMode.MESSAGE
            writer.set_compression(mode, CompressionFormat.ZSTD)
        conns: dict[tuple[str, str], Any] = {}
        with writer:
            for message in messages:
                key = (message.topic, message.msgtype)
                conn = conns.get(key)
                if conn is None:
                    if message.msgtype not in TYPESTORE.types:
                        raise BagError(f"message type {message.msgtype} on {message.topic} "
                                       "is not a ROS 2 Jazzy standard type; cannot write it")
                    conn = writer.add_connection(message.topic, message.msgtype,
                                                 typestore=TYPESTORE)
                    conns[key] = conn
                writer.write(conn, int(message.log_time_ns), message.data)
        for child in inner.iterdir():
            child.rename(tmp / child.name)
        inner.rmdir()
        for name, content in extras.items():
            data = content.encode("utf-8") if isinstance(content, str) else bytes(content)
            (tmp / name).write_bytes(data)
    return out


def write_image_bag(out_dir: Path | str, records: Iterable[ImageRecord], *,
                    extra_files: Mapping[str, str | bytes] | None = None,
                    compression: str = "zstd", storage: str = "mcap",
                    overwrite: bool = False) -> Path:
    """Write images as a rosbag2 folder ``out_dir/metadata.yaml + out_dir/<name>.mcap``.

    Each record becomes a sensor_msgs/msg/Image (or CompressedImage when
    ``record.compressed`` is set) with log time = header stamp. Records are
    streamed, so a generator keeps memory bounded; give them in time order.
    Atomic as :func:`write_messages_bag` (temp folder + rename, ``extra_files``
    such as truth.yaml placed inside before the rename). CRCs are written as 0
    (rosbags), see the module docstring.

    Args:
        out_dir: the bag folder to create.
        records: the images.
        extra_files: name -> text or bytes, written inside the folder.
        compression: "zstd" (default, MCAP chunk compression) or "none".
        storage: "mcap" (default) or "sqlite3" (a .db3 bag, mainly for tests).
        overwrite: replace an existing ``out_dir``.

    Returns:
        ``out_dir``.

    Raises:
        BagError: an image not matching its encoding, a negative stamp, a bad option.
        InputError: ``out_dir`` exists (without ``overwrite``) or cannot be written.
    """
    return write_messages_bag(out_dir, (_image_message(r) for r in records),
                              extra_files=extra_files, compression=compression,
                              storage=storage, overwrite=overwrite)


__all__ = [
    "COMPRESSED_TYPE",
    "IMAGE_TYPE",
    "IMAGE_TYPES",
    "TYPESTORE",
    "BagInfo",
    "DecodedImage",
    "ImageRecord",
    "RawMessage",
    "StereoFrame",
    "StereoStream",
    "TopicInfo",
    "decode_image",
    "iter_raw",
    "open_bag",
    "read_images",
    "read_stereo",
    "write_image_bag",
    "write_messages_bag",
]
