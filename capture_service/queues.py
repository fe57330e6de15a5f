"""The two hand-offs between threads that never block the producer.

`DropOldest` does not lock: it lives inside its owner's lock, which guards it together with the
owner's other state. `NewestWins` is the whole hand-off between producers and the consumer
threads that wait on it, so it holds its own condition.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Hashable
from typing import Generic, TypeVar

__all__ = ["DropOldest", "NewestWins"]

T = TypeVar("T")
K = TypeVar("K", bound=Hashable)


class DropOldest(Generic[T]):
    """A FIFO of at most `capacity` items: pushing onto a full one drops the oldest (counted
    in `dropped`), so a slow consumer loses old items, never blocks a fast producer."""

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1, got {capacity}")
        self.capacity = capacity
        self.dropped = 0
        self._items: deque[T] = deque()

    def push(self, item: T) -> bool:
        """Append `item`; True when the oldest was dropped to make room."""
        full = len(self._items) >= self.capacity
        self.push_evicting(item)
        return full

    def push_evicting(self, item: T) -> T | None:
        """Append `item`; the oldest item when it was dropped to make room, else None."""
        evicted = None
        if len(self._items) >= self.capacity:
            evicted = self._items.popleft()
            self.dropped += 1
        self._items.append(item)
        return evicted

    def pop(self) -> T | None:
        """The oldest item, or None when empty."""
        return self._items.popleft() if self._items else None

    def drain(self) -> list[T]:
        """Every item, oldest first, leaving it empty."""
        items = list(self._items)
        self._items.clear()
        return items

    def __len__(self) -> int:
        return len(self._items)


class NewestWins(Generic[K, T]):
    """One waiting item per key: offering a newer one replaces (skips, counted in `skipped`)
    the one still waiting, so a slow consumer always gets the newest and never a backlog.
    Keys are taken in the order they first became waiting. Thread-safe: producers `offer`,
    consumer threads block in `wait_take` until an item waits or the hand-off is closed."""

    def __init__(self) -> None:
        self.offered = 0
        self.skipped = 0
        self._waiting: dict[K, T] = {}
        self._cond = threading.Condition()
        self._closed = False

    def offer(self, key: K, item: T) -> bool:
        """Make `item` the one waiting for `key`; True when it replaced an older one."""
        with self._cond:
            self.offered += 1
            replaced = key in self._waiting
            if replaced:
                self.skipped += 1
            self._waiting[key] = item
            self._cond.notify()
            return replaced

    def take(self) -> tuple[K, T] | None:
        """The longest-waiting key and its (newest) item, or None when nothing waits."""
        with self._cond:
            return self._take()

    def wait_take(self) -> tuple[K, T] | None:
        """Block until an item waits and take it, as `take`; None once `close` was called
        (a consumer's signal to end; what still waits is left)."""
        with self._cond:
            while not self._waiting and not self._closed:
                self._cond.wait()
            return None if self._closed else self._take()

    def close(self) -> None:
        """Wake every consumer blocked in `wait_take`; from now on it returns None."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def _take(self) -> tuple[K, T] | None:
        if not self._waiting:
            return None
        key = next(iter(self._waiting))
        return key, self._waiting.pop(key)

    def __len__(self) -> int:
        with self._cond:
            return len(self._waiting)
