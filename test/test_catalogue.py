"""The catalogue of bad inputs and faults (docs/CATALOGUE.md): one test per entry.

Each entry goes through what a user runs (``calib-ros <verb>``, or the calibrator node)
and asserts what the user sees: one line ``error: ...`` naming the problem and the
remedy, exit code 1 (bad input) or 2 (refused), no traceback, nothing half written.
Node variants: the node keeps running and counts the fault in its status.
"""

from __future__ import annotations

import json
import os
import re
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zstandard
from mcap.reader import make_reader

from calib_ros.cli.main import main
from calib_ros.core.camera import CameraModel
from calib_ros.core.observations import Detection
from calib_ros.core.rotation import rotvec_to_matrix
from calib_ros.core.targets import chessboard
from calib_ros.io.bags import (
    IMAGE_TYPE,
    ImageRecord,
    RawMessage,
    jazzy_typestore,
    write_image_bag,
    write_messages_bag,
)
from calib_ros.io.camera_yaml import read_camera_yaml, read_stereo_yaml
from calib_ros.io.session import save_session, session_from_pairs

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
LEFT, RIGHT = "/stereo/left/image_raw", "/stereo/right/image_raw"
T0 = 1_700_000_000_000_000_000
BOARD = ["--board", "chessboard", "--cols", "9", "--rows", "6", "--square", "0.025"]
SIZE = (640, 480)


# ----------------------------------------------------------------------------- helpers


def cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def assert_error(code: int, err: str, exit_code: int, *patterns: str) -> str:
    """One ``error: ...`` line matching every pattern, the exit code, no traceback."""
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.startswith("error: ")]
    assert len(lines) == 1, err
    for p in patterns:
        assert re.search(p, lines[0]), f"{p!r} not in {lines[0]!r}"
    assert code == exit_code, (code, lines[0])
    return lines[0]


def calibrate_bag(bag: Path, out: Path, capsys: pytest.CaptureFixture[str],
                  *extra: str) -> tuple[int, str]:
    code, _out, err = cli(["calibrate", "--bag", str(bag), *BOARD, "--out", str(out),
                           "--workers", "1", "--no-progress", "--no-report", *extra], capsys)
    return code, err


def image_raw(topic: str, stamp_ns: int, *, height: int = 48, width: int = 64,
              encoding: str = "mono8", step: int | None = None,
              data: bytes | None = None) -> RawMessage:
    """A serialized Image with any (also inconsistent) fields."""
    step = width if step is None else step
    data = bytes(np.tile(np.arange(width, dtype=np.uint8), height)[: height * step]) \
        if data is None else data
    types = jazzy_typestore().types
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    msg = types[IMAGE_TYPE](
        header=types["std_msgs/msg/Header"](stamp=types["builtin_interfaces/msg/Time"](
            sec=sec, nanosec=nsec), frame_id="cam"),
        height=height, width=width, encoding=encoding, is_bigendian=0, step=step,
        data=np.frombuffer(data, np.uint8))
    data = bytes(jazzy_typestore().serialize_cdr(msg, IMAGE_TYPE))
    return RawMessage(topic, IMAGE_TYPE, stamp_ns, data)


def stereo_bag(path: Path, bad: dict[int, dict[str, Any]] | None = None, n: int = 6) -> Path:
    """n stereo pairs of small images; ``bad[k]`` overrides the fields of left image k."""
    msgs = []
    for k in range(n):
        stamp = T0 + k * 33_333_333
        msgs.append(image_raw(LEFT, stamp, **(bad or {}).get(k, {})))
        msgs.append(image_raw(RIGHT, stamp))
    return write_messages_bag(path, msgs)


@pytest.fixture(scope="module")
def good_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A bag written here (with CRCs): 8 pairs of noisy 320x240 images."""
    rng = np.random.default_rng(3)
    recs = [ImageRecord(t, T0 + k * 33_333_333, "cam",
                        rng.integers(0, 255, (240, 320), dtype=np.uint8), "mono8")
            for k in range(8) for t in (LEFT, RIGHT)]
    return write_image_bag(tmp_path_factory.mktemp("good") / "good", recs)


def synthetic_pairs(n: int, seed: int = 0) -> list[tuple[Detection, Detection]]:
    """n stereo views of a 9x6 board by a known rig (0.1 px noise), all corners visible."""
    target = chessboard(9, 6, 0.025)
    rng = np.random.default_rng(seed)
    left = CameraModel(SIZE, [[600, 0, 320], [0, 605, 240], [0, 0, 1]], [-0.2, 0.05, 0, 0, 0])
    right = CameraModel(SIZE, [[610, 0, 315], [0, 612, 245], [0, 0, 1]], [-0.18, 0.04, 0, 0, 0])
    R, T = rotvec_to_matrix(np.array([0.01, -0.02, 0.005])), np.array([-0.1, 0.002, 0.001])
    obj = target.object_points
    out: list[tuple[Detection, Detection]] = []
    while len(out) < n:
        Rb = rotvec_to_matrix(np.array([*rng.uniform(-0.6, 0.6, 2), rng.uniform(-0.3, 0.3)]))
        z = rng.uniform(0.3, 0.6)
        t = np.array([rng.uniform(-0.2, 0.2) * z, rng.uniform(-0.15, 0.15) * z, z]) \
            - Rb @ obj.mean(0)
        dets = []
        for cam, Rc, Tc in ((left, np.eye(3), np.zeros(3)), (right, R, T)):
            uv = cam.project_world(Rc @ Rb, Rc @ t + Tc, obj) + rng.normal(0, 0.1, (len(obj), 2))
            if not (np.isfinite(uv).all() and (uv > 5).all() and (uv[:, 0] < SIZE[0] - 5).all()
                    and (uv[:, 1] < SIZE[1] - 5).all()):
                break
            dets.append(Detection(uv, target.point_ids, SIZE, 50.0, T0 + len(out) * 10**8))
        if len(dets) == 2:
            out.append((dets[0], dets[1]))
    return out


@pytest.fixture(scope="module")
def session_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("session") / "session.json"
    save_session(path, session_from_pairs(synthetic_pairs(14), chessboard(9, 6, 0.025),
                                          stats={"kept": 14}))
    return path


@pytest.fixture(scope="module")
def calib_dir(tmp_path_factory: pytest.TempPathFactory, session_file: Path) -> Path:
    out = tmp_path_factory.mktemp("calib") / "calib"
    assert main(["calibrate", "--session", str(session_file), "--out", str(out),
                 "--no-report", "--no-gate"]) == 0
    return out


def no_output(out: Path) -> None:
    assert not out.exists() or not [p for p in out.rglob("*") if p.is_file()], \
        sorted(out.rglob("*"))


# ----------------------------------------------------------------------------- bags


def test_truncated_mcap(good_bag: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = (good_bag / "good.mcap").read_bytes()
    (tmp_path / "t.mcap").write_bytes(data[: len(data) // 2])
    code, err = calibrate_bag(tmp_path / "t.mcap", tmp_path / "out", capsys)
    assert_error(code, err, 1, r"t\.mcap", "truncated or corrupt", "re-record or re-copy")
    no_output(tmp_path / "out")


def test_zero_byte_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "z.mcap").write_bytes(b"")
    code, err = calibrate_bag(tmp_path / "z.mcap", tmp_path / "out", capsys)
    assert_error(code, err, 1, r"zero-byte", "re-record or re-copy")
    no_output(tmp_path / "out")


def test_wrong_magic(good_bag: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = (good_bag / "good.mcap").read_bytes()
    (tmp_path / "m.mcap").write_bytes(b"NOTMCAP!" + data[8:])
    code, err = calibrate_bag(tmp_path / "m.mcap", tmp_path / "out", capsys)
    assert_error(code, err, 1, r"magic is invalid", "re-record or re-copy")
    no_output(tmp_path / "out")


def test_chunk_index_claiming_a_terabyte_is_refused_before_reading(
        good_bag: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = good_bag / "good.mcap"
    data = bytearray(path.read_bytes())
    with path.open("rb") as fh:
        ci = make_reader(fh).get_summary().chunk_indexes[0]
    old = struct.pack("<QQ", ci.compressed_size, ci.uncompressed_size)
    at = data.rindex(old)  # in the chunk index of the summary section
    data[at:at + 16] = struct.pack("<QQ", ci.compressed_size, 10**12)
    (tmp_path / "bomb.mcap").write_bytes(data)
    t0 = time.perf_counter()
    code, err = calibrate_bag(tmp_path / "bomb.mcap", tmp_path / "out", capsys)
    assert_error(code, err, 1, r"claims 1000000000000 bytes uncompressed",
                 "decompression bomb", "re-record or re-copy")
    assert time.perf_counter() - t0 < 5
    no_output(tmp_path / "out")


def _lying_bomb(path: Path, zeros: int) -> Path:
    """A rosbags-written bag (CRC 0) whose first chunk declares its true size but holds a
    zstd frame of that chunk followed by ``zeros`` zero bytes (a real decompression bomb)."""
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    def bomb(raw: bytes) -> bytes:
        c = zstandard.ZstdCompressor(level=1).compressobj()
        parts = [c.compress(raw)]
        block = bytes(2**20)
        for _ in range(zeros // len(block)):
            parts.append(c.compress(block))
        parts.append(c.flush())
        return b"".join(parts)

    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with writer:
        writer.storage.compressor = bomb  # type: ignore[union-attr]
        conns = {t: writer.add_connection(t, IMAGE_TYPE, typestore=jazzy_typestore())
                 for t in (LEFT, RIGHT)}
        for k in range(4):
            for t in (LEFT, RIGHT):
                m = image_raw(t, T0 + k * 33_333_333)
                writer.write(conns[t], m.log_time_ns, m.data)
    return path


def test_chunk_that_decompresses_beyond_its_declared_size_is_refused_without_allocating(
        tmp_path: Path) -> None:
    bag = _lying_bomb(tmp_path / "lying", 1024 * 2**20)  # 1 GiB of zeros in ~40 kB
    assert sum(f.stat().st_size for f in bag.iterdir()) < 2**20
    # A fresh process, so that its peak RSS tells whether the gigabyte was allocated. Its
    # VmHWM, not ru_maxrss: Linux carries ru_maxrss over from the forking parent (this
    # pytest process, large after the rendering tests) across exec.
    code = ("import re, sys\nfrom calib_ros.cli.main import main\n"
            f"rc = main(['calibrate', '--bag', {str(bag)!r}, '--workers', '1', '--no-progress',"
            f" '--no-report', *{BOARD!r}])\n"
            "peak = int(re.search(r'VmHWM:\\s+(\\d+)', open('/proc/self/status').read())[1])\n"
            "print(f'PEAK_KB {peak}', file=sys.stderr)\nsys.exit(rc)\n")
    proc = subprocess.run([PY, "-c", code], capture_output=True, text=True, timeout=90)
    assert_error(proc.returncode, proc.stderr, 1, r"decompresses to more than the \d+ bytes",
                 "corrupt or hostile", "re-record or re-copy")
    peak_mb = int(re.search(r"PEAK_KB (\d+)", proc.stderr).group(1)) / 1024
    assert peak_mb < 600, f"peak RSS {peak_mb:.0f} MB: the bomb was decompressed"


@pytest.mark.parametrize("where", [0.1, 0.5, 0.9])
def test_flipped_byte_in_a_chunk_is_a_checksum_error(
        good_bag: Path, tmp_path: Path, where: float, capsys: pytest.CaptureFixture[str]) -> None:
    path = good_bag / "good.mcap"
    data = bytearray(path.read_bytes())
    with path.open("rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    ci = chunks[int(where * len(chunks))]
    at = ci.chunk_start_offset + ci.chunk_length - int(ci.compressed_size * (1 - where)) - 1
    data[at] ^= 0x40
    (tmp_path / "flip.mcap").write_bytes(data)
    code, err = calibrate_bag(tmp_path / "flip.mcap", tmp_path / "out", capsys)
    assert_error(code, err, 1, rf"checksum mismatch in chunk at offset {ci.chunk_start_offset}",
                 "corrupt", "re-copy")
    no_output(tmp_path / "out")


def test_bags_written_here_carry_verifiable_crcs(good_bag: Path) -> None:
    with (good_bag / "good.mcap").open("rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        assert sum(1 for _ in reader.iter_messages()) == 16  # the mcap library validates
        summary = reader.get_summary()
    with (good_bag / "good.mcap").open("rb") as fh:
        fh.seek(summary.chunk_indexes[0].chunk_start_offset + 1 + 8 + 24)
        assert struct.unpack("<I", fh.read(4))[0] != 0  # chunk CRC present
    meta = (good_bag / "metadata.yaml").read_text()
    for field in ("version: 9", "storage_identifier: mcap", "relative_file_paths",
                  "type_description_hash", "offered_qos_profiles", "ros_distro"):
        assert field in meta


def test_unknown_message_type_on_the_image_topic(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    string = jazzy_typestore().types["std_msgs/msg/String"](data="not an image")
    msgs = [RawMessage(LEFT, "std_msgs/msg/String", T0,
                       bytes(jazzy_typestore().serialize_cdr(string, "std_msgs/msg/String"))),
            image_raw(RIGHT, T0)]
    bag = write_messages_bag(tmp_path / "typ", msgs)
    code, err = calibrate_bag(bag, tmp_path / "out", capsys)
    assert_error(code, err, 1, r"std_msgs/msg/String", "not an image")
    no_output(tmp_path / "out")


@pytest.mark.parametrize(("fields", "patterns"), [
    ({"data": bytes(48 * 64 - 10)}, (r"holds 3062 bytes but height\*step", "truncated")),
    ({"step": 32, "data": bytes(48 * 32)}, (r"step 32 is shorter than a row", "fix the publisher")),
    ({"encoding": "yuv422"}, (r"unsupported image encoding 'yuv422'", "convert the images")),
    ({"height": 24, "width": 32}, (r"size", "resolution|split the bag|separately")),
], ids=["data_vs_height_step", "step_too_short", "unsupported_encoding", "size_change"])
def test_bad_image_fields_in_a_bag(tmp_path: Path, fields: dict[str, Any],
                                   patterns: tuple[str, ...],
                                   capsys: pytest.CaptureFixture[str]) -> None:
    # From frame 3 on: calibrate reads frames sparsely (it skips ahead between the pairs
    # it examines), so a size change is caught at the next frame read after it.
    bag = stereo_bag(tmp_path / "bad", {k: fields for k in range(3, 6)})
    code, err = calibrate_bag(bag, tmp_path / "out", capsys)
    assert_error(code, err, 1, *patterns)
    no_output(tmp_path / "out")


# ----------------------------------------------------------------------------- YAML


def _track(calib: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    bag = ROOT / "bags" / "tracking_aruco"
    code, _out, err = cli(["track", "--bag", str(bag), "--calibration", str(calib),
                           "--bodies", str(bag / "bodies.yaml"),
                           "--csv", str(tmp_path / "csv")], capsys)
    return code, err


def _edited_calibration(calib_dir: Path, tmp_path: Path, old: str, new: str) -> Path:
    out = tmp_path / "edited"
    out.mkdir()
    for f in ("left.yaml", "right.yaml", "stereo.yaml"):
        (out / f).write_text((calib_dir / f).read_text())
    text = (out / "left.yaml").read_text()
    assert re.search(old, text), old
    (out / "left.yaml").write_text(re.sub(old, new, text, count=1))
    return out


@pytest.mark.parametrize(("old", "new", "patterns"), [
    (r"data: \[(\d)", r"data: [.nan, \1", (r"left\.yaml", "NaN or Inf|must be 3 x 3")),
    (r"data: \[[^,]+", "data: [.inf", (r"left\.yaml", "NaN or Inf", "recalibrate")),
    (r"image_width: 640\n", "image_width: 640\nimage_width: 320\n",
     (r"left\.yaml", "duplicate key 'image_width'")),
    (r"camera_matrix:\n  rows: 3\n  cols: 3\n  data: \[([^,]+), ([^,]+), ([^,]+), ",
     r"camera_matrix:\n  rows: 3\n  cols: 3\n  data: [\1, \2, ",
     (r"left\.yaml", r"camera_matrix must be 3 x 3 with 9 numbers")),
], ids=["nan", "inf", "duplicate_key", "wrong_shape"])
def test_bad_calibration_yaml(calib_dir: Path, tmp_path: Path, old: str, new: str,
                              patterns: tuple[str, ...],
                              capsys: pytest.CaptureFixture[str]) -> None:
    code, err = _track(_edited_calibration(calib_dir, tmp_path, old, new), tmp_path, capsys)
    assert_error(code, err, 1, *patterns)
    no_output(tmp_path / "csv")


def test_yaml_that_constructs_python_objects_is_refused_and_runs_nothing(
        calib_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    marker = tmp_path / "pwned"
    payload = f"camera_name: !!python/object/apply:os.system ['touch {marker}']\n"
    calib = _edited_calibration(calib_dir, tmp_path, r"camera_name: .*\n", payload)
    code, err = _track(calib, tmp_path, capsys)
    assert_error(code, err, 1, r"left\.yaml", "invalid YAML", "python/object")
    assert not marker.exists()


def test_yaml_alias_bomb_is_refused_at_once(calib_dir: Path, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    lines = ["a0: &a0 [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]"]
    lines += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 10)}]" for i in range(1, 10)]
    calib = _edited_calibration(calib_dir, tmp_path, r"^", "\n".join(lines) + "\n")
    t0 = time.perf_counter()
    code, err = _track(calib, tmp_path, capsys)
    assert_error(code, err, 1, r"left\.yaml", r"alias \*a0 is not allowed")
    assert time.perf_counter() - t0 < 5  # expanded, it would be 10^9 numbers


def test_calibration_files_say_what_produced_them(calib_dir: Path) -> None:
    from calib_ros import __version__

    for name in ("left.yaml", "right.yaml", "stereo.yaml"):
        head = {m.group(1): m.group(2) for m in re.finditer(
            r"^# (\w+): (.*)$", (calib_dir / name).read_text(), re.M)}
        assert head["generator"] == f"calib_ros {__version__}"
        assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\+00:00", head["date"])
        assert "chessboard" in head["board"] and "9" in head["board"]
        assert head["model"] == "plumb_bob"
        assert head["views"] == "14"
        assert 0 < float(head["rms_px"]) < 0.3  # 0.1 px noise
    assert read_camera_yaml(calib_dir / "left.yaml").width == SIZE[0]  # comments are ignored


# ----------------------------------------------------------------------------- CSV, sessions


@pytest.mark.parametrize(("text", "patterns"), [
    ("plane,u,v,X,Y,Z\nXY,12.5,abc,0.1,0.2,0\n", (r"line 2, column v: 'abc' is not a number",)),
    ("XY,1,2,3,4,0\rXY,1,2\r", (r"line 2: expected 6 fields",)),
], ids=["non_numeric", "bare_carriage_returns"])
def test_bad_points_csv(tmp_path: Path, text: str, patterns: tuple[str, ...],
                        capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "p.csv").write_text(text, newline="")
    code, _out, err = cli(["calibrate-points", str(tmp_path / "p.csv"), "--method", "trihedral",
                           "--image-size", "640", "480", "--out", str(tmp_path / "out")], capsys)
    assert_error(code, err, 1, *patterns)
    no_output(tmp_path / "out")


@pytest.mark.parametrize("version", [0, 2, 99])
def test_session_from_another_version(session_file: Path, tmp_path: Path, version: int,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    doc = json.loads(session_file.read_text())
    doc["version"] = version
    (tmp_path / "s.json").write_text(json.dumps(doc))
    code, _out, err = cli(["calibrate", "--session", str(tmp_path / "s.json"),
                           "--out", str(tmp_path / "out")], capsys)
    assert_error(code, err, 1, rf"version {version}", "re-run with --save-session|upgrade")
    no_output(tmp_path / "out")


def test_quality_gate_refusal_exits_2_and_writes_nothing(session_file: Path, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    # The synthetic views leave the right image's right edge uncovered.
    code, _out, err = cli(["calibrate", "--session", str(session_file),
                           "--out", str(tmp_path / "out"), "--no-report"], capsys)
    assert_error(code, err, 2, r"refused by the quality gate", "poor coverage",
                 "cover the right edge")
    no_output(tmp_path / "out")


def test_too_few_views_is_refused_with_exit_code_2(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "few.json"
    save_session(path, session_from_pairs(synthetic_pairs(2), chessboard(9, 6, 0.025)))
    code, _out, err = cli(["calibrate", "--session", str(path), "--out", str(tmp_path / "out"),
                           "--no-report"], capsys)
    assert_error(code, err, 2, r"view")
    no_output(tmp_path / "out")


# ----------------------------------------------------------------------------- output paths


@pytest.mark.parametrize("name", ["../escape", "/etc/calib", "a/../../b", "..", ""])
def test_camera_name_cannot_leave_the_output_folder(session_file: Path, tmp_path: Path,
                                                    name: str,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "nest" / "out"
    code, _out, err = cli(["calibrate", "--session", str(session_file), "--out", str(out),
                           "--left-name", name or "ok", "--right-name", name, "--no-report",
                           "--no-gate"], capsys)
    assert_error(code, err, 1, r"camera name .* is not allowed", "no '\\.\\.'")
    assert sorted(p for p in tmp_path.rglob("*") if p.is_file()) == []


def test_body_name_cannot_leave_the_csv_folder(calib_dir: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    bag = ROOT / "bags" / "tracking_aruco"
    bodies = (bag / "bodies.yaml").read_text()
    first = re.search(r"name: (\w+)", bodies).group(1)
    (tmp_path / "b.yaml").write_text(bodies.replace(f"name: {first}", "name: ../../escape", 1))
    code, _out, err = cli(["track", "--bag", str(bag), "--calibration", str(bag),
                           "--bodies", str(tmp_path / "b.yaml"),
                           "--csv", str(tmp_path / "csv" / "inner")], capsys)
    assert_error(code, err, 1, r"body name '\.\./\.\./escape' is not allowed")
    assert not (tmp_path / "escape.csv").exists() and not (tmp_path / "csv").exists()


def test_output_folder_under_a_regular_file(session_file: Path, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "file").write_text("x")
    code, _out, err = cli(["calibrate", "--session", str(session_file),
                           "--out", str(tmp_path / "file" / "out"), "--no-report",
                           "--no-gate"], capsys)
    assert_error(code, err, 1, r"file/out", "choose another")


def test_output_folder_in_proc_is_refused(session_file: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    code, _out, err = cli(["calibrate", "--session", str(session_file),
                           "--out", "/proc/calib_ros_out", "--no-report", "--no-gate"], capsys)
    assert_error(code, err, 1, r"/proc/calib_ros_out", "choose another")


@pytest.mark.parametrize(("errno_", "reason"), [(28, "no space left on device"),
                                                (30, "read-only filesystem")])
def test_full_or_read_only_disk_leaves_no_partial_file(
        session_file: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, errno_: int,
        reason: str, capsys: pytest.CaptureFixture[str]) -> None:
    import calib_ros.io.atomic as atomic

    calls = {"n": 0}
    real = os.replace

    def failing_replace(src: Any, dst: Any) -> None:
        calls["n"] += 1
        if calls["n"] == 2:  # the second file: the first is in place already
            raise OSError(errno_, os.strerror(errno_))
        real(src, dst)

    monkeypatch.setattr(atomic.os, "replace", failing_replace)
    out = tmp_path / "out"
    code, _out, err = cli(["calibrate", "--session", str(session_file), "--out", str(out),
                           "--no-report", "--no-gate"], capsys)
    assert_error(code, err, 1, reason, "choose another output path")
    files = sorted(p.name for p in out.iterdir())
    assert files == ["left.yaml"]  # complete (atomic) and no temporary left behind
    assert read_camera_yaml(out / "left.yaml").width == SIZE[0]


def test_process_killed_while_writing_leaves_no_half_file(tmp_path: Path) -> None:
    target = tmp_path / "big.bin"
    code = ("import sys\nfrom calib_ros.io.atomic import atomic_write_bytes\n"
            f"atomic_write_bytes({str(target)!r}, bytes(range(256)) * (400 * 2**20 // 256))\n")
    proc = subprocess.Popen([PY, "-c", code])
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:  # kill once the temporary file is growing
            tmps = list(tmp_path.glob(".big.bin.*.tmp"))
            if tmps and tmps[0].stat().st_size > 2**20:
                break
            time.sleep(0.005)
        else:
            pytest.fail("the writer never started")
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        proc.kill()
    assert not target.exists()  # never a half file under the final name
    leftovers = list(tmp_path.glob(".big.bin.*.tmp"))
    assert all(p.name.startswith(".") for p in leftovers)  # only a hidden temporary


def test_two_writers_to_one_output_folder(session_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "shared"
    cmd = [PY, "-m", "calib_ros", "calibrate", "--session", str(session_file), "--out", str(out),
           "--no-report", "--no-gate"]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    results = [(p.wait(timeout=90), p.stderr.read()) for p in procs]
    for code, err in results:
        assert "Traceback" not in err
        assert code == 0 or (code == 1 and "error: " in err), err
    assert any(code == 0 for code, _ in results)
    assert sorted(p.name for p in out.iterdir()) == ["left.yaml", "right.yaml", "stereo.yaml"]
    for side in ("left", "right"):
        assert read_camera_yaml(out / f"{side}.yaml").camera_name == side
    R, _T = read_stereo_yaml(out / "stereo.yaml")
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
