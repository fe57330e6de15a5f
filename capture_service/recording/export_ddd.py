"""Export a recording to the layout the paper's training code reads (VCL3D/DeepDepthDenoising).

Sterzentsenko et al.'s loader (`dataset/dataloader.py`, `importers/`) reads a folder holding
`device_repository.json` (each device's depth intrinsics at 1280x720) and one folder per
recording with `Data/<id>_<device>_<type>_.png` (16-bit depth in millimetres, 8-bit 3-channel
"color") and `Calibration/<device>.extrinsics` (the camera-to-rig pose as four rows of three
numbers). It splits file names on `_`, so device names cannot hold one, and it groups images by
id, so an id must name one set of the whole recording. The contract's "Export to the paper's
training layout" section has the details; `export_ddd` writes exactly that, plus the clean depth
as a third image type where the recording has one (the loader keeps only the types it uses) and
an `export.json` beside `Data/` (the loader reads nothing else there), so that the export reads
back as the very sets of the recording (`dataset.MultiViewDataset`).

An export never replaces anything: a recording whose folder is already in OUT is refused. Images
go to `Data.partial/`, each under a temporary name first, and the folder becomes `Data/` only
when every set is written; the loader skips a recording folder without `Data/`, so an export
killed half-way is never read as data. A failed export removes what it wrote.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from capture_service.errors import UserError
from capture_service.fileio import fsync_dir, write_atomic
from capture_service.frames import Intrinsics
from capture_service.recording.dataset import (
    CALIBRATION_DIR,
    DATA,
    DATA_PARTIAL,
    EXTRINSICS_SUFFIX,
    MANIFEST,
    MANIFEST_FORMAT,
    DatasetError,
    RecordingSets,
    device_names,
)
from capture_service.recording.device_repository import FILENAME as REPOSITORY
from capture_service.recording.device_repository import KEY as REPOSITORY_KEY
from capture_service.recording.device_repository import (
    RepositoryError,
    read_repository,
    repository_matrix,
)
from capture_service.recording.format import PNG_PARAMS, lock_exclusive, now_iso

__all__ = [
    "DEFAULT_WORKERS",
    "ExportError",
    "ExportSummary",
    "export_ddd",
]

# two encoders and two decoders keep a core each busy; more only queue for the disk
DEFAULT_WORKERS = 4


class ExportError(UserError):
    """An export that cannot be written: the message names the problem and how to proceed."""


@dataclass(frozen=True)
class ExportSummary:
    """What `export_ddd` wrote."""

    sets_written: int
    sets_skipped: int  # sets missing a camera, which the paper's loader cannot use
    devices: dict[str, str]  # camera name -> device name in the export
    folder: Path  # OUT/<recording>: this recording's Data/ and Calibration/
    root: Path  # OUT: the folder holding device_repository.json, which the loader is given


def export_ddd(
    recording: Path,
    out: Path,
    progress: Callable[[int, int], None] | None = None,
    *,
    workers: int | None = None,
) -> ExportSummary:
    """Export the complete sets of `recording` into `out` in the paper's layout.

    Writes `out/<recording name>/Data/`, `.../Calibration/` and `.../export.json`, and adds the
    recording's devices to `out/device_repository.json` (created, or extended where `out` holds
    other exports: one device name has one set of intrinsics there, so a device already listed
    with other intrinsics is refused). `progress(done, total)` is called after each set written,
    `total` being the number of complete sets. Set ids are the sets' positions in the
    recording's index, zero-padded to 8 digits.
    """
    source = RecordingSets(Path(recording))  # RecordingError unless it is a recording
    folder = source.folder
    out = Path(out)
    name = folder.resolve().name
    dest = out / name
    _check_destination(folder, out, dest)
    try:
        devices = device_names(source.cameras)
    except DatasetError as exc:
        raise ExportError(str(exc)) from None
    if not source.entries:
        if source.total == 0:
            raise ExportError(f"{folder}: holds no set to export; record some sets first")
        raise ExportError(
            f"{folder}: none of its {source.total} sets has every camera "
            f"({', '.join(source.cameras)}), and the paper's loader needs all of them; record "
            "with every camera connected"
        )

    first = source.load(0)
    shapes = {v.camera: v.depth.shape for v in first.views}
    intrinsics = {v.camera: v.intrinsics for v in first.views}
    _check_one_calibration(source, shapes, intrinsics)
    matrices = {devices[c]: repository_matrix(intrinsics[c]) for c in source.cameras}
    models = source.models[source.entries[0][1].segment]
    poses = {devices[c]: models[c].T_rig_camera for c in source.cameras}
    serials = _serials(source.reader.session)

    with _exclusive(out):
        _check_destination(folder, out, dest)  # again, now that no other export runs here
        repository_path = out / REPOSITORY
        repository = _merged_repository(repository_path, matrices, serials, devices)
        previous = repository_path.read_bytes() if repository_path.exists() else None
        repository_written = False
        try:
            dest.mkdir()
        except FileExistsError:
            _check_destination(folder, out, dest)
            raise
        except OSError as exc:
            raise ExportError(
                f"cannot write to {out}: {exc.strerror or exc}; choose a folder you can write to"
            ) from None
        try:
            _write_calibration(dest / CALIBRATION_DIR, poses)
            written = _write_sets(source, dest / DATA_PARTIAL, devices, shapes, progress, workers)
            if repository is not None:
                write_atomic(repository_path, _json(repository), durable=True)
                repository_written = True
                fsync_dir(out)
            os.replace(dest / DATA_PARTIAL, dest / DATA)
            write_atomic(dest / MANIFEST, _json(_manifest(source, devices, written)), durable=True)
            fsync_dir(dest)
        except BaseException as exc:
            # everything under dest is this call's: it was created above, exclusively
            shutil.rmtree(dest, ignore_errors=True)
            if repository_written:  # the devices of an export that is not there
                with contextlib.suppress(OSError):
                    if previous is None:
                        repository_path.unlink()
                    else:
                        write_atomic(repository_path, previous, durable=True)
            if isinstance(exc, OSError):
                raise ExportError(
                    f"cannot write the export to {dest}: {exc.strerror or exc}; free space or "
                    "fix the folder's permissions, then export again"
                ) from None
            raise
    return ExportSummary(
        sets_written=len(written),
        sets_skipped=source.total - len(written),
        devices=devices,
        folder=dest,
        root=out,
    )


def _check_destination(recording: Path, out: Path, dest: Path) -> None:
    """Refuse an output that would overwrite anything, or write into the recording."""
    rec = recording.resolve()
    out_r = out.resolve()
    if out_r == rec or rec in out_r.parents:
        raise ExportError(
            f"{out}: is inside the recording {recording}; export into a folder outside it"
        )
    if out.exists() and not out.is_dir():
        raise ExportError(f"{out}: is a file, not a folder; name a folder for the export")
    if dest.resolve() == rec:
        raise ExportError(
            f"{out}: holds the recording {recording.name} itself, so its export cannot go there "
            "under the same name; export into another folder"
        )
    if dest.exists() or dest.is_symlink():
        source = _manifest_source(dest)
        if source is None:
            raise ExportError(
                f"{dest}: already exists (an unfinished export, or another folder of that name) "
                "and an export never overwrites; delete or move it, or export into another folder"
            )
        if source == str(rec):
            raise ExportError(
                f"{dest}: already holds the export of {recording} and an export never "
                "overwrites; delete it to export again, or export into another folder"
            )
        raise ExportError(
            f"{dest}: already holds the export of another recording of that name ({source}); "
            "export into another folder"
        )
    if out.exists() and not os.access(out, os.W_OK | os.X_OK):
        raise ExportError(
            f"{out}: not writable; choose a folder you can write to, or fix its permissions"
        )


def _manifest_source(dest: Path) -> str | None:
    with contextlib.suppress(OSError, ValueError, TypeError, AttributeError):
        doc = json.loads((dest / MANIFEST).read_text(encoding="utf-8"))
        if doc.get("format") == MANIFEST_FORMAT:
            return str(doc.get("source"))
    return None


@contextlib.contextmanager
def _exclusive(out: Path) -> Iterator[None]:
    """Hold OUT for this export: two exports into one folder would lose each other's devices."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd = os.open(out, os.O_RDONLY)
    except OSError as exc:
        raise ExportError(
            f"cannot write to {out}: {exc.strerror or exc}; choose a folder you can write to"
        ) from None
    try:
        if not lock_exclusive(fd):
            raise ExportError(
                f"{out}: another export is writing into it; wait for it to finish, or export "
                "into another folder"
            )
        yield
    finally:
        os.close(fd)  # releases the lock


def _check_one_calibration(
    source: RecordingSets,
    shapes: dict[str, tuple[int, ...]],
    intrinsics: dict[str, Intrinsics],
) -> None:
    """The layout holds one pose per recording and device: refuse runs calibrated otherwise."""
    first = source.entries[0][1].segment
    for segment, models in source.models.items():
        for camera, model in models.items():
            h, w = shapes[camera]
            same_pose = np.allclose(
                model.T_rig_camera, source.models[first][camera].T_rig_camera, rtol=0, atol=1e-9
            )
            if not same_pose or not _same(model.intrinsics_at(w, h), intrinsics[camera]):
                raise ExportError(
                    f"{source.folder}: camera {camera!r} is calibrated differently in segment "
                    f"{segment} than in segment {first}, and the paper's layout holds one "
                    "calibration per recording; export runs with different calibrations from "
                    "separate recordings"
                )


def _same(a: Intrinsics, b: Intrinsics) -> bool:
    return (a.width, a.height) == (b.width, b.height) and np.allclose(
        [a.fx, a.fy, a.cx, a.cy], [b.fx, b.fy, b.cx, b.cy], rtol=0, atol=1e-6
    )


def _serials(session: dict[str, Any]) -> dict[str, str]:
    cameras = session.get("cameras")
    if not isinstance(cameras, dict):
        return {}
    return {
        name: info["serial"]
        for name, info in cameras.items()
        if isinstance(info, dict) and isinstance(info.get("serial"), str) and info["serial"]
    }


def _merged_repository(
    path: Path,
    matrices: dict[str, list[float]],
    serials: dict[str, str],
    devices: dict[str, str],
) -> list[Any] | None:
    """OUT's device repository with this recording's devices added (the others kept as they are).

    None when it lists every device already, with the same intrinsics: nothing to write.
    """
    doc: list[Any] = []
    if path.exists():
        try:
            existing = read_repository(path)
        except RepositoryError as exc:
            raise ExportError(f"{exc}; restore it, or export again into a new folder") from None
        doc = json.loads(path.read_text(encoding="utf-8"))
        for device, matrix in matrices.items():
            if device in existing and not np.allclose(existing[device], matrix, rtol=0, atol=1e-6):
                raise ExportError(
                    f"{path}: already lists device {device!r} with other intrinsics (another "
                    "recording's camera of that name), and the loader keeps one per device "
                    "name; export into another folder"
                )
        matrices = {d: m for d, m in matrices.items() if d not in existing}
        if not matrices:
            return None
    camera_of = {d: c for c, d in devices.items()}
    for device, matrix in matrices.items():
        entry: dict[str, Any] = {"Device": device}
        serial = serials.get(camera_of[device])
        if serial is not None:
            entry["Serial"] = serial
        entry["Depth Intrinsics"] = [{REPOSITORY_KEY: matrix}]
        doc.append(entry)
    return doc


def _write_calibration(folder: Path, poses: dict[str, npt.NDArray[np.float64]]) -> None:
    folder.mkdir()
    for device, T in poses.items():
        rows = [*T[:3, :3], T[:3, 3]]
        text = "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in rows)
        write_atomic(folder / f"{device}{EXTRINSICS_SUFFIX}", text.encode(), durable=False)


def _write_sets(
    source: RecordingSets,
    data: Path,
    devices: dict[str, str],
    shapes: dict[str, tuple[int, ...]],
    progress: Callable[[int, int], None] | None,
    workers: int | None,
) -> list[tuple[str, int]]:
    """Write every complete set's images; (id, entry index) of each, in index order."""
    data.mkdir()
    total = len(source.entries)

    def write(k: int) -> tuple[str, int]:
        position, s = source.entries[k]
        set_id = f"{position:08d}"
        coloured = any(
            cam.get("color") is not None or cam.get("ir_format") == "rgb8"
            for cam in s.cameras.values()
        )
        ws, colors = source.load_with_color(k) if coloured else (source.load(k), {})
        for view in ws.views:
            if view.depth.shape != shapes[view.camera]:
                h, w = shapes[view.camera]
                raise ExportError(
                    f"{source.folder}: set {s.set_id} of segment {s.segment}, camera "
                    f"{view.camera!r}, is {view.depth.shape[1]}x{view.depth.shape[0]} where the "
                    f"first set is {w}x{h}, and the paper's layout holds one resolution per "
                    "device; export runs of different resolutions from separate recordings"
                )
            # the real colour, registered to depth, where it was recorded; else the grey IR
            # three times (the loader unpacks h, w, c)
            rgb = colors.get(view.camera)
            color = (
                cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
                if rgb is not None
                else cv2.merge([view.ir] * 3)
            )
            images: list[tuple[str, npt.NDArray[Any]]] = [("depth", view.depth), ("color", color)]
            if s.cameras[view.camera].get("truth") is not None:
                images.append(("truth", view.truth))
            for kind, img in images:
                ok, buf = cv2.imencode(".png", img, PNG_PARAMS)
                if not ok:
                    raise ExportError(f"{source.folder}: set {s.set_id}: PNG encoding failed")
                path = data / f"{set_id}_{devices[view.camera]}_{kind}_.png"
                write_atomic(path, buf.tobytes(), durable=False)
        return set_id, k

    n = max(1, workers or min(DEFAULT_WORKERS, os.cpu_count() or 1))
    done: list[tuple[str, int]] = []
    pending: deque[Future[tuple[str, int]]] = deque()

    def finish_one() -> None:
        done.append(pending.popleft().result())
        if progress is not None:
            progress(len(done), total)

    with ThreadPoolExecutor(max_workers=n, thread_name_prefix="export-ddd") as pool:
        try:
            for k in range(total):
                pending.append(pool.submit(write, k))
                if len(pending) >= 2 * n:  # a bounded window: memory stays a few sets
                    finish_one()
            while pending:
                finish_one()
        except BaseException:
            for f in pending:
                f.cancel()
            raise
    fsync_dir(data)
    return done


def _manifest(
    source: RecordingSets, devices: dict[str, str], written: list[tuple[str, int]]
) -> dict[str, Any]:
    sets = []
    for set_id, k in written:
        _, s = source.entries[k]
        sets.append({"id": set_id, "segment": s.segment, "set": s.set_id, "t_sync_ns": s.t_sync_ns})
    return {
        "format": MANIFEST_FORMAT,
        "source": str(source.folder.resolve()),
        "recording_created": source.reader.session.get("created"),
        "exported": now_iso(),
        "cameras": {d: c for c, d in devices.items()},
        "sets_written": len(written),
        "sets_skipped": source.total - len(written),
        "sets": sets,
    }


def _json(doc: Any) -> bytes:
    return (json.dumps(doc, indent=4) + "\n").encode()
