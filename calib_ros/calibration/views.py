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

import logging
import os
import threading
from collections import Counter
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from calib_ros.calibration.detection import DetectorOptions, detect
from calib_ros.calibration.selection import (
    DropReason,
    Verdict,
    ViewSelector,
)
from calib_ros.core.errors import BagError, CalibError, InputError, NotEnoughViewsError
from calib_ros.core.observations import Detection
from calib_ros.core.targets import Target
from calib_ros.io.images import read_image_file

if TYPE_CHECKING:
    from calib_ros.calibration.segments import SegmentResult

_log = logging.getLogger(__name__)

DEFAULT_LEFT_TOPIC = "/stereo/left/image_raw"
DEFAULT_RIGHT_TOPIC = "/stereo/right/image_raw"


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
    # (the bag libraries and the process pool are imported here, not by the module: image
    # folders never need them)
    from calib_ros.calibration.segments import (
        SegmentJob,
        estimate_slop,
        run_segments,
        segment_windows,
    )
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
        slop, log_times = estimate_slop(bag, topics[0])
        slop = options.slop_ns if options.slop_ns is not None else slop
    interval_ns = int(options.min_interval_s * 1e9)
    segment_ns = int(options.segment_s * 1e9)
    if interval_ns > 0 and options.max_examined > 0:
        longer = (info.end_ns - info.start_ns) // options.max_examined
        if longer > interval_ns:
            # A segment examines its first pair afresh: hold several intervals in each.
            interval_ns, segment_ns = longer, max(segment_ns, 5 * longer)
    segs = segment_windows(info.start_ns, info.end_ns, max(segment_ns, 1))
    workers = options.workers or min(os.cpu_count() or 1, len(segs))
    jobs = [SegmentJob(path=str(p), left_topic=options.left_topic,
                       right_topic=options.right_topic, start_ns=a, stop_ns=b, slop_ns=slop,
                       board=target.describe(), detector=options.detector,
                       skip_similar=options.skip_similar,
                       similar_gray_levels=options.similar_gray_levels,
                       max_skip_ns=max(int(options.max_skip_s * 1e9), 2 * interval_ns),
                       min_interval_ns=interval_ns, want_sample=k == len(segs) // 2,
                       skip_moving=options.skip_moving, max_motion_px=options.max_motion_px,
                       moving_stride_ns=int(options.moving_stride_s * 1e9),
                       log_time_stamps=log_times)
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
    for seg in run_segments(jobs, workers, prepare):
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


def _tally_segment(seg: SegmentResult, p: Path, stats: Counter[str],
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
