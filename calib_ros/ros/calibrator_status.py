"""What the calibrator node reports.

Stage timings, a status snapshot, bad-message counts, and their DiagnosticArray and
log-line forms (kept out of the node so it stays readable).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from rclpy.impl.rcutils_logger import RcutilsLogger

from calib_ros.calibration.collector import Progress
from calib_ros.core.results import StereoCalibration


@dataclass(slots=True)
class IngestTiming:
    """Seconds spent per stage (sums; see bench/bench_node.py).

    Attributes:
        callback_s: image callbacks on the executor (validation, pairing, queueing).
        convert_s: decoding and conversion to gray.
        detect_s: target detection in both images.
        select_s: view selection and coverage.
        solve_s: calibration solves.
        frames: frames processed.
    """

    callback_s: float = 0.0
    convert_s: float = 0.0
    detect_s: float = 0.0
    select_s: float = 0.0
    solve_s: float = 0.0
    frames: int = 0


@dataclass(frozen=True, slots=True, kw_only=True)
class CalibratorStatus:
    """A snapshot of what the node did (what the status topic reports).

    Attributes:
        progress: coverage of the kept views.
        images_received: image messages received (both sides, bad ones included).
        pairs: stereo pairs formed.
        processed: pairs the worker processed.
        dropped: pairs replaced in the queue before processing (load).
        unmatched_left, unmatched_right: images that found no partner within the slop.
        bad: bad messages by kind.
        gate: last quality-gate verdict ("not run", "passed", "refused: ...").
        calibrated: a calibration is published.
        unpaired_dropped: images dropped unpaired because a pairing queue was full
            (``max_pending``: e.g. one camera stopped).
    """

    progress: Progress
    images_received: int
    pairs: int
    processed: int
    dropped: int
    unmatched_left: int
    unmatched_right: int
    bad: dict[str, int] = field(default_factory=dict)
    gate: str = "not run"
    calibrated: bool = False
    unpaired_dropped: int = 0

    @property
    def drop_rate(self) -> float:
        """Pairs dropped before detection (load) / pairs formed; 0 before any pair."""
        return self.dropped / self.pairs if self.pairs else 0.0


class BadMessageLog:
    """Counts bad messages by kind; logs the first of each kind (thread-safe)."""

    def __init__(self, logger: RcutilsLogger) -> None:
        self._logger = logger
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {}

    def report(self, kind: str, detail: str) -> None:
        """Count one bad message of ``kind``; the first of each kind is logged with ``detail``."""
        with self._lock:
            n = self.counts.get(kind, 0) + 1
            self.counts[kind] = n
        if n == 1:
            self._logger.warning(
                f"skipping bad message ({kind}): {detail}; further '{kind}' messages are "
                "counted in the status, not logged")

    def snapshot(self) -> dict[str, int]:
        """Counts by kind so far."""
        with self._lock:
            return dict(self.counts)


def diagnostic_status(st: CalibratorStatus, *, name: str,
                      calibration: StereoCalibration | None) -> DiagnosticStatus:
    """The status as one ``diagnostic_msgs/DiagnosticStatus`` (values are strings).

    Level OK while collecting or calibrated, WARN after a quality-gate refusal.
    """
    p = st.progress
    values: dict[str, object] = {
        "views": p.views, "coverage_x": f"{p.x:.3f}", "coverage_y": f"{p.y:.3f}",
        "coverage_size": f"{p.size:.3f}", "coverage_skew": f"{p.skew:.3f}",
        "sharpness": f"{p.sharpness:.4f}", "ready": p.ready,
        "images_received": st.images_received, "pairs": st.pairs,
        "processed": st.processed, "dropped_frames": st.dropped,
        "drop_rate": f"{st.drop_rate:.4f}", "unpaired_dropped": st.unpaired_dropped,
        "unmatched_left": st.unmatched_left, "unmatched_right": st.unmatched_right,
        "gate": st.gate, "calibrated": st.calibrated, "hints": "; ".join(p.hints)}
    values.update({f"bad_{k}": v for k, v in st.bad.items()})
    if calibration is not None:
        values.update(rms_px=f"{calibration.rms_px:.4f}",
                      epipolar_px=f"{calibration.epipolar_px:.4f}",
                      baseline_m=f"{calibration.baseline_m:.5f}")
    refused = not st.calibrated and st.gate.startswith("refused")
    summary = "calibrated" if st.calibrated else \
        f"collecting: {p.views} views" + (", gate refused" if refused else "")
    lost = lost_frames(st)
    if lost:
        values["lost"] = lost
        summary += f"; frames lost: {lost}"
    return DiagnosticStatus(level=DiagnosticStatus.WARN if refused else DiagnosticStatus.OK,
                            name=name, message=summary, hardware_id="stereo",
                            values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])


def status_line(st: CalibratorStatus, *, min_views: int) -> str:
    """One readable log line of the status."""
    p = st.progress
    line = (f"views {p.views}/{min_views} | x {p.x:.2f} y {p.y:.2f} size {p.size:.2f} skew "
            f"{p.skew:.2f} | pairs {st.pairs} dropped {st.dropped} unmatched "
            f"{st.unmatched_left}+{st.unmatched_right} bad {sum(st.bad.values())} | gate: "
            f"{st.gate}")
    lost = lost_frames(st)
    if lost:
        line += f" | lost: {lost}"
    if p.hints and not st.calibrated:
        line += f" | next: {p.hints[0]}"
    return line


def lost_frames(st: CalibratorStatus) -> str:
    """What was lost before detection, as a sentence ("" when nothing was).

    Frames the busy detector skipped, and images whose partner never arrived (lost on the
    way).
    """
    parts = []
    if st.dropped:
        parts.append(f"{st.dropped} of {st.pairs} stereo frames skipped while the detector "
                     "was busy")
    unmatched = st.unmatched_left + st.unmatched_right + st.unpaired_dropped
    if unmatched:
        parts.append(f"{unmatched} images without their partner (lost in transport or "
                     "out of sync)")
    if not parts:
        return ""
    return "; ".join(parts) + " (slow the source down: a bag player with ready= or pace " \
        "'recorded', or a lower camera rate)"


__all__ = ["BadMessageLog", "CalibratorStatus", "IngestTiming", "diagnostic_status",
           "lost_frames", "status_line"]
