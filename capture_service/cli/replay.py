"""`capture-service replay`: a recording published as the live rig was."""

from __future__ import annotations

import argparse
from pathlib import Path

from capture_service.cli.common import (
    SubParsers,
    add_pipeline_flags,
    apply_run_flags,
    run_service,
)
from capture_service.errors import UserError

__all__ = ["add_parser", "cmd_replay"]


def add_parser(sub: SubParsers) -> None:
    replay = sub.add_parser(
        "replay",
        help="play a recording through the pipeline (publish, denoise, view, record) as if "
        "its cameras were there",
    )
    replay.add_argument("folder", type=Path, metavar="DIR", help="the recording's folder")
    replay.add_argument(
        "--speed", type=float, default=1.0, metavar="X",
        help="1 = the recorded pace (default), 2 = twice as fast, 0 = as fast as it reads",
    )  # fmt: skip
    replay.add_argument("--loop", action="store_true", help="start again at the end")
    replay.add_argument(
        "--config", type=Path, metavar="FILE",
        help="service config for everything but the cameras (Zenoh, denoiser, viewer, ...)",
    )  # fmt: skip
    replay.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    add_pipeline_flags(replay)
    replay.set_defaults(handler=cmd_replay)


def cmd_replay(args: argparse.Namespace) -> int:
    from capture_service.config import load_config
    from capture_service.sources.replay import replay_config

    if not 0 <= args.speed <= 100:
        raise UserError(f"--speed {args.speed:g}: give 0 (as fast as it reads) up to 100")
    if not args.folder.is_dir():
        raise UserError(f"{args.folder}: no such folder; name a recording's folder")
    base = load_config(args.config) if args.config else None
    config = replay_config(args.folder, base, speed=args.speed, loop=args.loop)
    apply_run_flags(config, args)
    if config.recorder.enabled and config.recorder.directory.resolve() == args.folder.resolve():
        raise UserError(f"--record {args.record}: that is the recording being played; record into another folder")  # fmt: skip
    return run_service(config, args)
