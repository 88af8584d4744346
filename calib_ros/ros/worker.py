"""A background thread fed through a latest-item-wins slot (keeps callbacks light).

Hand-written (the standard ``queue.Queue`` blocks or raises when full; a
calibrator wants the opposite: a new frame replaces the waiting one, and the
replacement is counted). Jobs (solve, reset) go through a separate FIFO and run
before the next frame, on the same thread, so the state the worker owns needs no
lock against itself.
"""

from __future__ import annotations

import collections
import functools
import threading
from collections.abc import Callable
from typing import Generic, TypeVar

T = TypeVar("T")


class LatestSlot(Generic[T]):
    """At most ``capacity`` waiting items; a put into a full slot drops the oldest.

    Args:
        capacity: items kept waiting (>= 1; 1 = latest-frame-wins).
    """

    def __init__(self, capacity: int = 1) -> None:
        if capacity < 1:
            raise ValueError(f"capacity = {capacity}; pass at least 1")
        self._items: collections.deque[T] = collections.deque()
        self._capacity = capacity
        self._cond = threading.Condition()
        self.dropped = 0

    def put(self, item: T) -> bool:
        """Add ``item``; returns True when an older item was dropped to make room."""
        with self._cond:
            dropped = len(self._items) >= self._capacity
            if dropped:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self._cond.notify()
            return dropped

    def get(self, timeout_s: float) -> T | None:
        """The oldest waiting item, or None after ``timeout_s`` without one."""
        with self._cond:
            if not self._items:
                self._cond.wait(timeout_s)
            return self._items.popleft() if self._items else None

    def clear(self) -> int:
        """Drop every waiting item (not counted as dropped); returns how many."""
        with self._cond:
            n = len(self._items)
            self._items.clear()
            return n

    def wake(self) -> None:
        """Wake a waiting ``get`` (used to deliver jobs and to stop)."""
        with self._cond:
            self._cond.notify_all()

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


class FrameWorker(Generic[T]):
    """One daemon thread running ``process(item)`` on the newest items and queued jobs.

    Args:
        process: called with each item taken from the slot.
        capacity: slot size (1 = latest-frame-wins).
        name: thread name.
        on_error: called with an exception ``process`` or a job raised (the thread
            keeps running).
    """

    def __init__(self, process: Callable[[T], None], *, capacity: int = 1,
                 name: str = "calib_ros-worker",
                 on_error: Callable[[BaseException], None] | None = None) -> None:
        self.slot: LatestSlot[T] = LatestSlot(capacity)
        self._process = process
        self._on_error = on_error
        self._jobs: collections.deque[Callable[[], None]] = collections.deque()
        self._stop = threading.Event()
        self._busy = threading.Event()
        self.processed = 0
        self._submitted = 0
        self._cleared = 0
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    @property
    def idle(self) -> bool:
        """Nothing waiting, no job queued, nothing being processed."""
        # Counts, not the slot's length: an item taken but not yet processed is not idle.
        settled = self.processed + self.slot.dropped + self._cleared
        return settled >= self._submitted and not self._jobs and not self._busy.is_set()

    def submit(self, item: T) -> bool:
        """Hand over an item; returns True when a waiting one was dropped for it."""
        self._submitted += 1
        return self.slot.put(item)

    def clear(self) -> int:
        """Drop the waiting items (not counted as dropped frames)."""
        n = self.slot.clear()
        self._cleared += n
        return n

    def run_job(self, job: Callable[[], None]) -> None:
        """Run ``job()`` on the worker thread before the next item."""
        self._jobs.append(job)
        self.slot.wake()

    def _run(self) -> None:
        while not self._stop.is_set():
            if self._jobs:
                self._call(self._jobs.popleft())
                continue
            item = self.slot.get(0.1)
            if item is None:
                continue
            try:
                self._call(functools.partial(self._process, item))
            finally:
                self.processed += 1

    def _call(self, fn: Callable[[], None]) -> None:
        self._busy.set()
        try:
            fn()
        except Exception as err:  # the worker must survive a bad frame or a failed job
            if self._on_error is not None:
                self._on_error(err)
        finally:
            self._busy.clear()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the thread (after the item or job it is on) and wait for it."""
        self._stop.set()
        self.slot.wake()
        self._thread.join(timeout_s)


__all__ = ["FrameWorker", "LatestSlot"]
