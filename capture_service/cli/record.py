"""`capture-service record`: synchronised sets into a folder; `record info DIR`; `record start
DIR` / `record stop` of a running service; `--raw-sdk`: one camera's librealsense stream."""

from __future__ import annotations

import argparse
import json
import sys
import threading
from pathlib import Path

from capture_service.cli.common import (
    SubParsers,
    add_color_flag,
    add_zenoh_flags,
    apply_color_flag,
    install_stop_handlers,
    run_service,
)
from capture_service.errors import UserError
from capture_service.fileio import check_writable

__all__ = ["add_parser", "cmd_record"]


def add_parser(sub: SubParsers) -> None:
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
    add_color_flag(record)
    record.add_argument(
        "--codec", choices=["zstd", "png"],
        help="images of a new recording: zstd (format 2, the default) or png (format 1)",
    )  # fmt: skip
    record.add_argument("--overwrite", action="store_true", help="--raw-sdk: replace OUT.db3")
    record.add_argument("--rig", default="*", help="start/stop: the rig (the one that answers)")
    add_zenoh_flags(record, "tcp/127.0.0.1:7447")
    record.set_defaults(handler=cmd_record)


def cmd_record(args: argparse.Namespace) -> int:
    if not args.raw_sdk:
        return _record_sets(args)
    if args.serial is None and args.camera is None:
        raise UserError("record --raw-sdk needs --serial S or --camera NAME (with --config)")
    from capture_service.config import RealSenseCameraConfig, load_config
    from capture_service.sources.realsense.record import record_raw

    if args.camera:
        if args.config is None:
            raise UserError("--camera needs --config (the file that defines the camera)")
        config = load_config(args.config)
        cams = {c.name: c for c in config.cameras}
        if args.camera not in cams:
            raise UserError(f"{args.config}: no camera {args.camera!r} (it has: {', '.join(cams)})")
        # its device settings, if the config gives it any; the rest of a camera carries over
        fields = cams[args.camera].model_dump(exclude={"backend", "mock"})
        cam = RealSenseCameraConfig.model_validate(fields | {"backend": "realsense"})
    else:
        cam = RealSenseCameraConfig(name="cam0", serial=args.serial, backend="realsense")
    stop = threading.Event()
    install_stop_handlers(stop.set)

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
        check_writable(args.output)
    except OSError as exc:
        raise UserError(f"cannot record to {args.output}: {exc.strerror or exc}; pick a writable folder") from None  # fmt: skip
    # training sets are raw: the denoiser stays off unless the config asks for it
    if args.config is None:
        config.denoiser.enabled = False
    apply_color_flag(config, args)
    return run_service(config, args)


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
