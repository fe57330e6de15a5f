"""`capture-service export-ddd`: a recording in the layout of the paper's loader."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from capture_service.cli.common import (
    SubParsers,
)
from capture_service.errors import UserError

__all__ = ["add_parser", "cmd_export_ddd"]


def add_parser(sub: SubParsers) -> None:
    export_ddd = sub.add_parser(
        "export-ddd",
        help="export a recording in the layout the paper's own training code reads "
        "(docs/recording-format.md)",
    )
    export_ddd.add_argument("folder", type=Path, metavar="DIR", help="the recording's folder")
    export_ddd.add_argument(
        "out", type=Path, metavar="OUT",
        help="the export's root (device_repository.json; the recording goes into OUT/<name>)",
    )  # fmt: skip
    export_ddd.set_defaults(handler=cmd_export_ddd)


def cmd_export_ddd(args: argparse.Namespace) -> int:
    from capture_service.recording.export_ddd import export_ddd

    if not args.folder.is_dir():
        raise UserError(f"{args.folder}: no such folder; name a recording's folder")
    tty = sys.stderr.isatty()
    shown = [0.0]

    def progress(done: int, total: int) -> None:
        now = time.monotonic()
        if done == total or now - shown[0] >= (0.2 if tty else 5.0):
            shown[0] = now
            line = f"{args.folder}: {done}/{total} sets exported"
            print(f"\r{line}" if tty else line, end="" if tty else "\n", file=sys.stderr)

    summary = export_ddd(args.folder, args.out, progress)
    if tty:
        print(file=sys.stderr)
    devices = ", ".join(f"{cam} as {dev}" for cam, dev in summary.devices.items())
    skipped = f"; {summary.sets_skipped} sets missing a camera left out" if summary.sets_skipped else ""  # fmt: skip
    print(
        f"{summary.folder}: {summary.sets_written} sets of {devices}{skipped}; give the "
        f"paper's loader {summary.root}"
    )
    return 0
