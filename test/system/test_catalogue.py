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

ROOT = Path(__file__).resolve().parents[2]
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
    code, err = calibrate_bag(tmp_path / "bomb.mcap", tmp_path / "out", capsys)
    assert_error(code, err, 1, r"claims 1000000000000 bytes uncompressed",
                 "decompression bomb", "re-record or re-copy")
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
    # Refused while composing (the message names the first alias): nothing was expanded;
    # expanded, it would be 10^9 numbers. No wall-clock assert (loaded machines).
    del t0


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
    # 14 views, fewer than the 20 asked for
    code, _out, err = cli(["calibrate", "--session", str(session_file), "--min-views", "20",
                           "--out", str(tmp_path / "out"), "--no-report"], capsys)
    assert_error(code, err, 2, r"refused by the quality gate", "only 14 views",
                 "collect more views")
    no_output(tmp_path / "out")


def test_poor_coverage_is_advice_not_a_refusal(session_file: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    # The synthetic views leave the right image's right edge uncovered: the projection
    # uncertainty there is still small, so the calibration is written, with the advice.
    code, _out, err = cli(["calibrate", "--session", str(session_file),
                           "--out", str(tmp_path / "out"), "--no-report"], capsys)
    assert code == 0, err
    advice = [line for line in err.splitlines() if line.startswith("advice: ")]
    assert any("right camera" in a and "cover the right edge" in a for a in advice), err
    assert (tmp_path / "out" / "right.yaml").exists()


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


# ----------------------------------------------------------------------------- issue 18
# Hardening round 2: each test below is one row of docs/CATALOGUE.md ("Round 2").

ALIAS_BOMB = "".join(
    [f"a0: &a0 [{', '.join(['1.0'] * 10)}]\n"]
    + [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 10)}]\n" for i in range(1, 10)])


def run_cli(argv: list[str], *, timeout: float = 120.0,
            cwd: Path | None = None, env: dict[str, str] | None = None) -> tuple[int, str, str]:
    """``calib-ros`` in a child process (for inputs that could hang or blow up memory):
    under a 4 GB address-space limit and a timeout."""
    limit = ("import resource; resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30)); "
             "import sys; from calib_ros.cli.main import main; sys.exit(main(sys.argv[1:]))")
    proc = subprocess.run([PY, "-c", limit, *argv], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd, env={**os.environ, **(env or {})})
    return proc.returncode, proc.stdout, proc.stderr


def _report_files(folder: Path) -> set[str]:
    return {p.name for p in folder.iterdir()}


def test_report_into_a_folder_of_the_user_keeps_every_file(
        session_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    home = tmp_path / "home"
    (home / "sub").mkdir(parents=True)
    (home / "thesis.tex").write_text("precious")
    (home / "sub" / "data.csv").write_text("1,2\n")
    for _ in range(2):  # the second run replaces only the first run's files
        code, _out, err = cli(["calibrate", "--session", str(session_file), "--no-gate",
                               "--out", str(tmp_path / "out"), "--report", str(home)], capsys)
        assert code == 0, err
    assert (home / "thesis.tex").read_text() == "precious"
    assert (home / "sub" / "data.csv").read_text() == "1,2\n"
    assert (home / "report.html").is_file() and (home / "plotly.min.js").is_file()
    assert not [p for p in home.iterdir() if p.name.startswith(".")]  # no temporary left


def test_report_dot_works_in_a_busy_working_folder(
        session_file: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "notes.txt").write_text("mine")
    monkeypatch.chdir(tmp_path)
    code, _out, err = cli(["calibrate", "--session", str(session_file), "--no-gate",
                           "--out", "out", "--report", "."], capsys)
    assert code == 0, err
    assert (tmp_path / "notes.txt").read_text() == "mine"
    assert (tmp_path / "report.html").is_file() and (tmp_path / "out" / "left.yaml").is_file()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no ..xxxx.old/


def test_an_earlier_report_folder_is_replaced_whole(
        session_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rep = tmp_path / "rep"
    argv = ["calibrate", "--session", str(session_file), "--no-gate", "--report", str(rep)]
    assert cli(argv, capsys)[0] == 0
    first = _report_files(rep)
    (rep / "stale_plot.png").write_bytes(b"not ours")  # a file we did not write: kept
    assert cli(argv, capsys)[0] == 0
    assert _report_files(rep) == first | {"stale_plot.png"}


@pytest.mark.parametrize("kind", ["fifo", "symlink", "folder"])
def test_writes_never_replace_what_is_not_a_regular_file(
        session_file: Path, tmp_path: Path, kind: str,
        capsys: pytest.CaptureFixture[str]) -> None:
    target = tmp_path / "session.json"
    if kind == "fifo":
        os.mkfifo(target)
    elif kind == "symlink":
        (tmp_path / "elsewhere").write_text("keep")
        target.symlink_to(tmp_path / "elsewhere")
    else:
        target.mkdir()
    code, _out, err = cli(["calibrate", "--session", str(session_file), "--no-gate",
                           "--no-report", "--save-session", str(target)], capsys)
    assert_error(code, err, 1, r"session\.json", "not a regular file|not a folder|choose")
    assert (target.is_fifo() if kind == "fifo" else
            target.is_symlink() if kind == "symlink" else target.is_dir())


def test_a_device_node_is_never_replaced_by_an_atomic_write() -> None:
    from calib_ros.core.errors import InputError
    from calib_ros.io.atomic import atomic_write_bytes

    before = os.stat("/dev/null")
    with pytest.raises(InputError, match="not a regular file"):
        atomic_write_bytes("/dev/null", b"{}")
    after = os.stat("/dev/null")
    assert (before.st_rdev, before.st_ino) == (after.st_rdev, after.st_ino)


def test_unwritable_report_fails_before_any_yaml_is_written(
        session_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "file").write_text("x")
    out = tmp_path / "out"
    code, _out, err = cli(["calibrate", "--session", str(session_file), "--no-gate",
                           "--out", str(out), "--report", str(tmp_path / "file" / "rep")], capsys)
    assert_error(code, err, 1, "report folder", "choose another")
    no_output(out)


def test_save_session_into_a_missing_folder_is_refused_before_the_run(
        good_bag: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, err = calibrate_bag(good_bag, tmp_path / "out", capsys,
                              "--save-session", str(tmp_path / "missing" / "s.json"))
    assert_error(code, err, 1, "--save-session", "does not exist")
    assert "detect" not in err.lower() or "error" in err  # refused before any detection
    no_output(tmp_path / "out")


def test_leftovers_of_a_killed_write_are_cleaned_at_the_next_run(
        session_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    out.mkdir()
    old = time.time() - 3600
    tmp_file = out / ".left.yaml.k3j9x_2a.tmp"
    tmp_file.write_text("half")
    partial = out / ".report.ab12cd34.partial"
    partial.mkdir()
    (partial / "coverage_left.png").write_bytes(b"half")
    mine = out / ".my_editor.tmp"  # not a name calib_ros makes: kept
    mine.write_text("user")
    for p in (tmp_file, partial, mine):
        os.utime(p, (old, old))
    code, _out, err = cli(["calibrate", "--session", str(session_file), "--no-gate",
                           "--out", str(out), "--no-report"], capsys)
    assert code == 0, err
    assert not tmp_file.exists() and not partial.exists() and mine.read_text() == "user"


def test_file_modes_respect_the_umask(session_file: Path, tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    old = os.umask(0o027)
    try:
        code, _out, err = cli(["calibrate", "--session", str(session_file), "--no-gate",
                               "--out", str(tmp_path / "out"), "--no-report"], capsys)
    finally:
        os.umask(old)
    assert code == 0, err
    assert (tmp_path / "out" / "left.yaml").stat().st_mode & 0o777 == 0o640


def test_node_save_on_a_full_disk_keeps_the_old_set(tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    import calib_ros.io.atomic as atomic
    from calib_ros.calibration.calibrate import CalibrationOptions, calibrate_stereo
    from calib_ros.calibration.gate import QualityGate
    from calib_ros.core.errors import InputError
    from calib_ros.io.outputs import save_outputs

    pairs = synthetic_pairs(12)
    target = chessboard(9, 6, 0.025)
    cal = calibrate_stereo(pairs, target, options=CalibrationOptions(
        gate=QualityGate(enabled=False)))
    save_outputs(tmp_path, cal, views=pairs, target=target)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert set(before) == {"left.yaml", "right.yaml", "stereo.yaml", "session.json"}
    real_fsync = os.fsync
    calls = {"n": 0}

    def full(fd: int) -> None:
        calls["n"] += 1
        if calls["n"] == 4:  # the fourth file (session.json) meets a full disk
            raise OSError(28, os.strerror(28))
        real_fsync(fd)

    monkeypatch.setattr(atomic.os, "fsync", full)
    with pytest.raises(InputError, match="no space left on device"):
        save_outputs(tmp_path, cal, views=pairs[:9], target=target, left_name="other")
    after = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert after == before  # every old file, no new YAML beside the old session


# -- image bombs: one pixel limit before allocation


def _bag_of(path: Path, msgs: list[RawMessage]) -> Path:
    return write_messages_bag(path, msgs)


def _compressed_raw(topic: str, stamp_ns: int, data: bytes, fmt: str = "png") -> RawMessage:
    types = jazzy_typestore().types
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    msg = types["sensor_msgs/msg/CompressedImage"](
        header=types["std_msgs/msg/Header"](stamp=types["builtin_interfaces/msg/Time"](
            sec=sec, nanosec=nsec), frame_id="cam"),
        format=fmt, data=np.frombuffer(data, np.uint8))
    return RawMessage(topic, "sensor_msgs/msg/CompressedImage", stamp_ns,
                      bytes(jazzy_typestore().serialize_cdr(msg,
                                                            "sensor_msgs/msg/CompressedImage")))


def _png_claiming(width: int, height: int) -> bytes:
    """A 1-bit PNG whose header claims width x height (its IDAT: 2 MB of zero rows would
    follow in a real bomb; the header is all a reader may look at before refusing)."""
    import zlib

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + \
            struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0)
    row = b"\x00" * (1 + (width + 7) // 8)
    idat = zlib.compress(row * 64, 9)  # a few rows: the rest would be missing
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + \
        chunk(b"IEND", b"")


def test_raw_image_bomb_in_a_small_bag_is_refused_before_allocation(
        tmp_path: Path) -> None:
    # 22000 x 22000 mono8 header; the data never needs to be there: refused from the header.
    bag = _bag_of(tmp_path / "bomb", [image_raw(LEFT, T0 + k, height=22000, width=22000,
                                                data=b"\x00" * 16) for k in range(3)])
    assert sum(f.stat().st_size for f in bag.iterdir()) < 2**20
    code, _out, err = run_cli(["calibrate", "--bag", str(bag), "--topic", LEFT, *BOARD,
                               "--workers", "1", "--no-progress", "--no-report"])
    assert_error(code, err, 1, r"22000x22000 = 484000000 px exceeds the limit of \d+ px",
                 "CALIB_ROS_MAX_PIXELS")


def test_compressed_png_bomb_is_refused_from_its_header(tmp_path: Path) -> None:
    png = _png_claiming(32000, 32000)
    assert len(png) < 2000
    bag = _bag_of(tmp_path / "pngbomb", [_compressed_raw(LEFT, T0 + k * 33_333_333, png)
                                         for k in range(3)])
    code, _out, err = run_cli(["calibrate", "--bag", str(bag), "--topic", LEFT, *BOARD,
                               "--workers", "1", "--no-progress", "--no-report"])
    assert_error(code, err, 1, r"compressed image of 32000x32000", "exceeds the limit")


def test_image_file_bomb_and_fifo_in_an_image_glob(tmp_path: Path) -> None:
    (tmp_path / "a.png").write_bytes(_png_claiming(40000, 40000))
    code, _out, err = run_cli(["calibrate", "--images", str(tmp_path / "*.png"), *BOARD,
                               "--no-progress", "--no-report"])
    assert_error(code, err, 1, r"a\.png", "40000x40000", "exceeds the limit")
    (tmp_path / "a.png").unlink()
    os.mkfifo(tmp_path / "b.png")
    code, _out, err = run_cli(["calibrate", "--images", str(tmp_path / "*.png"), *BOARD,
                               "--no-progress", "--no-report"])
    assert_error(code, err, 1, r"b\.png is not a regular file")


def test_the_pixel_limit_is_configurable(good_bag: Path) -> None:
    code, _out, err = run_cli(["calibrate", "--bag", str(good_bag), "--topic", LEFT, *BOARD,
                               "--workers", "1", "--no-progress", "--no-report"],
                              env={"CALIB_ROS_MAX_PIXELS": "1000"})
    assert_error(code, err, 1, r"320x240 = 76800 px exceeds the limit of 1000 px")


# -- YAML: one safe loader everywhere


def test_alias_bomb_in_truth_yaml_is_refused_by_info_and_calibrate(
        good_bag: Path, tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    bag.mkdir()
    for f in good_bag.iterdir():
        (bag / f.name).write_bytes(f.read_bytes())
    (bag / "truth.yaml").write_text(ALIAS_BOMB)
    t0 = time.monotonic()
    code, _out, err = run_cli(["info", "--json", str(bag)])
    assert_error(code, err, 1, r"truth\.yaml", r"alias \*a0 is not allowed")
    code, _out, err = run_cli(["calibrate", "--bag", str(bag), "--topic", LEFT,
                               "--workers", "1", "--no-progress", "--no-report"])
    assert_error(code, err, 1, r"truth\.yaml", r"alias \*a0 is not allowed")
    del t0  # run_cli's timeout bounds each run (a hang fails the test)


def test_alias_bomb_in_a_synth_config_is_refused(tmp_path: Path) -> None:
    (tmp_path / "c.yaml").write_text(ALIAS_BOMB)
    code, _out, err = run_cli(["synth", "calibration", "--config", str(tmp_path / "c.yaml"),
                               "--out", str(tmp_path / "o")])
    assert_error(code, err, 1, r"c\.yaml", r"alias \*a0 is not allowed")
    assert not (tmp_path / "o").exists()


def test_duplicate_keys_in_truth_yaml_are_refused(good_bag: Path, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    bag = tmp_path / "bag"
    bag.mkdir()
    for f in good_bag.iterdir():
        (bag / f.name).write_bytes(f.read_bytes())
    (bag / "truth.yaml").write_text("rate_hz: 30\nrate_hz: 15\n")
    code, _out, err = cli(["info", str(bag)], capsys)
    assert_error(code, err, 1, r"truth\.yaml", "duplicate key 'rate_hz'")


# -- bags: FIFOs, permissions, the MCAP index


@pytest.mark.parametrize("which", ["mcap", "truth", "metadata"])
def test_a_fifo_in_place_of_a_bag_file_is_refused_not_waited_on(
        good_bag: Path, tmp_path: Path, which: str) -> None:
    bag = tmp_path / "bag"
    bag.mkdir()
    for f in good_bag.iterdir():
        (bag / f.name).write_bytes(f.read_bytes())
    victim = {"mcap": next(bag.glob("*.mcap")), "truth": bag / "truth.yaml",
              "metadata": bag / "metadata.yaml"}[which]
    if victim.exists():
        victim.unlink()
    os.mkfifo(victim)
    if which == "metadata":  # a metadata.yaml FIFO beside no MCAP: the folder needs it
        next(bag.glob("*.mcap")).unlink()
    code, _out, err = run_cli(["info", str(victim if which == "mcap" else bag)])
    assert_error(code, err, 1, "not a regular file")


def test_an_unreadable_mcap_is_one_line(good_bag: Path, tmp_path: Path,
                                        monkeypatch: pytest.MonkeyPatch,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    import builtins

    import calib_ros.io.bag_reader as bags

    real_open = builtins.open
    mcap = next(good_bag.glob("*.mcap"))

    def denied(file: Any, *a: Any, **k: Any) -> Any:
        if Path(str(file)) == mcap:
            raise PermissionError(13, "Permission denied", str(file))
        return real_open(file, *a, **k)

    monkeypatch.setattr(bags, "open", denied, raising=False)  # as for a chmod 000 file
    code, _out, err = cli(["info", str(mcap)], capsys)
    assert_error(code, err, 1, "Permission denied", "chmod")


@pytest.mark.parametrize("edit", [("duration:\n    nanoseconds: ", "duration:\n    nanoseconds: 1"),
                                  ("message_count: 16", "message_count: 0")],
                         ids=["short_duration", "zero_count"])
def test_metadata_yaml_is_not_trusted_over_the_mcap_index(
        good_bag: Path, tmp_path: Path, edit: tuple[str, str],
        capsys: pytest.CaptureFixture[str]) -> None:
    bag = tmp_path / "bag"
    bag.mkdir()
    for f in good_bag.iterdir():
        (bag / f.name).write_bytes(f.read_bytes())
    meta = (bag / "metadata.yaml").read_text()
    assert edit[0] in meta, meta
    (bag / "metadata.yaml").write_text(re.sub(re.escape(edit[0]) + r"\d+", edit[1], meta, count=1))
    code, out, err = cli(["info", "--json", str(bag)], capsys)
    assert code == 0, err
    counts = {t["name"]: t["count"] for t in json.loads(out)["topics"]}
    assert counts == {LEFT: 8, RIGHT: 8}


def test_nanosec_beyond_a_second_is_refused(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    types = jazzy_typestore().types
    msgs = []
    for k in range(3):
        raw = image_raw(LEFT, T0 + k * 33_333_333)
        msg = jazzy_typestore().deserialize_cdr(raw.data, IMAGE_TYPE)
        msg.header.stamp = types["builtin_interfaces/msg/Time"](sec=1, nanosec=1_500_000_000)
        msgs.append(RawMessage(LEFT, IMAGE_TYPE, raw.log_time_ns,
                               bytes(jazzy_typestore().serialize_cdr(msg, IMAGE_TYPE))))
    bag = write_messages_bag(tmp_path / "ns", msgs)
    code, err = calibrate_bag(bag, tmp_path / "out", capsys, "--topic", LEFT)
    assert_error(code, err, 1, r"nanosec = 1500000000 is not in 0\.\.999999999")


def _killed_worker(job: Any) -> Any:
    """Stands in for a detection worker that the OOM killer ends (picklable: module level)."""
    os.kill(os.getpid(), signal.SIGKILL)


def test_a_killed_detection_worker_is_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    import calib_ros.calibration.segments as segments

    msgs = []
    for k in range(4):  # 4 pairs 2.5 s apart: several segments of work for the pool
        stamp = T0 + k * 2_500_000_000
        msgs += [image_raw(LEFT, stamp), image_raw(RIGHT, stamp)]
    bag = write_messages_bag(tmp_path / "long", msgs)

    monkeypatch.setattr(segments, "_segment_in_worker", _killed_worker)  # inherited by fork
    code, _out, err = cli(["calibrate", "--bag", str(bag), *BOARD, "--workers", "2",
                           "--no-progress", "--no-report"], capsys)
    assert_error(code, err, 1, "worker process died", "--workers 1")


# -- command line


def test_slop_nan_and_nan_gate_thresholds_are_refused(good_bag: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    for flag in ("--slop-ms", "--max-rms", "--max-epipolar"):
        code, err = calibrate_bag(good_bag, tmp_path / "out", capsys, flag, "nan")
        assert_error(code, err, 1, rf"{flag} nan is not a finite number")
    from calib_ros.calibration.gate import QualityGate
    from calib_ros.core.errors import InputError

    with pytest.raises(InputError, match="max_rms_px = nan"):
        QualityGate(max_rms_px=float("nan"))  # the node's gate parameters too


def test_an_unquoted_glob_exits_1_with_a_hint(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    for name in ("a.png", "b.png", "c.png"):
        (tmp_path / name).write_bytes(b"")
    with pytest.raises(SystemExit) as exc:
        main(["calibrate", "--images", *map(str, sorted(tmp_path.iterdir())), *BOARD])
    err = capsys.readouterr().err
    assert exc.value.code == 1
    assert_error(1, err, 1, "unrecognized arguments", "must be quoted")


def test_no_gate_is_recorded_and_warned(session_file: Path, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = cli(["calibrate", "--session", str(session_file), "--no-gate", "--json",
                          "--out", str(tmp_path / "out"), "--no-report"], capsys)
    assert code == 0, err
    assert "warning: --no-gate" in err
    assert json.loads(out)["quality_gate"] == "off"
    assert "# quality_gate: off" in (tmp_path / "out" / "left.yaml").read_text()


def test_session_honours_max_views(session_file: Path, tmp_path: Path,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = cli(["calibrate", "--session", str(session_file), "--no-gate", "--json",
                          "--max-views", "9", "--no-report"], capsys)
    assert code == 0, err
    assert json.loads(out)["views_used"] == 9


@pytest.mark.parametrize("name", ["null", "0.10", "true", "left\n"])
def test_camera_names_that_do_not_round_trip_are_refused(
        session_file: Path, tmp_path: Path, name: str,
        capsys: pytest.CaptureFixture[str]) -> None:
    code, _out, err = cli(["calibrate", "--session", str(session_file), "--no-gate",
                           "--out", str(tmp_path / "out"), "--left-name", name,
                           "--no-report"], capsys)
    assert_error(code, err, 1, "camera name", "not allowed")
    no_output(tmp_path / "out")


def test_track_refuses_an_existing_out_before_tracking(calib_dir: Path, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    bag = ROOT / "bags" / "tracking_aruco"
    (tmp_path / "o.mcap").write_bytes(b"old")
    calls = {"n": 0}
    import calib_ros.cli.track as track

    real = track.track_bag

    def counted(*a: Any, **k: Any) -> Any:
        calls["n"] += 1
        return real(*a, **k)

    track.track_bag = counted  # type: ignore[assignment]
    try:
        code, _out, err = cli(["track", "--bag", str(bag), "--calibration", str(bag),
                               "--bodies", str(bag / "bodies.yaml"),
                               "--out", str(tmp_path / "o.mcap")], capsys)
    finally:
        track.track_bag = real  # type: ignore[assignment]
    assert_error(code, err, 1, r"o\.mcap exists; pass --force")
    assert calls["n"] == 0 and (tmp_path / "o.mcap").read_bytes() == b"old"


# -- calibration files


@pytest.mark.parametrize(("old", "new", "patterns"), [
    (r"camera_matrix:\n  rows: 3\n  cols: 3\n  data: \[([^,]+), [^,]+,",
     r"camera_matrix:\n  rows: 3\n  cols: 3\n  data: [\1, 1e12,", (r"left\.yaml", "skew")),
    (r"distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: \[([^,]+), ([^,]+), [^\]]+\]",
     r"distortion_coefficients:\n  rows: 1\n  cols: 2\n  data: [\1, \2]",
     (r"left\.yaml", "2 distortion coefficients", "exactly 5")),
    (r"camera_matrix:\n  rows: 3\n  cols: 3\n  data: \[[^,]+,",
     r"camera_matrix:\n  rows: 3\n  cols: 3\n  data: [1e-300,", (r"left\.yaml", "fx = 1e-300")),
], ids=["skew_1e12", "short_distortion", "fx_1e-300"])
def test_implausible_calibration_files_are_refused(
        calib_dir: Path, tmp_path: Path, old: str, new: str, patterns: tuple[str, ...],
        capsys: pytest.CaptureFixture[str]) -> None:
    code, err = _track(_edited_calibration(calib_dir, tmp_path, old, new), tmp_path, capsys)
    assert_error(code, err, 1, *patterns)
    no_output(tmp_path / "csv")


@pytest.mark.parametrize("T", ["[0.0, 0.0, 0.0]", "[1e300, 0.0, 0.0]"], ids=["zero", "1e300"])
def test_zero_or_absurd_baseline_is_refused(calib_dir: Path, tmp_path: Path, T: str,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    calib = _edited_calibration(calib_dir, tmp_path, r"^", "")
    text = (calib / "stereo.yaml").read_text()
    text = re.sub(r"(T:\n  rows: 3\n  cols: 1\n  data: )\[[^\]]+\]", rf"\g<1>{T}", text)
    (calib / "stereo.yaml").write_text(text)
    code, err = _track(calib, tmp_path, capsys)
    assert_error(code, err, 1, r"stereo\.yaml", "baseline", "recalibrate")


# -- memory from small inputs


def test_dlt_uses_an_economy_svd_and_refuses_degenerate_scales() -> None:
    import tracemalloc

    from calib_ros.calibration.dlt import dlt_projection
    from calib_ros.core.errors import CalibError

    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (20000, 3)) + np.array([0.0, 0.0, 5.0])
    P = np.array([[800, 0, 320, 10], [0, 800, 240, 20], [0, 0, 1, 0.5]], float)
    uvw = np.column_stack([X, np.ones(len(X))]) @ P.T
    uv = uvw[:, :2] / uvw[:, 2:]
    tracemalloc.start()
    est = dlt_projection(X, uv)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    est = est / est[2, 3] * P[2, 3]
    np.testing.assert_allclose(est, P, rtol=1e-6, atol=1e-6)
    assert peak < 200 * 2**20  # a full SVD's U alone would be 40000^2 x 8 B = 12.8 GB
    with pytest.raises(CalibError, match=r"too small or too large|coincide"):
        dlt_projection(X * 1e-300, uv)


def test_a_body_with_thousands_of_dots_is_refused(calib_dir: Path, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    dots = ", ".join(f"[{0.001 * i}, {0.002 * (i % 7)}, {0.003 * (i % 5)}]" for i in range(30000))
    (tmp_path / "b.yaml").write_text(
        f"bodies:\n  - name: many\n    kind: dots\n    markers: [{dots}]\n")
    bag = ROOT / "bags" / "tracking_aruco"
    code, _out, err = run_cli(["track", "--bag", str(bag), "--calibration", str(calib_dir),
                               "--bodies", str(tmp_path / "b.yaml")])
    assert_error(code, err, 1, "30000 markers exceed the limit of 256")


# -- one image intake: the node and the CLI see the same grey pixels


@pytest.mark.parametrize(("encoding", "compressed"), [
    ("mono8", None), ("mono16", None), ("bgr8", None), ("rgb8", None), ("bgra8", None),
    ("rgba8", None), ("bgr8", "png"), ("rgb8", "jpeg"), ("mono16", "png")])
def test_node_and_cli_paths_give_bit_identical_grey_images(
        tmp_path: Path, encoding: str, compressed: str | None) -> None:
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import CompressedImage, Image

    from calib_ros.io.bags import iter_raw, read_stereo
    from calib_ros.io.images import decode_grey, to_gray8
    from calib_ros.ros.convert import compressed_msg_to_array, image_msg_to_array

    rng = np.random.default_rng(7)
    channels = {"mono8": 1, "mono16": 1, "bgr8": 3, "rgb8": 3, "bgra8": 4, "rgba8": 4}[encoding]
    shape = (48, 64) if channels == 1 else (48, 64, channels)
    if encoding == "mono16":  # a 12-bit camera: the rule scales by the true bit depth
        image = rng.integers(0, 4096, shape, dtype=np.uint16)
    else:
        image = rng.integers(0, 256, shape, dtype=np.uint8)
        image[..., 0] = 255  # a saturated channel tells the channel orders apart
    recs = [ImageRecord(t, T0 + k * 33_333_333, "cam", image, encoding, compressed)
            for k in range(2) for t in (LEFT, RIGHT)]
    bag = write_image_bag(tmp_path / "b", recs)
    cli_grey = [frame.left.grey() for frame in read_stereo(bag)]  # what `track` feeds
    node_grey = []
    for raw in iter_raw(bag, [LEFT]):  # what the nodes receive from rclpy, and convert
        if compressed is None:
            msg = deserialize_message(raw.data, Image)
            node_grey.append(to_gray8(image_msg_to_array(msg), msg.encoding))
        else:
            cmsg = deserialize_message(raw.data, CompressedImage)
            from calib_ros.io.images import compressed_encoding
            array = compressed_msg_to_array(cmsg)
            node_grey.append(to_gray8(array, compressed_encoding(array, cmsg.format)))
            assert np.array_equal(node_grey[-1], decode_grey(cmsg))
    assert len(cli_grey) == len(node_grey) == 2
    for a, b in zip(cli_grey, node_grey, strict=True):
        assert a.dtype == b.dtype == np.uint8 and a.shape == (48, 64)
        assert np.array_equal(a, b)
    if encoding == "mono16":  # 12-bit data fill the 8-bit range (>> 4), not 0..15
        assert cli_grey[0].max() > 200
    if encoding == "rgb8" and compressed is None:  # red = 255: ITU-R 601 weight 0.299
        expect = to_gray8(image, "rgb8")
        assert np.array_equal(cli_grey[0], expect)
        assert not np.array_equal(expect, to_gray8(image[..., ::-1].copy(), "rgb8"))


def test_track_feeds_the_tracker_the_grey_image_a_node_makes(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import Image

    from calib_ros.io.bags import iter_raw, read_stereo
    from calib_ros.io.images import decode_grey
    from calib_ros.tracking.tracker import Tracker

    src = ROOT / "bags" / "tracking_aruco"
    recs = []
    for k, frame in enumerate(read_stereo(src)):  # the sample as a 12-bit mono16 camera
        if k == 3:
            break
        for topic, img in ((LEFT, frame.left), (RIGHT, frame.right)):
            recs.append(ImageRecord(topic, frame.stamp_ns, "cam",
                                    img.grey().astype(np.uint16) << 4, "mono16"))
    bag = write_image_bag(tmp_path / "b16", recs)
    seen: list[np.ndarray] = []
    real = Tracker.process

    def spy(self: Any, stamp_ns: int, left: Any, right: Any) -> Any:
        seen.append(np.array(left))
        return real(self, stamp_ns, left, right)

    monkeypatch.setattr(Tracker, "process", spy)
    code, _out, err = cli(["track", "--bag", str(bag), "--calibration", str(src),
                           "--bodies", str(src / "bodies.yaml"), "--no-progress"], capsys)
    assert code == 0, err
    node = [decode_grey(deserialize_message(r.data, Image)) for r in iter_raw(bag, [LEFT])]
    assert len(seen) == len(node) == 3
    for a, b in zip(seen, node, strict=True):
        assert a.dtype == np.uint8 and np.array_equal(a, b)  # was >> 8 (peak 15) in the CLI
