"""Read speed of ``calib_ros.io.bags.read_stereo`` against the mcap library read directly.

Generates a 640x480 mono8 stereo bag in a temporary folder (or uses
bags/stereo_chessboard when present and --generate is not given), then prints
frames/s and MB/s of ``read_stereo`` (decode to arrays + stereo pairing) next to
a baseline reading the same .mcap with ``mcap.reader.make_reader`` and
``mcap_ros2.decoder.DecoderFactory`` (decode to arrays, no pairing), and their
ratio. Best of ``--repeat`` runs. Not part of the test suite.

    .venv/bin/python bench/bench_bag_read.py [--frames 300] [--repeat 3] [--generate]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from calib_ros.io.bags import ImageRecord, open_bag, read_stereo, write_image_bag

LEFT, RIGHT = "/stereo/left/image_raw", "/stereo/right/image_raw"
ROOT = Path(__file__).resolve().parent.parent


def records(n: int, width: int = 640, height: int = 480) -> Iterator[ImageRecord]:
    """A chessboard-like texture moving one pixel a frame, with sensor noise."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:height, 0:width + n]
    base = (((xx // 40) + (yy // 40)) % 2 * 200 + 30).astype(np.int16)
    for k in range(n):
        t = 1_700_000_000_000_000_000 + k * 33_333_333
        noise = rng.integers(-4, 5, (height, width), dtype=np.int16)
        img = np.clip(base[:, k:k + width] + noise, 0, 255).astype(np.uint8)
        yield ImageRecord(LEFT, t, "left", img, "mono8")
        yield ImageRecord(RIGHT, t, "right", np.ascontiguousarray(img[:, ::-1]), "mono8")


def mcap_file(bag: Path) -> Path:
    return bag if bag.is_file() else sorted(bag.glob("*.mcap"))[0]


def time_read_stereo(bag: Path) -> tuple[float, int, int]:
    t0 = time.perf_counter()
    frames = nbytes = 0
    for frame in read_stereo(bag, left_topic=LEFT, right_topic=RIGHT):
        frames += 1
        nbytes += frame.left.array.nbytes + frame.right.array.nbytes
    return time.perf_counter() - t0, frames, nbytes


def time_mcap(bag: Path) -> tuple[float, int, int]:
    t0 = time.perf_counter()
    images = nbytes = 0
    with mcap_file(bag).open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _schema, _channel, _message, msg in reader.iter_decoded_messages(
                topics=[LEFT, RIGHT]):
            array = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.step)
            images += 1
            nbytes += array.nbytes
    return time.perf_counter() - t0, images // 2, nbytes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300, help="stereo frames to generate")
    parser.add_argument("--repeat", type=int, default=3, help="runs of each reader; best counts")
    parser.add_argument("--generate", action="store_true",
                        help="always generate, even if bags/stereo_chessboard exists")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        sample = ROOT / "bags" / "stereo_chessboard"
        if sample.exists() and not args.generate:
            bag = sample
        else:
            t0 = time.perf_counter()
            bag = write_image_bag(Path(tmp) / "bench", records(args.frames))
            print(f"wrote {args.frames} stereo frames 640x480 mono8 in "
                  f"{time.perf_counter() - t0:.2f} s")
        info = open_bag(bag)
        size_mb = mcap_file(bag).stat().st_size / 1e6
        print(f"bag: {bag} ({size_mb:.1f} MB on disk, {info.topics[LEFT].count} frames)")
        ours = min((time_read_stereo(bag) for _ in range(args.repeat)), key=lambda r: r[0])
        base = min((time_mcap(bag) for _ in range(args.repeat)), key=lambda r: r[0])
        for name, (secs, frames, nbytes) in (("read_stereo", ours), ("mcap + mcap_ros2", base)):
            print(f"{name:18s} {frames / secs:8.0f} stereo frames/s  {nbytes / secs / 1e6:8.0f} "
                  f"MB/s (decoded)  {secs:.3f} s for {frames} frames")
        print(f"ratio read_stereo / mcap: {(ours[1] / ours[0]) / (base[1] / base[0]):.2f}")


if __name__ == "__main__":
    main()
