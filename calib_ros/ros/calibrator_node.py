"""``calibrator_node``: live stereo calibration from two image topics.

Run standalone::

    calibrator_node --ros-args -r __ns:=/stereo --params-file config/calibrator.yaml

or compose it in Python (:mod:`calib_ros.ros.scripting`). Graph, relative to the
node's namespace:

- subscribes ``left/image_raw``, ``right/image_raw`` (sensor_msgs/Image, or
  CompressedImage when the topic ends in ``/compressed``), best-effort QoS so
  both best-effort and reliable publishers are received (``swap:=true`` exchanges
  them);
- publishes, once calibrated, under its own name so that it never shares a topic
  with the camera driver: ``~/left/camera_info``, ``~/right/camera_info``
  (sensor_msgs/CameraInfo) and ``~/extrinsics`` (geometry_msgs/TransformStamped,
  parent = left optical frame, child = right optical frame), all latched
  (reliable + transient local), and the extrinsics on ``/tf_static``
  (tf2_msgs/TFMessage; without tf2_msgs a start-up line says why not and what to
  install). Stamps and frame ids follow the images: the stamp of the newest image
  of the solve, the images' header.frame_id unless ``left_frame_id`` /
  ``right_frame_id`` override it;
- publishes ``~/left/annotated`` and ``~/right/annotated`` (sensor_msgs/Image bgr8:
  corners, kept/dropped verdict and reason, coverage bars) at most
  ``annotate_rate_hz`` per image-stamp second, only while someone subscribes;
- publishes a diagnostic_msgs/DiagnosticArray on ``/diagnostics`` every second;
- serves ``~/calibrate``, ``~/reset``, ``~/save`` (std_srvs/Trigger); never the
  driver's ``set_camera_info``: ``commit_to_driver`` calls the driver's
  ``left/set_camera_info`` and ``right/set_camera_info`` instead, as ROS
  camera_calibration does on commit; ``serve_set_camera_info:=true`` (driver-less
  setups) serves ``~/left/set_camera_info`` and ``~/right/set_camera_info``.

Threads: subscription callbacks only validate, pair (StereoSynchronizer) and hand
the pair to one worker thread through a latest-frame-wins slot; detection and the
automatic solve run on the worker, so the executor never waits on them. The
``calibrate`` service waits for its solve (up to ``solve_timeout_s``): while it
runs this node's callbacks pause and best-effort images are dropped by DDS.
"""

from __future__ import annotations

import functools
import re
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TransformStamped
from numpy.typing import NDArray
from rclpy.client import Client
from rclpy.context import Context
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from sensor_msgs.srv import SetCameraInfo
from std_srvs.srv import Trigger

from calib_ros.calibration.calibrate import QualityGate
from calib_ros.calibration.collector import FrameOutcome, StereoView, ViewCollector
from calib_ros.calibration.detection import DetectorOptions
from calib_ros.calibration.rig_check import check_rig
from calib_ros.core.errors import CalibError, InputError, QualityGateError
from calib_ros.core.observations import Detection
from calib_ros.core.results import CameraInfoData, StereoCalibration
from calib_ros.core.targets import make_target
from calib_ros.io.images import to_gray8
from calib_ros.io.outputs import save_outputs
from calib_ros.io.overlay import draw_calibration
from calib_ros.io.pairing import Pair
from calib_ros.ros.calibrator_config import CalibratorConfig, declare_config
from calib_ros.ros.calibrator_status import (
    BadMessageLog,
    CalibratorStatus,
    IngestTiming,
    diagnostic_status,
    lost_frames,
    status_line,
)
from calib_ros.ros.convert import (
    array_to_image_msg,
    camera_info_from_msg,
    camera_info_to_msg,
    extrinsics_to_transform,
)
from calib_ros.ros.driver import commit_camera_info
from calib_ros.ros.ingest import SIDES, Frame, SizeGuard, StereoIngest
from calib_ros.ros.node_base import (
    WorkerStatusNode,
    guarded_callback,
    guarded_service,
    service_qos,
)
from calib_ros.ros.qos import ANNOTATED_QOS, IMAGE_QOS, LATCHED_QOS
from calib_ros.ros.tf import TF_MISSING, TFMessage
from calib_ros.ros.worker import FrameWorker

#: A frame id a caller of set_camera_info may give (ROS names: letters, digits, _ and /).
_FRAME_ID_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_/]{0,255}")

BAD_KINDS = ("encoding", "empty", "malformed", "size_change", "mismatched_sizes", "decode",
             "camera_info_invalid")


class Outcome(NamedTuple):
    """Result of a calibrate/reset/save request: success and a sentence for the caller."""

    ok: bool
    message: str


class CalibratorNode(WorkerStatusNode):
    """Live stereo calibrator (module docstring lists topics, services, parameters).

    Args:
        node_name: node name (default ``calibrator``).
        namespace: e.g. ``/stereo``; topics and services are relative to it.
        context: rclpy context (one per session or test).
        parameters: parameter values (names of :class:`CalibratorConfig`), taking
            precedence over ``--params-file`` values.
        **kwargs: passed to ``rclpy.node.Node``.

    Attributes:
        config: the frozen parameters.
        calibration: the last published stereo calibration (None until then).
        calibration_views: the (left, right) detections it was solved from.
        camera_infos: the last CameraInfo published per side ("left", "right").
        commit_results: per side, what the driver said ("ok", "refused: ...", "no service").
        timing: worker time per stage.

    Raises:
        InputError: invalid parameters (all problems in one message).
    """

    def __init__(self, *, node_name: str = "calibrator", namespace: str | None = None,
                 context: Context | None = None, parameters: Mapping[str, Any] | None = None,
                 **kwargs: Any) -> None:
        overrides = [Parameter(k, value=v) for k, v in (parameters or {}).items()]
        super().__init__(node_name, namespace=namespace, context=context,
                         parameter_overrides=overrides, **kwargs)
        try:
            self.config: CalibratorConfig = declare_config(self)
            cfg = self.config
            target = make_target(cfg.board, cfg.cols, cfg.rows, cfg.square, marker=cfg.marker,
                                 dictionary=cfg.dictionary)
            gate = QualityGate(min_views=cfg.min_views, max_rms_px=cfg.gate_max_rms_px,
                               max_epipolar_px=cfg.gate_max_epipolar_px,
                               min_tilt_deg=cfg.gate_min_tilt_deg,
                               min_coverage=cfg.min_coverage)
            self.collector = ViewCollector(
                target, detector=DetectorOptions(method=cfg.detector,
                                                 coarse_scale=cfg.coarse_scale),
                calibration=ViewCollector.options_from(model=cfg.model, robust=cfg.robust,
                                                       gate=gate),
                min_views=cfg.min_views, max_views=cfg.max_views,
                max_motion_px=cfg.max_motion_px, min_sharpness=cfg.min_sharpness)
        except CalibError:
            super().destroy_node()
            raise
        self.calibration: StereoCalibration | None = None
        self.camera_infos: dict[str, CameraInfo] = {}
        self.timing = IngestTiming()
        self._bad = BadMessageLog(self.get_logger())
        # Nothing collected at the size fixed so far (a stray pair from anyone on the
        # domain): a new size that persists replaces it.
        self._size_guard = SizeGuard(self._bad,
                                     may_replace=lambda: self.collector.progress().views == 0)
        self._ingest = StereoIngest(bad=self._bad, slop_ns=cfg.slop_ns,
                                    max_pending=cfg.max_pending,
                                    submit=self._submit,
                                    size_guard=self._size_guard)
        self._gate_verdict = "not run"
        self._views_at_last_attempt = 0
        self._solve_lock = threading.Lock()
        self._pending_result: StereoCalibration | None = None
        self._pending_views: list[StereoView] = []
        self.calibration_views: list[StereoView] = []
        self._result_lock = threading.Lock()
        self._last_log = time.monotonic()
        #: Per side: (stamp ns, header frame id) of the newest processed image.
        self._image_header: dict[str, tuple[int, str]] = {}
        self._annotated_stamp: dict[str, int] = {}
        self.annotated_published = 0

        # Publications under our own name (latched results, annotated images, status).
        self._info_pubs = {s: self.create_publisher(CameraInfo, f"~/{s}/camera_info",
                                                    LATCHED_QOS) for s in SIDES}
        self._extrinsics_pub = self.create_publisher(TransformStamped, "~/extrinsics",
                                                     LATCHED_QOS)
        self._tf_pub = self.create_publisher(TFMessage, "/tf_static", LATCHED_QOS) \
            if TFMessage is not None and cfg.publish_tf_static else None
        if TFMessage is None and cfg.publish_tf_static:
            self.get_logger().warning(f"/tf_static is off: {TF_MISSING}")
        self._annotated_pubs = {s: self.create_publisher(Image, f"~/{s}/annotated",
                                                         ANNOTATED_QOS) for s in SIDES}
        self._status_pub = self.create_publisher(DiagnosticArray, cfg.status_topic, 10)

        # Image subscriptions: callbacks stay light, the worker does the rest.
        for index, topic in enumerate(cfg.image_topics):
            self._subscribe_images(index, topic)

        # Services, all under our own name.
        self.create_service(Trigger, "~/calibrate", self._on_calibrate, qos_profile=service_qos())
        self.create_service(Trigger, "~/reset", self._on_reset, qos_profile=service_qos())
        self.create_service(Trigger, "~/save", self._on_save, qos_profile=service_qos())
        if cfg.serve_set_camera_info:
            for name in SIDES:
                self.create_service(SetCameraInfo, f"~/{name}/set_camera_info",
                                    functools.partial(self._on_set_camera_info, name),
                                    qos_profile=service_qos())
        self._driver_clients: dict[str, Client] = {}
        if cfg.commit_to_driver:
            self._driver_clients = {
                "left": self.create_client(SetCameraInfo, cfg.driver_left_service),
                "right": self.create_client(SetCameraInfo, cfg.driver_right_service)}
        self.commit_results: dict[str, str] = {}

        self._result_guard = self.create_guard_condition(self._publish_pending)
        self.create_timer(cfg.status_period_s, self._on_status_timer)
        self._worker: FrameWorker[Pair[Frame]] = FrameWorker(
            self._process_pair, capacity=cfg.queue_size, name=f"{node_name}-detector",
            on_error=self._on_worker_error)
        self.get_logger().info(
            f"calibrating {cfg.board} {cfg.cols}x{cfg.rows} square {cfg.square} m, model "
            f"{cfg.model}; images {self.resolve_topic_name(cfg.image_topics[0])} + "
            f"{self.resolve_topic_name(cfg.image_topics[1])}"
            f"{' (swapped)' if cfg.swap else ''}, slop {cfg.slop} s; auto_calibrate "
            f"{cfg.auto_calibrate}; results on {self._info_pubs['left'].topic_name}, "
            f"{self._info_pubs['right'].topic_name}, {self._extrinsics_pub.topic_name}")
        if cfg.square > 0.5:
            self.get_logger().warning(
                f"square = {cfg.square} m is implausible for a printed board: was it given in "
                f"millimetres? {cfg.square:g} mm is {cfg.square / 1000:g} m")

    # ------------------------------------------------------------------ ingest (executor)

    @guarded_callback()
    def _on_image(self, side: int, msg: Image) -> None:
        t0 = time.perf_counter()
        try:
            self._ingest.on_image(side, msg)
        finally:
            self.timing.callback_s += time.perf_counter() - t0

    @guarded_callback()
    def _on_compressed(self, side: int, msg: CompressedImage) -> None:
        t0 = time.perf_counter()
        try:
            self._ingest.on_compressed(side, msg)
        finally:
            self.timing.callback_s += time.perf_counter() - t0

    def _subscribe_images(self, side: int, topic: str) -> None:
        """Subscribe camera ``side`` (0 left, 1 right) to ``topic`` (raw or compressed)."""
        if self.resolve_topic_name(topic).endswith("/compressed"):
            self.create_subscription(CompressedImage, topic,
                                     functools.partial(self._on_compressed, side), IMAGE_QOS)
        else:
            self.create_subscription(Image, topic, functools.partial(self._on_image, side),
                                     IMAGE_QOS)

    def _submit(self, pair: Pair[Frame]) -> None:
        self._worker.submit(pair)

    @property
    def images_received(self) -> int:
        """Images received on either topic (bad ones included)."""
        return self._ingest.images_received

    def ready_for(self, published: int) -> bool:
        """For a lock-step :class:`~calib_ros.ros.player.BagPlayer`.

        All ``published`` images were received and the worker has nothing left to do.
        """
        return self.images_received >= published and self._worker.idle

    @property
    def frames_waiting(self) -> int:
        """Stereo frames queued for the detector (at most ``queue_size``)."""
        return len(self._worker.slot)

    @property
    def idle(self) -> bool:
        """The worker has no frame or job waiting or running."""
        return self._worker.idle

    # ------------------------------------------------------------------ worker thread

    def _process_pair(self, pair: Pair[Frame]) -> None:
        t0 = time.perf_counter()
        left = self._ingest.decoded(0, pair.left)
        right = self._ingest.decoded(1, pair.right)
        if left is None or right is None:
            return
        compressed = pair.left.compressed is not None or pair.right.compressed is not None
        if compressed and not self._size_guard.check_pair((left[0].shape[1], left[0].shape[0]),
                                               (right[0].shape[1], right[0].shape[0])):
            return  # raw pairs were checked before queueing
        gray_l = to_gray8(*left)
        gray_r = to_gray8(*right)
        t1 = time.perf_counter()
        self.timing.convert_s += t1 - t0
        det_l, det_r = self.collector.detect_pair(gray_l, gray_r,
                                                  stamp_left_ns=pair.left_stamp_ns,
                                                  stamp_right_ns=pair.right_stamp_ns)
        t2 = time.perf_counter()
        outcome = self.collector.offer(det_l, det_r)
        t3 = time.perf_counter()
        self.timing.detect_s += t2 - t1
        self.timing.select_s += t3 - t2
        self.timing.frames += 1
        self._image_header = {"left": (pair.left_stamp_ns, pair.left.frame_id),
                              "right": (pair.right_stamp_ns, pair.right.frame_id)}
        self._annotate(((gray_l, det_l, pair.left_stamp_ns, pair.left.frame_id),
                        (gray_r, det_r, pair.right_stamp_ns, pair.right.frame_id)), outcome)
        if outcome.kept and self._auto_due():
            self._solve("auto")

    def _auto_due(self) -> bool:
        cfg = self.config
        if not cfg.auto_calibrate or self.calibration is not None or \
                self._pending_result is not None:
            return False
        progress = self.collector.progress()
        if not progress.ready:
            return False
        first = self._views_at_last_attempt == 0
        return first or progress.views >= self._views_at_last_attempt + cfg.auto_retry_views

    def _solve(self, source: str) -> tuple[bool, str]:
        """Solve from the kept views (worker thread); queue a success for publication."""
        with self._solve_lock:
            views = self.collector.views()
            self._views_at_last_attempt = max(len(views), 1)
            t0 = time.perf_counter()
            try:
                result = self.collector.solve(views)
            except QualityGateError as err:
                self._gate_verdict = "refused: " + " | ".join(err.reasons)
                self.get_logger().warning(
                    f"{source} calibration from {len(views)} views refused by the quality "
                    f"gate: {'; '.join(err.reasons)}; collecting more views")
                return False, str(err)
            except CalibError as err:
                self._gate_verdict = f"refused: {err}"
                self.get_logger().warning(f"{source} calibration from {len(views)} views "
                                          f"failed: {err}")
                return False, str(err)
            finally:
                self.timing.solve_s += time.perf_counter() - t0
            try:
                for warning in check_rig(result.R, result.T, square_m=self.config.square,
                                         swap_remedy="set the parameter swap:=true"):
                    self.get_logger().warning(f"{source} calibration: {warning}")
            except CalibError as err:
                self._gate_verdict = f"refused: {err}"
                self.get_logger().error(f"{source} calibration refused: {err}")
                return False, str(err)
            self._gate_verdict = "passed"
            with self._result_lock:
                self._pending_result = result
                self._pending_views = views
        if self.collector.model_choice is not None:
            self.get_logger().info(f"{source} calibration: model auto chose "
                                   f"{self.collector.model_choice.model} "
                                   f"({self.collector.model_choice.reason})")
        self.get_logger().info(
            f"{source} calibration from {len(views)} views: RMS {result.rms_px:.3f} px, "
            f"epipolar {result.epipolar_px:.3f} px, baseline {result.baseline_m:.4f} m")
        self._result_guard.trigger()  # publish on the executor thread
        return True, (f"calibrated from {len(views)} views: RMS {result.rms_px:.3f} px, "
                      f"epipolar {result.epipolar_px:.3f} px, baseline "
                      f"{result.baseline_m:.4f} m")

    def _on_worker_error(self, err: BaseException) -> None:
        self.get_logger().error(f"detector thread: {type(err).__name__}: {err}")

    # ------------------------------------------------------------------ results (executor)

    def _publish_pending(self) -> None:
        with self._result_lock:
            result, self._pending_result = self._pending_result, None
            views = self._pending_views
        if result is not None:
            self.calibration_views = views
            self._publish_calibration(result)

    def frame_id(self, side: str) -> str:
        """The optical frame of ``side``.

        The parameter, else the images' header.frame_id, else
        ``<side>_camera_optical_frame``.
        """
        given = self.config.left_frame_id if side == "left" else self.config.right_frame_id
        return given or self._image_header.get(side, (0, ""))[1] or \
            f"{side}_camera_optical_frame"

    def _publish_calibration(self, result: StereoCalibration) -> None:
        cfg = self.config
        now = max(self.get_clock().now().nanoseconds, 0)
        stamps = {s: self._image_header.get(s, (now, ""))[0] for s in SIDES}
        frames = {s: self.frame_id(s) for s in SIDES}
        names = {"left": cfg.left_camera_name, "right": cfg.right_camera_name}
        for side in SIDES:
            info = result.camera_info(side, names[side])
            msg = camera_info_to_msg(info, frame_id=frames[side], stamp_ns=stamps[side])
            self.camera_infos[side] = msg
            self._info_pubs[side].publish(msg)
        tf = extrinsics_to_transform(result.R, result.T, parent_frame=frames["left"],
                                     child_frame=frames["right"], stamp_ns=stamps["left"])
        self._extrinsics_pub.publish(tf)
        if self._tf_pub is not None and TFMessage is not None:
            self._tf_pub.publish(TFMessage(transforms=[tf]))
        self.calibration = result
        if cfg.commit_to_driver:
            self._commit_to_driver()

    def _annotate(self, sides: tuple[tuple[NDArray[np.uint8], Detection | None, int, str], ...],
                  outcome: FrameOutcome) -> None:
        """Publish the annotated images (worker thread).

        Only while subscribed, at most ``annotate_rate_hz`` per second of image stamps (a
        stamp going back restarts).
        """
        period_ns = round(1e9 / self.config.annotate_rate_hz)
        progress = None
        for name, (gray, det, stamp_ns, frame_id) in zip(SIDES, sides, strict=True):
            pub = self._annotated_pubs[name]
            if pub.get_subscription_count() == 0:
                continue
            last = self._annotated_stamp.get(name)
            if last is not None and last <= stamp_ns < last + period_ns:
                continue
            self._annotated_stamp[name] = stamp_ns
            if progress is None:
                progress = self.collector.progress()
            cfg = self.config
            coverage = (("x", progress.x, cfg.gate_min_coverage_x),
                        ("y", progress.y, cfg.gate_min_coverage_y),
                        ("size", progress.size, cfg.gate_min_coverage_size),
                        ("skew", progress.skew, cfg.gate_min_coverage_skew))
            image = draw_calibration(gray, None if det is None else det.image_points,
                                     kept=outcome.kept, reason=outcome.reason,
                                     coverage=coverage, views=progress.views)
            pub.publish(array_to_image_msg(image, "bgr8", stamp_ns=stamp_ns,
                                           frame_id=self.frame_id(name) if frame_id == ""
                                           else frame_id))
            self.annotated_published += 1

    def _commit_to_driver(self) -> None:
        """Send the CameraInfo to the driver without blocking (see :mod:`.driver`)."""
        commit_camera_info(self, self._driver_clients, dict(self.camera_infos),
                           timeout_s=self.config.driver_timeout_s,
                           on_result=self.commit_results.__setitem__)

    # ------------------------------------------------------------------ services (executor)

    def calibrate(self) -> Outcome:
        """Solve now with the views collected (the ``calibrate`` service).

        Runs on the worker thread (after the frame it is on) and waits for it, up to
        ``solve_timeout_s``; a success is published before this returns.
        """
        done = threading.Event()
        box: dict[str, tuple[bool, str]] = {}

        def job() -> None:
            try:
                box["out"] = self._solve("requested")
            finally:
                done.set()

        self._worker.run_job(job)
        if not done.wait(self.config.solve_timeout_s):
            return Outcome(False, f"the solve did not finish within "
                                  f"{self.config.solve_timeout_s} s; raise solve_timeout_s")
        ok, message = box.get("out", (False, "the solve failed (see the log)"))
        self._publish_pending()  # before answering: a caller may subscribe right away
        return Outcome(ok, message)

    def reset(self) -> Outcome:
        """Forget the collected views and the resolution (the ``reset`` service).

        The published calibration stays (latched) until a new one replaces it.
        """
        done = threading.Event()

        def job() -> None:
            self._worker.clear()
            self.collector.reset()
            self._views_at_last_attempt = 0
            self._gate_verdict = "not run"
            done.set()

        self._worker.run_job(job)
        if not done.wait(self.config.solve_timeout_s):
            return Outcome(False, "the worker is still solving; try again")
        self._ingest.reset()
        return Outcome(True, "views cleared; the published calibration stays until a new one")

    def save(self, out_dir: str | None = None) -> Outcome:
        """Write left.yaml, right.yaml, stereo.yaml and session.json (the ``save`` service).

        Args:
            out_dir: folder; default the ``output_dir`` parameter.
        """
        cfg = self.config
        folder = cfg.output_dir if out_dir is None else out_dir
        if self.calibration is None:
            return Outcome(False, "nothing to save: not calibrated yet (call calibrate first)")
        if not folder:
            return Outcome(False, "parameter output_dir is empty; set it to a folder to save "
                                  "into")
        try:
            written = save_outputs(
                folder, self.calibration, views=self.calibration_views,
                target=self.collector.target, left_name=cfg.left_camera_name,
                right_name=cfg.right_camera_name,
                source={"node": self.get_fully_qualified_name(),
                        "topics": [self.resolve_topic_name(t) for t in cfg.image_topics],
                        "swapped": cfg.swap,
                        "frames": {s: self.frame_id(s) for s in SIDES},
                        "stream": self._stream_summary()},
                detector={"method": cfg.detector, "coarse_scale": cfg.coarse_scale},
                stats=self.collector.drop_counts())
        except CalibError as err:
            return Outcome(False, str(err))
        message = "wrote " + ", ".join(str(p) for p in written)
        self.get_logger().info(message)
        return Outcome(True, message)

    def _stream_summary(self) -> dict[str, Any]:
        """What the node saw of the image streams (saved with the session for the report)."""
        st = self.status()
        return {"images_received": st.images_received, "pairs": st.pairs,
                "processed": st.processed, "skipped_busy": st.dropped,
                "unmatched_left": st.unmatched_left, "unmatched_right": st.unmatched_right,
                "unpaired_dropped": st.unpaired_dropped, "bad": dict(st.bad),
                "lost": lost_frames(st), "annotated_published": self.annotated_published}

    @staticmethod
    def _answer(outcome: Outcome, response: Trigger.Response) -> Trigger.Response:
        response.success, response.message = outcome.ok, outcome.message
        return response

    @guarded_service
    def _on_calibrate(self, _request: Trigger.Request, response: Trigger.Response,
                      ) -> Trigger.Response:
        return self._answer(self.calibrate(), response)

    @guarded_service
    def _on_reset(self, _request: Trigger.Request, response: Trigger.Response,
                  ) -> Trigger.Response:
        return self._answer(self.reset(), response)

    @guarded_service
    def _on_save(self, _request: Trigger.Request, response: Trigger.Response,
                 ) -> Trigger.Response:
        return self._answer(self.save(), response)

    @guarded_service
    def _on_set_camera_info(self, side: str, request: SetCameraInfo.Request,
                            response: SetCameraInfo.Response) -> SetCameraInfo.Response:
        try:
            info: CameraInfoData = camera_info_from_msg(request.camera_info, camera_name=side)
        except InputError as err:
            self._bad.report("camera_info_invalid", f"{side}/set_camera_info: {err}")
            response.success = False
            response.status_message = str(err)
            return response
        given = str(request.camera_info.header.frame_id)
        if given and not _FRAME_ID_RE.fullmatch(given):
            response.success = False
            response.status_message = (f"frame_id {given[:80]!r} is not a ROS frame name "
                                       "(letters, digits, '_' and '/'); send a valid frame_id")
            self._bad.report("camera_info_invalid", f"{side}/set_camera_info: "
                             f"{response.status_message}")
            return response
        msg = camera_info_to_msg(info, frame_id=request.camera_info.header.frame_id or
                                 self.frame_id(side),
                                 stamp_ns=max(self.get_clock().now().nanoseconds, 0))
        self.camera_infos[side] = msg
        self._info_pubs[side].publish(msg)
        response.success = True
        response.status_message = f"published on {self._info_pubs[side].topic_name}"
        return response

    # ------------------------------------------------------------------ status

    def status(self) -> CalibratorStatus:
        """What the node did so far."""
        stats = self._ingest.synchronizer.stats
        return CalibratorStatus(
            progress=self.collector.progress(), images_received=self.images_received,
            pairs=self._ingest.pairs, processed=self._worker.processed,
            dropped=self._worker.slot.dropped, unmatched_left=stats.unmatched_left,
            unmatched_right=stats.unmatched_right, bad=self._bad.snapshot(),
            gate=self._gate_verdict, calibrated=self.calibration is not None,
            unpaired_dropped=stats.dropped)

    @guarded_callback()
    def _on_status_timer(self) -> None:
        st = self.status()
        self._publish_status(diagnostic_status(st, name=self.get_fully_qualified_name(),
                                               calibration=self.calibration),
                             status_line(st, min_views=self.config.min_views))


def main(args: Sequence[str] | None = None) -> int:
    """Console script ``calibrator_node``: spin one CalibratorNode until shut down."""
    from calib_ros.ros.calibrator_config import _DESCRIPTIONS, parameter_help
    from calib_ros.ros.scripting import run_node_main

    usage = (__doc__ or "") + "\nParameters (--ros-args -p name:=value, or --params-file):\n" + \
        parameter_help(CalibratorConfig, _DESCRIPTIONS)
    return run_node_main(lambda context: CalibratorNode(context=context), args, usage)


if __name__ == "__main__":
    sys.exit(main())
