"""systemd's notify protocol, so that `Type=notify` units know when the service is ready and
its watchdog restarts a service that hangs.

Without `NOTIFY_SOCKET` (not under systemd) every call does nothing. The protocol is one
datagram per message on a Unix socket (`@` names one in the abstract namespace); no library
is needed for it.
"""

from __future__ import annotations

import logging
import os
import socket

__all__ = ["Notifier"]

log = logging.getLogger(__name__)


class Notifier:
    def __init__(self) -> None:
        self._address = os.environ.get("NOTIFY_SOCKET") or None
        usec = os.environ.get("WATCHDOG_USEC")
        pid = os.environ.get("WATCHDOG_PID")
        # the watchdog is ours unless it names another process
        mine = pid is None or pid == str(os.getpid())
        self.watchdog_s = int(usec) / 1e6 if usec and usec.isdigit() and mine else None
        self._sock: socket.socket | None = None
        self._failed = False

    @property
    def enabled(self) -> bool:
        return self._address is not None

    def notify(self, *lines: str) -> None:
        """Send `KEY=value` lines (READY=1, STATUS=..., WATCHDOG=1, STOPPING=1)."""
        if self._address is None or self._failed:
            return
        address = self._address
        if address.startswith("@"):
            address = "\0" + address[1:]
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto("\n".join(lines).encode(), address)
        except OSError as exc:  # systemd gone or the socket wrong: say so once, then stay quiet
            self._failed = True
            log.warning("systemd notify socket %s: %s; not notifying", self._address, exc)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
