"""Scenes: a rig, a target, a motion and render options, turned into frames and truth.

:class:`CalibrationScene` is what ``calib-ros synth calibration`` renders; it can
be rebuilt from a truth.yaml (:func:`scene_from_truth`) to re-render any frame
pixel-exactly: frame ``i`` of camera ``c`` draws its noise from
``np.random.default_rng([seed, i, c])``, independent of the other frames.

Targets beyond the planar boards of ``calib_ros.core.targets`` are built here as
functions returning a :class:`~calib_ros.core.targets.Target`; the renderer needs
no change for them (e.g. :func:`trihedral`, METHODS.md section 4).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib_ros.core.errors import InputError
from calib_ros.core.rotation import rotvec_to_matrix
from calib_ros.core.targets import Target, trihedral
from calib_ros.io.bags import ImageRecord
from calib_ros.io.truth import CornerTruth, FrameTruth, Truth
from calib_ros.synth.render import RenderOptions, render_view, visible_corners
from calib_ros.synth.rig import StereoRig
from calib_ros.synth.trajectory import Trajectory

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: First header stamp of synthetic bags: 2023-11-14T22:13:20Z (ns since the epoch).
START_NS = 1_700_000_000_000_000_000
LEFT_TOPIC = "/stereo/left/image_raw"
RIGHT_TOPIC = "/stereo/right/image_raw"


def stereo_records(scene: CalibrationScene | Any) -> Iterator[ImageRecord]:
    """Bag records of a stereo scene in log-time order (left then right of each frame).

    ``scene`` has ``len``, ``render_frame(i) -> (left, right)``, ``left_stamps_ns``,
    ``right_stamps_ns``, ``rig`` (frame ids), ``topics`` and ``options.encoding``; frames
    are rendered lazily, one at a time.
    """
    enc = scene.options.encoding
    for i in range(len(scene)):
        left, right = scene.render_frame(i)
        pair = [ImageRecord(scene.topics["left"], int(scene.left_stamps_ns[i]),
                            scene.rig.left_frame_id, left, enc),
                ImageRecord(scene.topics["right"], int(scene.right_stamps_ns[i]),
                            scene.rig.right_frame_id, right, enc)]
        pair.sort(key=lambda r: r.stamp_ns)
        yield from pair


def frame_rng(seed: int, index: int, camera: int) -> np.random.Generator:
    """Noise generator of frame ``index`` of camera ``camera`` (0 left, 1 right)."""
    return np.random.default_rng([int(seed), int(index), int(camera)])


def frame_stamps(n_frames: int, rate_hz: float, *, seed: int, jitter_ms: float = 0.0,
                 start_ns: int = START_NS) -> tuple[IntArray, IntArray]:
    """Left and right header stamps (ns).

    Left stamps are ``start_ns + round(i * 1e9 / rate_hz)``; right stamps equal them,
    or differ by a uniform offset in ``[-jitter_ms, +jitter_ms]`` (seeded).
    """
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise InputError(f"rate must be a positive frequency in Hz, got {rate_hz}")
    if not (np.isfinite(jitter_ms) and 0 <= jitter_ms < 500.0 / rate_hz):
        raise InputError(f"jitter of {jitter_ms} ms must be >= 0 and below half the frame "
                         f"period ({500.0 / rate_hz:.3f} ms) or pairs become ambiguous")
    left = start_ns + np.rint(np.arange(n_frames) * (1e9 / rate_hz)).astype(np.int64)
    right = left.copy()
    if jitter_ms > 0:
        rs = np.random.default_rng([int(seed), 0x5EED])
        right += np.rint(rs.uniform(-jitter_ms, jitter_ms, n_frames) * 1e6).astype(np.int64)
    return left, right


@dataclass(frozen=True, slots=True, eq=False, kw_only=True)
class CalibrationScene:
    """A stereo calibration sequence: everything needed to render frames and write truth.

    Attributes:
        rig: the stereo rig.
        target: the target.
        board: ``target.describe()`` (kept for truth.yaml).
        trajectory: target poses in the left camera.
        options: render options (the same for both cameras).
        seed: noise seed.
        rate_hz: frame rate.
        left_stamps_ns, right_stamps_ns: (N,) header stamps.
        topics: {"left", "right"} image topics.
    """

    rig: StereoRig
    target: Target
    board: dict[str, object]
    trajectory: Trajectory
    options: RenderOptions
    seed: int
    rate_hz: float
    left_stamps_ns: IntArray
    right_stamps_ns: IntArray
    topics: dict[str, str] = field(default_factory=lambda: {"left": LEFT_TOPIC,
                                                            "right": RIGHT_TOPIC})

    def __len__(self) -> int:
        return len(self.trajectory)

    def poses(self, index: int) -> tuple[tuple[FloatArray, FloatArray],
                                         tuple[FloatArray, FloatArray]]:
        """((R, t) of the target in the left camera, (R, t) in the right camera)."""
        R = rotvec_to_matrix(self.trajectory.rvecs[index])
        t = np.asarray(self.trajectory.tvecs[index], float)
        return (R, t), self.rig.right_pose(R, t)

    def render_frame(self, index: int) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
        """Left and right images of frame ``index`` (uint8, see :func:`render_view`)."""
        (Rl, tl), (Rr, tr) = self.poses(index)
        left = render_view(self.rig.left, self.target, Rl, tl, options=self.options,
                           rng=frame_rng(self.seed, index, 0))
        right = render_view(self.rig.right, self.target, Rr, tr, options=self.options,
                            rng=frame_rng(self.seed, index, 1))
        return left, right

    def frame_truth(self, index: int) -> FrameTruth:
        """Exact visible corners of frame ``index`` in both cameras."""
        (Rl, tl), (Rr, tr) = self.poses(index)
        vl = visible_corners(self.rig.left, self.target, Rl, tl)
        vr = visible_corners(self.rig.right, self.target, Rr, tr)
        return FrameTruth(index=index, stamp_ns=int(self.left_stamps_ns[index]),
                          right_stamp_ns=int(self.right_stamps_ns[index]),
                          rvec_left_target=np.asarray(self.trajectory.rvecs[index], float).copy(),
                          t_left_target=np.asarray(self.trajectory.tvecs[index], float).copy(),
                          left=CornerTruth(vl.ids, vl.uv), right=CornerTruth(vr.ids, vr.uv))

    def truth(self) -> Truth:
        """The whole ground truth (no rendering needed)."""
        return Truth(
            left=self.rig.left,
            right=self.rig.right,
            R=self.rig.R,
            T=self.rig.T,
            board=dict(self.board),
            rate_hz=float(self.rate_hz),
            seed=int(self.seed),
            sequence=self.trajectory.name,
            frames=tuple(self.frame_truth(i) for i in range(len(self))),
            left_frame_id=self.rig.left_frame_id,
            right_frame_id=self.rig.right_frame_id,
            encoding=self.options.encoding,
            topics=dict(self.topics),
            render=self.options.to_mapping(),
        )

    def records(self) -> Iterator[ImageRecord]:
        """Bag records in log-time order (left then right of each frame), rendered lazily."""
        return stereo_records(self)


def scene_from_truth(truth: Truth) -> CalibrationScene:
    """The scene a truth file describes (to re-render its frames)."""
    from calib_ros.synth.rig import StereoRig

    rig = StereoRig(
        truth.left, truth.right, truth.R, truth.T, truth.left_frame_id, truth.right_frame_id
    )
    traj = Trajectory(
        truth.sequence,
        np.array([f.rvec_left_target for f in truth.frames]).reshape(-1, 3),
        np.array([f.t_left_target for f in truth.frames]).reshape(-1, 3),
    )
    options = RenderOptions.from_mapping({**truth.render, "encoding": truth.encoding})
    return CalibrationScene(
        rig=rig,
        target=truth.target(),
        board=dict(truth.board),
        trajectory=traj,
        options=options,
        seed=truth.seed,
        rate_hz=truth.rate_hz,
        left_stamps_ns=np.array([f.stamp_ns for f in truth.frames], dtype=np.int64),
        right_stamps_ns=np.array([f.right_stamp_ns for f in truth.frames], dtype=np.int64),
        topics=dict(truth.topics),
    )


def calibration_scene(
    rig: StereoRig,
    target: Target,
    *,
    sequence: str = "good",
    n_frames: int = 40,
    rate_hz: float = 30.0,
    seed: int = 0,
    jitter_ms: float = 0.0,
    options: RenderOptions | None = None,
) -> CalibrationScene:
    """A calibration sequence (``good``, ``fronto``, ``corner``) of ``n_frames`` frames.

    The seed perturbs the keyframes of the ``good`` and ``corner`` motions slightly,
    jitters the right stamps (``jitter_ms``) and drives the image noise.
    """
    from calib_ros.synth.trajectory import make_sequence

    if n_frames < 1:
        raise InputError(f"`frames` must be at least 1, got {n_frames}")
    traj = make_sequence(sequence, rig, target, n_frames, seed=seed)
    left, right = frame_stamps(n_frames, rate_hz, seed=seed, jitter_ms=jitter_ms)
    return CalibrationScene(
        rig=rig,
        target=target,
        board=target.describe(),
        trajectory=traj,
        options=options or RenderOptions(),
        seed=int(seed),
        rate_hz=float(rate_hz),
        left_stamps_ns=left,
        right_stamps_ns=right,
    )


__all__ = [
    "LEFT_TOPIC",
    "RIGHT_TOPIC",
    "START_NS",
    "CalibrationScene",
    "calibration_scene",
    "frame_rng",
    "frame_stamps",
    "scene_from_truth",
    "stereo_records",
    "trihedral",
]
