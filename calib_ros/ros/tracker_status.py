"""What the tracker node reports.

Per-body state, a status snapshot, and its DiagnosticArray and log-line forms (kept out
of the node, as :mod:`calib_ros.ros.calibrator_status`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

#: Body state before its first frame.
NOT_SEEN = "not seen yet"


@dataclass(frozen=True, slots=True)
class BodyState:
    """One body as of the last processed frame.

    Attributes:
        name: body name.
        status: ``tracked``, ``lost`` or :data:`NOT_SEEN`.
        reason: why it is lost ("" when tracked).
        tracked_frames, lost_frames: frames so far in each state.
        kinematics_reason: why the last frame had no twist/accel ("" when it had).
    """

    name: str
    status: str = NOT_SEEN
    reason: str = ""
    tracked_frames: int = 0
    lost_frames: int = 0
    kinematics_reason: str = ""


@dataclass(frozen=True, slots=True, kw_only=True)
class TrackerStatus:
    """A snapshot of what the node did (what the status topic reports).

    Attributes:
        calibrated: a calibration is loaded (file or topics).
        frame_id: world frame of the outputs.
        images_received: image messages received (both sides, bad ones included).
        pairs: stereo pairs formed.
        processed: pairs the worker took (tracked or refused).
        tracked_frames: pairs that went through the tracker.
        dropped: pairs replaced in the queue before processing (load).
        waiting_for_calibration: pairs skipped because no calibration had arrived yet.
        unmatched_left, unmatched_right: images that found no partner within the slop.
        bad: bad messages by kind.
        last_error: the last refusal of a pair by the tracker ("" if none).
        bodies: per body state.
        points_last: accepted triangulated points in the last frame.
        points_rejected: points rejected so far (reprojection error, fit outliers).
        sigma_px: pixel noise in use, px (0 before the first frame).
        rate_hz: frames tracked per second over the last status period (wall clock).
        latency_ms: mean (node clock now - image stamp) at publication over that period,
            ms; None when no frame was published or the clock is not running.
        processing_ms: mean tracker time per frame over that period, ms.
    """

    calibrated: bool
    frame_id: str
    images_received: int
    pairs: int
    processed: int
    tracked_frames: int
    dropped: int
    waiting_for_calibration: int
    unmatched_left: int
    unmatched_right: int
    bad: dict[str, int] = field(default_factory=dict)
    last_error: str = ""
    bodies: tuple[BodyState, ...] = ()
    points_last: int = 0
    points_rejected: int = 0
    sigma_px: float = 0.0
    rate_hz: float = 0.0
    latency_ms: float | None = None
    processing_ms: float | None = None

    @property
    def n_tracked(self) -> int:
        """Bodies tracked in the last frame."""
        return sum(b.status == "tracked" for b in self.bodies)


def summary(st: TrackerStatus) -> tuple[int, str]:
    """(DiagnosticStatus level, one sentence) for the status.

    ERROR: the tracker refuses the images (e.g. a calibration for another image size) and
    nothing is tracked. WARN: no calibration yet, no stereo pairs although images arrive,
    or a body lost. OK otherwise.
    """
    n = len(st.bodies)
    if st.last_error and st.n_tracked == 0:
        return DiagnosticStatus.ERROR, f"images refused: {st.last_error}"
    if not st.calibrated:
        return DiagnosticStatus.WARN, "waiting for the calibration (camera_info and extrinsics)"
    if st.pairs == 0:
        if st.images_received:
            return DiagnosticStatus.WARN, (
                f"no stereo pairs from {st.images_received} images ({st.unmatched_left} left "
                f"and {st.unmatched_right} right unmatched): stamps further apart than the "
                "slop, or one camera silent")
        return DiagnosticStatus.WARN, "no images yet"
    lost = [b for b in st.bodies if b.status != "tracked"]
    if lost:
        detail = "; ".join(f"{b.name} {b.status}" + (f" ({b.reason})" if b.reason else "")
                           for b in lost)
        return DiagnosticStatus.WARN, f"tracking {n - len(lost)}/{n} bodies: {detail}"
    return DiagnosticStatus.OK, f"tracking {n}/{n} bodies"


def diagnostic_status(st: TrackerStatus, *, name: str) -> DiagnosticStatus:
    """The status as one ``diagnostic_msgs/DiagnosticStatus`` (values are strings).

    Keys: the counts of :class:`TrackerStatus`, ``bad_<kind>`` per bad-message kind, and per
    body ``<body>`` (``tracked`` or ``lost: <reason>``), ``<body>_tracked_frames``,
    ``<body>_lost_frames``, ``<body>_kinematics`` (``ok`` or why not).
    """
    values: dict[str, object] = {
        "calibrated": st.calibrated, "frame_id": st.frame_id,
        "images_received": st.images_received, "pairs": st.pairs, "processed": st.processed,
        "tracked_frames": st.tracked_frames, "dropped_frames": st.dropped,
        "waiting_for_calibration": st.waiting_for_calibration,
        "unmatched_left": st.unmatched_left, "unmatched_right": st.unmatched_right,
        "rate_hz": f"{st.rate_hz:.2f}",
        "latency_ms": "unknown" if st.latency_ms is None else f"{st.latency_ms:.1f}",
        "processing_ms": "unknown" if st.processing_ms is None else f"{st.processing_ms:.2f}",
        "sigma_px": f"{st.sigma_px:.4f}", "points_last": st.points_last,
        "points_rejected": st.points_rejected, "bodies_tracked": st.n_tracked,
        "bodies_lost": len(st.bodies) - st.n_tracked, "last_error": st.last_error}
    values.update({f"bad_{k}": v for k, v in st.bad.items()})
    for b in st.bodies:
        values[b.name] = b.status if b.status != "lost" else f"lost: {b.reason}"
        values[f"{b.name}_tracked_frames"] = b.tracked_frames
        values[f"{b.name}_lost_frames"] = b.lost_frames
        values[f"{b.name}_kinematics"] = b.kinematics_reason or "ok"
    level, message = summary(st)
    return DiagnosticStatus(level=level, name=name, message=message, hardware_id="stereo",
                            values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])


def status_line(st: TrackerStatus) -> str:
    """One readable log line of the status."""
    _, message = summary(st)
    latency = "?" if st.latency_ms is None else f"{st.latency_ms:.0f}"
    return (f"{message} | {st.rate_hz:.1f} Hz, latency {latency} ms, "
            f"{st.processing_ms or 0.0:.1f} ms/frame | pairs {st.pairs} dropped {st.dropped} "
            f"unmatched {st.unmatched_left}+{st.unmatched_right} bad {sum(st.bad.values())} | "
            f"sigma {st.sigma_px:.3f} px, {st.points_rejected} points rejected")


__all__ = ["NOT_SEEN", "BodyState", "TrackerStatus", "diagnostic_status", "status_line",
           "summary"]
