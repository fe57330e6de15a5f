"""`capture-service listen`: per-topic rate, latency and drops of what a service publishes."""

from __future__ import annotations

import argparse
import time

from capture_service.cli.common import (
    SubParsers,
    add_zenoh_flags,
    install_stop_handlers,
)

__all__ = ["add_parser", "cmd_listen"]


def add_parser(sub: SubParsers) -> None:
    listen = sub.add_parser("listen", help="subscribe and print per-topic rate, latency and drops")
    listen.add_argument(
        "--key", default="capture/**", metavar="KEYEXPR", help="key expression (capture/**)"
    )
    listen.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    listen.add_argument(
        "--interval", type=float, default=1.0, metavar="S", help="report period (1 s)"
    )
    add_zenoh_flags(listen, "none")
    listen.set_defaults(handler=cmd_listen)


def cmd_listen(args: argparse.Namespace) -> int:
    from capture_service.client import CaptureClient
    from capture_service.listen import ListenReport

    stopped = False

    def stop() -> None:
        nonlocal stopped
        stopped = True

    install_stop_handlers(stop)
    with CaptureClient(
        connect=args.connect, listen=args.listen, zenoh_config=args.zenoh_config
    ) as client:
        stream = client.subscribe(args.key, buffer=256)
        report = ListenReport()
        start = last = time.monotonic()
        print(f"listening on {args.key} (Ctrl-C to stop)", flush=True)
        while not stopped and (args.duration is None or time.monotonic() - start < args.duration):
            msg = stream.get(timeout=0.1)
            if msg is not None:
                report.add(msg)
            now = time.monotonic()
            if now - last >= args.interval:
                report.print_interval(stream.dropped, stream.rejected, now)
                last = now
        report.print_summary(stream.dropped, stream.rejected)
    return 0
