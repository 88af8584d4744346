"""Stereo pairing by stamp: exact, jittered, missing frames, never matching, loops, floods."""

from __future__ import annotations

import numpy as np
import pytest

from calib_ros.core.errors import InputError
from calib_ros.io.pairing import (
    Pair,
    PairingStats,
    StereoSynchronizer,
    default_slop_ns,
    pair_stamps,
)

PERIOD = 33_333_333  # 30 Hz
T0 = 1_700_000_000_000_000_000


def stamps(n: int) -> np.ndarray:
    return T0 + PERIOD * np.arange(n, dtype=np.int64)


def test_exact_stamps_pair_immediately() -> None:
    sync: StereoSynchronizer[str] = StereoSynchronizer(slop_ns=PERIOD // 2)
    for k, t in enumerate(stamps(5)):
        assert sync.add_left(int(t), f"L{k}") == []
        out = sync.add_right(int(t), f"R{k}")
        assert out == [Pair(int(t), int(t), f"L{k}", f"R{k}")]
    assert sync.flush() == []
    assert sync.stats == PairingStats(matched=5)


def test_jittered_right_stamps_within_slop_all_pair_with_their_own_left() -> None:
    rng = np.random.default_rng(7)
    left = stamps(200)
    right = left + rng.integers(-PERIOD // 4, PERIOD // 4, left.size)
    result = pair_stamps(left, right, slop_ns=PERIOD // 2)
    np.testing.assert_array_equal(result.left_index, np.arange(200))
    np.testing.assert_array_equal(result.right_index, np.arange(200))
    assert result.stats == PairingStats(matched=200)


def test_incremental_pairs_come_out_no_later_than_one_frame() -> None:
    sync: StereoSynchronizer[int] = StereoSynchronizer(slop_ns=PERIOD // 2)
    left = stamps(10)
    emitted: list[int] = []
    for k, t in enumerate(left):
        emitted += [p.left for p in sync.add_left(int(t), k)]
        emitted += [p.left for p in sync.add_right(int(t) + 2_000_000, k)]
        assert len(emitted) >= k  # frame k-1 is final once frame k has arrived
    emitted += [p.left for p in sync.flush()]
    assert emitted == list(range(10))


@pytest.mark.parametrize("side", ["left", "right"])
def test_missing_frames_on_one_side_are_counted_and_the_rest_pair(side: str) -> None:
    full = stamps(30)
    missing = {3, 4, 17, 29}
    kept = np.array([t for k, t in enumerate(full) if k not in missing])
    jitter = 1_000_000
    left, right = (kept, full + jitter) if side == "left" else (full, kept + jitter)
    result = pair_stamps(left, right, slop_ns=PERIOD // 2)
    assert result.stats.matched == 26
    lost = result.stats.unmatched_right if side == "left" else result.stats.unmatched_left
    assert lost == 4
    # every pair joins the same frame index
    np.testing.assert_array_equal(left[result.left_index] + (jitter if side == "left" else 0),
                                  right[result.right_index] - (0 if side == "left" else jitter))


def test_stamps_that_never_match_give_no_pair() -> None:
    left = stamps(20)
    right = left + PERIOD // 2  # half-way between two left frames, outside the slop of both
    result = pair_stamps(left, right, slop_ns=PERIOD // 2 - 1)
    assert result.left_index.size == 0
    assert result.stats == PairingStats(unmatched_left=20, unmatched_right=20)


def test_nearest_candidate_wins_and_each_message_is_used_once() -> None:
    sync: StereoSynchronizer[str] = StereoSynchronizer(slop_ns=10)
    out = sync.add_left(100, "a")
    out += sync.add_right(108, "x")   # within slop of a, but a better partner may come
    out += sync.add_left(107, "b")    # nearer to x than a
    out += sync.add_right(130, "y")
    out += sync.add_left(131, "c")
    out += sync.flush()
    assert [(p.left, p.right) for p in out] == [("b", "x"), ("c", "y")]
    assert sync.stats == PairingStats(matched=2, unmatched_left=1)


def test_stamps_going_backwards_reset_and_pairing_goes_on() -> None:
    loop = stamps(10)
    left = np.concatenate([loop, loop])
    right = np.concatenate([loop, loop]) + 1_000
    sync: StereoSynchronizer[int] = StereoSynchronizer(slop_ns=PERIOD // 2)
    pairs: list[Pair[int]] = []
    for k in range(20):
        pairs += sync.add_left(int(left[k]), k)
        pairs += sync.add_right(int(right[k]), k)
    pairs += sync.flush()
    assert sync.stats.resets == 1
    assert sync.stats.matched + sync.stats.unmatched_left == 20
    assert sync.stats.matched >= 18  # at most the frame pending at the loop point is lost
    assert all(p.left == p.right for p in pairs)


def test_flood_of_one_side_keeps_memory_bounded() -> None:
    sync: StereoSynchronizer[int] = StereoSynchronizer(slop_ns=PERIOD // 2, max_pending=30)
    for k, t in enumerate(stamps(1000)):
        assert sync.add_left(int(t), k) == []
        assert sync.pending[0] <= 30
    assert sync.stats.dropped == 970
    assert sync.pending == (30, 0)
    assert sync.flush() == []
    assert sync.stats.unmatched_left == 30


def test_flood_with_far_away_other_side_marks_messages_unmatched_not_pending() -> None:
    sync: StereoSynchronizer[int] = StereoSynchronizer(slop_ns=PERIOD // 2)
    sync.add_right(T0 + 10**12, 0)  # the right side is far ahead: no left can match
    for k, t in enumerate(stamps(100)):
        sync.add_left(int(t), k)
    assert sync.pending == (0, 1)
    assert sync.stats.unmatched_left == 100 and sync.stats.dropped == 0


def test_default_slop_is_half_the_frame_period() -> None:
    assert default_slop_ns(stamps(10)) == PERIOD // 2
    assert default_slop_ns([5]) == 0
    result = pair_stamps(stamps(5), stamps(5) + PERIOD // 3)
    assert result.slop_ns == PERIOD // 2 and result.stats.matched == 5


def test_bad_options_raise() -> None:
    with pytest.raises(InputError, match="slop_ns = -1 is negative"):
        StereoSynchronizer(slop_ns=-1)
    with pytest.raises(InputError, match="max_pending = 0"):
        StereoSynchronizer(slop_ns=0, max_pending=0)
