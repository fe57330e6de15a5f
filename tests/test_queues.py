"""The non-blocking hand-offs between threads."""

from __future__ import annotations

import threading
import time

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


def test_a_consumer_waiting_on_newest_wins_gets_the_newest_item_and_ends_at_close():
    slots: NewestWins[str, int] = NewestWins()
    got: list[tuple[str, int] | None] = []
    started = threading.Event()

    def consume() -> None:
        started.set()
        while (taken := slots.wait_take()) is not None:
            got.append(taken)

    consumer = threading.Thread(target=consume)
    consumer.start()
    started.wait(5)
    slots.offer("a", 1)
    deadline = time.monotonic() + 5
    while not got and time.monotonic() < deadline:
        time.sleep(0.001)
    assert got == [("a", 1)]  # woken by the offer, not by a poll
    slots.close()
    consumer.join(5)
    assert not consumer.is_alive()  # close ends the wait
    slots.offer("b", 2)
    assert slots.wait_take() is None and len(slots) == 1  # closed: nothing more is handed out
    assert slots.offered == 2 and slots.skipped == 0
