"""Read rosbag2 folders, bare .mcap files and sqlite3 (.db3) bags; write MCAP rosbag2 folders.

Reading uses rosbags' ``AnyReader``; (de)serialization the Jazzy typestore
:func:`jazzy_typestore`, so :func:`decode_image` also works in worker processes that only
receive raw CDR bytes (:func:`iter_raw`). Building that store of every Jazzy message costs
about 40 ms (``python -X importtime``), so it is built on first use: images decode with a
store of the four types they need (:data:`IMAGE_MSG_DEFINITIONS`, checked against Jazzy's
hashes by the tests), and a bag is opened with the message definitions it carries (the full
store only for bags without them). Every failure of the bag libraries, including those on
corrupt data, becomes one :class:`~calib_ros.core.errors.BagError` naming the file and the
remedy.

Hostile or broken files: before a bag is read, the chunk index of each MCAP file
is checked (no chunk may claim more than :data:`MAX_CHUNK_BYTES` uncompressed, or
lie outside the file), and chunk decompression is bounded by the size the chunk
declares, so a decompression bomb is refused before anything large is allocated.
A chunk whose CRC does not match (a flipped byte) is reported with its offset.

Writing uses rosbags' ``Writer(version=9)`` for the rosbag2 folder layout and its
metadata.yaml, with the MCAP storage file written by the mcap library's writer
(:class:`_CrcMcapStorage`) so that chunk CRCs and the data-section CRC are real
(rosbags writes them as 0). Everything is built inside
:func:`~calib_ros.io.atomic.atomic_directory`, so a failure never leaves a half bag.
"""

from __future__ import annotations

import io
import itertools
import os
import struct
import zlib
from collections.abc import Collection, Iterable, Iterator, Mapping
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any, NamedTuple

import lz4.frame
import numpy as np
import zstandard
from mcap.reader import SeekingReader
from mcap.writer import CompressionType
from mcap.writer import Writer as McapLibWriter
from numpy.typing import NDArray
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.rosbag2 import storage_mcap as _rosbags_mcap
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from calib_ros import __version__
from calib_ros.core.errors import BagError, CalibError, ImageFormatError
from calib_ros.io.atomic import atomic_directory
from calib_ros.io.images import (
    array_to_compressed_fields,
    array_to_image_fields,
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


#: Largest uncompressed MCAP chunk accepted, bytes. A chunk holds at least one message;
#: the largest images of a lab (4K, 16-bit colour: 50 MB) fit many times over.
MAX_CHUNK_BYTES = 512 * 2**20


# ----------------------------------------------------------------------------- hardening


def _bomb(declared: int) -> BagError:
    return BagError(f"an MCAP chunk claims {declared} bytes uncompressed (limit "
                    f"{MAX_CHUNK_BYTES}); the file is corrupt or hostile (decompression bomb); "
                    "re-record or re-copy it")


def _bounded(read: Any, declared: int) -> bytes:
    """Read at most ``declared + 1`` decompressed bytes: more means the chunk lies."""
    if declared < 0 or declared > MAX_CHUNK_BYTES:
        raise _bomb(declared)
    out = read(declared + 1)
    if len(out) > declared:
        raise BagError(f"an MCAP chunk decompresses to more than the {declared} bytes it "
                       "declares; the file is corrupt or hostile; re-record or re-copy it")
    return out


def _zstd_bounded(data: bytes, declared: int) -> bytes:
    # zstandard.decompress() would allocate what the frame header claims; a stream
    # reader with an explicit read size allocates at most what we ask for.
    reader = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data), read_across_frames=True)
    return _bounded(lambda n: reader.read(n), declared)


def _lz4_bounded(data: bytes, declared: int) -> bytes:
    dec = lz4.frame.LZ4FrameDecompressor()
    return _bounded(lambda n: dec.decompress(data, max_length=n), declared)


def _plain_bounded(data: bytes, declared: int) -> bytes:
    if declared < 0 or declared > MAX_CHUNK_BYTES:
        raise _bomb(declared)
    return data


# rosbags decompresses MCAP chunks through this table with the size each chunk declares
# (rosbags.rosbag2.storage_mcap.decompress); its own entries are unbounded.
_rosbags_mcap.DECOMPRESSORS.update({"": _plain_bounded, "zstd": _zstd_bounded,
                                    "lz4": _lz4_bounded})
_DECOMPRESS = {"": _plain_bounded, "zstd": _zstd_bounded, "lz4": _lz4_bounded}


def _mcap_summary(file: Path) -> Any:
    """The summary section of an MCAP file, or None when the mcap library cannot read it."""
    try:
        with file.open("rb") as fh:
            return SeekingReader(fh, record_size_limit=MAX_CHUNK_BYTES).get_summary()
    except Exception:  # unreadable summaries are left to rosbags, which reports them clearly
        return None


def _check_chunk_index(file: Path) -> list[int]:
    """Refuse chunks that claim sizes beyond :data:`MAX_CHUNK_BYTES` or outside the file.

    Returns the log time of each chunk's first message (empty without a chunk index).
    """
    summary = _mcap_summary(file)
    if summary is None:
        return []
    size = file.stat().st_size
    for ci in summary.chunk_indexes:
        if ci.uncompressed_size > MAX_CHUNK_BYTES:
            raise BagError(f"bag {file}: the chunk at offset {ci.chunk_start_offset} claims "
                           f"{ci.uncompressed_size} bytes uncompressed (limit "
                           f"{MAX_CHUNK_BYTES}); the file is corrupt or hostile "
                           "(decompression bomb); re-record or re-copy it")
        if ci.chunk_start_offset + ci.chunk_length > size or ci.compressed_size > ci.chunk_length:
            raise BagError(f"bag {file}: the chunk at offset {ci.chunk_start_offset} extends "
                           f"past the end of the file ({size} bytes); the file is truncated or "
                           "corrupt (re-record or re-copy it)")
    return [int(ci.message_start_time) for ci in summary.chunk_indexes]


_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, length, start, end, uncompressed size, crc


def _read_chunk(fh: Any, offset: int, length: int) -> tuple[int, int, bytes] | None:
    """(declared size, crc, uncompressed records) of the chunk record at ``offset``."""
    fh.seek(offset)
    head = fh.read(_CHUNK_HEAD.size)
    if len(head) < _CHUNK_HEAD.size:
        return None
    op, _rec_len, _t0, _t1, declared, crc = _CHUNK_HEAD.unpack(head)
    if op != 0x06:
        return None
    (n,) = struct.unpack("<I", fh.read(4))
    compression = fh.read(min(n, 64)).decode("ascii", "replace")
    (csize,) = struct.unpack("<Q", fh.read(8))
    if csize > length:
        return None
    data = fh.read(csize)
    return declared, crc, _DECOMPRESS.get(compression, _plain_bounded)(data, declared)


def find_corrupt_chunk(file: Path | str) -> int | None:
    """Offset of the first MCAP chunk whose data fail to decompress or mismatch their CRC.

    Chunks with CRC 0 (rosbags-written files) are checked for decompression only.

    Args:
        file: an .mcap file with a chunk index.

    Returns:
        The byte offset of the chunk record, or None when every chunk checks out
        (or the file has no readable chunk index).
    """
    path = Path(file)
    summary = _mcap_summary(path)
    if summary is None:
        return None
    with path.open("rb") as fh:
        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            try:
                got = _read_chunk(fh, ci.chunk_start_offset, ci.chunk_length)
            except Exception:
                return int(ci.chunk_start_offset)
            if got is None:
                return int(ci.chunk_start_offset)
            declared, crc, raw = got
            if len(raw) != declared or (crc and zlib.crc32(raw) != crc):
                return int(ci.chunk_start_offset)
    return None


_FOOTER = struct.Struct("<BQQQI")  # opcode 0x02, length 20, summary start, offsets start, crc
_DATA_END = struct.Struct("<BQI")  # opcode 0x0F, length 4, data section crc
_VERIFIED: set[tuple[str, int, int]] = set()
_MAGIC = b"\x89MCAP0\r\n"


def _crc_of(fh: Any, start: int, stop: int) -> int:
    fh.seek(start)
    crc, left = 0, stop - start
    while left > 0:
        block = fh.read(min(left, 4 * 2**20))
        if not block:
            break
        crc = zlib.crc32(block, crc)
        left -= len(block)
    return crc


def _mismatch(file: Path, where: str) -> BagError:
    return BagError(f"cannot read bag {file}: checksum mismatch in {where}: the file is "
                    "truncated or corrupt (re-copy it)")


def verify_mcap_crcs(file: Path | str) -> None:
    """Check the summary and data-section CRCs of an MCAP file (when it has them).

    Files written here carry them (:class:`_CrcMcapStorage`); rosbags-written files
    have CRC 0 and pass unchecked. The data check reads the whole file once
    (about 1 GB/s); a file verified before in this process (same size and
    modification time) is not read again. Chunk CRCs are checked by rosbags as it
    decompresses each chunk.

    Raises:
        BagError: a CRC does not match (naming the chunk's offset when one chunk
            is at fault): the file is corrupt.
    """
    path = Path(file)
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key in _VERIFIED:
        return
    size = st.st_size
    with path.open("rb") as fh:
        tail_at = size - 8 - _FOOTER.size
        if tail_at < 8 or fh.read(8) != _MAGIC:
            return  # too short or not an MCAP file: rosbags reports it
        fh.seek(size - 8)
        if fh.read(8) != _MAGIC:
            return
        fh.seek(tail_at)
        op, length, summary_start, _offsets, summary_crc = _FOOTER.unpack(fh.read(_FOOTER.size))
        if op != 0x02 or length != 20 or summary_start > tail_at:
            return  # not a well-formed footer: rosbags reports it
        if summary_start and summary_crc and \
                _crc_of(fh, summary_start, tail_at + 1 + 8 + 8 + 8) != summary_crc:
            raise _mismatch(path, "the summary section (the index)")
        data_end = (summary_start or tail_at) - _DATA_END.size
        if data_end < 8:
            return
        fh.seek(data_end)
        op, length, data_crc = _DATA_END.unpack(fh.read(_DATA_END.size))
        if op != 0x0F or length != 4:
            return
        if data_crc and _crc_of(fh, 0, data_end) != data_crc:
            offset = find_corrupt_chunk(path)
            raise _mismatch(path, f"chunk at offset {offset}" if offset is not None else
                            f"the data section (bytes 0 to {data_end})")
    _VERIFIED.add(key)


class _CrcMcapStorage:
    """rosbags storage plugin writing the .mcap with the mcap library (real CRCs).

    Implements rosbags' ``StorageWriter`` protocol (rosbags.rosbag2.writer) so that
    rosbags keeps producing the folder and metadata.yaml exactly as for its own
    MCAP storage; the file holds the same records rosbags writes (profile ros2,
    ros2msg schemas from the typestore, cdr channels with ``offered_qos_profiles``
    metadata, a ``rosbag2`` metadata record), plus chunk and data CRCs.
    """

    def __init__(self, path: Path, compression: CompressionMode) -> None:
        self.path = path / f"{path.name}.mcap"
        self._fh = self.path.open("xb")
        kind = CompressionType.ZSTD if compression == CompressionMode.STORAGE \
            else CompressionType.NONE
        self._writer = McapLibWriter(self._fh, chunk_size=2**20, compression=kind,
                                     enable_crcs=True, enable_data_crcs=True)
        self._writer.start(profile="ros2", library=f"calib_ros-{__version__}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[int, int] = {}

    def add_msgtype(self, connection: Any) -> None:
        fmt = "ros2msg" if connection.msgdef.format.name == "MSG" else "ros2idl"
        self._schemas[connection.msgtype] = self._writer.register_schema(
            name=connection.msgtype, encoding=fmt, data=connection.msgdef.data.encode())

    def add_connection(self, connection: Any, offered_qos_profiles: str) -> None:
        self._channels[connection.id] = self._writer.register_channel(
            topic=connection.topic, message_encoding=connection.ext.serialization_format,
            schema_id=self._schemas[connection.msgtype],
            metadata={"offered_qos_profiles": offered_qos_profiles})

    def write(self, connection: Any, timestamp: int, data: bytes | memoryview) -> None:
        self._writer.add_message(self._channels[connection.id], log_time=timestamp,
                                 data=bytes(data), publish_time=timestamp)

    def close(self, version: int, metadata: str) -> None:
        del version  # in metadata already
        self._writer.add_metadata("rosbag2", {"serialized_metadata": metadata})
        self._writer.finish()
        self._fh.close()

    def abort(self) -> None:
        self._fh.close()


class _CrcWriter(Writer):
    """rosbags' rosbag2 Writer with the CRC-writing MCAP storage."""

    STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: _CrcMcapStorage}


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

    def grey(self) -> NDArray[np.uint8]:
        """The image as (H, W) uint8 grey, by the one rule of every image path
        (:func:`calib_ros.io.images.to_gray8`)."""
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

    def __init__(self, path: Path | str, *, verify_crcs: bool = True) -> None:
        self.given = Path(path)
        self.resolved = _resolve(path)
        starts: list[int] = []
        for file in _storage_files(self.resolved):
            if file.suffix == ".mcap":
                starts += _check_chunk_index(file)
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
        topics[conn.topic] = TopicInfo(conn.msgtype, count)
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
    """Refuse a storage file that is not a regular, readable file before it is opened
    (a FIFO would block the reader forever; an unreadable file gave a traceback)."""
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

    Raises:
        BagError: bad path, a topic not in the bag, or corrupt data.
    """

    def __init__(self, path: Path | str, topics: Collection[str] | None = None, *,
                 verify_crcs: bool = True) -> None:
        self.path = Path(path)
        self._opened = _Reader(path, verify_crcs=verify_crcs)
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
        msg = _IMAGE_STORE.deserialize_cdr(data, msgtype)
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
    types = jazzy_typestore().types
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
                      bytes(jazzy_typestore().serialize_cdr(msg, msgtype)))


def write_messages_bag(out_dir: Path | str, messages: Iterable[RawMessage], *,
                       extra_files: Mapping[str, str | bytes] | None = None,
                       compression: str = "zstd", storage: str = "mcap",
                       overwrite: bool = False) -> Path:
    """Write already-serialized messages as a rosbag2 folder, atomically.

    The folder ``out_dir`` gets ``metadata.yaml`` and ``<out_dir.name>.mcap`` (or
    ``.db3``), plus ``extra_files`` (name -> text or bytes, e.g. "truth.yaml"),
    all written under a temporary name and renamed into place at the end: an
    exception leaves nothing. Messages are streamed (memory bounded). Message
    types must be known to :func:`jazzy_typestore` (Jazzy standard messages).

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
        writer = _CrcWriter(inner, version=9, storage_plugin=plugin)
        if compression == "zstd":
            mode = CompressionMode.STORAGE if storage == "mcap" else CompressionMode.MESSAGE
            writer.set_compression(mode, CompressionFormat.ZSTD)
        conns: dict[tuple[str, str], Any] = {}
        with writer:
            for message in messages:
                key = (message.topic, message.msgtype)
                conn = conns.get(key)
                if conn is None:
                    if message.msgtype not in jazzy_typestore().types:
                        raise BagError(f"message type {message.msgtype} on {message.topic} "
                                       "is not a ROS 2 Jazzy standard type; cannot write it")
                    conn = writer.add_connection(message.topic, message.msgtype,
                                                 typestore=jazzy_typestore())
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
    such as truth.yaml placed inside before the rename). MCAP chunk and data CRCs
    are written (see the module docstring).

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
    "IMAGE_MSG_DEFINITIONS",
    "IMAGE_TYPE",
    "IMAGE_TYPES",
    "MAX_CHUNK_BYTES",
    "BagInfo",
    "BagWindows",
    "DecodedImage",
    "ImageRecord",
    "RawMessage",
    "StereoFrame",
    "StereoStream",
    "TopicInfo",
    "decode_image",
    "find_corrupt_chunk",
    "iter_raw",
    "jazzy_typestore",
    "open_bag",
    "read_images",
    "read_stereo",
    "verify_mcap_crcs",
    "write_image_bag",
    "write_messages_bag",
]
