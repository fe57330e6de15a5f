"""`capture-service devices`: the attached RealSense cameras."""

from __future__ import annotations

import argparse
import json

from capture_service.cli.common import (
    SubParsers,
)

__all__ = ["add_parser", "cmd_devices"]


def add_parser(sub: SubParsers) -> None:
    devices = sub.add_parser("devices", help="list attached RealSense cameras")
    devices.add_argument("--json", action="store_true", help="print JSON, one object per camera")
    devices.set_defaults(handler=cmd_devices)


def cmd_devices(args: argparse.Namespace) -> int:
    from capture_service.sources.realsense.devices import (
        description_json,
        format_devices,
        list_devices,
    )
    from capture_service.sources.realsense.sdk import sdk_version

    found = list_devices()  # RealSenseUnavailable (exit 2) says why the SDK cannot load
    if args.json:
        print(json.dumps([description_json(d) for d in found], indent=2))
    else:
        print(format_devices(found, sdk_version() or "?"))
    return 0
