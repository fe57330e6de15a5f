"""`capture-service view`: a running service in Rerun, over Zenoh."""

from __future__ import annotations

import argparse
import threading
from pathlib import Path

from capture_service.cli.common import (
    SubParsers,
    add_zenoh_flags,
    install_stop_handlers,
)
from capture_service.errors import UserError

__all__ = ["add_parser", "cmd_view"]


def add_parser(sub: SubParsers) -> None:
    view = sub.add_parser(
        "view", help="show a running service in Rerun (subscribes over Zenoh; default spawn)"
    )
    view.add_argument(
        "--rerun",
        default="spawn",
        metavar="MODE",
        help="spawn[=PORT] (default), connect[=URL], serve[=PORT] or save=PATH",
    )
    view.add_argument("--rig", default="*", help="rig name (the first service that answers)")
    view.add_argument("--prefix", default="capture")
    view.add_argument(
        "--every-nth", type=int, metavar="N", help="log one set in N (default: viewer.every_nth, 3)"
    )
    view.add_argument(
        "--viewer-config",
        type=Path,
        metavar="FILE",
        help="a service config whose viewer section (bind, memory limits, ...) applies",
    )
    view.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    view.add_argument(
        "--timeout",
        type=float,
        default=5.0,
        metavar="S",
        help="how long to wait for the service to answer (5 s)",
    )
    add_zenoh_flags(view, "none")
    view.set_defaults(handler=cmd_view)


def cmd_view(args: argparse.Namespace) -> int:
    from capture_service.client import CaptureClient
    from capture_service.config import ViewerConfig, load_config
    from capture_service.viewer.sink import parse_spec
    from capture_service.viewer.subscriber import view_service

    spec = parse_spec(args.rerun)
    viewer = load_config(args.viewer_config).viewer if args.viewer_config else ViewerConfig()
    if args.every_nth is not None:
        if args.every_nth < 1:
            raise UserError(f"--every-nth {args.every_nth}: must be 1 or more")
        viewer.every_nth = args.every_nth
    stopped = threading.Event()
    install_stop_handlers(stopped.set)
    with CaptureClient(
        connect=args.connect, listen=args.listen, zenoh_config=args.zenoh_config, prefix=args.prefix
    ) as client:
        view_service(
            client,
            spec,
            viewer,
            rig=args.rig,
            stop=stopped,
            duration_s=args.duration,
            timeout_s=args.timeout,
        )
    return 0
