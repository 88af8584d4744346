"""Integrity of MCAP files read here: bounded decompression, chunk-index and CRC checks.

Hostile or broken files: before a bag is read, the chunk index of each MCAP file
is checked (no chunk may claim more than :data:`MAX_CHUNK_BYTES` uncompressed, or
lie outside the file), and chunk decompression is bounded by the size the chunk
declares, so a decompression bomb is refused before anything large is allocated
(rosbags decompresses through this module's table). A chunk whose CRC does not match
(a flipped byte) is reported with its offset (:func:`find_corrupt_chunk`);
:func:`verify_mcap_crcs` checks the summary and whole data-section CRCs.
Re-exported by :mod:`calib_ros.io.bags`.
"""

from __future__ import annotations

import io
import struct
import zlib
from pathlib import Path
from typing import Any

import lz4.frame
import zstandard
from mcap.reader import SeekingReader
from rosbags.rosbag2 import storage_mcap as _rosbags_mcap

from calib_ros.core.errors import BagError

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
    # zstandard's one-shot decompress() allocates what the frame header claims: used only
    # when that is the (checked) size the chunk declares, about 20 % faster than a stream
    # reader (3.3 vs 4.2 ms per 1.8 MB chunk of bench_offline's 1280 x 720 bag); otherwise
    # a stream reader with an explicit read size allocates at most what we ask for.
    if declared < 0 or declared > MAX_CHUNK_BYTES:
        raise _bomb(declared)
    try:
        stated = zstandard.frame_content_size(data)
    except zstandard.ZstdError:
        stated = -1
    if stated == declared:
        try:
            out = zstandard.ZstdDecompressor().decompress(data, max_output_size=declared + 1)
        except zstandard.ZstdError:
            out = b""
        if len(out) == declared:
            return out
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


#: Chunk starts of the files checked in this process, by (path, size, mtime). A forked
#: detection worker inherits the table its parent filled moments before and reads it
#: (``reuse``) instead of parsing the summary again; any other open checks afresh (a
#: file rewritten in place within the file system's time resolution keeps its key).
_CHECKED_INDEX: dict[tuple[str, int, int], list[int]] = {}
#: Files remembered at most (the table is emptied when full: only a worker forked just
#: after its parent's check needs an entry).
_CHECKED_INDEX_MAX = 32


def _check_chunk_index(file: Path, *, reuse: bool = False) -> list[int]:
    """Refuse chunks that claim sizes beyond :data:`MAX_CHUNK_BYTES` or outside the file.

    Args:
        file: an .mcap file.
        reuse: take the result of an earlier check of the same (path, size, mtime)
            from :data:`_CHECKED_INDEX` when there is one.

    Returns:
        The log time of each chunk's first message (empty without a chunk index).
    """
    st = file.stat()
    key = (str(file.resolve()), st.st_size, st.st_mtime_ns)
    if not (reuse and key in _CHECKED_INDEX):
        starts = _checked_chunk_starts(file, st.st_size)
        if len(_CHECKED_INDEX) >= _CHECKED_INDEX_MAX:  # a long-lived process (bag player)
            _CHECKED_INDEX.clear()
        _CHECKED_INDEX[key] = starts
    return list(_CHECKED_INDEX[key])


def _checked_chunk_starts(file: Path, size: int) -> list[int]:
    """:func:`_check_chunk_index` without the table."""
    summary = _mcap_summary(file)
    if summary is None:
        return []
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



__all__ = ["MAX_CHUNK_BYTES", "find_corrupt_chunk", "verify_mcap_crcs"]
