"""`capture-service calibrate`: the rig's extrinsics from ChArUco board views, live or recorded."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from capture_service.cli.common import (
    SubParsers,
    add_zenoh_flags,
)
from capture_service.errors import UserError
from capture_service.fileio import write_atomic

__all__ = ["add_parser", "cmd_calibrate"]

if TYPE_CHECKING:
    from capture_service.calibration.live import IrSet


def add_parser(sub: SubParsers) -> None:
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
    add_zenoh_flags(calibrate, "none")
    calibrate.set_defaults(handler=cmd_calibrate)


def cmd_calibrate(args: argparse.Namespace) -> int:
    from capture_service.calibration import (
        builtin_calibration_text,
        parse_rig_calibration,
    )
    from capture_service.calibration.board import BoardSpec
    from capture_service.calibration.charuco import calibrate_rig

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


def _live_ir_sets(args: argparse.Namespace) -> tuple[list[IrSet], str | None]:
    from capture_service.calibration.live import live_ir_sets
    from capture_service.client import CaptureClient

    tty = sys.stderr.isatty()

    def progress(done: int, total: int) -> None:
        if tty:
            print(f"\rframe sets: {done}/{total}", end="", file=sys.stderr)

    where = ", ".join(args.connect or ["tcp/127.0.0.1:7447"])
    with CaptureClient(args.connect, args.listen, args.zenoh_config, prefix=args.prefix) as client:
        found = live_ir_sets(client, args.rig, args.sets, args.interval, progress, where=where)
    if tty:
        print(file=sys.stderr)
    return found
