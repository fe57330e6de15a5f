"""`capture-service status`: a running service's health."""

from __future__ import annotations

import argparse
import json
import sys

from capture_service.cli.common import (
    SubParsers,
    add_zenoh_flags,
)

__all__ = ["add_parser", "cmd_status"]


def add_parser(sub: SubParsers) -> None:
    status = sub.add_parser("status", help="ask a running service for its health")
    status.add_argument("--rig", default="*", help="rig name (all rigs)")
    status.add_argument("--prefix", default="capture", help="first chunk of the service's keys")
    status.add_argument("--timeout", type=float, default=2.0, metavar="S")
    add_zenoh_flags(status, "none")
    status.set_defaults(handler=cmd_status)


def cmd_status(args: argparse.Namespace) -> int:
    from capture_service.client import CaptureClient

    with CaptureClient(
        connect=args.connect,
        listen=args.listen,
        zenoh_config=args.zenoh_config,
        prefix=args.prefix,
    ) as client:
        answers = client.status(rig=args.rig, timeout=args.timeout)
    if not answers:
        endpoints = ", ".join(args.connect or ["tcp/127.0.0.1:7447"])
        print(f"no capture service answered on {endpoints}; is one running?", file=sys.stderr)
        return 1
    for status in answers:
        print(json.dumps(status, indent=2))
    return 0
