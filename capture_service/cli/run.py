"""`capture-service run`: the capture daemon on the mock rig, a config's cameras or every
attached one."""

from __future__ import annotations

import argparse
from pathlib import Path

from capture_service.cli.common import (
    SubParsers,
    add_color_flag,
    add_pipeline_flags,
    apply_color_flag,
    apply_run_flags,
    log,
    run_service,
)
from capture_service.errors import UserError

__all__ = ["add_parser", "cmd_run"]


def add_parser(sub: SubParsers) -> None:
    run = sub.add_parser(
        "run", help="run the capture daemon (the mock rig unless --config says otherwise)"
    )
    run.add_argument("--config", type=Path, metavar="FILE", help="service config (YAML)")
    run.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    run.add_argument(
        "--attached",
        action="store_true",
        help="without --config: run every attached RealSense camera instead of the mock rig",
    )
    run.add_argument("--truth", action="store_true", help="mock rig: also publish the clean depth")
    add_color_flag(run)
    add_pipeline_flags(run)
    run.set_defaults(handler=cmd_run)


def cmd_run(args: argparse.Namespace) -> int:
    from capture_service.config import default_mock_config, load_config

    if args.config:
        config = load_config(args.config)
    else:
        from capture_service.sources.realsense import attached_rig_config

        attached = attached_rig_config() if args.attached else None
        if attached is None:
            if args.attached:
                raise UserError(
                    "--attached: no RealSense camera attached (`capture-service devices` says "
                    "more); run without --attached for the mock rig"
                )
            config = default_mock_config()
        else:
            config = attached
            log.info("running the %d attached RealSense cameras", len(config.cameras))
    if args.truth:
        config.mock.truth = True
    apply_color_flag(config, args)
    apply_run_flags(config, args)
    return run_service(config, args)
