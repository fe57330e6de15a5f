"""`capture-service denoise`: the stand-alone denoise worker."""

from __future__ import annotations

import argparse
import math
import os
import threading
import time
from pathlib import Path

from capture_service.cli.common import (
    DEFAULT_MODEL,
    SubParsers,
    add_engine_flags,
    add_zenoh_flags,
    install_stop_handlers,
    log,
)
from capture_service.errors import UserError
from capture_service.waiting import wait_handling_signals

__all__ = ["add_parser", "cmd_denoise"]


def add_parser(sub: SubParsers) -> None:
    denoise = sub.add_parser(
        "denoise", help="a stand-alone denoise worker: subscribes raw, publishes denoised"
    )
    denoise.add_argument(
        "--model",
        type=Path,
        default=DEFAULT_MODEL,
        metavar="FILE.onnx",
        help=f"the model (default: the shipped {DEFAULT_MODEL.name})",
    )
    add_engine_flags(denoise)
    denoise.add_argument(
        "--providers",
        default="cpu",
        help="onnxruntime providers, e.g. tensorrt,cuda,cpu (cpu); GPU ones with --engine onnxruntime",
    )
    denoise.add_argument("--threads", type=int, metavar="N", help="inference threads (all cores)")
    denoise.add_argument(
        "--nice", type=int, default=0, metavar="N",
        help="lower the worker's CPU priority by N (a worker beside capture on one host)",
    )  # fmt: skip
    denoise.add_argument(
        "--parent-pid", type=int, metavar="PID",
        help="stop when process PID is gone (the service that started this worker)",
    )  # fmt: skip
    denoise.add_argument("--rig", default="*", help="rig name (all rigs)")
    denoise.add_argument("--prefix", default="capture")
    denoise.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    denoise.add_argument(
        "--wait", nargs="?", type=float, const=math.inf, metavar="S",
        help="keep trying to reach the service or router for S seconds, or for ever without S "
        "(30 s, then exit 2: a router that refuses this identity looks like one that is not up)",
    )  # fmt: skip
    add_zenoh_flags(denoise, "none")
    denoise.set_defaults(handler=cmd_denoise)


def cmd_denoise(args: argparse.Namespace) -> int:
    from capture_service.denoise.runtime import Denoiser
    from capture_service.denoise.worker import (
        CONNECT_WAIT_S,
        DenoiseWorker,
        open_when_reachable,
        stop_with_parent,
    )
    from capture_service.transport.session import build_config, client_settings, shm_pool_bytes

    wait_s = CONNECT_WAIT_S if args.wait is None else args.wait
    if not wait_s >= 0:
        raise UserError(f"--wait {args.wait:g}: give the seconds to keep trying (0 or more), or no number to keep trying for ever")  # fmt: skip
    if args.nice > 0:
        os.nice(args.nice)
    denoiser = Denoiser(
        args.model,
        engine=args.engine,
        precision=args.precision,
        providers=args.providers.split(","),
        threads=args.threads,
    )
    # client mode: the service's session routes what a client publishes to everyone connected
    # to it; a peer that does not listen would reach nobody but its own direct connections
    settings = client_settings(connect=args.connect, listen=args.listen, mode="client")
    # endpoints given on the command line apply over a Zenoh config file too
    conf = build_config(settings, connect=args.connect, listen=args.listen, config_file=args.zenoh_config)  # fmt: skip
    stopped = threading.Event()
    install_stop_handlers(stopped.set)
    if args.parent_pid is not None:
        stop_with_parent(args.parent_pid, stopped)
    deadline = None if args.duration is None else time.monotonic() + args.duration
    give_up = None if math.isinf(wait_s) else wait_s
    session = open_when_reachable(conf, stopped, deadline, give_up_after_s=give_up)
    if session is None:
        return 0
    pool = shm_pool_bytes(conf, settings)  # the service's size, for the rig's denoised stream
    worker = DenoiseWorker(session, denoiser, prefix=args.prefix, rig=args.rig, shm_pool_bytes=pool)
    log.info("denoising %s/%s/*/depth/raw with %s", args.prefix, args.rig, denoiser.model_id)
    try:
        wait_handling_signals(stopped, None if deadline is None else max(0.0, deadline - time.monotonic()))  # fmt: skip
    finally:
        worker.close()
        session.close()
    return 0
