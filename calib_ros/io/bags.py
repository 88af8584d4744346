"""Read rosbag2 folders, bare .mcap files and sqlite3 (.db3) bags; write MCAP rosbag2 folders.

The one import point for bags; the code is in three modules:

- :mod:`calib_ros.io.bag_reader`: opening, windows read by log time
  (:class:`BagWindows`), image decoding, stereo pairing of a bag (:func:`read_stereo`);
- :mod:`calib_ros.io.bag_writer`: MCAP rosbag2 folders with real CRCs, written atomically;
- :mod:`calib_ros.io.bag_integrity`: bounded decompression, chunk-index and CRC checks
  against corrupt or hostile files.
"""

from __future__ import annotations

from calib_ros.io.bag_integrity import MAX_CHUNK_BYTES, find_corrupt_chunk, verify_mcap_crcs
from calib_ros.io.bag_reader import (
    _IMAGE_STORE,
    COMPRESSED_TYPE,
    IMAGE_MSG_DEFINITIONS,
    IMAGE_TYPE,
    IMAGE_TYPES,
    BagInfo,
    BagWindows,
    DecodedImage,
    ImageRecord,
    RawMessage,
    StereoFrame,
    StereoStream,
    TopicInfo,
    decode_image,
    iter_raw,
    jazzy_typestore,
    open_bag,
    read_images,
    read_stereo,
)
from calib_ros.io.bag_writer import write_image_bag, write_messages_bag

__all__ = [
    "COMPRESSED_TYPE",
    "IMAGE_MSG_DEFINITIONS",
    "IMAGE_TYPE",
    "IMAGE_TYPES",
    "MAX_CHUNK_BYTES",
    "_IMAGE_STORE",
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
