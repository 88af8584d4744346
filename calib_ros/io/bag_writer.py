"""Write MCAP rosbag2 folders (with real chunk and data CRCs).

Writing uses rosbags' ``Writer(version=9)`` for the rosbag2 folder layout and its
metadata.yaml, with the MCAP storage file written by the mcap library's writer
(:class:`_CrcMcapStorage`) so that chunk CRCs and the data-section CRC are real
(rosbags writes them as 0). Everything is built inside
:func:`~calib_ros.io.atomic.atomic_directory`, so a failure never leaves a half bag.
Re-exported by :mod:`calib_ros.io.bags`.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType
from mcap.writer import Writer as McapLibWriter
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

from calib_ros import __version__
from calib_ros.core.errors import BagError, ImageFormatError
from calib_ros.io.atomic import atomic_directory
from calib_ros.io.bag_reader import (
    COMPRESSED_TYPE,
    IMAGE_TYPE,
    ImageRecord,
    RawMessage,
    jazzy_typestore,
)
from calib_ros.io.images import (
    array_to_compressed_fields,
    array_to_image_fields,
)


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


__all__ = ["write_image_bag", "write_messages_bag"]
