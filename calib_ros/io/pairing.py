"""Pair left and right images by header stamp, incrementally.

Hand-written because message_filters is not available as a wheel here
(docs/ROS_FACTS.md). The same :class:`StereoSynchronizer` serves the offline bag
readers and the live nodes, so it is incremental: each ``add_*`` returns the
pairs that became final.

Rule (an approximate-time policy without message_filters' queue search):
a left stamp ``l`` and a right stamp ``r`` pair when

1. ``|l - r| <= slop_ns``;
2. they are mutual nearest among the pending messages (ties: the earlier stamp);
3. no message still to come can be nearer to either: stamps increase per side,
   so a future right message is at least ``last_right`` away from ``l`` by
   ``last_right - l``; the pair is final once ``last_right - l >= |l - r|`` and
   ``last_left - r >= |l - r|``. Exact matches (``l == r``) are final at once.

A pending message is unmatched once no pending or future message of the other
side can lie within the slop. Each side keeps at most ``max_pending`` messages
(the oldest is dropped and counted). A stamp earlier than its side's last one
(a bag played in a loop, a clock reset) resets the state: pending messages are
counted unmatched and ``resets`` goes up.
"""

from __future__ import annotations

import heapq
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np
from numpy.typing import NDArray

from calib_ros.core.errors import InputError

T = TypeVar("T")

_LEFT, _RIGHT = 0, 1


@dataclass(frozen=True, slots=True)
class Pair(Generic[T]):
    """A left and a right item whose stamps matched.

    Attributes:
        left_stamp_ns, right_stamp_ns: header stamps, ns.
        left, right: the items given to ``add_left`` / ``add_right``.
    """

    left_stamp_ns: int
    right_stamp_ns: int
    left: T
    right: T


@dataclass(frozen=True, slots=True)
class PairingStats:
    """What happened to the messages fed so far.

    Attributes:
        matched: pairs emitted.
        unmatched_left, unmatched_right: messages that found no partner within the slop.
        dropped: messages pushed out of a full queue (``max_pending``).
        resets: times a stamp went backwards and the state was cleared.
    """

    matched: int = 0
    unmatched_left: int = 0
    unmatched_right: int = 0
    dropped: int = 0
    resets: int = 0


class StereoSynchronizer(Generic[T]):
    """Incremental stamp pairing of two streams (see the module docstring for the rule).

    Args:
        slop_ns: largest stamp difference of a pair, ns (>= 0; 0 = exact only).
        max_pending: most messages kept waiting per side (>= 1).

    Raises:
        InputError: negative ``slop_ns`` or ``max_pending`` < 1.
    """

    def __init__(self, *, slop_ns: int, max_pending: int = 30) -> None:
        if slop_ns < 0:
            raise InputError(f"slop_ns = {slop_ns} is negative; pass 0 (exact) or more")
        if max_pending < 1:
            raise InputError(f"max_pending = {max_pending}; pass at least 1")
        self.slop_ns = int(slop_ns)
        self.max_pending = int(max_pending)
        self._pending: tuple[list[tuple[int, T]], list[tuple[int, T]]] = ([], [])
        self._last: list[int | None] = [None, None]
        self._counts = {"matched": 0, "unmatched_left": 0, "unmatched_right": 0,
                        "dropped": 0, "resets": 0}

    @property
    def stats(self) -> PairingStats:
        """Counts so far."""
        return PairingStats(**self._counts)

    @property
    def pending(self) -> tuple[int, int]:
        """Messages waiting (left, right)."""
        return (len(self._pending[0]), len(self._pending[1]))

    def add_left(self, stamp_ns: int, item: T) -> list[Pair[T]]:
        """Add a left message; returns the pairs that became final (in stamp order)."""
        return self._add(_LEFT, int(stamp_ns), item)

    def add_right(self, stamp_ns: int, item: T) -> list[Pair[T]]:
        """Add a right message; returns the pairs that became final (in stamp order)."""
        return self._add(_RIGHT, int(stamp_ns), item)

    def flush(self) -> list[Pair[T]]:
        """End of stream: pair what is left (nearest first), count the rest unmatched."""
        pairs = self._match(final=True)
        self._last = [None, None]
        return pairs

    def _unmatched(self, side: int, n: int = 1) -> None:
        self._counts["unmatched_left" if side == _LEFT else "unmatched_right"] += n

    def _add(self, side: int, stamp: int, item: T) -> list[Pair[T]]:
        last = self._last[side]
        if last is not None and stamp < last:
            for s in (_LEFT, _RIGHT):
                self._unmatched(s, len(self._pending[s]))
                self._pending[s].clear()
            self._last = [None, None]
            self._counts["resets"] += 1
        self._last[side] = stamp
        queue = self._pending[side]
        queue.append((stamp, item))
        if len(queue) > self.max_pending:
            del queue[0]
            self._counts["dropped"] += 1
        return self._match(final=False)

    @staticmethod
    def _nearest(queue: list[tuple[int, T]], stamp: int) -> int | None:
        best: int | None = None
        best_d = 0
        for i, (s, _item) in enumerate(queue):
            d = abs(s - stamp)
            if best is None or d < best_d:  # ties keep the earlier (queue is sorted)
                best, best_d = i, d
        return best

    def _match(self, *, final: bool) -> list[Pair[T]]:
        left, right = self._pending
        out: list[Pair[T]] = []
        changed = True
        while changed:
            changed = False
            for i, (ls, litem) in enumerate(left):
                j = self._nearest(right, ls)
                if j is None:
                    break
                rs, ritem = right[j]
                d = abs(ls - rs)
                if d > self.slop_ns or self._nearest(left, rs) != i:
                    continue
                last_l, last_r = self._last
                if final or (last_r is not None and last_l is not None
                             and last_r - ls >= d and last_l - rs >= d):
                    del left[i]
                    del right[j]
                    out.append(Pair(ls, rs, litem, ritem))
                    self._counts["matched"] += 1
                    changed = True
                    break
        self._drop_dead(final=final)
        out.sort(key=lambda p: p.left_stamp_ns)
        return out

    def _drop_dead(self, *, final: bool) -> None:
        for side in (_LEFT, _RIGHT):
            queue, other = self._pending[side], self._pending[1 - side]
            last_other = self._last[1 - side]
            keep: list[tuple[int, T]] = []
            for s, item in queue:
                near = any(abs(s - o) <= self.slop_ns for o, _ in other)
                future = not final and (last_other is None or last_other <= s + self.slop_ns)
                if near or future:
                    keep.append((s, item))
                else:
                    self._unmatched(side)
            queue[:] = keep


@dataclass(frozen=True, slots=True, eq=False)
class PairingResult:
    """Offline pairing of two stamp lists.

    Attributes:
        left_index, right_index: (M,) int64 indices into the given stamp lists;
            pair k is ``(left[left_index[k]], right[right_index[k]])``, by stamp.
        stats: the counts.
        slop_ns: the slop used, ns.
    """

    left_index: NDArray[np.int64]
    right_index: NDArray[np.int64]
    stats: PairingStats
    slop_ns: int


def default_slop_ns(stamps_ns: Sequence[int] | NDArray[np.int64]) -> int:
    """Half the frame period: half the median positive difference of the sorted stamps.

    Returns 0 (exact matches only) when fewer than two distinct stamps are given.
    """
    s = np.unique(np.asarray(stamps_ns, dtype=np.int64))
    if s.size < 2:
        return 0
    return int(np.median(np.diff(s)) // 2)


def pair_stamps(left_stamps_ns: Sequence[int] | NDArray[np.int64],
                right_stamps_ns: Sequence[int] | NDArray[np.int64], *,
                slop_ns: int | None = None, max_pending: int = 30) -> PairingResult:
    """Pair two stamp lists offline with :class:`StereoSynchronizer`.

    The two lists are merged in time order, each keeping its own order (left
    first on equal stamps).

    Args:
        left_stamps_ns: (N,) left header stamps, ns.
        right_stamps_ns: (M,) right header stamps, ns.
        slop_ns: largest difference of a pair; default :func:`default_slop_ns` of
            the left stamps.
        max_pending: as for :class:`StereoSynchronizer`.

    Returns:
        The pair indices, the counts and the slop used.
    """
    left = np.asarray(left_stamps_ns, dtype=np.int64).ravel()
    right = np.asarray(right_stamps_ns, dtype=np.int64).ravel()
    if slop_ns is None:
        slop_ns = default_slop_ns(left)
    sync: StereoSynchronizer[int] = StereoSynchronizer(slop_ns=slop_ns, max_pending=max_pending)
    # heapq.merge keeps each side's own order, so a stamp going backwards stays visible.
    events = heapq.merge([(int(s), _LEFT, i) for i, s in enumerate(left)],
                         [(int(s), _RIGHT, i) for i, s in enumerate(right)])
    pairs: list[Pair[int]] = []
    for stamp, side, index in events:
        pairs += (sync.add_left if side == _LEFT else sync.add_right)(stamp, index)
    pairs += sync.flush()
    return PairingResult(
        left_index=np.array([p.left for p in pairs], dtype=np.int64),
        right_index=np.array([p.right for p in pairs], dtype=np.int64),
        stats=sync.stats, slop_ns=int(slop_ns))


__all__ = ["Pair", "PairingResult", "PairingStats", "StereoSynchronizer", "default_slop_ns",
           "pair_stamps"]
