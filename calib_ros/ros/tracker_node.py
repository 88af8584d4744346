"""``tracker_node``: live rigid-body tracking from two image topics.

Run standalone::

    tracker_node --ros-args -r __ns:=/stereo --params-file config/tracker.yaml

or compose it in Python (:mod:`calib_ros.ros.scripting`). A thin adapter over the ROS-free
:class:`calib_ros.tracking.tracker.Tracker` (the pipeline ``calib-ros track`` runs offline), so live
and offline results agree. Graph, relative to the node's namespace (``tracker`` =
parameter ``topic_prefix``):

- subscribes ``left/image_raw``, ``right/image_raw`` (sensor_msgs/Image, or
  CompressedImage when the topic ends in ``/compressed``), best-effort QoS so both
  best-effort and reliable publishers are received; with ``use_camera_info`` also
  ``calibrator/left/camera_info``, ``calibrator/right/camera_info``
  (sensor_msgs/CameraInfo) and ``calibrator/extrinsics`` (geometry_msgs/TransformStamped),
  latched, as a calibrator node named ``calibrator`` publishes them;
- publishes per body ``tracker/<body>/pose`` (geometry_msgs/PoseStamped),
  ``tracker/<body>/pose_cov`` (PoseWithCovarianceStamped; 6x6 covariance in m and rad,
  order x, y, z, rotation about the fixed world x, y, z), ``tracker/<body>/twist``
  (TwistStamped: linear velocity m/s, angular velocity rad/s) and
  ``tracker/<body>/accel`` (AccelStamped: m/s^2, rad/s^2), all in the world frame, and
  ``tracker/<body>/twist_cov``, ``accel_cov`` (the same With Covariance: the kinematics
  fit's variances on the diagonal, tracking.export.rate_covariance);
  ``tracker/points`` (sensor_msgs/PointCloud2, fields x, y, z float32, m): every
  accepted triangulated point of the frame;
- publishes a diagnostic_msgs/DiagnosticArray on ``/diagnostics`` every
  ``status_period_s`` (:mod:`calib_ros.ros.tracker_status`);
- with ``publish_tf``: one transform per tracked body on ``/tf`` (tf2_msgs/TFMessage,
  world frame -> ``<body_frame_prefix><body>``, as mocap drivers publish them) and, with
  a world frame, the left optical frame in it on ``/tf_static``; without tf2_msgs a
  start-up line says why not and what to install;
- while subscribed, at most ``annotate_rate_hz`` per second of image stamps:
  ``~/annotated`` (sensor_msgs/Image bgr8: the left image with the points, their body
  and id, and the body axes) and ``~/markers`` (visualization_msgs/MarkerArray).

Stamps and frames: every header stamp is an image stamp (the left image's exposure time),
never the processing time; ``frame_id`` is the tracker's world frame (``world_file``'s, else
the left optical frame). Pose, pose_cov and points carry the frame's stamp. Twist and accel
carry the stamp of the frame they describe: the same frame in ``causal`` mode, the frame
about window_s / 2 earlier in ``centered`` mode (published that much later). A lost body
publishes nothing for that frame (no extrapolation; in centered mode no twist/accel for a
frame whose pose was not published), is reported lost with its reason in the status and is
reacquired as soon as it is seen again.

Threads: subscription callbacks only validate, pair (StereoSynchronizer) and hand the
pair to one worker thread through a latest-frame-wins slot (replaced pairs are counted as
dropped); tracking and publication run on the worker, so the executor never waits for
them. Bad messages (empty, unknown encoding, malformed, undecodable, an image size not
matching the calibration, an invalid CameraInfo) are counted per kind, logged once per
kind and skipped.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import (
    Accel,
    AccelStamped,
    AccelWithCovariance,
    AccelWithCovarianceStamped,
    Point,
    Pose,
    PoseStamped,
    PoseWithCovariance,
    PoseWithCovarianceStamped,
    Quaternion,
    TransformStamped,
    Twist,
    TwistStamped,
    TwistWithCovariance,
    TwistWithCovarianceStamped,
    Vector3,
)
from numpy.typing import NDArray
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2, PointField
from std_msgs.msg import Header
from visualization_msgs.msg import MarkerArray

from calib_ros.core.errors import CalibError, ImageFormatError, InputError
from calib_ros.io.images import to_gray8
from calib_ros.io.pairing import Pair
from calib_ros.ros.calibrator_status import BadMessageLog
from calib_ros.ros.convert import (
    array_to_image_msg,
    camera_info_from_msg,
    ns_to_time,
    transform_to_extrinsics,
)
from calib_ros.ros.ingest import Frame, StereoIngest
from calib_ros.ros.node_base import WorkerStatusNode, guarded_callback
from calib_ros.ros.qos import ANNOTATED_QOS, IMAGE_QOS, LATCHED_QOS
from calib_ros.ros.tf import TF_MISSING, TFMessage
from calib_ros.ros.tracker_config import TrackerConfig, declare_tracker_config
from calib_ros.ros.tracker_status import (
    BodyState,
    TrackerStatus,
    diagnostic_status,
    status_line,
)
from calib_ros.ros.tracker_viz import (
    annotated_left,
    body_markers,
    body_transforms,
    camera_transform,
)
from calib_ros.ros.worker import FrameWorker
from calib_ros.tracking.bodies import Body
from calib_ros.tracking.export import rate_covariance
from calib_ros.tracking.tracker import (
    FrameResult,
    Tracker,
    TrackerOptions,
    load_bodies,
    load_stereo_calibration,
    load_world_frame,
)

#: Kinds of bad messages, counted and logged once each.
BAD_KINDS = ("empty", "encoding", "malformed", "decode", "size_mismatch",
             "camera_info_invalid", "worker_error")

#: Publication QoS of the outputs: reliable, enough depth for a burst of frames.
_OUTPUT_DEPTH = 10
#: Tracked stamps remembered per body (centered mode publishes twist only for those).
_TRACKED_MEMORY = 512
#: Frames kept for the rate, latency and processing-time figures of the status.
_TIMING_MEMORY = 2048

_XYZ_FIELDS = [PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1)
               for i, n in enumerate("xyz")]


def _vector3(v: NDArray[np.float64]) -> Vector3:
    return Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def points_to_cloud(points: NDArray[np.float64], header: Header) -> PointCloud2:
    """(K, 3) points (m) as an unorganized PointCloud2 with float32 x, y, z.

    Args:
        points: (K, 3) points (m).
        header: stamp and frame of the cloud.

    Returns:
        The cloud message (height 1, width K).
    """
    xyz = np.ascontiguousarray(np.asarray(points, float).reshape(-1, 3), dtype="<f4")
    return PointCloud2(header=header, height=1, width=len(xyz), fields=_XYZ_FIELDS,
                       is_bigendian=False, point_step=12, row_step=12 * len(xyz),
                       data=xyz.tobytes(), is_dense=True)


class _BodyOutputs:
    """The publishers of one body and what was published on them.

    Args:
        node: the node that owns the publishers.
        prefix: topic prefix; the body's topics are ``<prefix>/<body name>/...``.
        body: the body.

    Raises:
        InputError: the body name does not make a valid topic name.
    """

    def __init__(self, node: Node, prefix: str, body: Body) -> None:
        base = f"{prefix}/{body.name}"
        try:
            self.pose = node.create_publisher(PoseStamped, f"{base}/pose", _OUTPUT_DEPTH)
        except Exception as err:  # rclpy's InvalidTopicNameException and friends
            raise InputError(f"body name {body.name!r} does not make a valid topic name "
                             f"({base}/pose: {err}); use letters, digits and underscores") \
                from err
        self.pose_cov = node.create_publisher(PoseWithCovarianceStamped, f"{base}/pose_cov",
                                              _OUTPUT_DEPTH)
        self.twist = node.create_publisher(TwistStamped, f"{base}/twist", _OUTPUT_DEPTH)
        self.accel = node.create_publisher(AccelStamped, f"{base}/accel", _OUTPUT_DEPTH)
        self.twist_cov = node.create_publisher(TwistWithCovarianceStamped, f"{base}/twist_cov",
                                               _OUTPUT_DEPTH)
        self.accel_cov = node.create_publisher(AccelWithCovarianceStamped, f"{base}/accel_cov",
                                               _OUTPUT_DEPTH)
        self.poses_published = 0
        self.kinematics_published = 0
        self.last_kinematics_ns: int | None = None
        self.tracked_stamps: collections.deque[int] = collections.deque(maxlen=_TRACKED_MEMORY)


class TrackerNode(WorkerStatusNode):
    """Live stereo rigid-body tracker.

    The module docstring lists the topics; the parameters are those of
    :class:`~calib_ros.ros.tracker_config.TrackerConfig`.

    Args:
        node_name: node name (default ``tracker``).
        namespace: e.g. ``/stereo``; topics are relative to it.
        context: rclpy context (one per session or test).
        parameters: parameter values (names of :class:`TrackerConfig`), taking precedence
            over ``--params-file`` values.
        **kwargs: passed to ``rclpy.node.Node``.

    Attributes:
        config: the frozen parameters.
        bodies: the tracked bodies (from ``bodies_file``).
        last_result: the last FrameResult (None before the first tracked frame).

    Raises:
        InputError: invalid parameters, bodies file, world file or calibration files (all
            parameter problems in one message).
    """

    def __init__(self, *, node_name: str = "tracker", namespace: str | None = None,
                 context: Context | None = None, parameters: Mapping[str, Any] | None = None,
                 **kwargs: Any) -> None:
        overrides = [Parameter(k, value=v) for k, v in (parameters or {}).items()]
        super().__init__(node_name, namespace=namespace, context=context,
                         parameter_overrides=overrides, **kwargs)
        try:
            self.config: TrackerConfig = declare_tracker_config(self)
            cfg = self.config
            self.bodies: tuple[Body, ...] = load_bodies(cfg.bodies_file)
            world = load_world_frame(cfg.world_file) if cfg.world_file else None
            self._options = TrackerOptions(
                sigma_px=cfg.sigma_px if cfg.sigma_px > 0 else None, k_sigma=cfg.k_sigma,
                max_position_sigma_m=cfg.max_position_sigma_m, window_s=cfg.window_s,
                degree=cfg.degree, mode=cfg.mode, world=world, left_frame_id=cfg.left_frame_id)
            self._tracker: Tracker | None = None
            if cfg.calibration_dir:
                left, right, R, T = load_stereo_calibration(cfg.calibration_dir)
                self._tracker = Tracker(left, right, R, T, self.bodies, options=self._options)
            self._outputs = [_BodyOutputs(self, cfg.topic_prefix, b) for b in self.bodies]
        except CalibError:
            super().destroy_node()
            raise
        self.last_result: FrameResult | None = None
        self._bad = BadMessageLog(self.get_logger())
        # Image sizes are checked against the calibration, per pair, on the worker.
        self._ingest = StereoIngest(bad=self._bad, slop_ns=cfg.slop_ns,
                                    max_pending=cfg.max_pending,
                                    submit=self._submit)
        self._lock = threading.Lock()  # worker-written state read by the status timer
        self._tracked_frames = 0
        self._waiting = 0
        self._points_rejected = 0
        self._last_error = ""
        self._body_states = [BodyState(b.name) for b in self.bodies]
        self._timings: collections.deque[tuple[float, float | None, float]] = \
            collections.deque(maxlen=_TIMING_MEMORY)
        self._last_transition_log = [0.0] * len(self.bodies)
        self._last_log = time.monotonic()
        self._calibration_key: tuple[bytes, ...] | None = None
        self._infos: dict[str, CameraInfo] = {}
        self._extrinsics: TransformStamped | None = None

        self._points_pub: Publisher | None = self.create_publisher(
            PointCloud2, f"{cfg.topic_prefix}/points", _OUTPUT_DEPTH) \
            if cfg.publish_points else None
        self._status_pub = self.create_publisher(DiagnosticArray, cfg.status_topic, 10)
        tf_on = cfg.publish_tf and TFMessage is not None
        if cfg.publish_tf and TFMessage is None:
            self.get_logger().warning(f"/tf is off: {TF_MISSING}")
        self._tf_pub = self.create_publisher(TFMessage, "/tf", 100) if tf_on else None
        self._tf_static_pub = self.create_publisher(TFMessage, "/tf_static", LATCHED_QOS) \
            if tf_on else None
        self._camera_tf_frame: str | None = None
        self._annotated_pub = self.create_publisher(Image, "~/annotated", ANNOTATED_QOS)
        self._markers_pub = self.create_publisher(MarkerArray, "~/markers", ANNOTATED_QOS)
        self._annotated_stamp: int | None = None
        self.annotated_published = 0
        for side, topic in enumerate((cfg.left_topic, cfg.right_topic)):
            if self.resolve_topic_name(topic).endswith("/compressed"):
                self.create_subscription(CompressedImage, topic,
                                         functools.partial(self._on_compressed, side),
                                         IMAGE_QOS)
            else:
                self.create_subscription(Image, topic, functools.partial(self._on_image, side),
                                         IMAGE_QOS)
        if cfg.use_camera_info:
            for name, topic in (("left", cfg.left_camera_info_topic),
                                ("right", cfg.right_camera_info_topic)):
                self.create_subscription(CameraInfo, topic,
                                         functools.partial(self._on_camera_info, name),
                                         LATCHED_QOS)
            self.create_subscription(TransformStamped, cfg.extrinsics_topic,
                                     self._on_extrinsics, LATCHED_QOS)
        self.create_timer(cfg.status_period_s, self._on_status_timer)
        self._worker: FrameWorker[Pair[Frame]] = FrameWorker(
            self._process_pair, capacity=cfg.queue_size, name=f"{node_name}-tracker",
            on_error=self._on_worker_error)
        source = cfg.calibration_dir or (
            f"topics {self.resolve_topic_name(cfg.left_camera_info_topic)}, "
            f"{self.resolve_topic_name(cfg.right_camera_info_topic)}, "
            f"{self.resolve_topic_name(cfg.extrinsics_topic)}")
        self.get_logger().info(
            f"tracking {', '.join(b.name for b in self.bodies)} in frame "
            f"{self._options.frame_id}; calibration from {source}; images "
            f"{self.resolve_topic_name(cfg.left_topic)} + "
            f"{self.resolve_topic_name(cfg.right_topic)}, slop {cfg.slop} s; kinematics "
            f"{cfg.mode}, window {cfg.window_s} s")

    # ------------------------------------------------------------------ ingest (executor)

    @guarded_callback()
    def _submit(self, pair: Pair[Frame]) -> None:
        """Hand ``pair`` to the worker (it replaces, and counts as dropped, a waiting pair)."""
        self._worker.submit(pair)

    def _on_image(self, side: int, msg: Image) -> None:
        self._ingest.on_image(side, msg)

    @guarded_callback()
    def _on_compressed(self, side: int, msg: CompressedImage) -> None:
        self._ingest.on_compressed(side, msg)

    @property
    def images_received(self) -> int:
        """Images received on either topic (bad ones included)."""
        return self._ingest.images_received

    @guarded_callback()
    def _on_camera_info(self, side: str, msg: CameraInfo) -> None:
        try:
            camera_info_from_msg(msg, camera_name=side)
        except InputError as err:
            self._bad.report("camera_info_invalid", f"{side} camera_info: {err}")
            return
        self._infos[side] = msg
        self._maybe_install_calibration()

    @guarded_callback()
    def _on_extrinsics(self, msg: TransformStamped) -> None:
        try:
            transform_to_extrinsics(msg)
        except InputError as err:
            self._bad.report("camera_info_invalid", f"stereo extrinsics: {err}")
            return
        self._extrinsics = msg
        self._maybe_install_calibration()

    def _maybe_install_calibration(self) -> None:
        """Build a Tracker once both CameraInfos and the extrinsics are in.

        It is built again whenever one of them changes; the worker swaps it in before its
        next frame. A CameraInfo or extrinsics message that does not make a calibration is
        reported as a bad message and leaves the current Tracker in place.
        """
        if len(self._infos) < 2 or self._extrinsics is None:
            return
        try:  # a hostile latched CameraInfo must not end the node
            left = camera_info_from_msg(self._infos["left"], camera_name="left").camera
            right = camera_info_from_msg(self._infos["right"], camera_name="right").camera
            R, T = transform_to_extrinsics(self._extrinsics)
        except (InputError, ValueError, np.linalg.LinAlgError) as err:
            self._bad.report("camera_info_invalid", f"calibration from topics: {err}")
            return
        key = tuple(np.asarray(a, float).tobytes() for a in
                    (left.K, left.D, right.K, right.D, R, T, left.image_size, right.image_size))
        if key == self._calibration_key:
            return
        frame = self._infos["left"].header.frame_id or self.config.left_frame_id
        options = dataclasses.replace(self._options, left_frame_id=frame)
        try:
            tracker = Tracker(left, right, R, T, self.bodies, options=options)
        except (InputError, ValueError, np.linalg.LinAlgError) as err:
            self._bad.report("camera_info_invalid", f"calibration from topics: {err}")
            return
        self._calibration_key = key
        self._worker.run_job(lambda: self._install(tracker))
        self.get_logger().info(
            f"calibration received: {left.image_size[0]}x{left.image_size[1]}, baseline "
            f"{float(np.linalg.norm(T)):.4f} m, frame {tracker.frame_id}")

    def _install(self, tracker: Tracker) -> None:
        """Worker thread: use ``tracker`` from the next frame on."""
        with self._lock:
            self._tracker = tracker
            self._last_error = ""
        for out in self._outputs:
            out.last_kinematics_ns = None
            out.tracked_stamps.clear()

    def ready_for(self, published: int) -> bool:
        """Whether a lock-step :class:`~calib_ros.ros.player.BagPlayer` may publish on.

        Args:
            published: images the player has published so far (both topics).

        Returns:
            True when all ``published`` images were received and the worker is idle.
        """
        return self.images_received >= published and self._worker.idle

    @property
    def idle(self) -> bool:
        """The worker has no frame or job waiting or running."""
        return self._worker.idle

    @property
    def frames_waiting(self) -> int:
        """Stereo frames queued for the tracker (at most ``queue_size``)."""
        return len(self._worker.slot)

    @property
    def published_counts(self) -> dict[str, tuple[int, int]]:
        """Per body (poses published, twist/accel pairs published) so far."""
        return {b.name: (o.poses_published, o.kinematics_published)
                for b, o in zip(self.bodies, self._outputs, strict=True)}

    @property
    def frame_id(self) -> str:
        """The world frame of the outputs."""
        tracker = self._tracker
        return tracker.frame_id if tracker is not None else self._options.frame_id

    # ------------------------------------------------------------------ worker thread

    def _process_pair(self, pair: Pair[Frame]) -> None:
        tracker = self._tracker
        if tracker is None:
            with self._lock:
                self._waiting += 1
            self.get_logger().info("stereo pairs arrive but no calibration yet (waiting for "
                                   "camera_info and extrinsics)", once=True)
            return
        left = self._ingest.decoded(0, pair.left)
        right = self._ingest.decoded(1, pair.right)
        if left is None or right is None:
            return
        try:
            gray_l, gray_r = to_gray8(*left), to_gray8(*right)
            result = tracker.process(pair.left_stamp_ns, gray_l, gray_r)
        except ImageFormatError as err:
            self._bad.report("malformed", str(err))
            return
        except InputError as err:  # an image size that is not the calibration's
            self._bad.report("size_mismatch", str(err))
            with self._lock:
                self._last_error = str(err)
            return
        now_ns = self.get_clock().now().nanoseconds
        self._publish(result)
        self._publish_views(result, gray_l, tracker)
        self._record(result, now_ns)

    def _publish_views(self, result: FrameResult, gray_left: NDArray[np.uint8],
                       tracker: Tracker) -> None:
        """Publish the views of ``result`` (worker thread).

        The bodies' tf (and once the camera's), then, when someone subscribes, the annotated
        left image and the markers, throttled to ``annotate_rate_hz``.

        Args:
            result: the tracked frame.
            gray_left: the left image (8-bit gray) the annotation is drawn on.
            tracker: the tracker that produced ``result`` (camera and world frame).
        """
        if self._tf_pub is not None and TFMessage is not None:
            transforms = body_transforms(result, self.config.body_frame_prefix)
            if transforms:
                self._tf_pub.publish(TFMessage(transforms=transforms))
            left_frame = tracker.options.left_frame_id
            if self._tf_static_pub is not None and self._camera_tf_frame != left_frame:
                self._camera_tf_frame = left_frame
                cam = camera_transform(tracker.options.world, left_frame, result.stamp_ns)
                if cam is not None:
                    self._tf_static_pub.publish(TFMessage(transforms=[cam]))
        wanted = self._annotated_pub.get_subscription_count() > 0
        markers = self._markers_pub.get_subscription_count() > 0
        if not (wanted or markers):
            return
        last, period = self._annotated_stamp, round(1e9 / self.config.annotate_rate_hz)
        if last is not None and last <= result.stamp_ns < last + period:
            return
        self._annotated_stamp = result.stamp_ns
        if markers:
            self._markers_pub.publish(body_markers(result, self.config.body_frame_prefix))
        if wanted:
            image = annotated_left(gray_left, result, tracker.left, tracker.options.world,
                                   [b.name for b in self.bodies])
            self._annotated_pub.publish(array_to_image_msg(
                image, "bgr8", stamp_ns=result.stamp_ns,
                frame_id=tracker.options.left_frame_id))
            self.annotated_published += 1

    def _publish(self, result: FrameResult) -> None:
        header = Header(stamp=ns_to_time(result.stamp_ns), frame_id=result.frame_id)
        for br, out in zip(result.bodies, self._outputs, strict=True):
            if br.tracked:
                t, q, C = br.t_world_body, br.quaternion, br.covariance
                if t is None or q is None or C is None:
                    raise InputError(f"body {br.name!r} is tracked but has no pose")
                pose = Pose(position=Point(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                            orientation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                   w=float(q[3])))
                out.pose.publish(PoseStamped(header=header, pose=pose))
                cov = np.ascontiguousarray(C, float).reshape(36)
                out.pose_cov.publish(PoseWithCovarianceStamped(
                    header=header, pose=PoseWithCovariance(pose=pose, covariance=cov)))
                out.poses_published += 1
                out.tracked_stamps.append(result.stamp_ns)
            kin = br.kinematics
            # One twist/accel per described frame, and only for frames whose pose was
            # published (centered estimates lag; a lost frame gets nothing).
            if kin is None or kin.stamp_ns == out.last_kinematics_ns or \
                    kin.stamp_ns not in out.tracked_stamps:
                continue
            out.last_kinematics_ns = kin.stamp_ns
            kin_header = Header(stamp=ns_to_time(kin.stamp_ns), frame_id=result.frame_id)
            twist = Twist(linear=_vector3(kin.velocity), angular=_vector3(kin.angular_velocity))
            accel = Accel(linear=_vector3(kin.acceleration),
                          angular=_vector3(kin.angular_acceleration))
            out.twist.publish(TwistStamped(header=kin_header, twist=twist))
            out.accel.publish(AccelStamped(header=kin_header, accel=accel))
            out.twist_cov.publish(TwistWithCovarianceStamped(
                header=kin_header, twist=TwistWithCovariance(
                    twist=twist, covariance=rate_covariance(kin.variances, "twist"))))
            out.accel_cov.publish(AccelWithCovarianceStamped(
                header=kin_header, accel=AccelWithCovariance(
                    accel=accel, covariance=rate_covariance(kin.variances, "accel"))))
            out.kinematics_published += 1
        if self._points_pub is not None:
            self._points_pub.publish(points_to_cloud(result.points, header))

    def _record(self, result: FrameResult, now_ns: int) -> None:
        latency_ms = (now_ns - result.stamp_ns) * 1e-6 if now_ns > 0 else None
        mono = time.monotonic()
        with self._lock:
            self.last_result = result
            self._tracked_frames += 1
            self._last_error = ""
            self._points_rejected += result.counters.points_rejected
            self._timings.append((mono, latency_ms, result.timings.total_ms))
            previous = self._body_states
            self._body_states = [
                BodyState(b.name, b.status, b.reason,
                          s.tracked_frames + b.tracked, s.lost_frames + (not b.tracked),
                          b.kinematics_reason)
                for b, s in zip(result.bodies, previous, strict=True)]
        for k, (b, s) in enumerate(zip(result.bodies, previous, strict=True)):
            if b.status == s.status or mono - self._last_transition_log[k] < \
                    self.config.log_period_s:
                continue
            self._last_transition_log[k] = mono
            if b.tracked:
                self.get_logger().info(f"body {b.name} tracked ({b.n_points} points)")
            else:
                self.get_logger().warning(f"body {b.name} lost: {b.reason}")

    def _on_worker_error(self, err: BaseException) -> None:
        self._bad.report("worker_error", f"{type(err).__name__}: {err}")

    # ------------------------------------------------------------------ status

    def status(self) -> TrackerStatus:
        """Summarize what the node did so far.

        Returns:
            The counts since the start; rate, latency and processing time over the last
            ``status_period_s``.
        """
        stats = self._ingest.synchronizer.stats
        horizon = time.monotonic() - self.config.status_period_s
        with self._lock:
            recent = [t for t in self._timings if t[0] >= horizon]
            lat = [t[1] for t in recent if t[1] is not None]
            result = self.last_result
            st = TrackerStatus(
                calibrated=self._tracker is not None, frame_id=self.frame_id,
                images_received=self.images_received, pairs=self._ingest.pairs,
                processed=self._worker.processed, tracked_frames=self._tracked_frames,
                dropped=self._worker.slot.dropped, waiting_for_calibration=self._waiting,
                unmatched_left=stats.unmatched_left, unmatched_right=stats.unmatched_right,
                bad=self._bad.snapshot(), last_error=self._last_error,
                bodies=tuple(self._body_states),
                points_last=0 if result is None else len(result.points),
                points_rejected=self._points_rejected,
                sigma_px=0.0 if result is None else result.sigma_px,
                rate_hz=len(recent) / self.config.status_period_s,
                latency_ms=float(np.mean(lat)) if lat else None,
                processing_ms=float(np.mean([t[2] for t in recent])) if recent else None)
        return st

    @guarded_callback()
    def _on_status_timer(self) -> None:
        st = self.status()
        self._publish_status(diagnostic_status(st, name=self.get_fully_qualified_name()),
                             status_line(st))


def main(args: Sequence[str] | None = None) -> int:
    """Console script ``tracker_node``: spin one TrackerNode until shut down.

    Args:
        args: the command line, ROS arguments included (default ``sys.argv``).

    Returns:
        The exit code: 0 after ``--help`` or a shutdown by signal, that of a
        configuration error otherwise.
    """
    from calib_ros.ros.calibrator_config import parameter_help
    from calib_ros.ros.scripting import run_node_main
    from calib_ros.ros.tracker_config import _DESCRIPTIONS

    usage = (__doc__ or "") + "\nParameters (--ros-args -p name:=value, or --params-file):\n" + \
        parameter_help(TrackerConfig, _DESCRIPTIONS)
    return run_node_main(lambda context: TrackerNode(context=context), args, usage)


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["BAD_KINDS", "TrackerNode", "main", "points_to_cloud"]
