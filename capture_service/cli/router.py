"""`capture-service router`: a Zenoh router for a lab."""

from __future__ import annotations

import argparse
import threading
from pathlib import Path

from capture_service.cli.common import (
    SubParsers,
    install_stop_handlers,
)

__all__ = ["add_parser", "cmd_router"]


def add_parser(sub: SubParsers) -> None:
    router = sub.add_parser(
        "router",
        help="run the lab's Zenoh router (TLS, passwords, access control: docs/security.md)",
    )
    router.add_argument(
        "--config", type=Path, metavar="FILE.json5",
        help="its Zenoh config (deploy/zenoh/router.json5); without one a loopback-only router",
    )  # fmt: skip
    router.add_argument("--listen", action="append", metavar="EP", help="endpoint to listen on (repeatable; replaces the config's)")  # fmt: skip
    router.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    router.set_defaults(handler=cmd_router)


def cmd_router(args: argparse.Namespace) -> int:
    from capture_service.router import run_router

    stop = threading.Event()
    install_stop_handlers(stop.set)
    if args.duration is not None:
        timer = threading.Timer(args.duration, stop.set)
        timer.daemon = True
        timer.start()
    run_router(args.config, args.listen, stop)
    return 0
