"""Offline calibration straight from a bag: parallel detection, view selection, solve.

The bag is split into log-time segments; a process pool reads them (each worker keeps one
:class:`~calib_ros.io.bags.BagWindows` open and seeks through the chunk index), decodes,
pairs left/right by header stamp (:class:`calib_ros.io.pairing.StereoSynchronizer`) and
decides per pair, cheapest test first, whether to run the detector:

1. interval: at most one examined pair per ``min_interval_s`` of stamps (30 Hz
   neighbours hold the same pose). After each examined pair the worker *skips ahead* in
   log time to just before the next pair it may examine: the frames in between are never
   decompressed nor decoded (so they are not checked either; a size change that persists
   is caught at the next frame read).
2. moving: :func:`~calib_ros.calibration.selection.apparent_motion_px` against the preceding
   frame, on thumbnails, around where the last board was (motion elsewhere in view and
   changes of exposure do not count); a board moving faster than the selector accepts is
   not detected, and the next look is ``moving_stride_s`` later.
3. similar: a thumbnail that barely differs from the last examined pair.

The detector then runs with the stream's :class:`~calib_ros.calibration.detection.DetectionHint`
(coarse search only for boards large enough, the OpenCV detector that last worked first).
Only corners cross process boundaries (and one sample pair for the report); memory is
bounded whatever the bag length. A pair whose two messages straddle a segment boundary in
log time is lost (one per segment when the cameras are logged together; more when one
camera's messages are logged much later than the other's), and counted as unmatched.
``bench/bench_offline.py`` measures it all.

The main process then offers the detected pairs in stamp order to the
:class:`calib_ros.calibration.selection.ViewSelector` and solves with its well-spread subset.
"""

from __future__ import annotations

import bisect
import itertools
import logging
import multiprocessing as mp
import os
import sys
import threading
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from numpy.typing import NDArray

from calib_ros.calibration.detection import DetectionHint, DetectorOptions, detect, detect_next
from calib_ros.calibration.selection import (
    REFERENCE_RATE_HZ,
    DropReason,
    Verdict,
    ViewSelector,
    apparent_motion_px,
    corner_motion_px,
    motion_thumbnail,
    similar_to_previous,
    thumbnail,
)
from calib_ros.core.errors import BagError, CalibError, InputError, NotEnoughViewsError
from calib_ros.core.observations import Detection
from calib_ros.core.targets import Target, target_from_description
from calib_ros.io.images import read_image_file, to_gray8
from calib_ros.io.pairing import StereoSynchronizer, default_slop_ns

if TYPE_CHECKING:
    from calib_ros.io.bag_reader import BagWindows

_log = logging.getLogger(__name__)

DEFAULT_LEFT_TOPIC = "/stereo/left/image_raw"
DEFAULT_RIGHT_TOPIC = "/stereo/right/image_raw"

#: The pre-detection motion test compares a frame with its predecessor only when they are
#: at most this far apart: the brightness-constancy estimate holds for small motions.
MOTION_GATE_MAX_GAP_NS = 100_000_000


@dataclass(frozen=True, slots=True, kw_only=True)
class OfflineOptions:
    """How frames are read and filtered before the solve.

    Attributes:
        left_topic, right_topic: image topics (right None: mono calibration).
        slop_ns: stereo pairing tolerance; None = half the frame period.
        detector: detector options (coarse search at half resolution by default).
        workers: processes for detection (default: the machine's cores).
        segment_s: log-time length of one unit of work (at least five detection
            intervals when ``max_examined`` lengthens them).
        skip_similar: skip the detector on pairs whose thumbnails differ from the last
            processed pair by less than ``similar_gray_levels``...
        similar_gray_levels: ...mean absolute difference, grey levels.
        max_skip_s: ...but never skip for longer than this (or twice the detection
            interval, when ``max_examined`` makes that longer).
        skip_moving: skip the detector on pairs whose left image moved, by
            :func:`~calib_ros.calibration.selection.apparent_motion_px` against the preceding
            frame, more than ``max_motion_px`` (the selector would drop them), and look at
            a later pair instead; never for longer than ``max_skip_s``.
        moving_stride_s: ...the first pair at least this much later (frames in between
            are not even read: a board moving at one instant moves at the next).
        min_interval_s: run the detector at most once per this interval of stamps (30 Hz
            neighbours hold the same pose; 0 examines every pair).
        max_examined: ...and, in a long recording, at most about this many times over
            the whole bag: the interval grows to duration / max_examined, so the cost
            per second of recording falls as bags grow while the examined pairs still
            spread over all of it (0: no such limit; ignored when min_interval_s is 0).
        max_views: views used by the solve, chosen for coverage and tilt diversity.
        min_sharpness, max_motion_px: the selector's blur and motion thresholds.
    """

    left_topic: str = DEFAULT_LEFT_TOPIC
    right_topic: str | None = DEFAULT_RIGHT_TOPIC
    slop_ns: int | None = None
    detector: DetectorOptions = field(default_factory=lambda: DetectorOptions(coarse_scale=0.5))
    workers: int | None = None
    segment_s: float = 2.0
    skip_similar: bool = True
    similar_gray_levels: float = 1.5
    max_skip_s: float = 1.0
    skip_moving: bool = True
    moving_stride_s: float = 0.2
    min_interval_s: float = 0.2
    max_examined: int = 150
    max_views: int = 60
    min_sharpness: float = 0.1
    max_motion_px: float = 2.0


@dataclass(frozen=True, slots=True, eq=False)
class CollectedViews:
    """What the bag gave.

    Attributes:
        pairs: the selected (left, right) detections (right None for mono), stamp order.
        stats: counts: frames (read), pairs (formed from them), detected, boards_found,
            skipped_interval / _moving / _similar (detector not run), and per drop
            reason of the selector.
        image_size_left, image_size_right: image sizes (right None for mono).
        duration_s: recorded duration of the bag.
        slop_ns: the pairing tolerance used.
        sample: one raw (left, right) image pair for the report's rectified view.
        all_kept: number of views the selector kept before the final subset.
        verdicts: for image files, one ``{"files": [left, right], "verdict": ...}`` per
            offered image (pair) in offer order: ``"used"``, ``"kept"`` (pooled but not in
            the final subset) or the selector's drop reason. Empty for bags.
    """

    pairs: tuple[tuple[Detection, Detection | None], ...]
    stats: dict[str, int]
    image_size_left: tuple[int, int]
    image_size_right: tuple[int, int] | None
    duration_s: float
    slop_ns: int
    sample: tuple[NDArray[np.uint8], NDArray[np.uint8] | None] | None
    all_kept: int
    verdicts: tuple[dict[str, Any], ...] = ()


@dataclass(frozen=True, slots=True)
class _Job:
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
    log_time_stamps: bool  # header stamps do not advance: pair and time by log time

    @property
    def topics(self) -> tuple[str, ...]:
        return (self.left_topic,) + ((self.right_topic,) if self.right_topic else ())


@dataclass(frozen=True, slots=True)
class _PairResult:
    stamp_ns: int
    left: Detection | None
    right: Detection | None
    skipped: str | None  # None: examined; "interval", "similar", "moving": detector not run
    previous: Detection | None = None  # left corners tracked into the preceding frame


@dataclass(frozen=True, slots=True)
class _SegmentResult:
    results: tuple[_PairResult, ...]
    frames: dict[str, int]
    sizes: dict[str, tuple[tuple[int, int], ...]]
    unmatched: int
    sample: tuple[NDArray[np.uint8], NDArray[np.uint8] | None] | None


#: The bag each worker process keeps open across its segments (key: path and topics).
_WORKER_BAGS: dict[tuple[str, tuple[str, ...]], BagWindows] = {}


def _segment_in_worker(job: _Job) -> _SegmentResult:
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
        bag = _WORKER_BAGS[key] = BagWindows(job.path, job.topics, verify_crcs=False)
    return _process_segment(job, bag)


def _process_segment(job: _Job, bag: BagWindows) -> _SegmentResult:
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

    def __init__(self, job: _Job, bag: BagWindows) -> None:
        self.job = job
        self.bag = bag
        self.hints = [DetectionHint(), DetectionHint()]  # what each camera's last detection says
        self.target = target_from_description(job.board)
        self.frames: Counter[str] = Counter()
        self.sizes: dict[str, set[tuple[int, int]]] = {t: set() for t in job.topics}
        self.sync: StereoSynchronizer[NDArray[np.uint8]] = StereoSynchronizer(slop_ns=job.slop_ns)
        self.results: list[_PairResult] = []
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
        return m * 1e9 / (REFERENCE_RATE_HZ * (stamp_ns - before[0])) > job.max_motion_px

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
            self.results.append(_PairResult(stamp_ns, None, None, skipped))
            return
        self.last_stamp = stamp_ns
        self.due = stamp_ns + job.min_interval_ns
        dl = self.find(left, 0, stamp_ns)
        dr = None
        if right is not None and dl is not None:
            dr = self.find(right, 1, stamp_ns)
        both = dl is not None and (right is None or dr is not None)
        if job.want_sample and self.sample is None and both:
            self.sample = (left.copy(), None if right is None else right.copy())
        moved = _track_back(left, before, dl) if dl is not None else None
        if dl is not None:
            self.board_box = _grown_box(dl.image_points)
        if dl is None or not corner_motion_px(dl, moved) > job.max_motion_px:
            # Later pairs are compared with this one; not with a board the selector will
            # drop as moving (the first frame of a hold after a fast move would otherwise
            # hide the whole hold as "similar").
            self.last_thumb = (stamp_ns, thumb())
        self.results.append(_PairResult(stamp_ns, dl, dr, None, moved))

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

    def run(self) -> _SegmentResult:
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
        return _SegmentResult(tuple(self.results), dict(self.frames),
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


def _segments(start_ns: int, end_ns: int, segment_ns: int) -> list[tuple[int, int]]:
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


def _estimate_slop(bag: BagWindows, topic: str) -> tuple[int, bool]:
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


def _run_jobs(jobs: Sequence[_Job], workers: int,
              prepare: Callable[[], object] | None = None) -> Iterator[_SegmentResult]:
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
        with BagWindows(jobs[0].path, jobs[0].topics, verify_crcs=False) as bag:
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


def collect_views(path: str | Path, target: Target, *, options: OfflineOptions | None = None,
                  progress: Callable[[dict[str, float]], None] | None = None,
                  prepare: Callable[[], object] | None = None) -> CollectedViews:
    """Read a bag and select the views to calibrate with.

    Args:
        path: rosbag2 folder, bare .mcap, or .db3 folder.
        target: the calibration target.
        options: topics, detector, filters.
        progress: called once before reading (all counts 0) and after each segment with
            running counts for a progress bar: ``frames`` (read), ``boards`` (pairs with
            the board in both images), ``kept`` (views kept), ``coverage`` (the least of
            ROS's x, y, size and skew progress of the kept left views, 0..1),
            ``segments`` (done) and ``segments_total``.
        prepare: called once in this process after the workers have started, e.g. to
            import the solver while they detect (its import then costs no wall time).

    Raises:
        BagError: unreadable bag, missing topics, size mismatches.
        NotEnoughViewsError: the board was never found in both images.
    """
    # (the bag libraries are imported here, not by the module: image folders never need them)
    from calib_ros.io.bag_reader import BagWindows

    options = options or OfflineOptions()
    p = Path(path)
    topics = [options.left_topic] + ([options.right_topic] if options.right_topic else [])
    # No whole-file CRC pass (it reads every byte: a second per 1.7 GB): each chunk this
    # reads is CRC-checked as it is decompressed, and chunks never read cannot affect
    # the calibration.
    with BagWindows(p, verify_crcs=False) as bag:
        info = bag.info
        _check_topics(info, p, topics)
        slop, log_times = _estimate_slop(bag, topics[0])
        slop = options.slop_ns if options.slop_ns is not None else slop
    interval_ns = int(options.min_interval_s * 1e9)
    segment_ns = int(options.segment_s * 1e9)
    if interval_ns > 0 and options.max_examined > 0:
        longer = (info.end_ns - info.start_ns) // options.max_examined
        if longer > interval_ns:
            # A segment examines its first pair afresh: hold several intervals in each.
            interval_ns, segment_ns = longer, max(segment_ns, 5 * longer)
    segs = _segments(info.start_ns, info.end_ns, max(segment_ns, 1))
    workers = options.workers or min(os.cpu_count() or 1, len(segs))
    jobs = [_Job(str(p), options.left_topic, options.right_topic, a, b, slop, target.describe(),
                 options.detector, options.skip_similar, options.similar_gray_levels,
                 max(int(options.max_skip_s * 1e9), 2 * interval_ns), interval_ns,
                 k == len(segs) // 2, options.skip_moving, options.max_motion_px,
                 int(options.moving_stride_s * 1e9), log_times)
            for k, (a, b) in enumerate(segs)]
    stereo = options.right_topic is not None
    selector = ViewSelector(target, stereo=stereo, max_views=options.max_views,
                            min_sharpness=options.min_sharpness,
                            max_motion_px=options.max_motion_px)
    stats: Counter[str] = Counter()
    sizes: dict[str, set[tuple[int, int]]] = {t: set() for t in topics}
    sample = None
    done = 0
    if progress is not None:
        progress({"frames": 0, "boards": 0, "kept": 0, "coverage": 0.0, "segments": 0,
                  "segments_total": len(jobs)})
    for seg in _run_jobs(jobs, workers, prepare):
        _tally_segment(seg, p, stats, sizes, selector, stereo=stereo)
        if seg.sample is not None and sample is None:
            sample = seg.sample
        done += 1
        if progress is not None:
            cov = selector.coverage().progress if selector.n_kept else (0.0,) * 4
            progress({"frames": stats["frames"], "boards": stats["boards_found"],
                      "kept": selector.n_kept, "coverage": min(cov), "segments": done,
                      "segments_total": len(jobs)})
    size_l, size_r = _image_sizes(sizes, p, topics, stereo=stereo)
    if stereo and stats["pairs"] == 0:
        raise BagError(f"no left/right pair of bag {p} matches within the slop of "
                       f"{slop / 1e6:.1f} ms; check the topics or pass a larger `slop`")
    for reason, n in selector.counts().items():
        stats[f"dropped_{reason.name.lower()}"] = n
    stats["kept"] = selector.n_kept
    if selector.n_kept == 0:
        found = stats["boards_found"]
        raise NotEnoughViewsError(
            f"the board ({_describe(target)}) was found in {found} of {stats['detected']} "
            f"examined {'stereo pairs' if stereo else 'frames'} and no view was usable "
            f"({_drop_summary(selector)}); check the `board` (cols x rows count inner corners)")
    chosen = selector.select(options.max_views)
    pairs = selector.views(chosen)
    stats["used"] = len(pairs)
    return CollectedViews(tuple(pairs), dict(stats), size_l, size_r,
                          info.duration_ns / 1e9, slop, sample, selector.n_kept)


def _check_topics(info: Any, p: Path, topics: Sequence[str]) -> None:
    """Check that the bag holds each of ``topics`` with at least one message.

    Args:
        info: the bag's summary (:attr:`BagWindows.info`: ``topics``, ``image_topics``).
        p: the bag's path (for the messages).
        topics: the image topics to read.

    Raises:
        BagError: a topic is missing or empty.
    """
    for t in topics:
        if t not in info.topics:
            have = ", ".join(info.image_topics) or "none"
            raise BagError(f"bag {p} has no topic {t!r}; its image topics are: {have}. "
                           "Pass `left_topic` / `right_topic`")
        if info.topics[t].count == 0:
            raise BagError(f"topic {t!r} in bag {p} has no messages")


def _tally_segment(seg: _SegmentResult, p: Path, stats: Counter[str],
                   sizes: dict[str, set[tuple[int, int]]], selector: ViewSelector, *,
                   stereo: bool) -> None:
    """Add one segment's counts and sizes, and offer its examined pairs to the selector.

    Args:
        seg: the segment's result.
        p: the bag's path (for the messages).
        stats: running counts, updated in place.
        sizes: image sizes seen per topic, updated in place.
        selector: receives every examined pair, in stamp order.
        stereo: whether a board needs the right image too to count as found.

    Raises:
        BagError: a topic's image size changes within the bag.
    """
    stats["frames"] += sum(seg.frames.values())
    stats["unmatched_frames"] += seg.unmatched
    for t, s in seg.sizes.items():
        sizes[t].update(s)
        if len(sizes[t]) > 1:
            raise BagError(f"the image size of topic {t!r} changes within bag {p} "
                           f"({sorted(sizes[t])}); calibrate each resolution separately")
    for r in seg.results:
        stats["pairs"] += 1
        if r.skipped:
            stats[f"skipped_{r.skipped}"] += 1
            continue
        stats["detected"] += 1
        stats["boards_found"] += int(r.left is not None and (not stereo or r.right is not None))
        selector.offer(r.left, r.right, previous=r.previous)


def _image_sizes(sizes: dict[str, set[tuple[int, int]]], p: Path, topics: Sequence[str], *,
                 stereo: bool) -> tuple[tuple[int, int], tuple[int, int] | None]:
    """Return the (left, right) image size, (width, height) pixels; right None for mono.

    Args:
        sizes: the image sizes seen per topic (at most one each).
        p: the bag's path (for the messages).
        topics: the left topic, then the right one for stereo.
        stereo: whether there is a right camera.

    Raises:
        BagError: a camera has no image, or the two cameras' sizes differ.
    """
    size_l = next(iter(sizes[topics[0]]), None)
    size_r = next(iter(sizes[topics[1]]), None) if stereo else None
    if size_l is None or (stereo and size_r is None):
        raise BagError(f"bag {p} holds no image on {', '.join(topics)}")
    if size_r is not None and size_l != size_r:
        raise BagError(f"left images are {size_l[0]}x{size_l[1]} but right images are "
                       f"{size_r[0]}x{size_r[1]}; both cameras must have one resolution")
    return size_l, size_r


def _describe(target: Target) -> str:
    """Describe a target for messages, e.g. ``chessboard 9x6 inner corners``.

    Args:
        target: the target.
    """
    d = target.describe()
    return f"{d['type']} {d['cols']}x{d['rows']} inner corners"


def _drop_summary(selector: ViewSelector) -> str:
    """Summarize the selector's drop counts for messages (``none offered`` without any).

    Args:
        selector: the selector.
    """
    parts = [f"{n} {r.value}" for r, n in selector.counts().items() if n]
    return ", ".join(parts) or "none offered"


def collect_from_images(left_paths: Sequence[Path], right_paths: Sequence[Path] | None,
                        target: Target, *, detector: DetectorOptions | None = None,
                        max_views: int = 60,
                        progress: Callable[[int, int], None] | None = None) -> CollectedViews:
    """Select the views to calibrate with from image files (pairs by sorted order).

    Stills have no stamps: each detection's ``stamp_ns`` is the file's index (an order,
    not a time), and the selector runs without its motion test (``stills=True``).

    Args:
        left_paths: left (or mono) image files, in pairing order.
        right_paths: right image files, one per left file; None for mono.
        target: the calibration target.
        detector: detector options (default: thorough, :attr:`DetectorOptions.thorough`).
        max_views: views used by the solve.
        progress: called as ``progress(done, total)`` as pairs are detected (e.g. for a
            progress bar).

    Returns:
        The selected views; the verdict of every file is in ``CollectedViews.verdicts``.

    Raises:
        InputError: no images, unequal left/right counts, or differing image sizes.
        NotEnoughViewsError: the board was usable in no image (pair).
    """
    detector = detector or DetectorOptions(thorough=True)

    if right_paths is not None and len(left_paths) != len(right_paths):
        raise InputError(f"{len(left_paths)} left images but {len(right_paths)} right images; "
                         "the folders must pair one to one (sorted by name)")
    if not left_paths:
        raise InputError("no image matches the given pattern; check the glob (quote it)")
    stereo = right_paths is not None
    selector = ViewSelector(target, stereo=stereo, max_views=max_views, stills=True)
    offered: list[tuple[list[str], Verdict]] = []
    stats: Counter[str] = Counter()
    sizes: set[tuple[int, int]] = set()
    sample = None

    done, done_lock = [0], threading.Lock()

    def load_and_detect(k: int) -> tuple[list[NDArray[np.uint8]], Detection | None,
                                         Detection | None]:
        imgs = []
        for path in [left_paths[k]] + ([right_paths[k]] if right_paths is not None else []):
            imgs.append(read_image_file(path))  # the one image intake (limits, grey rule)
        dl = detect(imgs[0], target, options=detector, stamp_ns=k)
        dr = detect(imgs[1], target, options=detector, stamp_ns=k) if stereo and dl else None
        if progress is not None:
            with done_lock:
                done[0] += 1
                progress(done[0], len(left_paths))
        return imgs, dl, dr

    # Threads, not processes: OpenCV releases the GIL while it decodes and detects, so a
    # few dozen images need no worker start-up; results are taken in file order.
    with ThreadPoolExecutor(max_workers=max(1, min(os.cpu_count() or 1, 4))) as pool:
        loaded = list(pool.map(load_and_detect, range(len(left_paths))))
    for k, (imgs, dl, dr) in enumerate(loaded):
        lp = left_paths[k]
        sizes.update((img.shape[1], img.shape[0]) for img in imgs)
        if len(sizes) > 1:
            raise InputError(f"images have different sizes {sorted(sizes)} (at {lp}); "
                             "calibrate one resolution at a time")
        stats["frames"] += len(imgs)
        stats["pairs"] += 1
        stats["boards_found"] += int(dl is not None and (not stereo or dr is not None))
        if sample is None and dl is not None and (not stereo or dr is not None):
            sample = (imgs[0], imgs[1] if stereo else None)
        names = [lp.name] + ([right_paths[k].name] if right_paths is not None else [])
        offered.append((names, selector.offer(dl, dr)))
    for reason, n in selector.counts().items():
        stats[f"dropped_{reason.name.lower()}"] = n
    stats["kept"] = selector.n_kept
    if selector.n_kept == 0:
        raise NotEnoughViewsError(f"the board ({_describe(target)}) was not usable in any image "
                                  f"({_drop_summary(selector)}); check that the board type and "
                                  "--cols x --rows (inner corners) match the printed board and "
                                  "that the whole board is in view in each image (e.g. inside a "
                                  "fisheye lens's image circle)")
    chosen = selector.select(max_views)
    pairs = selector.views(chosen)
    stats["used"] = len(pairs)
    size = sizes.pop()
    used = set(chosen)
    verdicts = tuple(
        {"files": names, "verdict": ("used" if v.index in used else "kept") if v.kept
         else v.reason.value if v.reason is not None else "dropped"}
        for names, v in offered)
    return CollectedViews(tuple(pairs), dict(stats), size, size if stereo else None, 0.0, 0,
                          sample, selector.n_kept, verdicts)


__all__ = [
    "DEFAULT_LEFT_TOPIC",
    "DEFAULT_RIGHT_TOPIC",
    "CalibError",
    "CollectedViews",
    "DropReason",
    "OfflineOptions",
    "collect_from_images",
    "collect_views",
]
