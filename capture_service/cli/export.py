"""`capture-service export`: a training checkpoint as the ONNX model and its card (the train
extra)."""

from __future__ import annotations

import argparse
from pathlib import Path

from capture_service.cli.common import (
    SubParsers,
    train_extra,
)

__all__ = ["add_parser", "cmd_export"]


def add_parser(sub: SubParsers) -> None:
    export = sub.add_parser(
        "export", help="export a denoiser checkpoint to ONNX with its model card (train extra)"
    )
    export.add_argument("checkpoint", type=Path, help="a checkpoint written by training")
    export.add_argument("-o", "--output", type=Path, required=True, metavar="OUT.onnx")
    export.set_defaults(handler=cmd_export)


def cmd_export(args: argparse.Namespace) -> int:
    card = train_extra("capture_service.training.export").export_onnx(args.checkpoint, args.output)
    print(
        f"wrote {args.output} ({card['onnx']['bytes']} bytes, sha256 {card['onnx']['sha256'][:12]}…)"
        f" and {args.output.with_suffix('.json')}"
    )
    return 0
