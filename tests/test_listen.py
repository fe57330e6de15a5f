"""`listen`'s report: real rates, gaps apart from the denoiser's skips, one latency per stage,
a table that redraws on a terminal and plain lines when piped, and a closing summary."""

from __future__ import annotations

import io

import numpy as np

from capture_service.client import ImageMessage
from capture_service.listen import ListenReport


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _image(key: str, stage: str, frame: int, t_host: int, t_pub: int, **extra: object) -> ImageMessage:  # fmt: skip
    meta = {"stage": stage, "frame": frame, "t_host_ns": t_host, "t_pub_ns": t_pub, **extra}
    return ImageMessage(key, np.zeros((4, 4), np.uint16), meta, t_pub + 2_000_000)


def _feed(report: ListenReport, seconds: float) -> None:
    raw, den = "capture/r/c/depth/raw", "capture/r/c/depth/denoised"
    t0 = report.started
    for k in range(int(30 * seconds)):
        if k == 40:
            continue  # one raw frame lost
        now = t0 + k / 30
        report.add(_image(raw, "raw", k, 10**9 * k, 10**9 * k + 3_000_000), now)
        if k % 55 == 0:  # denoised: 0.55 frames a second, the rest skipped by the denoiser
            report.add(_image(den, "denoised", k, 10**9 * k, 10**9 * k + 900_000_000, t_denoise_ms=400.0), now)  # fmt: skip


def test_rates_gaps_skips_and_latencies_are_what_arrived():
    out = io.StringIO()
    report = ListenReport(out)
    _feed(report, 20)
    now = report.started + 20
    report.print_interval(dropped=0, rejected=3, now=now)
    rows = {line.split()[0]: line.split() for line in out.getvalue().splitlines() if line.startswith("capture/")}  # fmt: skip
    raw, den = rows["capture/r/c/depth/raw"], rows["capture/r/c/depth/denoised"]
    assert abs(float(raw[1]) - 30) < 0.5 and abs(float(den[1]) - 0.55) < 0.15
    assert (raw[3], raw[4]) == ("1", "0")  # the lost frame is a gap
    assert den[3] == "0" and int(den[4]) > 500  # the denoiser's skips are not gaps
    assert raw[5:7] == ["3.0", "ms"] and den[5:7] == ["900.0", "ms"]  # host→pub per stage
    assert den[7:9] == ["400.0", "ms"] and raw[7] == "-"  # inference, denoised only
    assert "skipped as malformed: 3" in out.getvalue()
    assert "\x1b" not in out.getvalue()

    report.print_summary(dropped=0, rejected=3, now=now)
    summary = out.getvalue().split("summary over 20.0 s", 1)[1]
    assert "capture/r/c/depth/denoised" in summary and "received" in summary


def test_a_terminal_gets_the_table_redrawn_in_place():
    term = Terminal()
    report = ListenReport(term)
    _feed(report, 2)
    report.print_interval(0, 0, report.started + 1)
    assert "\x1b" not in term.getvalue()
    report.print_interval(0, 0, report.started + 2)
    # back over the first table's lines (header, two topics, the drop line), then redrawn
    assert "\x1b[4F\x1b[J" in term.getvalue()
