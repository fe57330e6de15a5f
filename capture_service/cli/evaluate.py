"""`capture-service evaluate`: a model against raw depth and the tuned filters, on held-out
worlds."""

from __future__ import annotations

import argparse
from pathlib import Path

from capture_service.cli.common import (
    SubParsers,
    add_engine_flags,
)
from capture_service.errors import UserError

__all__ = ["add_parser", "cmd_evaluate"]


def add_parser(sub: SubParsers) -> None:
    evaluate = sub.add_parser(
        "evaluate",
        help="score models against raw depth and tuned classical filters on held-out "
        "scene families and noise settings (and on real D415 frames)",
    )
    evaluate.add_argument("models", type=Path, nargs="+", metavar="MODEL.onnx")
    evaluate.add_argument(
        "--worlds", type=int, default=2, help="test worlds per family and noise setting"
    )
    evaluate.add_argument(
        "--real", type=Path, action="append", default=[], metavar="DEPTH.png",
        help="a real D415 depth PNG (uint16 mm) with device_repository.json beside it",
    )  # fmt: skip
    evaluate.add_argument(
        "--out", type=Path, default=Path("benchmarks/results"), metavar="DIR",
        help="where the report goes (benchmarks/results)",
    )  # fmt: skip
    evaluate.add_argument("--stem", default="denoise_quality", help="the report's file name")
    evaluate.add_argument(
        "--cameras", type=int, default=4, choices=[1, 2, 3, 4], help="cameras per test world"
    )
    evaluate.add_argument(
        "--tuning-worlds", type=int, default=1, help="tuning worlds per family and setting"
    )
    evaluate.add_argument(
        "--filters", default=",".join(["bilateral", "rs-spatial", "rs-spatial-temporal", "edge-aware-mean"]),
        help="the classical filters to tune and compare, comma-separated",
    )  # fmt: skip
    add_engine_flags(evaluate)
    evaluate.add_argument(
        "--update-card", action="store_true",
        help="write the figures into the (first) model's card",
    )  # fmt: skip
    evaluate.set_defaults(handler=cmd_evaluate)


def cmd_evaluate(args: argparse.Namespace) -> int:
    from capture_service.denoise import benchmark

    if args.update_card and args.precision != "fp32":
        raise UserError(
            "--update-card records the model's own (fp32) errors; leave out --precision bf16"
        )
    specs = [benchmark.ModelSpec(p, args.engine, args.precision) for p in args.models]
    filters = [f for f in args.filters.split(",") if f]
    results = benchmark.run(
        specs, args.out, args.stem, test_worlds=args.worlds, test_cameras=args.cameras,
        tuning_worlds=args.tuning_worlds, real_frames=args.real, filters=filters,
    )  # fmt: skip
    print((args.out / f"{args.stem}.md").read_text())
    if args.update_card:
        benchmark.update_card(args.models[0], results, specs[0].name)
    return 0
