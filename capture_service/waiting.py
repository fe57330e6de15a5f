"""Waiting in the main thread so that a signal is handled at once.

Python runs signal handlers in the main thread, between bytecodes. The kernel may deliver a
process-directed signal (SIGINT, SIGTERM) to any thread that does not block it, and Zenoh's and
the SDKs' threads do not: when it lands on one of them, a main thread blocked in one long
`Event.wait` is not woken, and the handler (and with it the shutdown) waits until that wait
ends, up to a whole `--duration`. Waiting in short slices bounds that delay.
"""

from __future__ import annotations

import threading
import time

__all__ = ["SLICE_S", "wait_handling_signals"]

SLICE_S = 0.2  # the longest a signal waits for its handler


def wait_handling_signals(event: threading.Event, timeout_s: float | None = None) -> bool:
    """`event.wait(timeout_s)`, returning to the interpreter every `SLICE_S` so that signal
    handlers run within that time whichever thread the signal reached. True once set."""
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    while True:
        slice_s = SLICE_S if deadline is None else min(SLICE_S, deadline - time.monotonic())
        if slice_s <= 0:
            return event.is_set()
        if event.wait(slice_s):
            return True
