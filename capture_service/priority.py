"""Lowering the priority of background threads, so capture keeps its rate on a small host."""

from __future__ import annotations

import logging
import os
import threading

__all__ = ["lower_this_thread"]

log = logging.getLogger(__name__)


def lower_this_thread(nice: int, what: str) -> None:
    """Run the calling thread (and the threads it starts from now on, which inherit it) at
    `nice`. Where that is not possible (not Linux, or not allowed) it says so at debug level
    and carries on: a slower capture is better than none."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
    except (AttributeError, OSError):
        log.debug("could not lower the priority of %s", what, exc_info=True)
