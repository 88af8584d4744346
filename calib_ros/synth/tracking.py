"""Tracking scenes: rigid bodies with markers on analytic trajectories, with exact kinematics.

Bodies carry ArUco fiducials (each marker a planar face whose pattern samples the
marker's OpenCV image inside a white margin) or dot markers (white discs on a black
square plate, turned towards each camera like a sphere would look). They move on smooth
analytic motions whose derivatives are written in closed form, so positions, velocities,
accelerations, angular velocities and angular accelerations are known exactly:

- :class:`PendulumMotion`: rotation theta(t) = A sin(2 pi f t + phase) about a fixed axis
  through a pivot. omega = a theta_dot, alpha = a theta_ddot, v = omega x r,
  acc = alpha x r + omega x (omega x r) with r = p - pivot.
- :class:`HelixMotion`: p(t) = c + (r cos(w t + phase), -climb t, r sin(w t + phase)) (the
  optical frame's y points down: the body climbs), orientation
  R = Rot(a1, th1) Rot(a2, th2) R0 with th_i = A_i sin(2 pi f_i t), so
  omega = a1 th1' + Rot(a1, th1) a2 th2' and
  alpha = a1 th1'' + Rot(a1, th1) a2 th2'' + th1' a1 x (Rot(a1, th1) a2) th2'.

All quantities are in the world frame = the left camera's optical frame; angular
velocity is omega with R_dot R^T = omega^ (as in :mod:`calib_ros.tracking.kinematics`).
A frame's image is rendered by :func:`calib_ros.synth.render.render_view` with a
:class:`~calib_ros.core.targets.Target` made of all markers of all bodies in that frame;
frame ``i`` of camera ``c`` draws its noise from ``np.random.default_rng([seed, i, c])``.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from calib_ros.core.errors import InputError
from calib_ros.core.rotation import matrix_to_quaternion, matrix_to_rotvec, rotvec_to_matrix
from calib_ros.core.targets import Face, Target, aruco_dictionary
from calib_ros.io.bags import ImageRecord
from calib_ros.io.truth import TRACKING_TRUTH_KIND
from calib_ros.synth.render import RenderOptions, render_view
from calib_ros.synth.rig import StereoRig
from calib_ros.synth.scenes import (
    LEFT_TOPIC,
    RIGHT_TOPIC,
    frame_rng,
    frame_stamps,
    stereo_records,
)
from calib_ros.tracking.bodies import Body, FiducialMarker, make_dot_body, make_fiducial_body

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

MARKER_KINDS = ("aruco", "dots")
DEFAULT_DICTIONARY = "DICT_4X4_50"


# ----------------------------------------------------------------------------- patterns


@dataclass(frozen=True)
class ArucoMarkerPattern:
    """One fiducial on a face: the marker (side ``square``) centred at (0, 0), white margin.

    Face coordinates (a, b) in metres, a to the right and b down the printed marker.
    """

    dictionary: str
    marker_id: int
    square: float
    margin: float = 0.0
    texture_px: int = 96
    cols: int = 2
    rows: int = 2

    @cached_property
    def _texture(self) -> NDArray[np.uint8]:
        return np.asarray(cv2.aruco.generateImageMarker(
            aruco_dictionary(self.dictionary), int(self.marker_id), int(self.texture_px)),
            dtype=np.uint8)

    @property
    def points_2d(self) -> FloatArray:
        """(4, 2) marker corners on the face (m), in OpenCV's ArUco corner order."""
        h = 0.5 * self.square
        return np.array([[-h, -h], [h, -h], [h, h], [-h, h]])

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(a_min, a_max, b_min, b_max) of the marker and its white margin (m)."""
        h = 0.5 * self.square + (self.margin or 0.25 * self.square)
        return (-h, h, -h, h)

    def sample(self, a: FloatArray, b: FloatArray) -> FloatArray:
        """Reflectance in [0, 1] at face coordinates (a, b) (m); 1 (white) off the marker.

        Args:
            a: face coordinates to the right (m), any shape.
            b: face coordinates down the marker (m), the shape of ``a``.

        Returns:
            The reflectance, the shape of ``a``.
        """
        n = self.texture_px / self.square
        col = np.floor((a + 0.5 * self.square) * n).astype(np.int64)
        row = np.floor((b + 0.5 * self.square) * n).astype(np.int64)
        inside = (col >= 0) & (col < self.texture_px) & (row >= 0) & (row < self.texture_px)
        out = np.ones(np.shape(a))
        out[inside] = self._texture[row[inside], col[inside]] / 255.0
        return out


@dataclass(frozen=True)
class DotPattern:
    """A disc of diameter ``square`` at (0, 0) on a square plate (bright: white on black)."""

    square: float
    polarity: str = "bright"
    plate: float = 1.7
    cols: int = 1
    rows: int = 1

    @property
    def points_2d(self) -> FloatArray:
        """(1, 2) the disc centre on the face (m)."""
        return np.zeros((1, 2))

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(a_min, a_max, b_min, b_max) of the square plate (m)."""
        h = 0.5 * self.plate * self.square
        return (-h, h, -h, h)

    def sample(self, a: FloatArray, b: FloatArray) -> FloatArray:
        """Reflectance 0 or 1 at face coordinates (a, b) (m): the disc or the plate.

        Args:
            a: face coordinates (m), any shape.
            b: face coordinates (m), the shape of ``a``.

        Returns:
            The reflectance, the shape of ``a`` (1 on the disc when ``polarity`` is bright).
        """
        disc = (a * a + b * b) <= (0.5 * self.square) ** 2
        return np.where(disc, 1.0, 0.0) if self.polarity == "bright" else np.where(disc, 0.0, 1.0)


# ----------------------------------------------------------------------------- motions


@dataclass(frozen=True, slots=True, eq=False)
class BodyState:
    """Exact state of a body at one instant (world = left optical frame).

    Attributes:
        R: (3, 3) rotation body to world.
        position: (3,) body origin in the world (m).
        velocity: (3,) velocity of the body origin (m/s).
        acceleration: (3,) acceleration of the body origin (m/s^2).
        angular_velocity: (3,) angular velocity in the world frame, R_dot R^T = omega^
            (rad/s).
        angular_acceleration: (3,) derivative of ``angular_velocity`` (rad/s^2, world).
    """

    R: FloatArray
    position: FloatArray
    velocity: FloatArray
    acceleration: FloatArray
    angular_velocity: FloatArray
    angular_acceleration: FloatArray


class Motion(Protocol):
    """An analytic motion: the exact state at time t (s)."""

    def state(self, t_s: float) -> BodyState:
        """The exact state at one instant.

        Args:
            t_s: time since the first frame (s).

        Returns:
            The pose and its first two derivatives.
        """
        ...

    def describe(self) -> dict[str, Any]:
        """The motion's type and parameters as JSON-ready values (for the truth file)."""
        ...


def _unit(v: Sequence[float] | FloatArray) -> FloatArray:
    a = np.asarray(v, float)
    return a / np.linalg.norm(a)


@dataclass(frozen=True, slots=True, eq=False)
class PendulumMotion:
    """Rigid pendulum: theta(t) = amplitude sin(2 pi f t + phase) about ``axis`` through ``pivot``.

    Attributes:
        pivot: (3,) point on the rotation axis (m, world).
        axis: (3,) unit rotation axis (world).
        rest_position: (3,) body origin at theta = 0 (m, world).
        R0: (3, 3) body orientation at theta = 0.
        amplitude_rad: swing amplitude (rad).
        frequency_hz: swing frequency (Hz).
        phase_rad: swing phase at t = 0 (rad).
    """

    pivot: FloatArray
    axis: FloatArray
    rest_position: FloatArray
    R0: FloatArray
    amplitude_rad: float
    frequency_hz: float
    phase_rad: float = 0.0

    def state(self, t_s: float) -> BodyState:
        """The exact state at one instant.

        Args:
            t_s: time since the first frame (s).

        Returns:
            The pose and its first two derivatives.
        """
        w = 2 * np.pi * self.frequency_hz
        ph = w * t_s + self.phase_rad
        th = self.amplitude_rad * np.sin(ph)
        thd = self.amplitude_rad * w * np.cos(ph)
        thdd = -self.amplitude_rad * w * w * np.sin(ph)
        A = rotvec_to_matrix(self.axis * th)
        r = A @ (self.rest_position - self.pivot)
        omega = self.axis * thd
        alpha = self.axis * thdd
        return BodyState(A @ self.R0, self.pivot + r, np.cross(omega, r),
                         np.cross(alpha, r) + np.cross(omega, np.cross(omega, r)), omega, alpha)

    def describe(self) -> dict[str, Any]:
        """The motion's type and parameters as JSON-ready values (R0 as a rotation vector)."""
        return {"type": "pendulum", "pivot": self.pivot.tolist(), "axis": self.axis.tolist(),
                "rest_position": self.rest_position.tolist(),
                "rotvec0": matrix_to_rotvec(self.R0).tolist(),
                "amplitude_rad": self.amplitude_rad, "frequency_hz": self.frequency_hz,
                "phase_rad": self.phase_rad}


@dataclass(frozen=True, slots=True, eq=False)
class HelixMotion:
    """Body on a helix about the optical frame's y axis, wobbling about two axes.

    Attributes:
        center: (3,) helix centre at t = 0 (m, world).
        radius_m: helix radius (m).
        rate_radps: angular rate around the helix (rad/s).
        climb_mps: upwards speed (m/s, along -y).
        R0: (3, 3) rest orientation.
        axis1: (3,) unit axis of the first wobble (world).
        axis2: (3,) unit axis of the second wobble (turned by the first).
        amp1_rad: amplitude of the first wobble (rad).
        amp2_rad: amplitude of the second wobble (rad).
        freq1_hz: frequency of the first wobble (Hz).
        freq2_hz: frequency of the second wobble (Hz).
        phase_rad: angle around the helix at t = 0 (rad).
    """

    center: FloatArray
    radius_m: float
    rate_radps: float
    climb_mps: float
    R0: FloatArray
    axis1: FloatArray
    axis2: FloatArray
    amp1_rad: float
    amp2_rad: float
    freq1_hz: float
    freq2_hz: float
    phase_rad: float = 0.0

    def state(self, t_s: float) -> BodyState:
        """The exact state at one instant.

        Args:
            t_s: time since the first frame (s).

        Returns:
            The pose and its first two derivatives.
        """
        r, w, ph = self.radius_m, self.rate_radps, self.rate_radps * t_s + self.phase_rad
        p = self.center + np.array([r * np.cos(ph), -self.climb_mps * t_s, r * np.sin(ph)])
        v = np.array([-r * w * np.sin(ph), -self.climb_mps, r * w * np.cos(ph)])
        a = np.array([-r * w * w * np.cos(ph), 0.0, -r * w * w * np.sin(ph)])

        def angle(amp: float, f: float) -> tuple[float, float, float]:
            k = 2 * np.pi * f
            return amp * np.sin(k * t_s), amp * k * np.cos(k * t_s), -amp * k * k * np.sin(k * t_s)

        th1, th1d, th1dd = angle(self.amp1_rad, self.freq1_hz)
        th2, th2d, th2dd = angle(self.amp2_rad, self.freq2_hz)
        A1 = rotvec_to_matrix(self.axis1 * th1)
        A2 = rotvec_to_matrix(self.axis2 * th2)
        b = A1 @ self.axis2
        omega = self.axis1 * th1d + b * th2d
        alpha = self.axis1 * th1dd + b * th2dd + th1d * th2d * np.cross(self.axis1, b)
        return BodyState(A1 @ A2 @ self.R0, p, v, a, omega, alpha)

    def describe(self) -> dict[str, Any]:
        """The motion's type and parameters as JSON-ready values (R0 as a rotation vector)."""
        return {"type": "helix", "center": self.center.tolist(), "radius_m": self.radius_m,
                "rate_radps": self.rate_radps, "climb_mps": self.climb_mps,
                "rotvec0": matrix_to_rotvec(self.R0).tolist(), "axis1": self.axis1.tolist(),
                "axis2": self.axis2.tolist(), "amp1_rad": self.amp1_rad,
                "amp2_rad": self.amp2_rad, "freq1_hz": self.freq1_hz,
                "freq2_hz": self.freq2_hz, "phase_rad": self.phase_rad}


# ----------------------------------------------------------------------------- bodies


def fiducial_plate(name: str, first_id: int, *, size_m: float = 0.045,
                   spacing_m: float = 0.06, dictionary: str = DEFAULT_DICTIONARY) -> Body:
    """A body with 4 fiducials on a shallow pyramid (tilted 15 degrees outwards, 1 cm relief).

    Args:
        name: body name.
        first_id: id of the first marker (the four take ``first_id`` .. ``first_id + 3``).
        size_m: marker side (m).
        spacing_m: distance between neighbouring marker centres (m).
        dictionary: cv2.aruco dictionary name.

    Returns:
        The body (``center`` point mode).
    """
    h = 0.5 * spacing_m
    markers = []
    for k, (sx, sy) in enumerate(((-1, -1), (1, -1), (1, 1), (-1, 1))):
        tilt = np.radians(15.0) * np.array([sy, -sx, 0.0]) / np.sqrt(2.0)
        z = -0.01 if k % 2 else 0.0
        markers.append(FiducialMarker(first_id + k, np.array([sx * h, sy * h, z]),
                                      rotvec_to_matrix(tilt)))
    return make_fiducial_body(name, markers, dictionary=dictionary, marker_size_m=size_m)


#: Dot layouts with distinct inter-marker distances (m), scaled per body.
_DOT_LAYOUT = np.array([[0.0, 0.0, 0.0], [0.118, 0.0, 0.0], [-0.016, 0.078, 0.0],
                        [0.023, 0.091, -0.033]])


def dot_wand(name: str, scale: float = 1.0, *, diameter_m: float = 0.014) -> Body:
    """A body with 4 dots whose 6 distances differ by at least 17 mm x scale.

    Args:
        name: body name.
        scale: size factor of the dot layout.
        diameter_m: dot diameter (m).

    Returns:
        The body, its origin at the dots' centroid.
    """
    pts = _DOT_LAYOUT * scale
    return make_dot_body(name, pts - pts.mean(axis=0), diameter_m=diameter_m)


#: Placement of the tracking scene for ``--lens equidistant`` (its focal is ~2.5x shorter
#: than the pinhole rig's): closer, and spread towards the edge of the field.
FISHEYE_DISTANCE_M = 0.45
FISHEYE_SPREAD = 1.5


def _layout(n_bodies: int, *, distance_m: float = 1.0, spread: float = 1.0) -> list[Motion]:
    """Motions: a wide pendulum and helix for 1-2 bodies, a 2x2 grid of compact ones for 3-4.

    Args:
        n_bodies: number of bodies (1 to 4).
        distance_m: the scene's depth (m): every position and path length is scaled by
            ``distance_m`` / 1 m (the layout is designed at 1 m), angles are unchanged.
        spread: lateral factor on top (x and y of every pivot, rest position and centre):
            > 1 spreads the bodies towards the edge of a wide field.
    """
    R0 = np.eye(3)
    s = float(distance_m)
    lateral = np.array([s * spread, s * spread, s])

    def at(x: float, y: float, z: float) -> FloatArray:
        return lateral * np.array([x, y, z])

    if n_bodies <= 2:
        motions: list[Motion] = [
            PendulumMotion(at(-0.2, -0.42, 1.0), _unit([0.25, 0.0, 1.0]),
                           at(-0.2, 0.0, 1.0), R0, 0.38, 0.7, 0.3),
            HelixMotion(at(0.2, 0.05, 1.05), 0.07 * s, 2 * np.pi * 0.45, 0.05 * s, R0,
                        _unit([0.0, 1.0, 0.0]), _unit([1.0, 0.0, 0.2]), 0.35, 0.25, 0.6, 0.9),
        ]
        return motions[:n_bodies]
    motions = []
    for k, (x, y) in enumerate(((-0.21, -0.15), (0.21, -0.15), (-0.21, 0.15), (0.21, 0.15))):
        if k % 2 == 0:
            motions.append(PendulumMotion(at(x, y - 0.3, 1.0), _unit([0.2, 0.1, 1.0]),
                                          at(x, y, 1.0), R0, 0.16, 0.8, k * 0.5))
        else:
            motions.append(HelixMotion(at(x, y + 0.03, 1.0), 0.04 * s, 2 * np.pi * 0.5,
                                       0.03 * s, R0, _unit([0.0, 1.0, 0.0]),
                                       _unit([1.0, 0.0, 0.0]), 0.3, 0.2, 0.7, 1.1, k * 0.4))
    return motions[:n_bodies]


def scene_bodies(markers: str, n_bodies: int) -> tuple[Body, ...]:
    """The bodies of :func:`tracking_scene`: ``aruco`` plates or ``dots`` wands.

    Args:
        markers: ``aruco`` or ``dots``.
        n_bodies: number of bodies (1 to 4).

    Returns:
        The bodies, named ``pendulum``, ``helix``, ``pendulum2``, ``helix2`` in order.

    Raises:
        InputError: unknown ``markers``.
    """
    names = ("pendulum", "helix", "pendulum2", "helix2")
    if markers == "aruco":
        return tuple(fiducial_plate(names[k], 4 * k) for k in range(n_bodies))
    if markers == "dots":
        scales = (1.0, 1.2, 0.8, 0.9)
        return tuple(dot_wand(names[k], scales[k]) for k in range(n_bodies))
    raise InputError(f"unknown marker kind {markers!r}; use one of {MARKER_KINDS}")


# ----------------------------------------------------------------------------- scene


@dataclass(frozen=True, slots=True, eq=False)
class TrackingScene:
    """Bodies on analytic motions seen by a stereo rig.

    Attributes:
        rig: the stereo rig (world = its left optical frame).
        bodies: the bodies (their model points).
        motions: one motion per body.
        markers: ``aruco`` or ``dots``.
        options: render options.
        seed: noise seed.
        rate_hz: frame rate.
        left_stamps_ns: (N,) left header stamps (ns; time 0 = the first left stamp).
        right_stamps_ns: (N,) right header stamps (ns).
        topics: {"left", "right"} image topics.
        hidden_fraction: probability that a marker is left out of one camera's image of a
            frame (an occlusion; drawn independently per frame, camera and marker from
            ``np.random.default_rng([seed, frame, camera, 1])``); the truth is unchanged.
    """

    rig: StereoRig
    bodies: tuple[Body, ...]
    motions: tuple[Motion, ...]
    markers: str
    options: RenderOptions
    seed: int
    rate_hz: float
    left_stamps_ns: IntArray
    right_stamps_ns: IntArray
    topics: dict[str, str] = field(default_factory=lambda: {"left": LEFT_TOPIC,
                                                            "right": RIGHT_TOPIC})
    hidden_fraction: float = 0.0

    def __len__(self) -> int:
        return len(self.left_stamps_ns)

    def time_s(self, index: int) -> float:
        """Time of frame ``index`` since the first frame (s).

        Args:
            index: frame index.

        Returns:
            The time (s), from the left stamps.
        """
        return float(self.left_stamps_ns[index] - self.left_stamps_ns[0]) * 1e-9

    def state(self, index: int, body: int) -> BodyState:
        """Exact state of a body at a frame.

        Args:
            index: frame index.
            body: body index (in :attr:`bodies` order).

        Returns:
            The state at the frame's left stamp.
        """
        return self.motions[body].state(self.time_s(index))

    def target(self, index: int, camera: int) -> Target:
        """All markers of a frame as faces in the world frame, for one camera.

        Args:
            index: frame index.
            camera: 0 (left) or 1 (right): the dots face this camera, and the hidden
                markers are drawn per camera.

        Returns:
            The target to render (markers hidden from this camera left out).
        """
        centre = np.zeros(3) if camera == 0 else -self.rig.R.T @ self.rig.T
        # Face.pattern (core.targets) is annotated with the board classes only; the renderer
        # uses just the Pattern protocol, which ArucoMarkerPattern and DotPattern implement.
        faces = []
        n_markers = sum(len(b.markers) if b.kind == "aruco" else len(b.points)
                        for b in self.bodies)
        hide = (np.random.default_rng([self.seed, index, camera, 1]).random(n_markers)
                < self.hidden_fraction) if self.hidden_fraction > 0 else np.zeros(n_markers,
                                                                                    bool)
        j = -1
        for b, body in enumerate(self.bodies):
            s = self.state(index, b)
            if body.kind == "aruco":
                for m in body.markers:
                    j += 1
                    if hide[j]:
                        continue
                    R = s.R @ m.R_body_marker
                    t = s.R @ (m.position - body.origin_offset_m) + s.position
                    marker = ArucoMarkerPattern(body.dictionary, m.marker_id, body.marker_size_m)
                    name = f"{body.name}/{m.marker_id}"
                    faces.append(Face(marker, R, t, name))  # type: ignore[arg-type]  # Face.pattern: boards only
            else:
                for k, p in enumerate(body.points):
                    j += 1
                    if hide[j]:
                        continue
                    X = s.R @ p + s.position
                    z = _unit(X - centre)  # the disc faces the camera (like a sphere)
                    x = _unit(np.cross([0.0, 1.0, 0.0], z))
                    dot = DotPattern(body.dot_diameter_m, body.polarity)
                    R_face = np.column_stack([x, np.cross(z, x), z])
                    faces.append(Face(dot, R_face, X, f"{body.name}/{k}"))  # type: ignore[arg-type]  # Face.pattern: boards only
        return Target("tracking", tuple(faces))

    def render_frame(self, index: int) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
        """Left and right images of a frame.

        Args:
            index: frame index.

        Returns:
            The left and right images (uint8).
        """
        left = render_view(self.rig.left, self.target(index, 0), np.eye(3), np.zeros(3),
                           options=self.options, rng=frame_rng(self.seed, index, 0))
        right = render_view(self.rig.right, self.target(index, 1), self.rig.R, self.rig.T,
                            options=self.options, rng=frame_rng(self.seed, index, 1))
        return left, right

    def records(self) -> Iterator[ImageRecord]:
        """Bag records in log-time order (left then right of each frame), rendered lazily."""
        return stereo_records(self)

    def truth_mapping(self) -> dict[str, Any]:
        """The truth.yaml content (see :func:`calib_ros.io.truth.tracking_truth_from_mapping`)."""
        from calib_ros.io.truth import camera_to_mapping
        from calib_ros.tracking.bodies import bodies_to_mapping

        frames = []
        for i in range(len(self)):
            states = {}
            for b, body in enumerate(self.bodies):
                s = self.state(i, b)
                states[body.name] = {
                    "position": s.position.tolist(),
                    "quaternion": matrix_to_quaternion(s.R).tolist(),
                    "rvec": matrix_to_rotvec(s.R).tolist(),
                    "velocity": s.velocity.tolist(), "acceleration": s.acceleration.tolist(),
                    "angular_velocity": s.angular_velocity.tolist(),
                    "angular_acceleration": s.angular_acceleration.tolist()}
            frames.append({"index": i, "stamp_ns": int(self.left_stamps_ns[i]),
                           "right_stamp_ns": int(self.right_stamps_ns[i]), "bodies": states})
        return {
            "version": 1, "kind": TRACKING_TRUTH_KIND,
            "left": camera_to_mapping(self.rig.left, self.rig.left_frame_id),
            "right": camera_to_mapping(self.rig.right, self.rig.right_frame_id),
            "stereo": {"R": self.rig.R.ravel().tolist(), "T": self.rig.T.tolist(),
                       "baseline": self.rig.baseline},
            "world_frame_id": self.rig.left_frame_id,
            "markers": self.markers, "rate_hz": float(self.rate_hz), "seed": int(self.seed),
            "encoding": self.options.encoding, "topics": dict(self.topics),
            "render": self.options.to_mapping(),
            "bodies": bodies_to_mapping(self.bodies)["bodies"],
            "motions": {body.name: m.describe() for body, m in zip(self.bodies, self.motions,
                                                                   strict=True)},
            "frames": frames,
        }


def tracking_scene(*, markers: str = "aruco", n_frames: int = 30, rate_hz: float = 30.0,
                   seed: int = 0, n_bodies: int = 2, rig: StereoRig | None = None,
                   options: RenderOptions | None = None,
                   hidden_fraction: float = 0.0, distance_m: float = 1.0,
                   spread: float = 1.0) -> TrackingScene:
    """A tracking sequence: ``n_bodies`` (1 to 4) bodies, pendulums and helices.

    Args:
        markers: ``aruco`` (4 fiducials per body, DICT_4X4_50) or ``dots`` (4 dots per body).
        n_frames: number of stereo frames (>= 1).
        rate_hz: frame rate (Hz).
        seed: seed of the image noise and of the hidden markers.
        n_bodies: 1-2 (a pendulum and a helix across the view) or 3-4 (a 2 x 2 grid).
        rig: the stereo rig (default :func:`calib_ros.synth.rig.default_rig`).
        options: render options (default: camera-like noise 1.5, blur 0.6).
        hidden_fraction: probability of hiding each marker from each camera per frame.
        distance_m: depth of the scene (m, default 1): positions and path lengths scale
            with it, e.g. closer for the short focal of a fisheye rig.
        spread: lateral factor on the bodies' positions (default 1; > 1 towards the edge
            of a wide field).

    Returns:
        The scene (rendered lazily, frame by frame).

    Raises:
        InputError: ``n_frames`` < 1, ``n_bodies`` outside 1 to 4, unknown ``markers``, a
            non-positive ``rate_hz``, ``hidden_fraction`` outside [0, 1) or a non-positive
            ``distance_m`` or ``spread``.
    """
    from calib_ros.synth.rig import default_rig

    if n_frames < 1:
        raise InputError(f"`frames` must be at least 1, got {n_frames}")
    if not 1 <= n_bodies <= 4:
        raise InputError(f"n_bodies must be 1 to 4, got {n_bodies}")
    bodies = scene_bodies(markers, n_bodies)
    left, right = frame_stamps(n_frames, rate_hz, seed=seed)
    opts = options or RenderOptions(noise_sigma=1.5, blur_sigma_px=0.6, vignetting=0.12)
    if not 0.0 <= hidden_fraction < 1.0:
        raise InputError(f"hidden_fraction must be in [0, 1), got {hidden_fraction}")
    if not (distance_m > 0 and spread > 0):
        raise InputError(f"distance_m and spread must be positive, got {distance_m}, {spread}")
    motions = _layout(n_bodies, distance_m=distance_m, spread=spread)
    return TrackingScene(rig or default_rig(), bodies, tuple(motions), markers, opts,
                         int(seed), float(rate_hz), left, right,
                         hidden_fraction=float(hidden_fraction))


__all__ = [
    "FISHEYE_DISTANCE_M",
    "FISHEYE_SPREAD",
    "MARKER_KINDS",
    "ArucoMarkerPattern",
    "BodyState",
    "DotPattern",
    "HelixMotion",
    "Motion",
    "PendulumMotion",
    "TrackingScene",
    "dot_wand",
    "fiducial_plate",
    "scene_bodies",
    "tracking_scene",
]
