"""`capture-service train`: the denoiser's resumable training (the train extra: torch)."""

from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path
from types import FrameType

from capture_service.cli.common import (
    SubParsers,
    train_extra,
)
from capture_service.errors import UserError

__all__ = ["add_parser", "cmd_train"]


def add_parser(sub: SubParsers) -> None:
    train = sub.add_parser(
        "train",
        help="train the denoiser on procedural worlds: supervised, or self-supervised on "
        "multi-view sets as in the paper (train extra)",
    )
    train.add_argument("-o", "--output", type=Path, required=True, metavar="CHECKPOINT.pt")
    train.add_argument(
        "--mode", choices=["supervised", "self-supervised"], default="supervised",
        help="supervised against synthetic truth, or the paper's multi-view photometric "
        "self-supervision (truth only for the validation curve)",
    )  # fmt: skip
    train.add_argument(
        "--form", choices=["direct", "residual", "filtered", "chain", "guarded", "fast"],
        default="guarded",
        help="the network's output form (see docs/model-format.md)",
    )  # fmt: skip
    train.add_argument("--steps", type=int, default=20000, help="the run's total steps")
    train.add_argument("--batch", type=int, default=4, help="supervised crops per step")
    train.add_argument("--crop", type=int, default=160, help="supervised crop size in pixels")
    train.add_argument("--lr", type=float, default=3e-4)
    train.add_argument("--ndf", type=int, default=8, help="network width (8 in the paper)")
    train.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    train.add_argument("--seed", type=int, default=0)
    train.add_argument(
        "--precision", choices=["auto", "fp32", "bf16"], default="auto",
        help="bf16 autocast (auto: on CPUs with AMX or AVX-512 BF16)",
    )  # fmt: skip
    train.add_argument(
        "--terms", default="photometric,depth,normal",
        help="self-supervised loss terms, comma-separated (the paper's ablation)",
    )  # fmt: skip
    train.add_argument(
        "--checkpoint-every", type=float, default=180.0, metavar="S",
        help="rewrite the checkpoint every S seconds",
    )  # fmt: skip
    train.add_argument("--validate-every", type=int, default=500, metavar="STEPS")
    train.add_argument(
        "--huber", type=float, default=0.05, metavar="M",
        help="supervised: the loss is quadratic up to this error (m), linear beyond",
    )  # fmt: skip
    train.add_argument(
        "--flying-weight", type=float, default=0.2,
        help="supervised: the weight of the input's flying pixels' mean loss beside the rest's",
    )  # fmt: skip
    train.add_argument(
        "--resume", action="store_true", help="continue the run in --output where it stopped"
    )
    train.add_argument(
        "--time-limit", type=float, metavar="MIN",
        help="stop after MIN minutes with a checkpoint (continue later with --resume)",
    )  # fmt: skip
    train.add_argument(
        "--data", type=Path, metavar="DIR",
        help="self-supervised: train on the sets of a recording (or an export-ddd output) "
        "instead of procedural worlds",
    )  # fmt: skip
    train.add_argument(
        "--init",
        type=Path,
        metavar="CHECKPOINT.pt|MODEL.onnx",
        help="start from a checkpoint, or from an exported model with its card",
    )
    train.set_defaults(handler=cmd_train)


def cmd_train(args: argparse.Namespace) -> int:
    trainer = train_extra("capture_service.training.trainer")
    terms = tuple(t for t in args.terms.split(",") if t)
    unknown = sorted(set(terms) - {"photometric", "depth", "normal"})
    if unknown:
        raise UserError(
            f"--terms: unknown term(s) {unknown}; choose from photometric, depth, normal"
        )
    settings = trainer.TrainSettings(
        mode=args.mode, form=args.form, steps=args.steps, batch=args.batch, crop=args.crop,
        lr=args.lr, ndf=args.ndf, threads=args.threads, seed=args.seed,
        bf16={"auto": None, "fp32": False, "bf16": True}[args.precision],
        checkpoint_every_s=args.checkpoint_every, validate_every=args.validate_every,
        terms=terms, init=str(args.init) if args.init else None,
        data=str(args.data) if args.data else None,
        huber_m=args.huber, flying_weight=args.flying_weight,
    )  # fmt: skip

    # SIGTERM (kill, systemd) and SIGINT stop the run through the trainer's final save; a job
    # a shell starts in the background inherits SIGINT ignored, and Python then never raises
    # KeyboardInterrupt for it, so both are installed here explicitly
    def stop_training(signum: int, frame: FrameType | None) -> None:
        raise KeyboardInterrupt

    before = {n: signal.signal(n, stop_training) for n in (signal.SIGTERM, signal.SIGINT)}
    try:
        history = trainer.train(
            args.output, settings, resume=args.resume,
            time_limit_s=None if args.time_limit is None else 60 * args.time_limit,
        )  # fmt: skip
    except KeyboardInterrupt:
        print(f"stopped: {args.output} holds the run so far; `capture-service train -o {args.output} --resume` goes on", file=sys.stderr)  # fmt: skip
        return 130
    finally:
        for n, handler in before.items():
            signal.signal(n, handler)
    run = history["runs"][-1]
    print(f"wrote {args.output}: {run['steps']} steps in {run['wall_time_s']} s")
    return 0
