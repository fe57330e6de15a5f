"""Shared-memory payloads that never wait for a slow reader.

Zenoh hands large payloads to sessions on the same host in shared memory. Its automatic
"transport optimisation" copies each payload into a pool and, when the pool is full, waits
for readers to release buffers: one local subscriber that stops reading (a FIFO nobody
drains) holds its buffers for good, and then every put waits, so capture stops for every
subscriber. Here the service allocates the buffers itself with a policy that never blocks
(garbage-collect, else give up) and sends a plain copy when the pool is full: a stalled
reader costs the others the zero-copy path, never their frames.
"""

from __future__ import annotations

import logging
from typing import Any

import zenoh.shm as zshm

__all__ = ["MIN_SHM_BYTES", "ShmPayloads"]

log = logging.getLogger(__name__)

MIN_SHM_BYTES = 3072  # smaller payloads are cheaper to copy (Zenoh's own threshold)


class ShmPayloads:
    """Turns payload bytes into a shared-memory buffer when one is free, else leaves them."""

    def __init__(self, pool_bytes: int | None) -> None:
        """`pool_bytes` None: no shared memory (payloads go as they are)."""
        self._provider: Any = None
        self.sent = 0
        self.fallbacks = 0  # payloads sent as copies because the pool was full
        if pool_bytes:
            try:
                self._provider = zshm.ShmProvider.default_backend(pool_bytes)
            except Exception as exc:  # no /dev/shm, or too small: copies work everywhere
                log.warning("shared memory unavailable (%s); payloads are copied", exc)
        self._policy = zshm.GarbageCollect()

    @property
    def enabled(self) -> bool:
        return self._provider is not None

    def wrap(self, data: bytes) -> Any:
        if self._provider is None or len(data) < MIN_SHM_BYTES:
            return data
        try:
            buf = self._provider.alloc(len(data), policy=self._policy)
        except Exception:  # the pool is full of buffers readers still hold
            self.fallbacks += 1
            if self.fallbacks == 1 or self.fallbacks % 1000 == 0:
                log.warning(
                    "shared-memory pool full (a local subscriber holds its frames): %d "
                    "payloads sent as copies so far",
                    self.fallbacks,
                )
            return data
        buf[:] = data
        self.sent += 1
        return buf
