"""Bags: real rosbag2 folders, bare .mcap and .db3 written in tmp_path, read back pixel-exact."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from calib_ros.cli.main import main
from calib_ros.core.errors import BagError, InputError
from calib_ros.io.atomic import atomic_directory, atomic_write_bytes, atomic_write_text
from calib_ros.io.bags import (
    IMAGE_TYPE,
    ImageRecord,
    RawMessage,
    decode_image,
    iter_raw,
    jazzy_typestore,
    open_bag,
    read_images,
    read_stereo,
    write_image_bag,
    write_messages_bag,
)
from calib_ros.io.images import ENCODINGS

LEFT, RIGHT = "/stereo/left/image_raw", "/stereo/right/image_raw"
PERIOD = 33_333_333
T0 = 1_700_000_000_000_000_000
ROOT = Path(__file__).resolve().parents[2]


def image_for(encoding: str, seed: int, h: int = 6, w: int = 10) -> np.ndarray:
    info = ENCODINGS[encoding]
    shape = (h, w) if info.channels == 1 else (h, w, info.channels)
    rng = np.random.default_rng(seed)
    return rng.integers(0, np.iinfo(info.dtype).max, shape, dtype=info.dtype, endpoint=True)


def all_encoding_records() -> list[ImageRecord]:
    records = []
    for k in range(3):
        for e, encoding in enumerate(sorted(ENCODINGS)):
            records.append(ImageRecord(f"/cam/{encoding}", T0 + k * PERIOD + e, f"f_{encoding}",
                                       image_for(encoding, 10 * k + e), encoding))
        records.append(ImageRecord("/cam/png", T0 + k * PERIOD + 99, "png",
                                   image_for("bgr8", 1000 + k), "bgr8", compressed="png"))
    return records


def stereo_records(n: int, *, skip_left: set[int] = frozenset(),
                   skip_right: set[int] = frozenset(), jitter_ns: int = 0,
                   size: tuple[int, int] = (16, 12)) -> Iterator[ImageRecord]:
    w, h = size
    for k in range(n):
        t = T0 + k * PERIOD
        img = np.full((h, w), k % 256, np.uint8)  # pixel value = frame index
        if k not in skip_left:
            yield ImageRecord(LEFT, t, "left", img, "mono8")
        if k not in skip_right:
            yield ImageRecord(RIGHT, t + jitter_ns, "right", 255 - img, "mono8")


def bag_forms(tmp_path: Path, records: list[ImageRecord]) -> dict[str, Path]:
    folder = write_image_bag(tmp_path / "folder_bag", records, extra_files={"truth.yaml": "a: 1\n"})
    bare = tmp_path / "bare.mcap"
    shutil.copy(folder / "folder_bag.mcap", bare)
    db3 = write_image_bag(tmp_path / "db3_bag", records, storage="sqlite3")
    return {"folder": folder, "bare": bare, "db3": db3}


@pytest.fixture(scope="module")
def encoding_bags(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return bag_forms(tmp_path_factory.mktemp("enc"), all_encoding_records())


@pytest.mark.parametrize("form", ["folder", "bare", "db3"])
def test_every_encoding_round_trips_pixel_exact(encoding_bags: dict[str, Path], form: str) -> None:
    path = encoding_bags[form]
    expected = all_encoding_records()
    for topic in sorted({r.topic for r in expected}):
        want = [r for r in expected if r.topic == topic]
        got = list(read_images(path, topic))
        assert len(got) == len(want) == 3
        for w, g in zip(want, got, strict=True):
            assert g.stamp_ns == w.stamp_ns and g.frame_id == w.frame_id
            assert g.encoding == w.encoding
            assert g.array.dtype == w.image.dtype
            np.testing.assert_array_equal(g.array, w.image)


def test_bag_summary_and_layout(encoding_bags: dict[str, Path]) -> None:
    folder = encoding_bags["folder"]
    assert sorted(os.listdir(folder)) == ["folder_bag.mcap", "metadata.yaml", "truth.yaml"]
    assert (folder / "truth.yaml").read_text() == "a: 1\n"
    info = open_bag(folder)
    assert info.storage == "mcap" and open_bag(encoding_bags["db3"]).storage == "sqlite3"
    assert (info.topics["/cam/mono8"].msgtype, info.topics["/cam/mono8"].count) == (IMAGE_TYPE, 3)
    assert info.topics["/cam/png"].msgtype == "sensor_msgs/msg/CompressedImage"
    assert info.start_ns == T0
    assert info.end_ns == T0 + 2 * PERIOD + 99
    assert "/cam/bgr8" in info.image_topics


def test_iter_raw_is_in_log_time_order_and_decodes(encoding_bags: dict[str, Path]) -> None:
    raws = list(iter_raw(encoding_bags["bare"], ["/cam/mono16", "/cam/rgb8"]))
    assert [r.topic for r in raws] == ["/cam/mono16", "/cam/rgb8"] * 3
    times = [r.log_time_ns for r in raws]
    assert times == sorted(times)
    assert all(isinstance(r.data, bytes) for r in raws)
    image = decode_image(raws[0].data, raws[0].msgtype)
    seed = sorted(ENCODINGS).index("mono16")
    np.testing.assert_array_equal(image.array, image_for("mono16", seed))


def hand_made_image(*, encoding: str, height: int, width: int, step: int, data: bytes,
                    big: int = 0, stamp_ns: int = T0) -> RawMessage:
    types = jazzy_typestore().types
    header = types["std_msgs/msg/Header"](
        stamp=types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9),
        frame_id="hand")
    msg = types[IMAGE_TYPE](header=header, height=height, width=width, encoding=encoding,
                            is_bigendian=big, step=step, data=np.frombuffer(data, np.uint8))
    data = bytes(jazzy_typestore().serialize_cdr(msg, IMAGE_TYPE))
    return RawMessage("/hand", IMAGE_TYPE, stamp_ns, data)


def test_image_definitions_match_jazzy() -> None:
    """The four hand-written image definitions hash (RIHS01) exactly as Jazzy's own."""
    from calib_ros.io.bags import _IMAGE_STORE, IMAGE_MSG_DEFINITIONS

    jazzy = jazzy_typestore()
    for name in IMAGE_MSG_DEFINITIONS:
        assert _IMAGE_STORE.hash_rihs01(name) == jazzy.hash_rihs01(name), name


def test_bag_without_definitions_opens_with_the_jazzy_store(tmp_path: Path) -> None:
    """A rosbag2 MCAP whose channels carry no schema text still reads (old recorders)."""
    from mcap.writer import Writer as McapWriter

    path = tmp_path / "nodefs.mcap"
    msg = jazzy_typestore().types[IMAGE_TYPE](
        header=jazzy_typestore().types["std_msgs/msg/Header"](
            stamp=jazzy_typestore().types["builtin_interfaces/msg/Time"](sec=5, nanosec=7),
            frame_id="cam"),
        height=2, width=3, encoding="mono8", is_bigendian=0, step=3,
        data=np.arange(6, dtype=np.uint8))
    with path.open("wb") as fh:
        w = McapWriter(fh)
        w.start(profile="ros2", library="test")
        schema = w.register_schema(name=IMAGE_TYPE, encoding="ros2msg", data=b"")
        chan = w.register_channel(topic="/cam", message_encoding="cdr", schema_id=schema)
        w.add_message(chan, log_time=T0, publish_time=T0, sequence=0,
                      data=bytes(jazzy_typestore().serialize_cdr(msg, IMAGE_TYPE)))
        w.finish()
    [raw] = list(iter_raw(path, ["/cam"]))
    img = decode_image(raw.data, raw.msgtype)
    assert img.stamp_ns == 5_000_000_007
    assert img.array.tolist() == [[0, 1, 2], [3, 4, 5]]


@pytest.mark.parametrize("big", [0, 1])
def test_padded_rows_and_mono16_byte_order_survive_a_bag(tmp_path: Path, big: int) -> None:
    img = image_for("mono16", 5, h=4, w=7)
    rows = img.astype(">u2" if big else "<u2").view(np.uint8).reshape(4, 14)
    padded = np.concatenate([rows, np.full((4, 6), 0xEE, np.uint8)], axis=1)
    bag = write_messages_bag(tmp_path / "pad", [hand_made_image(
        encoding="mono16", height=4, width=7, step=20, data=padded.tobytes(), big=big)])
    (got,) = read_images(bag, "/hand")
    np.testing.assert_array_equal(got.array, img)


def test_stereo_pairs_with_jitter_and_missing_frames(tmp_path: Path) -> None:
    bag = write_image_bag(tmp_path / "st", stereo_records(
        40, skip_left={5, 6}, skip_right={20}, jitter_ns=3_000_000))
    stream = read_stereo(bag)
    frames = list(stream)
    assert stream.slop_ns == PERIOD // 2
    assert len(frames) == 37
    for f in frames:
        k = round((f.stamp_ns - T0) / PERIOD)
        assert f.right.stamp_ns - f.left.stamp_ns == 3_000_000
        assert (f.left.array == k).all() and (f.right.array == 255 - k).all()
    assert stream.stats.matched == 37
    assert stream.stats.unmatched_left == 1 and stream.stats.unmatched_right == 2


def test_stereo_exact_stamps_and_explicit_slop(tmp_path: Path) -> None:
    bag = write_image_bag(tmp_path / "ex", stereo_records(10))
    stream = read_stereo(bag, slop_ns=0)
    assert [round((f.stamp_ns - T0) / PERIOD) for f in stream] == list(range(10))


def test_write_is_atomic_when_records_fail(tmp_path: Path) -> None:
    def records() -> Iterator[ImageRecord]:
        yield from stereo_records(3)
        raise RuntimeError("renderer crashed")

    with pytest.raises(RuntimeError, match="renderer crashed"):
        write_image_bag(tmp_path / "out" / "half", records(), extra_files={"truth.yaml": "x"})
    assert os.listdir(tmp_path / "out") == []


def test_bad_record_leaves_nothing(tmp_path: Path) -> None:
    bad = [ImageRecord(LEFT, T0, "l", np.zeros((4, 4, 3), np.uint8), "mono8")]
    with pytest.raises(BagError, match=r"cannot write image on /stereo/left/image_raw.*shape"):
        write_image_bag(tmp_path / "bad", bad)
    assert os.listdir(tmp_path) == []


def test_existing_output_is_refused_or_replaced(tmp_path: Path) -> None:
    bag = write_image_bag(tmp_path / "b", stereo_records(2))
    with pytest.raises(InputError, match=r"b exists; set `overwrite` or choose another `out`"):
        write_image_bag(bag, stereo_records(3))
    assert open_bag(bag).topics[LEFT].count == 2
    write_image_bag(bag, stereo_records(5), overwrite=True)
    assert open_bag(bag).topics[LEFT].count == 5
    assert sorted(os.listdir(tmp_path)) == ["b"]


def test_bad_extra_file_name_is_refused(tmp_path: Path) -> None:
    with pytest.raises(BagError, match=r"extra file name 'metadata\.yaml' is not allowed"):
        write_image_bag(tmp_path / "x", stereo_records(1), extra_files={"metadata.yaml": ""})


def test_atomic_file_write_replaces_whole_and_cleans_up(tmp_path: Path) -> None:
    target = tmp_path / "truth.yaml"
    atomic_write_text(target, "old\n")
    atomic_write_bytes(target, b"new\n")
    assert target.read_bytes() == b"new\n"
    with pytest.raises(TypeError):
        atomic_write_bytes(target, "not bytes")  # type: ignore[arg-type]
    assert target.read_bytes() == b"new\n" and os.listdir(tmp_path) == ["truth.yaml"]
    with pytest.raises(InputError, match=r"cannot write .*nodir/x\.yaml: parent folder does not"):
        atomic_write_text(tmp_path / "nodir" / "x.yaml", "x")


def test_atomic_directory_removes_its_temp_on_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="boom"), atomic_directory(tmp_path / "d") as tmp:
        (tmp / "f").write_text("x")
        raise ValueError("boom")
    assert os.listdir(tmp_path) == []
    with atomic_directory(tmp_path / "d") as tmp:
        (tmp / "f").write_text("x")
    assert (tmp_path / "d" / "f").read_text() == "x"


# ----------------------------------------------------------------------------- bad input


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("small")
    string_type = "std_msgs/msg/String"
    text = jazzy_typestore().types[string_type](data="hello")
    note = RawMessage("/note", string_type, T0,
                      bytes(jazzy_typestore().serialize_cdr(text, string_type)))
    gradient = np.tile(np.arange(64, dtype=np.uint8), (48, 1))  # compressible: real zstd chunks
    images = [hand_made_image(encoding="mono8", height=48, width=64, step=64,
                              data=gradient.tobytes(), stamp_ns=T0 + k * PERIOD)
              for k in range(20)]
    images = [RawMessage(LEFT, m.msgtype, m.log_time_ns, m.data) for m in images]
    return write_messages_bag(root / "small", [note, *images])


def corrupt_variants(bag: Path, root: Path) -> dict[str, Path]:
    data = (bag / f"{bag.name}.mcap").read_bytes()
    variants = {
        "truncated": data[: len(data) // 2],
        "zero": b"",
        "magic": b"NOTMCAP!" + data[8:],
        "chunk": data[:300] + bytes(64) + data[364:],
    }
    paths = {}
    for name, content in variants.items():
        paths[name] = root / f"{name}.mcap"
        paths[name].write_bytes(content)
    return paths


@pytest.mark.parametrize(("kind", "match"), [
    ("truncated", r"cannot read bag .*truncated\.mcap: File end magic is invalid; the file is "
                  r"truncated or corrupt"),
    ("zero", r"zero\.mcap is an empty \(zero-byte\) file"),
    ("magic", r"magic\.mcap: File magic is invalid"),
    ("chunk", r"cannot read bag .*chunk\.mcap: .*truncated or corrupt"),
])
def test_corrupt_files_give_one_clear_error(small_bag: Path, tmp_path: Path, kind: str,
                                            match: str) -> None:
    path = corrupt_variants(small_bag, tmp_path)[kind]
    with pytest.raises(BagError, match=match):
        list(read_images(path, LEFT))


def test_missing_path_and_folder_without_bag(tmp_path: Path) -> None:
    with pytest.raises(BagError, match=r"nothere does not exist; check the path"):
        open_bag(tmp_path / "nothere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagError, match=r"folder .*empty holds no bag"):
        open_bag(tmp_path / "empty")
    (tmp_path / "x.txt").write_text("x")
    with pytest.raises(BagError, match=r"x\.txt is not a bag"):
        open_bag(tmp_path / "x.txt")


def test_unknown_topic_lists_the_image_topics(small_bag: Path) -> None:
    with pytest.raises(BagError, match=r"topic '/nope' is not in bag .*; the bag has image "
                                       r"topics: /stereo/left/image_raw$"):
        list(read_images(small_bag, "/nope"))
    with pytest.raises(BagError, match=r"topic '/stereo/right/image_raw' is not in bag"):
        list(read_stereo(small_bag))


def test_non_image_topic_is_refused(small_bag: Path) -> None:
    with pytest.raises(BagError, match=r"'/note' .* is of type std_msgs/msg/String, not an image"):
        list(read_images(small_bag, "/note"))
    (raw,) = list(iter_raw(small_bag, ["/note"]))
    with pytest.raises(BagError, match="std_msgs/msg/String is not an image"):
        decode_image(raw.data, raw.msgtype)


def test_unsupported_encoding_names_topic_and_encodings(tmp_path: Path) -> None:
    bag = write_messages_bag(tmp_path / "yuv", [hand_made_image(
        encoding="yuv422", height=2, width=2, step=4, data=bytes(8))])
    with pytest.raises(BagError, match=r"topic '/hand' .*unsupported image encoding 'yuv422'"):
        list(read_images(bag, "/hand"))


def test_stereo_size_mismatch_and_size_change_are_refused(tmp_path: Path) -> None:
    records = list(stereo_records(3))
    records[1] = ImageRecord(RIGHT, records[1].stamp_ns, "r", np.zeros((10, 8), np.uint8), "mono8")
    bag = write_image_bag(tmp_path / "mismatch", records)
    with pytest.raises(BagError, match=r"have different image sizes"):
        list(read_stereo(bag))
    later = ImageRecord(LEFT, T0 + 5 * PERIOD, "l", np.zeros((10, 8), np.uint8), "mono8")
    records = [*stereo_records(3), later]
    bag = write_image_bag(tmp_path / "change", records)
    with pytest.raises(BagError, match=r"'/stereo/left/image_raw' .* changes image size from "
                                       r"16x12 to 8x10"):
        list(read_images(bag, LEFT))


# ----------------------------------------------------------------------------- calib-ros info


def test_info_prints_topics_sizes_and_truth(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    truth = ("board: {type: chessboard, cols: 9, rows: 6, square_m: 0.025}\n"
             "left: {K: [[600, 0, 320], [0, 601, 240], [0, 0, 1]]}\n"
             "right: {K: [602, 0, 321, 0, 603, 241, 0, 0, 1]}\n"
             "baseline_m: 0.12\n")
    bag = write_image_bag(tmp_path / "st", stereo_records(31), extra_files={"truth.yaml": truth})
    assert main(["info", str(bag)]) == 0
    out = capsys.readouterr().out
    assert "duration: 1.000 s" in out
    assert f"{LEFT}  sensor_msgs/msg/Image  31 msgs  30.00 Hz  16x12 mono8" in out
    assert "K left: fx=600.000 fy=601.000 cx=320.000 cy=240.000" in out
    assert "K right: fx=602.000" in out and "baseline: 0.12 m" in out
    assert "square_m: 0.025" in out
    assert main(["info", str(bag), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["topics"][0]["width"] == 16 and report["truth"]["baseline_m"] == 0.12


@pytest.mark.parametrize("kind", ["truncated", "zero", "magic", "missing"])
def test_info_reports_bad_input_in_one_line(small_bag: Path, tmp_path: Path,
                                            capsys: pytest.CaptureFixture, kind: str) -> None:
    paths = corrupt_variants(small_bag, tmp_path)
    path = paths.get(kind, tmp_path / "missing")
    assert main(["info", str(path)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err


def test_info_subprocess_exits_1_without_traceback(small_bag: Path, tmp_path: Path) -> None:
    path = corrupt_variants(small_bag, tmp_path)["truncated"]
    proc = subprocess.run([sys.executable, "-m", "calib_ros", "info", str(path)], cwd=ROOT,
                          capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 1
    assert proc.stderr.startswith("error: cannot read bag") and "Traceback" not in proc.stderr


def test_a_worker_reuses_the_chunk_index_check_only_when_asked(
        small_bag: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A forked detection worker takes its parent's check of the chunk index (the
    ``reuse_index_check`` of BagWindows); every other open parses and checks it again,
    so a file changed in place is checked anew."""
    import calib_ros.io.bag_integrity as integrity
    from calib_ros.io.bag_reader import BagWindows

    calls: list[Path] = []
    real = integrity._checked_chunk_starts

    def counted(file: Path, size: int) -> list[int]:
        calls.append(file)
        return real(file, size)

    monkeypatch.setattr(integrity, "_checked_chunk_starts", counted)
    with BagWindows(small_bag) as bag:
        starts = bag.chunk_starts_ns
    with BagWindows(small_bag, reuse_index_check=True) as bag:
        assert bag.chunk_starts_ns == starts and len(starts) > 0
    assert len(calls) == 1  # the second open read the table
    with BagWindows(small_bag) as bag:
        assert bag.chunk_starts_ns == starts
    assert len(calls) == 2  # without reuse it is checked again
