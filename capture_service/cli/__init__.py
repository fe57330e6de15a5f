"""The `capture-service` command line: one module per command, each adding its own
subparser; handlers stay thin, the work lives in the package."""

from __future__ import annotations

import argparse
import contextlib
import faulthandler
import logging
import os
import signal
import sys
import traceback
from collections.abc import Sequence

from capture_service import __version__
from capture_service.cli import (
    calibrate,
    denoise,
    devices,
    evaluate,
    export,
    export_ddd,
    listen,
    record,
    replay,
    router,
    run,
    status,
    train,
    view,
)
from capture_service.cli.common import DEFAULT_MODEL
from capture_service.errors import UserError

__all__ = ["DEFAULT_MODEL", "build_parser", "main"]

COMMANDS = (
    run,
    view,
    listen,
    devices,
    record,
    replay,
    export_ddd,
    router,
    calibrate,
    denoise,
    train,
    evaluate,
    export,
    status,
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="capture-service",
        description="Live multi-camera depth capture, denoising and publishing over Zenoh.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("--debug", action="store_true", help="verbose logs and tracebacks")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    if not sys.stderr.isatty():
        # the Rust libraries' loggers (Zenoh, Rerun) colour their lines unless told not to:
        # none of that in log files and pipes
        os.environ.setdefault("NO_COLOR", "1")
    if hasattr(signal, "SIGUSR1"):
        # a process that hangs says where: `kill -USR1 PID` prints every thread's stack
        # not where stderr is no file (a program calling main() captures it)
        with contextlib.suppress(AttributeError, OSError, ValueError):
            faulthandler.register(signal.SIGUSR1, all_threads=True)
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    # --debug anywhere on the line, before or after the command (not after a bare "--")
    end = argv.index("--") if "--" in argv else len(argv)
    debug = "--debug" in argv[:end]
    argv = [a for i, a in enumerate(argv) if not (i < end and a == "--debug")]
    args = parser.parse_args(argv)
    args.debug = debug
    logging.basicConfig(
        level=logging.DEBUG if args.debug else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if not args.debug:
        logging.getLogger("numba").setLevel(logging.WARNING)
    if not getattr(args, "handler", None):
        parser.print_help()
        return 2
    try:
        return int(args.handler(args))
    except UserError as exc:
        if args.debug:
            traceback.print_exc()
        print(f"capture-service: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # output piped into `head` and the like
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
