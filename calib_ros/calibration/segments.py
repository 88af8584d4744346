"""The bag's units of work: one log-time segment read, paired, filtered and detected.

A segment is a window of log time (:func:`segment_windows`). A worker process keeps the
bag open across its segments (:func:`run_segments` runs them in a process pool, or in this
process) and, per segment, reads the window, pairs left/right by header stamp
(:class:`calib_ros.io.pairing.StereoSynchronizer`) and decides per pair, cheapest test
first, whether to run the detector (interval, motion, similarity; the tests are described
in :mod:`calib_ros.calibration.views`). Only corners cross process boundaries (and one
sample pair for the report). The result of a segment depends on its window only, so any
number of workers, in any order, gives the same calibration.
"""

from __future__ import annotations

import bisect
import itertools
import logging
import multiprocessing as mp
import sys
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from numpy.typing import NDArray

from calib_ros.calibration.detection import DetectionHint, DetectorOptions, detect_next
from calib_ros.calibration.selection import (
    REFERENCE_RATE_HZ,
    apparent_motion_px,
    corner_motion_px,
    motion_limit_px,
    motion_thumbnail,
    similar_to_previous,
    thumbnail,
)
from calib_ros.core.errors import CalibError
from calib_ros.core.observations import Detection
from calib_ros.core.targets import target_from_description
from calib_ros.io.images import to_gray8
from calib_ros.io.pairing import StereoSynchronizer, default_slop_ns

if TYPE_CHECKING:
    from calib_ros.io.bag_reader import BagWindows

_log = logging.getLogger(__name__)

#: The pre-detection motion test compares a frame with its predecessor only when they are
#: at most this far apart: the brightness-constancy estimate holds for small motions.
MOTION_GATE_MAX_GAP_NS = 100_000_000


@dataclass(frozen=True, slots=True, kw_only=True)
class SegmentJob:
    """One segment's work and every filter setting (picklable: it crosses to a worker).

    Attributes:
        path: the bag.
        left_topic, right_topic: image topics (right None: mono).
        start_ns, stop_ns: the half-open log-time window.
        slop_ns: stereo pairing tolerance.
        board: the target's description (:meth:`Target.describe`).
        detector: detector options.
        skip_similar, similar_gray_levels, max_skip_ns: the similarity skip
            (:class:`~calib_ros.calibration.views.OfflineOptions`).
        min_interval_ns: at most one examined pair per this interval of stamps.
        want_sample: keep one raw image pair (for the report).
        skip_moving, max_motion_px, moving_stride_ns: the motion skip.
        log_time_stamps: header stamps do not advance: pair and time by log time.
    """

    path: str
    left_topic: str
    right_topic: str | None
    start_ns: int
    stop_ns: int
    slop_ns: int
    board: dict
    detector: DetectorOptions
    skip_similar: bool
    similar_gray_levels: float
    max_skip_ns: int
    min_interval_ns: int
    want_sample: bool
    skip_moving: bool
    max_motion_px: float
    moving_stride_ns: int
    log_time_stamps: bool

    @property
    def topics(self) -> tuple[str, ...]:
        """The image topics read (left, then right when stereo)."""
        return (self.left_topic,) + ((self.right_topic,) if self.right_topic else ())


@dataclass(frozen=True, slots=True)
class PairResult:
    """One pair of a segment.

    Attributes:
        stamp_ns: the pair's stamp.
        left, right: the detections (None: not found, or the detector did not run).
        skipped: None when examined; ``"interval"``, ``"similar"`` or ``"moving"`` when
            the detector did not run.
        previous: the left corners tracked into the preceding frame (for the motion test).
    """

    stamp_ns: int
    left: Detection | None
    right: Detection | None
    skipped: str | None
    previous: Detection | None = None


@dataclass(frozen=True, slots=True)
class SegmentResult:
    """What one segment gave.

    Attributes:
        results: one per pair formed in the window, stamp order.
        frames: frames read per topic.
        sizes: image sizes seen per topic.
        unmatched: frames left without a partner.
        sample: one raw (left, right) image pair when the job asked for it.
    """

    results: tuple[PairResult, ...]
    frames: dict[str, int]
    sizes: dict[str, tuple[tuple[int, int], ...]]
    unmatched: int
    sample: tuple[NDArray[np.uint8], NDArray[np.uint8] | None] | None


#: The bag each worker process keeps open across its segments (key: path and topics).
_WORKER_BAGS: dict[tuple[str, tuple[str, ...]], BagWindows] = {}


def _segment_in_worker(job: SegmentJob) -> SegmentResult:
    """Run :func:`_process_segment` on this process's open bag (the pool's entry point).

    Args:
        job: the segment; its bag is opened on first use and kept open for the next jobs.
    """
    from calib_ros.io.bag_reader import BagWindows

    key = (job.path, job.topics)
    bag = _WORKER_BAGS.get(key)
    if bag is None:
        for old in _WORKER_BAGS.values():
            old.close()
        _WORKER_BAGS.clear()
        # A forked worker reads its parent's check of the chunk index (done just before).
        bag = _WORKER_BAGS[key] = BagWindows(job.path, job.topics, verify_crcs=False,
                                             reuse_index_check=True)
    return _process_segment(job, bag)


def _process_segment(job: SegmentJob, bag: BagWindows) -> SegmentResult:
    """Worker: read one log-time window, pair, skip near-duplicates, detect.

    The result depends on the window only (the detection hints start afresh in each
    segment), so any number of workers, in any order, gives the same calibration.

    Args:
        job: the window (``start_ns`` .. ``stop_ns``, log time) and every filter setting.
        bag: the open bag holding ``job.topics``.

    Returns:
        One result per pair formed in the window, the frame counts and image sizes per
        topic, the frames left unmatched and, when ``job.want_sample``, one image pair.
    """
    return _SegmentWorker(job, bag).run()


class _SegmentWorker:
    """The state of one segment's read: pairing, the skip tests and the detection hints."""

    def __init__(self, job: SegmentJob, bag: BagWindows) -> None:
        self.job = job
        self.bag = bag
        self.hints = [DetectionHint(), DetectionHint()]  # what each camera's last detection says
        self.target = target_from_description(job.board)
        self.frames: Counter[str] = Counter()
        self.sizes: dict[str, set[tuple[int, int]]] = {t: set() for t in job.topics}
        self.sync: StereoSynchronizer[NDArray[np.uint8]] = StereoSynchronizer(slop_ns=job.slop_ns)
        self.results: list[PairResult] = []
        self.last_thumb: tuple[int, NDArray[np.float32]] | None = None  # last still examined
        self.last_stamp = -(1 << 62)  # stamp of the last pair run through the detector
        self.due = -(1 << 62)  # pairs stamped before this are not examined
        self.sample: tuple[NDArray[np.uint8], NDArray[np.uint8] | None] | None = None
        self.prev: tuple[int, NDArray[np.uint8]] | None = None  # the preceding left frame
        self.last_motion: tuple[int, NDArray[np.float32]] | None = None  # newest motion thumb
        self.board_box: tuple[float, float, float, float] | None = None  # where the gate looks
        self.need_neighbour = False  # set on skipping ahead in a fast stream
        self.unmatched = 0
        self.offset: int | None = None  # min(log time - stamp) seen
        self.periods: list[int] = []  # recent left stamp steps
        self.last_left: int | None = None

    def moving(self, stamp_ns: int, left: NDArray[np.uint8],
               before: tuple[int, NDArray[np.uint8]] | None) -> bool:
        """Whether the board area of ``left`` moved faster than the selector accepts.

        Args:
            stamp_ns: stamp of ``left``.
            left: the left grey image, H x W uint8.
            before: (stamp, image) of the preceding left frame, or None.

        Returns:
            False without a close predecessor (stills, a gap) or after skipping for
            ``max_skip_ns``; otherwise whether the apparent motion, scaled to
            :data:`REFERENCE_RATE_HZ`, exceeds ``max_motion_px``.
        """
        job = self.job
        if (before is None or before[1].shape != left.shape
                or not 0 < stamp_ns - before[0] <= MOTION_GATE_MAX_GAP_NS
                or stamp_ns - self.last_stamp >= job.max_skip_ns):
            return False  # no close predecessor (stills, a gap), or skipped too long
        if self.last_motion is not None and self.last_motion[0] == before[0]:
            then = self.last_motion[1]  # scanning consecutive frames: reuse the thumbnail
        else:
            then = motion_thumbnail(before[1])
        now = motion_thumbnail(left)
        self.last_motion = (stamp_ns, now)
        m = apparent_motion_px(now, then, left.shape[1], region=self.board_box)
        return (m * 1e9 / (REFERENCE_RATE_HZ * (stamp_ns - before[0]))
                > motion_limit_px(job.max_motion_px, left.shape[1]))

    def find(self, image: NDArray[np.uint8], cam: int, stamp_ns: int) -> Detection | None:
        """Detect the board in camera ``cam``'s image, updating that camera's hint.

        Args:
            image: grey image, H x W uint8.
            cam: 0 left, 1 right.
            stamp_ns: the image's stamp, carried by the detection.

        Returns:
            The detection, or None when the board is not found.
        """
        det, self.hints[cam] = detect_next(image, self.target, self.hints[cam],
                                           options=self.job.detector, stamp_ns=stamp_ns)
        return det

    def _skip_reason(self, stamp_ns: int, left: NDArray[np.uint8],
                     before: tuple[int, NDArray[np.uint8]] | None,
                     thumb: Callable[[], NDArray[np.float32]]) -> str | None:
        """Why the pair stamped ``stamp_ns`` is not examined, cheapest test first.

        Args:
            stamp_ns: the pair's stamp.
            left: its left grey image, H x W uint8.
            before: (stamp, image) of the preceding left frame, or None.
            thumb: the left image's thumbnail (computed only when the similarity test
                runs).

        Returns:
            ``"interval"``, ``"moving"`` or ``"similar"``; None to run the detector.
        """
        job = self.job
        if stamp_ns < self.due or (self.need_neighbour and before is None):
            # (after a skip ahead, the first pair read is the next one's neighbour only)
            self.need_neighbour = False
            return "interval"
        if job.skip_moving and self.moving(stamp_ns, left, before):
            self.due = stamp_ns + job.moving_stride_ns
            return "moving"
        last = self.last_thumb
        if (job.skip_similar and last is not None
                and stamp_ns - last[0] < job.max_skip_ns
                and similar_to_previous(thumb(), last[1],
                                        max_mean_abs_diff=job.similar_gray_levels)):
            return "similar"
        return None

    def handle(self, stamp_ns: int, left: NDArray[np.uint8],
               right: NDArray[np.uint8] | None) -> None:
        """Run one pair through the skip tests and, if it passes, the detector.

        Args:
            stamp_ns: the pair's (left) stamp.
            left: left grey image, H x W uint8.
            right: right grey image, or None for mono.
        """
        job = self.job
        if stamp_ns < self.last_stamp:  # the stamps went back (a clock reset): start afresh
            self.last_stamp = self.due = -(1 << 62)
            self.last_thumb = self.prev = None
        before, self.prev = self.prev, (stamp_ns, left)
        thumbs: list[NDArray[np.float32]] = []

        def thumb() -> NDArray[np.float32]:
            if not thumbs:
                thumbs.append(thumbnail(left))
            return thumbs[0]

        skipped = self._skip_reason(stamp_ns, left, before, thumb)
        if skipped is not None:
            self.results.append(PairResult(stamp_ns, None, None, skipped))
            return
        self.last_stamp = stamp_ns
        self.due = stamp_ns + job.min_interval_ns
        dl = self.find(left, 0, stamp_ns)
        dr = None
        if right is not None and dl is not None:
            # The right image is searched only when the left one has the board: it is no
            # look without the board, so the whole-image sector-based search may end it
            # whatever its hint's last one (detection.SB_PROBE_INTERVAL_NS spares looks
            # that most likely have no board, not this pair's).
            self.hints[1] = replace(self.hints[1], sb_probe_ns=None)
            dr = self.find(right, 1, stamp_ns)
        both = dl is not None and (right is None or dr is not None)
        if job.want_sample and self.sample is None and both:
            self.sample = (left.copy(), None if right is None else right.copy())
        moved = _track_back(left, before, dl) if dl is not None else None
        if dl is not None:
            self.board_box = _grown_box(dl.image_points)
        if dl is None or not (corner_motion_px(dl, moved)
                              > motion_limit_px(job.max_motion_px, dl.image_size[0])):
            # Later pairs are compared with this one; not with a board the selector will
            # drop as moving (the first frame of a hold after a fast move would otherwise
            # hide the whole hold as "similar").
            self.last_thumb = (stamp_ns, thumb())
        self.results.append(PairResult(stamp_ns, dl, dr, None, moved))

    def _read(self, raw: Any) -> int | None:
        """Count, decode and pair one message of the window; find where to skip ahead to.

        Args:
            raw: one bag message (``topic``, ``data``, ``msgtype``, ``log_time_ns``) at or
                after the window's start.

        Returns:
            The log time to resume reading at when the next pair due is more than a frame
            period away, else None (read on).
        """
        from calib_ros.io.bag_reader import decode_image

        job = self.job
        img = decode_image(raw.data, raw.msgtype)
        stamp = raw.log_time_ns if job.log_time_stamps else img.stamp_ns
        self.frames[raw.topic] += 1
        self.sizes[raw.topic].add(img.image_size)
        lag = raw.log_time_ns - stamp
        self.offset = lag if self.offset is None else min(self.offset, lag)
        if raw.topic == job.left_topic:
            if self.last_left is not None and stamp > self.last_left:
                self.periods = [*self.periods[-4:], stamp - self.last_left]
            self.last_left = stamp
        gray = to_gray8(img.array, img.encoding)
        if job.right_topic is None:
            self.handle(stamp, gray, None)
        else:
            add = self.sync.add_left if raw.topic == job.left_topic else self.sync.add_right
            for pair in add(stamp, gray):
                self.handle(pair.left_stamp_ns, pair.left, pair.right)
        if self.periods and self.offset is not None:
            period = max(self.periods)
            due_log = self.due - 2 * period + self.offset
            if due_log > raw.log_time_ns + period:
                # When the pair due starts a chunk, resume there rather than in the
                # chunk before (for its neighbour): the next pair is examined instead,
                # one period later, and one chunk fewer is decompressed.
                chunks = self.bag.chunk_starts_ns
                k = bisect.bisect_right(chunks, self.due + self.offset) - 1
                return max(due_log, chunks[k]) if k >= 0 else due_log
        return None

    def _read_window(self, start: int) -> int | None:
        """Read from log time ``start`` until the window ends or a skip ahead is due.

        Args:
            start: log time to read from, ns.

        Returns:
            The log time to resume at, or None at the end of the window.
        """
        from calib_ros.io.bag_reader import decode_image

        job = self.job
        for raw in self.bag.messages(start, job.stop_ns):
            if raw.log_time_ns < job.start_ns:
                if raw.topic == job.left_topic:
                    img = decode_image(raw.data, raw.msgtype)
                    stamp = raw.log_time_ns if job.log_time_stamps else img.stamp_ns
                    self.prev = (stamp, to_gray8(img.array, img.encoding))
                continue
            resume = self._read(raw)
            if resume is not None:
                return resume
        return None

    def run(self) -> SegmentResult:
        """Read the whole window and return what it gave (see :func:`_process_segment`)."""
        # Read the window; after each examined pair, skip ahead in log time to just before
        # the next pair the interval allows (chunks in between are not even decompressed).
        # Stamps map to log times by the smallest (log - stamp) offset seen, frames by the
        # longest recent frame period; resuming two periods early brings back the
        # preceding frame the motion tests compare with.
        job = self.job
        # Start a little early: the frame before the window is the first pair's neighbour
        # for the motion tests (it is not paired or counted: the previous segment owns it).
        start = max(job.start_ns - MOTION_GATE_MAX_GAP_NS, 0)
        while True:
            resume = self._read_window(start)
            if resume is None:  # the end of the window
                for pair in self.sync.flush():
                    self.handle(pair.left_stamp_ns, pair.left, pair.right)
                break
            # Frames read past the last pair are dropped with this synchronizer, not
            # counted as unmatched: their partners were skipped, not lost.
            st = self.sync.stats
            self.unmatched += st.unmatched_left + st.unmatched_right
            self.sync = StereoSynchronizer(slop_ns=job.slop_ns)
            self.prev = self.last_left = None
            self.need_neighbour = max(self.periods) <= MOTION_GATE_MAX_GAP_NS
            if resume >= job.stop_ns:
                break
            start = resume
        st = self.sync.stats
        return SegmentResult(tuple(self.results), dict(self.frames),
                              {t: tuple(sorted(s)) for t, s in self.sizes.items()},
                              self.unmatched + st.unmatched_left + st.unmatched_right,
                              self.sample)


def _grown_box(points: NDArray[np.float64]) -> tuple[float, float, float, float]:
    """Return the corners' bounding box grown by half its size (and 16 px) on each side.

    That is where the motion gate looks next (the board moves between looks; motion
    elsewhere in view is not its own).

    Args:
        points: image corners, N x 2 pixels.

    Returns:
        (x0, y0, x1, y1) in pixels.
    """
    lo, hi = points.min(axis=0), points.max(axis=0)
    pad = 0.5 * (hi - lo) + 16.0
    return (float(lo[0] - pad[0]), float(lo[1] - pad[1]), float(hi[0] + pad[0]),
            float(hi[1] + pad[1]))


def _track_back(gray: NDArray[np.uint8], before: tuple[int, NDArray[np.uint8]] | None,
                det: Detection) -> Detection | None:
    """Follow the detection's corners into the preceding frame (pyramidal Lucas-Kanade).

    A cheap stand-in for detecting the neighbour: the selector's motion test compares
    the two (board moving fast = motion blur and stereo de-synchronization).

    Args:
        gray: the detection's (H, W) uint8 image.
        before: (stamp, image) of the preceding frame, or None.
        det: the detection in ``gray``.

    Returns:
        The corners tracked (stamped ``before``'s stamp), or None without a preceding
        frame of the same size or with fewer than 4 corners tracked.
    """
    if before is None or before[1].shape != gray.shape:
        return None
    pts = det.image_points.astype(np.float32).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.03)
    back, status, _ = cv2.calcOpticalFlowPyrLK(gray, before[1], pts, None, winSize=(15, 15),
                                               maxLevel=3, criteria=crit)
    ok = status.ravel() == 1
    if ok.sum() < 4:
        return None
    return Detection(back.reshape(-1, 2)[ok].astype(float), det.point_ids[ok], det.image_size,
                     stamp_ns=before[0])


def segment_windows(start_ns: int, end_ns: int, segment_ns: int) -> list[tuple[int, int]]:
    """Split the log times start_ns..end_ns (inclusive) into windows of ``segment_ns``.

    Args:
        start_ns: first log time, ns.
        end_ns: last log time, ns.
        segment_ns: window length, ns (> 0).

    Returns:
        Half-open (start, stop) windows covering the range, at least one.
    """
    n = max(1, int(np.ceil((end_ns + 1 - start_ns) / segment_ns)))
    edges = [start_ns + k * segment_ns for k in range(n)] + [end_ns + 1]
    return list(itertools.pairwise(edges))


def estimate_slop(bag: BagWindows, topic: str) -> tuple[int, bool]:
    """Estimate the pairing tolerance from the first frames of ``topic``.

    Header stamps that do not advance (a driver that leaves them 0) cannot pair or time
    frames: the bag's log times (receive times) then stand in for them.

    Args:
        bag: the open bag.
        topic: the left image topic (its first 16 frames are read).

    Returns:
        (pairing tolerance in ns, whether to use log times instead of header stamps).
    """
    from calib_ros.io.bag_reader import decode_image

    stamps, logs = [], []
    for raw in bag.messages(topics=[topic]):
        stamps.append(decode_image(raw.data, raw.msgtype).stamp_ns)
        logs.append(raw.log_time_ns)
        if len(stamps) >= 16:
            break
    if len(stamps) < 2:
        return 5_000_000, False
    if len(set(stamps)) == 1:
        _log.warning("the header stamps of %s do not advance (all %d ns): frames are paired "
                     "and timed by the bag's log times; fix the camera driver's stamps",
                     topic, stamps[0])
        return default_slop_ns(logs), True
    return default_slop_ns(stamps), False


def run_segments(jobs: Sequence[SegmentJob], workers: int,
              prepare: Callable[[], object] | None = None) -> Iterator[SegmentResult]:
    """Run the segment jobs, in this process or a process pool; yield results in job order.

    Args:
        jobs: the segments (all of one bag).
        workers: processes; 1 (or a single job) reads in this process.
        prepare: called once after the workers have started.

    Raises:
        CalibError: a worker process died.
    """
    from calib_ros.io.bag_reader import BagWindows

    if workers <= 1 or len(jobs) == 1:
        if prepare is not None:
            prepare()
        with BagWindows(jobs[0].path, jobs[0].topics, verify_crcs=False,
                        reuse_index_check=True) as bag:
            for job in jobs:
                yield _process_segment(job, bag)
        return
    # Fork starts workers in milliseconds with everything imported; "spawn" when this
    # process may hold rclpy/DDS threads (forking those is unsafe) or on other platforms.
    method = "fork" if (sys.platform == "linux" and "rclpy" not in sys.modules) else "spawn"
    ctx = mp.get_context(method)
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        results = pool.map(_segment_in_worker, jobs)  # submits every job now
        if prepare is not None:
            prepare()
        try:
            yield from results
        except BrokenProcessPool:
            raise CalibError("a detection worker process died (killed by the out-of-memory "
                             "killer or a signal); free memory or pass --workers 1") from None


__all__ = [
    "MOTION_GATE_MAX_GAP_NS",
    "PairResult",
    "SegmentJob",
    "SegmentResult",
    "estimate_slop",
    "run_segments",
    "segment_windows",
]
