"""Property-based tests (hypothesis) of the parsers, converters and the math.

Deterministic in CI (``derandomize=True``, fixed ``max_examples``); ``bench/fuzz_long.py``
runs the same properties (the :data:`PROPERTIES` registry) with random seeds for minutes.

Parsers may only raise their own error class (never KeyError, TypeError, numpy or
yaml exceptions) and, when they accept an input, return something that is right.
"""

from __future__ import annotations

import json
import math
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from calib_ros.calibration.homography import fit_homography
from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import (
    CalibrationFileError,
    DegenerateGeometryError,
    ImageFormatError,
    InputError,
    SessionError,
)
from calib_ros.core.observations import Detection
from calib_ros.core.results import CameraInfoData
from calib_ros.core.rotation import (
    gibbs_to_matrix,
    matrix_to_gibbs,
    matrix_to_quaternion,
    matrix_to_rotvec,
    quaternion_to_matrix,
    rotation_angle,
    rotvec_to_matrix,
)
from calib_ros.core.targets import chessboard
from calib_ros.core.triangulate import triangulate_points
from calib_ros.io.camera_yaml import camera_info_from_yaml, camera_info_to_yaml
from calib_ros.io.images import ENCODINGS, encoding_info, image_to_array
from calib_ros.io.pairing import StereoSynchronizer
from calib_ros.io.points_csv import parse_points_csv
from calib_ros.io.session import load_session, save_session, session_from_pairs

#: test name -> (undecorated property, its strategies); bench/fuzz_long.py re-runs these.
PROPERTIES: dict[str, tuple[Callable[..., None], dict[str, st.SearchStrategy[Any]]]] = {}


def prop(max_examples: int, **strategies: st.SearchStrategy[Any]
         ) -> Callable[[Callable[..., None]], Callable[..., None]]:
    """Register a property and return it as a deterministic CI test."""
    def wrap(fn: Callable[..., None]) -> Callable[..., None]:
        PROPERTIES[fn.__name__] = (fn, strategies)
        return settings(derandomize=True, max_examples=max_examples, deadline=None,
                        database=None, suppress_health_check=list(HealthCheck))(
            given(**strategies)(fn))
    return wrap


# ----------------------------------------------------------------------------- mutations

#: Snippets that break parsers in interesting ways, inserted at random places.
TOKENS = ("\n", ":", ": ", "- ", "[", "]", "{", "}", ",", "'", '"', "#", "&a ", "*a", "!!",
          "!!python/object/apply:os.system ['true']", "!!binary AAAA", ".nan", ".inf",
          "-.inf", "1e309", "-1", "0", "NaN", "null", "~", "true", "\t", "\x00", "\ufeff",
          "image_width: 1\n", "data: [1, 2]", "rows: 9", "<<: *a", "%YAML 1.1\n", "---\n",
          "...\n", "\\", "\r\n", "1,2,3,4,5,6\n", "XY,", "inf", "nan", '"views": []',
          '"version": 2', "null", "[[1, 2]]", "{}", "1" * 400)

EDIT = st.tuples(st.floats(0.0, 1.0), st.sampled_from(("delete", "insert", "replace", "token")),
                 st.text(max_size=3), st.sampled_from(TOKENS), st.integers(1, 40))
EDITS = st.lists(EDIT, min_size=1, max_size=6)


def mutate(text: str, edits: list[tuple[float, str, str, str, int]]) -> str:
    """Apply random edits (delete a span, insert text or a token, replace a span)."""
    for where, op, chars, token, span in edits:
        i = int(where * len(text))
        if op == "delete":
            text = text[:i] + text[i + span:]
        elif op == "insert":
            text = text[:i] + chars + text[i:]
        elif op == "replace":
            text = text[:i] + chars + text[i + len(chars):]
        else:
            text = text[:i] + token + text[i:]
    return text


# ----------------------------------------------------------------------------- camera YAML

_INFO = CameraInfoData(
    width=640,
    height=480,
    distortion_model="plumb_bob",
    D=np.array([-0.2, 0.05, 0.001, -0.001, 0.0]),
    K=np.array([[600.0, 0, 320], [0, 605, 240], [0, 0, 1]]),
    R=np.eye(3),
    P=np.array([[600.0, 0, 320, 0], [0, 605, 240, 0], [0, 0, 1, 0]]),
    camera_name="left",
)
VALID_YAML = camera_info_to_yaml(_INFO, provenance={"board": "chessboard 9x6 0.025 m"})


def _check_yaml(text: str) -> None:
    try:
        info = camera_info_from_yaml(text)
    except CalibrationFileError:
        return
    # Accepted: a usable camera (finite, right shapes).
    cam = info.camera
    assert cam.K.shape == (3, 3) and np.isfinite(cam.K).all() and np.isfinite(cam.D).all()
    assert info.width > 0 and info.height > 0
    assert np.asarray(info.P).shape == (3, 4) and np.asarray(info.R).shape == (3, 3)


@prop(400, text=st.text(max_size=300))
def test_camera_yaml_arbitrary_text_is_a_calibration_file_error_or_a_camera(text: str) -> None:
    _check_yaml(text)


@prop(800, edits=EDITS)
def test_camera_yaml_mutated_valid_file_is_a_calibration_file_error_or_a_camera(
    edits: list[Any],
) -> None:
    _check_yaml(mutate(VALID_YAML, edits))


# ----------------------------------------------------------------------------- points CSV

VALID_CSV = "plane,u,v,X,Y,Z\n" + "".join(
    f"{p},{100 + 7 * k:.3f},{200 - 3 * k:.3f},{x},{y},{z}\n"
    for k, (p, x, y, z) in enumerate(
        [("XY", 0.1, 0.2, 0), ("XY", 0.2, 0.1, 0), ("XZ", 0.1, 0, 0.2), ("YZ", 0, 0.1, 0.3)]
    )
)


def _check_csv(text: str) -> None:
    try:
        pts = parse_points_csv(text)
    except InputError as err:
        assert "\n" not in str(err).strip() or "line" in str(err)  # names the line
        return
    assert len(pts) > 0
    assert np.isfinite(pts.image_points).all() and np.isfinite(pts.object_points).all()
    assert pts.image_points.shape == (len(pts), 2) and pts.object_points.shape == (len(pts), 3)


@prop(400, text=st.text(max_size=300))
def test_points_csv_arbitrary_text_is_an_input_error_or_finite_points(text: str) -> None:
    _check_csv(text)


@prop(600, edits=EDITS)
def test_points_csv_mutated_valid_file_is_an_input_error_or_finite_points(edits: list[Any]) -> None:
    _check_csv(mutate(VALID_CSV, edits))


# ----------------------------------------------------------------------------- sessions

_TMP = Path(tempfile.mkdtemp(prefix="calib_ros_fuzz_"))
_TARGET = chessboard(5, 4, 0.03)


def _valid_session_text() -> str:
    ids = _TARGET.point_ids
    uv = np.column_stack([np.linspace(50, 400, len(ids)), np.linspace(60, 300, len(ids))])
    pairs = [
        (
            Detection(uv + k, ids, (640, 480), 12.5, 1_700_000_000 + k),
            Detection(uv - k, ids, (640, 480), float("nan"), 1_700_000_000 + k),
        )
        for k in range(2)
    ]
    path = _TMP / "valid.json"
    save_session(path, session_from_pairs(pairs, _TARGET, stats={"kept": 2}))
    return path.read_text(encoding="utf-8")


VALID_SESSION = _valid_session_text()


def _check_session(text: str) -> None:
    path = _TMP / "mutated.json"
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    try:
        session = load_session(path)
    except SessionError:
        return
    for left, right in session.pairs:
        for det in (left, right):
            if det is None:
                continue
            assert np.isfinite(det.image_points).all()
            assert len(det.point_ids) == len(det.image_points) == len(set(det.point_ids.tolist()))


@prop(600, edits=EDITS)
def test_session_mutated_valid_file_is_a_session_error_or_a_valid_session(edits: list[Any]) -> None:
    _check_session(mutate(VALID_SESSION, edits))


_JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c, max_size=4),
    max_leaves=12,
)


@prop(
    400,
    key=st.sampled_from(
        ("format", "version", "board", "image_size", "views", "stats", "source", "detector")
    ),
    value=_JSON,
)
def test_session_with_any_json_value_in_a_field_is_a_session_error_or_valid(
    key: str, value: Any
) -> None:
    doc = json.loads(VALID_SESSION)
    doc[key] = value
    _check_session(json.dumps(doc))


# ----------------------------------------------------------------------------- images


@prop(
    1000,
    encoding=st.sampled_from((*ENCODINGS, "yuv422", "", "MONO8", "8UC1x")),
    height=st.integers(-2, 12),
    width=st.integers(-2, 12),
    pad=st.integers(-8, 8),
    extra=st.integers(-6, 6),
    big=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_image_to_array_is_an_image_format_error_or_the_right_pixels(
    encoding: str, height: int, width: int, pad: int, extra: int, big: bool, seed: int
) -> None:
    try:
        info = encoding_info(encoding)
    except ImageFormatError:
        info = None
    item = np.dtype(info.dtype).itemsize if info else 1
    channels = info.channels if info else 1
    step = max(width, 0) * channels * item + pad
    n = max(height, 0) * max(step, 0) + extra
    data = np.random.default_rng(seed).integers(0, 256, max(n, 0), dtype=np.uint8).tobytes()

    class Msg:
        pass

    msg = Msg()
    msg.encoding, msg.height, msg.width, msg.step = encoding, height, width, step
    msg.is_bigendian, msg.data = int(big), data
    try:
        array = image_to_array(msg)
    except ImageFormatError:
        valid = info is not None and height > 0 and width > 0 and pad >= 0 and extra == 0
        assert not valid, "a well-formed image was refused"
        return
    assert info is not None and pad >= 0 and extra == 0
    # Reference: row by row, pixel by pixel, from the raw bytes.
    dt = np.dtype(info.dtype).newbyteorder(">" if big and item > 1 else "<")
    rows = [
        np.frombuffer(data[r * step : r * step + width * channels * item], dtype=dt)
        for r in range(height)
    ]
    expected = np.stack(rows).astype(info.dtype).reshape(array.shape)
    assert array.shape[:2] == (height, width)
    assert np.array_equal(array, expected)


# ----------------------------------------------------------------------------- pairing

STREAM = st.lists(st.tuples(st.sampled_from((0, 1)), st.integers(0, 400)), max_size=120)


@prop(600, events=STREAM, slop=st.integers(0, 20), max_pending=st.integers(1, 8))
def test_pairing_pairs_within_slop_uses_each_message_once_and_stays_bounded(
    events: list[tuple[int, int]], slop: int, max_pending: int
) -> None:
    sync: StereoSynchronizer[int] = StereoSynchronizer(slop_ns=slop, max_pending=max_pending)
    pairs = []
    for k, (side, stamp) in enumerate(events):
        add = sync.add_left if side == 0 else sync.add_right
        pairs += add(stamp, k)
        left, right = sync.pending
        assert left <= max_pending and right <= max_pending  # bounded memory
    pairs += sync.flush()
    used = [p.left for p in pairs] + [p.right for p in pairs]
    assert len(used) == len(set(used))  # each message at most once
    for p in pairs:
        assert abs(p.left_stamp_ns - p.right_stamp_ns) <= slop
        assert events[p.left] == (0, p.left_stamp_ns) and events[p.right] == (1, p.right_stamp_ns)
    st_ = sync.stats
    n_left = sum(1 for s, _ in events if s == 0)
    n_right = len(events) - n_left
    # Every message is accounted for: paired, unmatched, or dropped from a full queue.
    assert st_.matched == len(pairs)
    assert (
        2 * st_.matched + st_.unmatched_left + st_.unmatched_right + st_.dropped == n_left + n_right
    )


# ----------------------------------------------------------------------------- math

FINITE = {"allow_nan": False, "allow_infinity": False}


@prop(
    500,
    f=st.floats(200, 2000),
    aspect=st.floats(0.9, 1.1),
    k1=st.floats(-0.3, 0.3),
    k2=st.floats(-0.1, 0.1),
    p=st.tuples(st.floats(-0.002, 0.002), st.floats(-0.002, 0.002)),
    xy=st.tuples(st.floats(-0.5, 0.5), st.floats(-0.4, 0.4)),
    z=st.floats(0.2, 20),
)
def test_projection_then_unprojection_returns_the_ray(
    f: float,
    aspect: float,
    k1: float,
    k2: float,
    p: tuple[float, float],
    xy: tuple[float, float],
    z: float,
) -> None:
    cam = CameraModel(
        (1280, 720), [[f, 0, 640], [0, f * aspect, 360], [0, 0, 1]], [k1, k2, p[0], p[1], 0.0]
    )
    X = np.array([[xy[0] * z, xy[1] * z, z]])
    # Only where the distortion is monotonic along the ray (a real lens' valid field).
    r = np.linspace(0, np.hypot(*xy), 50)
    radial = r * (1 + k1 * r**2 + k2 * r**4)
    if np.any(np.diff(radial) <= 0):
        return
    uv = cam.project(X)
    ray = cam.undistort_points(uv)
    assert np.allclose(ray[0], xy, atol=1e-9 + 1e-7 * np.hypot(*xy))


ROTVEC = st.tuples(*[st.floats(-1, 1, **FINITE)] * 3).filter(lambda v: np.linalg.norm(v) > 1e-9)


@prop(500, axis=ROTVEC, angle=st.floats(0.0, np.pi - 1e-3))
def test_rotation_parametrizations_round_trip(
    axis: tuple[float, float, float], angle: float
) -> None:
    v = np.asarray(axis) / np.linalg.norm(axis) * angle
    R = rotvec_to_matrix(v)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1)
    assert np.allclose(rotvec_to_matrix(matrix_to_rotvec(R)), R, atol=1e-10)
    q = matrix_to_quaternion(R)
    assert np.isclose(np.linalg.norm(q), 1, atol=1e-12)
    assert np.allclose(quaternion_to_matrix(q), R, atol=1e-10)
    assert np.allclose(quaternion_to_matrix(-q), R, atol=1e-10)  # q and -q: one rotation
    assert math.isclose(rotation_angle(R), angle, abs_tol=1e-7)
    try:
        g = matrix_to_gibbs(R)
    except DegenerateGeometryError:
        assert angle > np.pi - 2e-4
        return
    assert np.allclose(g, np.tan(angle / 2) * v / max(angle, 1e-300), rtol=1e-6, atol=1e-9)
    assert np.allclose(gibbs_to_matrix(g), R, atol=1e-9)


@example(seed=33868, scale=0.01, shift=(8.0, 0.0))  # found by bench/fuzz_long.py
@prop(
    200,
    seed=st.integers(0, 2**16),
    scale=st.floats(0.01, 100),
    shift=st.tuples(st.floats(-10, 10), st.floats(-10, 10)),
)
def test_homography_fit_is_invariant_to_scaling_and_translating_the_plane(
    seed: int, scale: float, shift: tuple[float, float]
) -> None:
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.2, 0.2, (12, 2))
    R = rotvec_to_matrix(rng.uniform(-0.5, 0.5, 3))
    t = np.array([*rng.uniform(-0.1, 0.1, 2), rng.uniform(0.5, 2.0)])
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    H_true = K @ np.column_stack([R[:, 0], R[:, 1], t])
    uv_h = np.column_stack([xy, np.ones(12)]) @ H_true.T
    uv = uv_h[:, :2] / uv_h[:, 2:] + rng.normal(0, 0.3, (12, 2))
    # The similarity S maps plane coordinates x' = s x + c; then H' = H S^-1.
    S = np.array([[scale, 0, shift[0]], [0, scale, shift[1]], [0, 0, 1]])
    xy2 = xy * scale + np.asarray(shift)
    H1 = fit_homography(xy, uv).H
    H2 = fit_homography(xy2, uv).H

    def apply(H: np.ndarray, p: np.ndarray) -> np.ndarray:
        q = np.column_stack([p, np.ones(len(p))]) @ H.T
        return q[:, :2] / q[:, 2:]

    probe = rng.uniform(-0.25, 0.25, (20, 2))
    # Coordinates of size |shift| whose spread is 0.4 * scale lose about
    # log10(|shift| / (0.4 scale)) digits of double precision before any normalization
    # can act (fuzz_long found 4.6e-6 px at scale 0.01, shift 8): allow for that.
    digits_lost = 1.0 + float(np.hypot(*shift)) / (0.4 * scale)
    assert np.allclose(
        apply(H1, probe), apply(H2, probe * scale + np.asarray(shift)), atol=1e-7 * digits_lost
    )
    H2_back = H2 @ S
    assert np.allclose(
        H2_back / np.linalg.norm(H2_back) * np.sign(H2_back[2, 2]),
        H1 / np.linalg.norm(H1) * np.sign(H1[2, 2]),
        atol=1e-8 * digits_lost,
    )


@prop(
    150,
    seed=st.integers(0, 2**16),
    rv=st.tuples(*[st.floats(-3, 3, **FINITE)] * 3),
    shift=st.tuples(*[st.floats(-5, 5, **FINITE)] * 3),
)
def test_triangulation_moves_with_a_rigid_motion_of_the_world(
    seed: int, rv: tuple[float, float, float], shift: tuple[float, float, float]
) -> None:
    rng = np.random.default_rng(seed)
    cam = CameraModel((640, 480), [[600, 0, 320], [0, 600, 240], [0, 0, 1]], [-0.1, 0.02, 0, 0, 0])
    poses = [
        (np.eye(3), np.zeros(3)),
        (rotvec_to_matrix(np.array([0.0, -0.1, 0.0])), np.array([-0.2, 0.0, 0.01])),
    ]
    X = np.column_stack(
        [rng.uniform(-0.2, 0.2, 8), rng.uniform(-0.15, 0.15, 8), rng.uniform(0.8, 2.0, 8)]
    )
    uv = [cam.project_world(R, t, X) + rng.normal(0, 0.2, (8, 2)) for R, t in poses]
    # World moved by x' = M x + s: camera poses become (R M^T, t - R M^T s).
    M = rotvec_to_matrix(np.asarray(rv))
    s = np.asarray(shift)
    moved = [(R @ M.T, t - R @ M.T @ s) for R, t in poses]
    a = triangulate_points([cam, cam], poses, uv)
    b = triangulate_points([cam, cam], moved, uv)
    assert np.allclose(b.points, a.points @ M.T + s, atol=1e-7)
    # Covariances rotate with the world: C' = M C M^T.
    assert np.allclose(b.covariance, M @ a.covariance @ M.T, atol=1e-10, rtol=1e-5)
