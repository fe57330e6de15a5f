"""The non-blocking hand-offs between threads."""

from __future__ import annotations

import pytest

from capture_service.queues import DropOldest, NewestWins


def test_drop_oldest_keeps_the_newest_and_counts_what_it_dropped():
    q: DropOldest[int] = DropOldest(3)
    assert [q.push(i) for i in range(5)] == [False, False, False, True, True]
    assert q.dropped == 2 and len(q) == 3
    assert q.pop() == 2
    assert q.drain() == [3, 4] and len(q) == 0 and q.pop() is None
    with pytest.raises(ValueError, match="at least 1"):
        DropOldest(0)


def test_newest_wins_per_key_in_the_order_keys_began_waiting():
    slots: NewestWins[str, int] = NewestWins()
    assert not slots.offer("a", 1) and not slots.offer("b", 2)
    assert slots.offer("a", 3)  # replaces a's 1: skipped
    assert slots.skipped == 1 and len(slots) == 2
    assert slots.take() == ("a", 3) and slots.take() == ("b", 2) and slots.take() is None
    assert not slots.offer("a", 4)  # a waits again, nothing replaced
