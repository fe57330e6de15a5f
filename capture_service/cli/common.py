"""What several commands share: their flag groups, the run flags applied to a config, running
the service until a signal, and the torch-side imports of the train extra."""

from __future__ import annotations

import argparse
import importlib
import logging
import signal
from pathlib import Path
from types import FrameType
from typing import Any

from capture_service import __version__
from capture_service.denoise import DEFAULT_ENGINE, SHIPPED_MODEL
from capture_service.errors import UserError

__all__ = [
    "DEFAULT_MODEL",
    "SubParsers",
    "add_color_flag",
    "add_engine_flags",
    "add_pipeline_flags",
    "add_zenoh_flags",
    "apply_color_flag",
    "apply_run_flags",
    "install_stop_handlers",
    "log",
    "run_service",
    "train_extra",
]

# argparse's own type for what add_subparsers() returns
SubParsers = argparse._SubParsersAction

log = logging.getLogger("capture_service")

# the model that ships with the project (models/, carried in the wheel)
DEFAULT_MODEL = SHIPPED_MODEL


def add_zenoh_flags(p: argparse.ArgumentParser, listen_default: str) -> None:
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


def add_engine_flags(p: argparse.ArgumentParser) -> None:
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


def add_color_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--color", nargs="?", const="rgb", choices=["rgb", "ir", "both"],
        help="colour for every camera: rgb (the default) the RGB camera on <camera>/color at "
        "its config's size (640x360 unless cameras[].color says otherwise), ir the left "
        "imager's colour mode (<camera>/ir in rgb8), both; off by default (it adds the "
        "images' size to what is published and recorded)",
    )  # fmt: skip


def add_pipeline_flags(p: argparse.ArgumentParser) -> None:
    """What the running service does with its sets: `run`'s and `replay`'s flags alike
    (`apply_run_flags` reads them)."""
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
    add_zenoh_flags(p, "default tcp/127.0.0.1:7447")


def install_stop_handlers(stop: Any) -> None:
    def handler(signum: int, frame: FrameType | None) -> None:
        log.info("received %s, shutting down", signal.Signals(signum).name)
        stop()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def apply_color_flag(config: Any, args: argparse.Namespace) -> None:
    if getattr(args, "color", None) is not None:
        from capture_service.config import enable_color

        try:
            enable_color(config, args.color)
        except ValueError as exc:  # a camera whose colour mode the device lacks
            raise UserError(f"--color: {exc}") from None


def apply_run_flags(config: Any, args: argparse.Namespace) -> None:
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


def run_service(config: Any, args: argparse.Namespace) -> int:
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
    install_stop_handlers(service.stop)
    try:
        service.start()
        service.wait(args.duration)
    finally:
        service.close()
    return 0


def train_extra(module: str) -> Any:
    """Import a torch-side module, or say plainly which extra the command needs."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise UserError(
            f"this command needs the train extra ({exc.name} is missing): "
            "pip install 'capture-service[train]'"
        ) from None
