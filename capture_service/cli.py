"""The `capture-service` command line. Handlers stay thin: the work lives in the package."""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import math
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Sequence
from pathlib import Path
from types import FrameType
from typing import Any

from capture_service import __version__
from capture_service.denoise import DEFAULT_ENGINE, SHIPPED_MODEL
from capture_service.errors import UserError
from capture_service.fileio import write_atomic

log = logging.getLogger("capture_service")

# the model that ships with the project (models/, carried in the wheel)
DEFAULT_MODEL = SHIPPED_MODEL


def _add_zenoh_flags(p: argparse.ArgumentParser, listen_default: str) -> None:
    g = p.add_argument_group("zenoh")
    g.add_argument(
        "--connect", action="append", metavar="EP", help="endpoint to connect to (repeatable)"
    )
    g.add_argument(
        "--listen", action="append", metavar="EP", help=f"endpoint to listen on ({listen_default})"
    )
    g.add_argument(
        "--zenoh-config", type=Path, metavar="FILE", help="a Zenoh JSON5 config file, used as is"
    )


def _add_engine_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--engine",
        choices=["onnxruntime", "openvino", "auto"],
        default=DEFAULT_ENGINE,
        help=f"what runs the network ({DEFAULT_ENGINE}, as in the config; openvino is faster "
        "on CPUs, onnxruntime is the reference and has the GPU providers; auto times both at "
        "start-up and keeps the faster)",
    )
    p.add_argument(
        "--precision",
        choices=["fp32", "bf16"],
        default="fp32",
        help="bf16: engine openvino on CPUs with AMX / AVX-512 BF16, about twice as fast (fp32)",
    )


def _add_color_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--color", nargs="?", const="rgb", choices=["rgb", "ir", "both"],
        help="colour for every camera: rgb (the default) the RGB camera on <camera>/color at "
        "its config's size (640x360 unless cameras[].color says otherwise), ir the left "
        "imager's colour mode (<camera>/ir in rgb8), both; off by default (it adds the "
        "images' size to what is published and recorded)",
    )  # fmt: skip


def _add_pipeline_flags(p: argparse.ArgumentParser) -> None:
    """What the running service does with its sets: `run`'s and `replay`'s flags alike
    (`_apply_run_flags` reads them)."""
    p.add_argument(
        "--denoise", nargs="?", const=DEFAULT_MODEL, type=Path, metavar="MODEL.onnx",
        help=f"denoise with this model (default: the shipped {DEFAULT_MODEL.name})",
    )  # fmt: skip
    p.add_argument(
        "--no-denoise", action="store_true", help="publish raw depth only (no depth/denoised)"
    )
    p.add_argument(
        "--record", type=Path, metavar="DIR",
        help="also record the synchronised sets into DIR (docs/recording-format.md)",
    )  # fmt: skip
    p.add_argument(
        "--ros2", action="store_true",
        help="also publish ROS 2 topics through rmw_zenoh's format (docs/ros2.md)",
    )  # fmt: skip
    p.add_argument(
        "--metrics-port", type=int, metavar="PORT",
        help="serve Prometheus metrics on http://127.0.0.1:PORT/metrics (metrics.bind for more)",
    )  # fmt: skip
    p.add_argument(
        "--rerun", metavar="MODE",
        help="live view in Rerun: spawn[=PORT], connect[=URL], serve[=PORT], save=PATH or none "
        "(overrides the config's viewer section)",
    )  # fmt: skip
    _add_zenoh_flags(p, "default tcp/127.0.0.1:7447")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="capture-service",
        description="Live multi-camera depth capture, denoising and publishing over Zenoh.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("--debug", action="store_true", help="verbose logs and tracebacks")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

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
    _add_color_flag(run)
    _add_pipeline_flags(run)
    run.set_defaults(handler=cmd_run)

    view = sub.add_parser(
        "view", help="show a running service in Rerun (subscribes over Zenoh; default spawn)"
    )
    view.add_argument(
        "--rerun",
        default="spawn",
        metavar="MODE",
        help="spawn[=PORT] (default), connect[=URL], serve[=PORT] or save=PATH",
    )
    view.add_argument("--rig", default="*", help="rig name (the first service that answers)")
    view.add_argument("--prefix", default="capture")
    view.add_argument(
        "--every-nth", type=int, metavar="N", help="log one set in N (default: viewer.every_nth, 3)"
    )
    view.add_argument(
        "--viewer-config",
        type=Path,
        metavar="FILE",
        help="a service config whose viewer section (bind, memory limits, ...) applies",
    )
    view.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    view.add_argument(
        "--timeout",
        type=float,
        default=5.0,
        metavar="S",
        help="how long to wait for the service to answer (5 s)",
    )
    _add_zenoh_flags(view, "none")
    view.set_defaults(handler=cmd_view)

    listen = sub.add_parser("listen", help="subscribe and print per-topic rate, latency and drops")
    listen.add_argument(
        "--key", default="capture/**", metavar="KEYEXPR", help="key expression (capture/**)"
    )
    listen.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    listen.add_argument(
        "--interval", type=float, default=1.0, metavar="S", help="report period (1 s)"
    )
    _add_zenoh_flags(listen, "none")
    listen.set_defaults(handler=cmd_listen)

    devices = sub.add_parser("devices", help="list attached RealSense cameras")
    devices.add_argument("--json", action="store_true", help="print JSON, one object per camera")
    devices.set_defaults(handler=cmd_devices)

    record = sub.add_parser(
        "record",
        help="record synchronised sets into a folder (`record info DIR` describes one); "
        "--raw-sdk: one camera's librealsense stream (.db3)",
    )
    record.add_argument(
        "output", type=Path, metavar="DIR",
        help="the recording's folder (resumed if it exists); `info DIR`; `start DIR` / `stop` "
        "ask a running service (--connect) to start or stop recording; with --raw-sdk OUT.db3",
    )  # fmt: skip
    record.add_argument("folder", type=Path, nargs="?", help="after `info`: the recording")
    record.add_argument(
        "--raw-sdk",
        action="store_true",
        help="record librealsense's own stream of one camera (for the realsense-playback source)",
    )
    which = record.add_mutually_exclusive_group()
    which.add_argument("--serial", help="--raw-sdk: the camera's serial (default settings)")
    which.add_argument("--camera", metavar="NAME", help="--raw-sdk: a camera of --config")
    record.add_argument("--config", type=Path, metavar="FILE", help="service config (YAML)")
    record.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    record.add_argument("--every", type=int, metavar="N", help="record one set in N")
    record.add_argument("--max-gb", type=float, metavar="G", help="stop after G GB")
    record.add_argument("--min-free-gb", type=float, metavar="G", help="keep G GB free (1)")
    record.add_argument("--allow-partial", action="store_true", help="also sets missing a camera")
    _add_color_flag(record)
    record.add_argument(
        "--codec", choices=["zstd", "png"],
        help="images of a new recording: zstd (format 2, the default) or png (format 1)",
    )  # fmt: skip
    record.add_argument("--overwrite", action="store_true", help="--raw-sdk: replace OUT.db3")
    record.add_argument("--rig", default="*", help="start/stop: the rig (the one that answers)")
    _add_zenoh_flags(record, "tcp/127.0.0.1:7447")
    record.set_defaults(handler=cmd_record)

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
    _add_pipeline_flags(replay)
    replay.set_defaults(handler=cmd_replay)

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

    router = sub.add_parser(
        "router",
        help="run the lab's Zenoh router (TLS, passwords, access control: docs/security.md)",
    )
    router.add_argument(
        "--config", type=Path, metavar="FILE.json5",
        help="its Zenoh config (deploy/zenoh/router.json5); without one a loopback-only router",
    )  # fmt: skip
    router.add_argument("--listen", action="append", metavar="EP", help="endpoint to listen on (repeatable; replaces the config's)")  # fmt: skip
    router.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    router.set_defaults(handler=cmd_router)

    calibrate = sub.add_parser(
        "calibrate",
        help="measure the cameras' poses from IR images of a ChArUco board (a recording, or "
        "a running service) and write a calibration file (docs/calibration.md)",
    )
    calibrate.add_argument(
        "--board", required=True, metavar="SPEC",
        help="the board: charuco:SXxSY:SQUARE_M:MARKER_M:DICT, e.g. charuco:7x5:0.12:0.09:DICT_5X5_100",
    )  # fmt: skip
    calibrate.add_argument("--out", type=Path, required=True, metavar="FILE.yaml", help="the calibration file to write")  # fmt: skip
    calibrate.add_argument(
        "--recording", type=Path, metavar="DIR",
        help="take the frame sets from a recording (default: live, from a running service)",
    )  # fmt: skip
    calibrate.add_argument(
        "--calibration", type=Path, metavar="FILE.yaml",
        help="the starting calibration (intrinsics, the reference camera's pose): default the "
        "recording's, or live the one the service's cameras name, else the built-in rig",
    )  # fmt: skip
    calibrate.add_argument("--reference", metavar="CAMERA", help="the camera that keeps its pose (the file's first)")  # fmt: skip
    calibrate.add_argument("--sets", type=int, default=30, metavar="N", help="live: frame sets to take (30)")  # fmt: skip
    calibrate.add_argument("--interval", type=float, default=1.0, metavar="S", help="live: seconds between sets (1)")  # fmt: skip
    calibrate.add_argument("--rig", default="*", help="live: the rig (the first that answers)")
    calibrate.add_argument("--prefix", default="capture")
    calibrate.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    _add_zenoh_flags(calibrate, "none")
    calibrate.set_defaults(handler=cmd_calibrate)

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
    _add_engine_flags(denoise)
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
    _add_zenoh_flags(denoise, "none")
    denoise.set_defaults(handler=cmd_denoise)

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
        "--form", choices=["direct", "residual", "filtered", "chain", "guarded"], default="guarded",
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
    _add_engine_flags(evaluate)
    evaluate.add_argument(
        "--update-card", action="store_true",
        help="write the figures into the (first) model's card",
    )  # fmt: skip
    evaluate.set_defaults(handler=cmd_evaluate)

    export = sub.add_parser(
        "export", help="export a denoiser checkpoint to ONNX with its model card (train extra)"
    )
    export.add_argument("checkpoint", type=Path, help="a checkpoint written by training")
    export.add_argument("-o", "--output", type=Path, required=True, metavar="OUT.onnx")
    export.set_defaults(handler=cmd_export)

    status = sub.add_parser("status", help="ask a running service for its health")
    status.add_argument("--rig", default="*", help="rig name (all rigs)")
    status.add_argument("--prefix", default="capture", help="first chunk of the service's keys")
    status.add_argument("--timeout", type=float, default=2.0, metavar="S")
    _add_zenoh_flags(status, "none")
    status.set_defaults(handler=cmd_status)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    if not sys.stderr.isatty():
        # the Rust libraries' loggers (Zenoh, Rerun) colour their lines unless told not to:
        # none of that in log files and pipes
        os.environ.setdefault("NO_COLOR", "1")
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


# --- handlers ------------------------------------------------------------------------------


def _install_stop_handlers(stop: Any) -> None:
    def handler(signum: int, frame: FrameType | None) -> None:
        log.info("received %s, shutting down", signal.Signals(signum).name)
        stop()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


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
    _apply_color_flag(config, args)
    _apply_run_flags(config, args)
    return _run_service(config, args)


def _apply_color_flag(config: Any, args: argparse.Namespace) -> None:
    if getattr(args, "color", None) is not None:
        from capture_service.config import enable_color

        try:
            enable_color(config, args.color)
        except ValueError as exc:  # a camera whose colour mode the device lacks
            raise UserError(f"--color: {exc}") from None


def _apply_run_flags(config: Any, args: argparse.Namespace) -> None:
    if args.denoise is not None and args.no_denoise:
        raise UserError("--denoise and --no-denoise contradict each other; pass one")
    if args.denoise is not None:
        config.denoiser.enabled, config.denoiser.kind = True, "onnx"
        config.denoiser.model = args.denoise
    if args.no_denoise:
        config.denoiser.enabled = False
    if args.record is not None:
        config.recorder.enabled, config.recorder.directory = True, args.record
    if args.ros2:
        config.ros2.enabled = True
    if args.metrics_port is not None:
        if not 0 <= args.metrics_port <= 65535:
            raise UserError(f"--metrics-port {args.metrics_port}: give a port from 0 to 65535")
        config.metrics.port = args.metrics_port


def cmd_replay(args: argparse.Namespace) -> int:
    from capture_service.config import load_config
    from capture_service.sources.replay import replay_config

    if not 0 <= args.speed <= 100:
        raise UserError(f"--speed {args.speed:g}: give 0 (as fast as it reads) up to 100")
    if not args.folder.is_dir():
        raise UserError(f"{args.folder}: no such folder; name a recording's folder")
    base = load_config(args.config) if args.config else None
    config = replay_config(args.folder, base, speed=args.speed, loop=args.loop)
    _apply_run_flags(config, args)
    if config.recorder.enabled and config.recorder.directory.resolve() == args.folder.resolve():
        raise UserError(f"--record {args.record}: that is the recording being played; record into another folder")  # fmt: skip
    return _run_service(config, args)


def _run_service(config: Any, args: argparse.Namespace) -> int:
    from capture_service.service import CaptureService
    from capture_service.viewer.sink import parse_spec

    rerun = parse_spec(args.rerun) if getattr(args, "rerun", None) is not None else None
    # once the config holds, at once: the model's warm-up and the first frames take seconds
    log.info("capture-service %s starting: %s rig %r, %d cameras", __version__,
             config.cameras[0].backend, config.rig, len(config.cameras))  # fmt: skip
    service = CaptureService(
        config,
        listen=args.listen,
        connect=args.connect,
        zenoh_config=args.zenoh_config,
        rerun=rerun,
    )
    _install_stop_handlers(service.stop)
    try:
        service.start()
        service.wait(args.duration)
    finally:
        service.close()
    return 0


def cmd_listen(args: argparse.Namespace) -> int:
    from capture_service.client import CaptureClient
    from capture_service.listen import ListenReport

    stopped = False

    def stop() -> None:
        nonlocal stopped
        stopped = True

    _install_stop_handlers(stop)
    with CaptureClient(
        connect=args.connect, listen=args.listen, zenoh_config=args.zenoh_config
    ) as client:
        stream = client.subscribe(args.key, buffer=256)
        report = ListenReport()
        start = last = time.monotonic()
        print(f"listening on {args.key} (Ctrl-C to stop)", flush=True)
        while not stopped and (args.duration is None or time.monotonic() - start < args.duration):
            msg = stream.get(timeout=0.1)
            if msg is not None:
                report.add(msg)
            now = time.monotonic()
            if now - last >= args.interval:
                report.print_interval(stream.dropped, stream.rejected, now)
                last = now
        report.print_summary(stream.dropped, stream.rejected)
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    from capture_service.client import CaptureClient
    from capture_service.config import ViewerConfig, load_config
    from capture_service.viewer.sink import parse_spec
    from capture_service.viewer.subscriber import view_service

    spec = parse_spec(args.rerun)
    viewer = load_config(args.viewer_config).viewer if args.viewer_config else ViewerConfig()
    if args.every_nth is not None:
        if args.every_nth < 1:
            raise UserError(f"--every-nth {args.every_nth}: must be 1 or more")
        viewer.every_nth = args.every_nth
    stopped = threading.Event()
    _install_stop_handlers(stopped.set)
    with CaptureClient(
        connect=args.connect, listen=args.listen, zenoh_config=args.zenoh_config, prefix=args.prefix
    ) as client:
        view_service(
            client,
            spec,
            viewer,
            rig=args.rig,
            stop=stopped,
            duration_s=args.duration,
            timeout_s=args.timeout,
        )
    return 0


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


def cmd_record(args: argparse.Namespace) -> int:
    if not args.raw_sdk:
        return _record_sets(args)
    if args.serial is None and args.camera is None:
        raise UserError("record --raw-sdk needs --serial S or --camera NAME (with --config)")
    from capture_service.config import CameraConfig, load_config
    from capture_service.sources.realsense.record import record_raw

    if args.camera:
        if args.config is None:
            raise UserError("--camera needs --config (the file that defines the camera)")
        config = load_config(args.config)
        cams = {c.name: c for c in config.cameras}
        if args.camera not in cams:
            raise UserError(f"{args.config}: no camera {args.camera!r} (it has: {', '.join(cams)})")
        cam = cams[args.camera].model_copy(update={"backend": "realsense"})
    else:
        cam = CameraConfig(name="cam0", serial=args.serial, backend="realsense")
    stop = threading.Event()
    _install_stop_handlers(stop.set)

    def progress(frames: int, elapsed: float) -> None:
        print(f"\r{args.output}: {frames} frames, {elapsed:.0f} s", end="", file=sys.stderr)

    result = record_raw(
        cam, args.output, args.duration, stop=stop, progress=progress, overwrite=args.overwrite
    )
    print(file=sys.stderr)
    print(
        f"{result.path}: {result.depth_frames} depth + {result.ir_frames} infrared frames of "
        f"{result.serial} in {result.seconds:.1f} s; play it with backend realsense-playback"
    )
    return 0


def _record_sets(args: argparse.Namespace) -> int:
    from capture_service.config import default_mock_config, load_config

    if str(args.output) == "info":
        if args.folder is None:
            raise UserError("record info needs the recording's folder: record info DIR")
        from capture_service.recording.format import RecordingReader

        info = RecordingReader(args.folder).info()
        print(json.dumps(info, indent=2))
        return 0
    if str(args.output) in ("start", "stop"):
        return _record_remote(args)
    if args.folder is not None:
        raise UserError(f"record takes one folder; {args.folder} is one too many")
    if args.serial or args.camera:
        raise UserError("--serial and --camera are for record --raw-sdk")
    from pydantic import ValidationError

    from capture_service.config import RecorderConfig

    config = load_config(args.config) if args.config else default_mock_config()
    flags = {"every": args.every, "max_gb": args.max_gb, "min_free_gb": args.min_free_gb, "codec": args.codec}  # fmt: skip
    update = {k: v for k, v in flags.items() if v is not None}
    update |= {"enabled": True, "directory": args.output}
    update["allow_partial"] = config.recorder.allow_partial or args.allow_partial
    try:
        config.recorder = RecorderConfig.model_validate(config.recorder.model_dump() | update)
    except ValidationError as exc:
        err = exc.errors()[0]
        raise UserError(f"record --{str(err['loc'][0]).replace('_', '-')}: {err['msg']}") from None
    try:  # the command's whole purpose: a folder it cannot write is bad input
        args.output.mkdir(parents=True, exist_ok=True)
        probe = args.output / ".write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise UserError(f"cannot record to {args.output}: {exc.strerror or exc}; pick a writable folder") from None  # fmt: skip
    # training sets are raw: the denoiser stays off unless the config asks for it
    if args.config is None:
        config.denoiser.enabled = False
    _apply_color_flag(config, args)
    return _run_service(config, args)


def _record_remote(args: argparse.Namespace) -> int:
    """`record start DIR` / `record stop`: the running service's recorder, over Zenoh."""
    from capture_service.client import CaptureClient
    from capture_service.transport.session import client_settings

    start = str(args.output) == "start"
    if start and args.folder is None:
        raise UserError("record start needs the folder: record start DIR [--connect EP]")
    if not start and args.folder is not None:
        raise UserError("record stop takes no folder")
    settings = client_settings(connect=args.connect, listen=args.listen, mode="client")
    with CaptureClient(args.connect, args.listen, args.zenoh_config, settings=settings) as client:
        if start:
            reply = client.start_recording(
                args.rig, str(args.folder), args.duration, args.every, args.max_gb
            )
        else:
            reply = client.stop_recording(args.rig)
    if not reply.get("ok"):
        raise UserError(f"record {args.output}: {reply.get('error', 'refused')}")
    rec = reply.get("recorder", {})
    if start:
        print(f"recording to {reply['folder']} (segment {rec.get('segment')})")
    else:
        print(f"stopped recording to {reply['folder']}: {rec.get('sets_written')} sets written, {rec.get('sets_dropped')} dropped")  # fmt: skip
    return 0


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


def cmd_router(args: argparse.Namespace) -> int:
    from capture_service.router import run_router

    stop = threading.Event()
    _install_stop_handlers(stop.set)
    if args.duration is not None:
        timer = threading.Timer(args.duration, stop.set)
        timer.daemon = True
        timer.start()
    run_router(args.config, args.listen, stop)
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from capture_service.calibration import (
        builtin_calibration_text,
        parse_rig_calibration,
    )
    from capture_service.calibration.charuco import BoardSpec, calibrate_rig

    board = BoardSpec.parse(args.board)
    if args.out.exists() and not args.overwrite:
        raise UserError(f"{args.out} exists; pass --overwrite to replace it, or choose another name")  # fmt: skip
    if args.sets < 2 or args.interval < 0:
        raise UserError("--sets needs at least 2 and --interval 0 s or more")
    base_text: str | None = None
    base_source = str(args.calibration)
    if args.calibration is not None:
        try:
            base_text = args.calibration.read_text(encoding="utf-8")
        except OSError as exc:
            raise UserError(f"{args.calibration}: cannot read it ({exc.strerror})") from None
    if args.recording is not None:
        from capture_service.recording.format import RecordingReader

        if not args.recording.is_dir():
            raise UserError(f"{args.recording}: no such folder; name a recording's folder")
        reader = RecordingReader(args.recording)
        if base_text is None:
            base_text = reader.calibration_yaml or builtin_calibration_text()
            base_source = f"{args.recording / 'calibration.yaml'}"
        frames: Any = (
            {cam: ir for cam, (_, ir, _) in s.load().items()}
            for s in reader.sets()
            if len(s.cameras) >= 2
        )
    else:
        frames, named = _live_ir_sets(args)
        if base_text is None and named is not None and Path(named).is_file():
            base_text, base_source = Path(named).read_text(encoding="utf-8"), named
        if base_text is None:
            base_text, base_source = builtin_calibration_text(), "<built-in rig>"
    base = parse_rig_calibration(base_text, base_source)
    tty = sys.stderr.isatty()

    def progress(stage: str, done: int, total: int | None) -> None:
        if tty:
            of = f"/{total}" if total else ""
            print(f"\r{stage}: {done}{of}   ", end="", file=sys.stderr)

    result = calibrate_rig(frames, board, base, reference=args.reference, progress=progress)
    if tty:
        print(file=sys.stderr)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, result.to_yaml(base_text).encode("utf-8"))
    print(result.report())
    print(f"wrote {args.out}; point the config's `calibration:` at it")
    return 0


def _live_ir_sets(args: argparse.Namespace) -> tuple[list[dict[str, Any]], str | None]:
    """`--sets` synchronised IR sets from a running service, one per `--interval` seconds, and
    the calibration file its cameras name."""
    from capture_service.client import CaptureClient, ImageMessage

    key = f"{args.prefix}/{args.rig}/*/ir"
    sets: list[dict[str, Any]] = []
    with CaptureClient(args.connect, args.listen, args.zenoh_config, prefix=args.prefix) as client:
        statuses = client.status(args.rig, timeout=5.0)
        if not statuses:
            endpoints = ", ".join(args.connect or ["tcp/127.0.0.1:7447"])
            raise UserError(f"calibrate: no capture service answered on {endpoints}; start one, or pass --recording DIR")  # fmt: skip
        rig = statuses[0]["rig"]
        cameras = sorted(statuses[0]["cameras"])
        info = client.camera_info(rig, cameras[0]) or {}
        stream = client.subscribe(f"{args.prefix}/{rig}/*/ir", buffer=4 * len(cameras) + 8)
        pending: dict[int, dict[str, Any]] = {}
        next_take = time.monotonic()
        deadline = time.monotonic() + 30 + args.sets * (args.interval + 1)
        while len(sets) < args.sets:
            if time.monotonic() > deadline:
                raise UserError(f"calibrate: {len(sets)} of {args.sets} complete IR sets arrived on {key}; is every camera streaming?")  # fmt: skip
            msg = stream.get(timeout=0.5)
            if not isinstance(msg, ImageMessage) or time.monotonic() < next_take:
                continue
            group = pending.setdefault(msg.meta["set"], {})
            group[msg.meta["camera"]] = msg.image.copy()
            if len(group) == len(cameras):
                sets.append(group)
                pending.clear()
                next_take = time.monotonic() + args.interval
                if sys.stderr.isatty():
                    print(f"\rframe sets: {len(sets)}/{args.sets}", end="", file=sys.stderr)
            elif len(pending) > 8:
                pending.pop(min(pending))
    if sys.stderr.isatty():
        print(file=sys.stderr)
    return sets, info.get("calibration") or None


def cmd_denoise(args: argparse.Namespace) -> int:
    from capture_service.denoise.runtime import Denoiser
    from capture_service.denoise.worker import CONNECT_WAIT_S, DenoiseWorker, open_when_reachable
    from capture_service.transport.session import build_config, client_settings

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
    _install_stop_handlers(stopped.set)
    if args.parent_pid is not None:
        _stop_with_parent(args.parent_pid, stopped)
    deadline = None if args.duration is None else time.monotonic() + args.duration
    give_up = None if math.isinf(wait_s) else wait_s
    session = open_when_reachable(conf, stopped, deadline, give_up_after_s=give_up)
    if session is None:
        return 0
    worker = DenoiseWorker(session, denoiser, prefix=args.prefix, rig=args.rig)
    log.info("denoising %s/%s/*/depth/raw with %s", args.prefix, args.rig, denoiser.model_id)
    try:
        stopped.wait(None if deadline is None else max(0.0, deadline - time.monotonic()))
    finally:
        worker.close()
        session.close()
    return 0


def _stop_with_parent(pid: int, stopped: threading.Event) -> None:
    """A worker the service supervises must not outlive it (even a `kill -9` of it)."""

    def watch() -> None:
        while not stopped.wait(1.0):
            if os.getppid() != pid:
                log.info("the service (pid %d) is gone; stopping", pid)
                stopped.set()

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _train_extra(module: str) -> Any:
    """Import a torch-side module, or say plainly which extra the command needs."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise UserError(
            f"this command needs the train extra ({exc.name} is missing): "
            "pip install 'capture-service[train]'"
        ) from None


def cmd_train(args: argparse.Namespace) -> int:
    trainer = _train_extra("capture_service.training.trainer")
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


def cmd_export(args: argparse.Namespace) -> int:
    card = _train_extra("capture_service.training.export").export_onnx(args.checkpoint, args.output)
    print(
        f"wrote {args.output} ({card['onnx']['bytes']} bytes, sha256 {card['onnx']['sha256'][:12]}…)"
        f" and {args.output.with_suffix('.json')}"
    )
    return 0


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


if __name__ == "__main__":
    raise SystemExit(main())
