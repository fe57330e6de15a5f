"""`capture-service listen`: what arrives on a key expression, per topic.

Every interval one table: each topic's rate (over the last few seconds, so a topic at 0.55/s
reads 0.55, not 1 or 0), bandwidth, counter gaps, and one named latency per stage, the same
quantities the service's status reports:

- `gaps`: frames missing from a raw topic's counter (lost on the way, or never captured);
- `skipped`: frames a denoised topic left out; the denoiser takes the newest frame and skips
  what it cannot keep up with (by design, not a loss);
- `host→pub`: from the frame reaching the service's host to its publication (`t_pub_ns -
  t_host_ns`): for raw depth the status's publish latency, for denoised depth the whole way
  through the denoiser (queueing and inference);
- `infer`: the network's inference time (`t_denoise_ms`), the status's denoiser latency;
- `transit`: publication to reception here (host clocks must agree across machines).

On a terminal the table redraws in place; piped, it is printed as plain lines. At the end a
summary covers the whole run.
"""

from __future__ import annotations

import sys
import time
from collections import deque
from dataclasses import dataclass, field
from typing import TextIO

from capture_service.client import ImageMessage, Message
from capture_service.stats import percentile

__all__ = [
    "COLUMNS",
    "RATE_WINDOW_S",
    "ListenReport",
]

RATE_WINDOW_S = 5.0
COLUMNS = ("topic", "Hz", "MB/s", "gaps", "skipped", "host→pub", "infer", "transit")


@dataclass
class _Topic:
    arrivals: deque[float] = field(default_factory=deque)  # monotonic, the last RATE_WINDOW_S
    nbytes: int = 0  # this interval
    gaps: int = 0  # totals from here on
    skipped: int = 0
    last_frame: int | None = None
    host_pub: deque[float] = field(default_factory=lambda: deque(maxlen=2000))
    infer: deque[float] = field(default_factory=lambda: deque(maxlen=2000))
    transit: deque[float] = field(default_factory=lambda: deque(maxlen=2000))
    count: int = 0
    first: float | None = None
    last: float | None = None
    total_bytes: int = 0

    def rate(self, now: float) -> float:
        """Messages per second over the last RATE_WINDOW_S, or over the last few messages
        for a slower topic; it falls off once the topic is overdue."""
        while len(self.arrivals) > 4 and now - self.arrivals[0] > RATE_WINDOW_S:
            self.arrivals.popleft()
        n = len(self.arrivals)
        if n < 2:
            return 0.0
        span = self.arrivals[-1] - self.arrivals[0]
        if now - self.arrivals[-1] > 2 * span / (n - 1):  # overdue: count the wait too
            span = now - self.arrivals[0]
        return (n - 1) / span if span > 0 else 0.0


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f} ms"


class ListenReport:
    """Collects what `listen` received and prints the per-interval table and the summary."""

    def __init__(self, out: TextIO | None = None) -> None:
        self.out = out or sys.stdout
        self.tty = self.out.isatty()
        self.topics: dict[str, _Topic] = {}
        self._drawn = 0  # lines of the last table, to redraw over on a terminal
        self._since = time.monotonic()
        self.started = self._since

    def add(self, msg: Message, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        t = self.topics.setdefault(msg.key, _Topic())
        t.arrivals.append(now)
        t.count += 1
        t.first = now if t.first is None else t.first
        t.last = now
        if not isinstance(msg, ImageMessage):
            return
        t.nbytes += msg.image.nbytes
        t.total_bytes += msg.image.nbytes
        meta = msg.meta
        frame = int(meta["frame"])
        if t.last_frame is not None and frame > t.last_frame + 1:
            if meta["stage"] == "denoised":
                t.skipped += frame - t.last_frame - 1
            else:
                t.gaps += frame - t.last_frame - 1
        t.last_frame = frame  # a smaller one: the device restarted its counter
        if isinstance(meta.get("t_host_ns"), int):
            t.host_pub.append((meta["t_pub_ns"] - meta["t_host_ns"]) / 1e6)
        if meta["stage"] == "denoised":
            t.infer.append(float(meta["t_denoise_ms"]))
        t.transit.append(msg.latency_ms)

    def _rows(self, now: float, dt: float, summary: bool) -> list[tuple[str, ...]]:
        rows: list[tuple[str, ...]] = []
        for key in sorted(self.topics):
            t = self.topics[key]
            if summary:
                span = (t.last - t.first) if t.first is not None and t.last is not None else 0.0
                rate = (t.count - 1) / span if t.count > 1 and span > 0 else 0.0
                mb = t.total_bytes / max(now - self.started, 1e-9) / 1e6
            else:
                rate, mb = t.rate(now), t.nbytes / max(dt, 1e-9) / 1e6
            rows.append((
                key, f"{rate:.2f}", f"{mb:.1f}", str(t.gaps), str(t.skipped),
                _ms(percentile(t.host_pub, 50)), _ms(percentile(t.infer, 50)),
                _ms(percentile(t.transit, 50)),
            ))  # fmt: skip
        return rows

    def _table(self, rows: list[tuple[str, ...]]) -> list[str]:
        widths = [max(len(c), *(len(r[i]) for r in rows)) for i, c in enumerate(COLUMNS)]
        line = lambda cells: "  ".join(  # noqa: E731
            c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths, strict=True))
        ).rstrip()  # fmt: skip
        return [line(COLUMNS), *(line(r) for r in rows)]

    def print_interval(self, dropped: int, rejected: int, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        dt, self._since = now - self._since, now
        rows = self._rows(now, dt, summary=False)
        for t in self.topics.values():
            t.nbytes = 0
        lines = self._table(rows) if rows else ["no messages"]
        lines.append(
            f"-- dropped by this listener (slow consumer): {dropped}; "
            f"skipped as malformed: {rejected}"
        )
        if self.tty and self._drawn:
            self.out.write(f"\x1b[{self._drawn}F\x1b[J")  # back to the last table's first line
        self.out.write("\n".join(lines) + "\n")
        self.out.flush()
        self._drawn = len(lines) if self.tty else 0

    def print_summary(self, dropped: int, rejected: int, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        self._drawn = 0
        lines = [f"summary over {now - self.started:.1f} s (rates over each topic's whole run):"]
        rows = self._rows(now, now - self.started, summary=True)
        lines += self._table(rows) if rows else ["no messages"]
        lines.append(
            f"-- received {sum(t.count for t in self.topics.values())} messages; "
            f"dropped by this listener: {dropped}; skipped as malformed: {rejected}"
        )
        self.out.write("\n".join(lines) + "\n")
        self.out.flush()
