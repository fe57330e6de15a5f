"""The on-disk format of synchronised recordings (docs/recording-format.md).

A recording folder holds `session.json`, an optional `calibration.yaml`, the index `sets.jsonl`
and one `seg-NNNN/` folder of images per recording run: in version 2 each image is a
zstd-compressed NPY file (`.npy.zst`), in version 1 a PNG. The writer only ever creates files
under temporary names and renames them into place, and it appends a set's index line only after
every image of the set exists, so a killed writer leaves a recording whose every indexed set loads.
`read_image` is the one reader of a recording's images, of either version.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from types import TracebackType
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
from numpy.lib import format as npy

if sys.version_info >= (3, 14):
    from compression import zstd
else:
    from backports import zstd

from capture_service.errors import UserError
from capture_service.fileio import TMP_SUFFIX, fsync_dir, write_atomic
from capture_service.frames import FrameSet
from capture_service.stats import percentile

__all__ = [
    "CALIBRATION",
    "CODECS",
    "FORMAT",
    "FORMAT_V1",
    "FORMAT_V2",
    "INDEX",
    "PNG_PARAMS",
    "SEGMENT",
    "SESSION",
    "ZSTD_LEVEL",
    "ImageSet",
    "RecordedSet",
    "RecordingError",
    "RecordingReader",
    "RecordingWriter",
    "decode_npy_zst",
    "encode_image",
    "lock_exclusive",
    "now_iso",
    "read_image",
]

FORMAT_V1 = "capture-service/recording/1"  # PNG images
FORMAT_V2 = "capture-service/recording/2"  # zstd-compressed NPY images
# recorder.codec -> the format a new recording of it is; a writer writes FORMAT by default
CODECS = {"zstd": FORMAT_V2, "png": FORMAT_V1}
FORMAT = FORMAT_V2
_SUFFIX = {FORMAT_V1: ".png", FORMAT_V2: ".npy.zst"}

SESSION = "session.json"
CALIBRATION = "calibration.yaml"
INDEX = "sets.jsonl"
SEGMENT = "segment.json"

_SEGMENT_DIR = re.compile(r"seg-(\d+)")
# the config's KEY_CHUNK: camera names become parts of file names
_CAMERA_NAME = re.compile(r"[A-Za-z0-9_\-]+")
# Level 1 with the RLE strategy and the SUB filter: what OpenCV writes given no parameters, pinned,
# because naming a level alone switches to zlib's default strategy. On a real D415 depth frame
# 1.8x faster than level 1 alone at the same size (2.9x on noisy IR). IMWRITE_PNG_FILTER is newer than
# the oldest OpenCV we accept (4.9).
PNG_PARAMS = [
    cv2.IMWRITE_PNG_COMPRESSION,
    1,
    cv2.IMWRITE_PNG_STRATEGY,
    cv2.IMWRITE_PNG_STRATEGY_RLE,
]
if hasattr(cv2, "IMWRITE_PNG_FILTER"):
    PNG_PARAMS += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]
# Version 2: zstd level 1 on the raw little-endian pixels. On the mock rig's 640x360 frames, one
# thread, a set of 4 depth + 4 IR images encodes in 9 ms where the PNG above takes 31 (a third
# to a fifth of the CPU across runs), depth at 0.23 of the raw size against PNG's 0.28, IR at
# 0.77 against 0.64: sets of the same size (benchmarks/results/recording_codecs.md). Levels
# 2-3 are barely smaller and much slower.
ZSTD_LEVEL = 1
# a frame that would decompress to more is damage, not an image (64 MiB: 4096x8192 z16)
_MAX_IMAGE_BYTES = 64 << 20
# the writer sets these session keys itself
_RESERVED = ("format", "created")

ImageSet = dict[
    str, tuple[npt.NDArray[np.uint16], npt.NDArray[np.uint8], npt.NDArray[np.uint16] | None]
]


class RecordingError(UserError):
    """A recording folder or file that cannot be read or written as a recording."""


def now_iso() -> str:
    # local time with its UTC offset: what an operator reads, still unambiguous
    return datetime.now().astimezone().isoformat(timespec="milliseconds")


def _read_at(fd: int, pos: int, n: int) -> bytes:
    os.lseek(fd, pos, os.SEEK_SET)
    chunks = []
    while n > 0:
        chunk = os.read(fd, n)
        if not chunk:
            break
        chunks.append(chunk)
        n -= len(chunk)
    return b"".join(chunks)


def _is_json(line: bytes) -> bool:
    try:
        json.loads(line)
    except ValueError:  # JSONDecodeError and UnicodeDecodeError both are
        return False
    return True


def _intact_length(fd: int) -> int:
    """Length of the index without a torn last line (what a crash mid-append leaves)."""
    size = os.fstat(fd).st_size
    pos, data = size, b""
    while pos > 0:
        step = min(1 << 16, pos)
        pos -= step
        data = _read_at(fd, pos, step) + data
        last_nl = data.rfind(b"\n")
        if last_nl < 0:
            continue
        prev_nl = data.rfind(b"\n", 0, last_nl)
        if prev_nl < 0 and pos > 0:
            continue  # the last complete line starts further back
        if _is_json(data[prev_nl + 1 : last_nl]):
            return pos + last_nl + 1
        return pos + prev_nl + 1
    return 0


def _segment_numbers(folder: Path) -> list[int]:
    numbers = []
    for entry in folder.iterdir():
        m = _SEGMENT_DIR.fullmatch(entry.name)
        if m and entry.is_dir():
            numbers.append(int(m.group(1)))
    return sorted(numbers)


def encode_image(img: npt.NDArray[Any], fmt: str = FORMAT) -> bytes:
    """One image's file content in recording format `fmt`: a PNG (version 1), or a zstd frame
    of an NPY file holding the (H, W) (or (H, W, 3) RGB) little-endian array (version 2)."""
    if fmt == FORMAT_V1:
        if img.ndim == 3:  # rgb8: PNG files hold their channels in OpenCV's order
            img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
        ok, buf = cv2.imencode(".png", img, PNG_PARAMS)
        if not ok:
            raise ValueError(f"a {img.dtype} {img.shape} image cannot be PNG-encoded")
        return buf.tobytes()
    little = np.ascontiguousarray(img, dtype=img.dtype.newbyteorder("<"))
    header = io.BytesIO()
    npy.write_array_header_1_0(header, npy.header_data_from_array_1_0(little))
    # zstd releases the GIL while it compresses: the images of a set are encoded side by side
    return zstd.compress(header.getvalue() + little.tobytes(), ZSTD_LEVEL)


def decode_npy_zst(data: bytes) -> npt.NDArray[Any]:
    """The array of a version 2 image file; ValueError saying what is wrong with it."""
    d = zstd.ZstdDecompressor()
    try:
        raw = d.decompress(data, max_length=_MAX_IMAGE_BYTES)
    except zstd.ZstdError as exc:
        raise ValueError(f"not zstd data ({exc})") from None
    if not d.eof:
        if not d.needs_input:
            raise ValueError(f"it decompresses to more than {_MAX_IMAGE_BYTES >> 20} MiB")
        raise ValueError(f"truncated: {len(data)} bytes end inside the zstd frame")
    if d.unused_data:
        raise ValueError(f"{len(d.unused_data)} bytes follow the zstd frame")
    f = io.BytesIO(raw)
    try:
        version = npy.read_magic(f)
    except ValueError as exc:
        raise ValueError(f"no NPY file in the zstd frame ({exc})") from None
    if version != (1, 0):
        raise ValueError(f"NPY version {version[0]}.{version[1]} in the zstd frame, not 1.0")
    try:
        shape, fortran_order, dtype = npy.read_array_header_1_0(f)
    except ValueError as exc:
        raise ValueError(f"a damaged NPY header in the zstd frame ({exc})") from None
    if fortran_order or not (len(shape) == 2 or (len(shape) == 3 and shape[2] == 3)):
        raise ValueError(f"a {'Fortran-ordered ' if fortran_order else ''}{shape} array, not (H, W) or (H, W, 3)")  # fmt: skip
    want = int(np.prod(shape)) * dtype.itemsize
    if len(raw) - f.tell() != want:
        raise ValueError(f"{len(raw) - f.tell()} bytes of pixels where {shape} {dtype} needs {want}")  # fmt: skip
    if dtype.hasobject or dtype.kind not in "ui":
        raise ValueError(f"pixels of type {dtype}")
    # a copy: the caller owns a writable array, as with cv2.imread
    return np.frombuffer(raw, dtype, offset=f.tell()).reshape(shape).astype(dtype.newbyteorder("="))


def read_image(
    path: Path, dtype: type[np.generic], what: str = "", channels: int = 1
) -> npt.NDArray[Any]:
    """The (H, W) image (`channels` 3: (H, W, 3) RGB) of a recording file of either version
    (by its name: `.png` version 1, `.npy.zst` version 2), checked to be of `dtype`. Anything
    else raises RecordingError in one line naming the file, what is wrong, and `what` (e.g.
    "set 12")."""
    where = f" ({what})" if what else ""
    img: npt.NDArray[Any]
    if path.name.endswith(_SUFFIX[FORMAT_V2]):
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise RecordingError(
                f"{path}: missing or not a readable image{where}: {exc.strerror or exc}; restore "
                "the file, or skip the set"
            ) from None
        try:
            img = decode_npy_zst(data)
        except ValueError as exc:
            raise RecordingError(
                f"{path}: not a readable image{where}: {exc}; restore the file, or skip the set"
            ) from None
    else:
        png = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if png is None:
            raise RecordingError(
                f"{path}: missing or not a readable image{where}; restore the file, or skip the set"
            )
        img = cv2.cvtColor(png, cv2.COLOR_BGR2RGB) if png.ndim == 3 and png.shape[2] == 3 else png
    want = "(H, W)" if channels == 1 else f"(H, W, {channels})"
    shape_ok = img.ndim == 2 if channels == 1 else img.ndim == 3 and img.shape[2] == channels
    if img.dtype != dtype or not shape_ok:
        raise RecordingError(
            f"{path}: a {img.dtype} {img.shape} image where {want} {np.dtype(dtype)} is "
            "expected; restore the file, or skip the set"
        )
    return img


def _read_session(folder: Path) -> dict[str, Any]:
    path = folder / SESSION
    try:
        session = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RecordingError(
            f"{folder} is not a recording: it has no {SESSION}; name a folder the recorder wrote"
        ) from None
    except (OSError, ValueError) as e:
        raise RecordingError(
            f"{path}: cannot be read as JSON ({e}); restore it from a backup of the recording"
        ) from None
    if not isinstance(session, dict):
        raise RecordingError(f"{path}: must be a JSON object; restore it from a backup")
    if session.get("format") not in _SUFFIX:
        known = " or ".join(repr(f) for f in _SUFFIX)
        raise RecordingError(
            f"{path}: format {session.get('format')!r} is not {known}; read it with the "
            "capture-service version that wrote it"
        )
    return session


def lock_exclusive(fd: int) -> bool:
    """Take an exclusive lock on `fd` without waiting (released when it is closed); False
    when another process holds it. Not on POSIX there is no lock: one writer per folder is
    then the operator's job."""
    try:
        import fcntl
    except ImportError:
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


class RecordingWriter:
    """Appends synchronised sets to a recording folder; a folder holding a recording is resumed."""

    def __init__(
        self,
        folder: Path,
        session: dict[str, Any],
        calibration_yaml: str | None = None,
        fsync_every_s: float = 1.0,
        allow_partial: bool = False,
        encoders: int = 2,
        encoder_setup: Callable[[], object] | None = None,
        codec: str = "zstd",
        record_truth: bool = True,
    ) -> None:
        """`codec`: "zstd" writes format version 2, "png" version 1, into a new folder; a
        folder that holds a recording goes on in its own version (see `format`).
        `record_truth`: also write the frames' clean depth, where they carry one."""
        if codec not in CODECS:
            raise ValueError(f"codec {codec!r} is not one of {', '.join(CODECS)}")
        self.folder = Path(folder)
        self.allow_partial = allow_partial
        self.record_truth = record_truth
        self.format = CODECS[codec]
        self.fsync_every_s = fsync_every_s
        session = {k: v for k, v in session.items() if k not in _RESERVED}
        # fail on an unserialisable session before anything is created
        json.dumps(session)
        self._fd: int | None = None
        self._sets_written = 0
        self._last_set_id = -1

        self.folder.mkdir(parents=True, exist_ok=True)
        if (self.folder / SESSION).exists():
            # resume only a recording of a format this reads, and in its own version: one
            # folder never mixes image formats
            self.format = _read_session(self.folder)["format"]
        else:
            self._create(session, calibration_yaml)
        # encoder_setup runs in each encoding thread first (the recorder lowers their priority)
        self._pool = ThreadPoolExecutor(
            max_workers=max(1, encoders), thread_name_prefix="encode", initializer=encoder_setup
        )

        fd = os.open(
            self.folder / INDEX,
            os.O_RDWR | os.O_APPEND | os.O_CREAT | getattr(os, "O_BINARY", 0),
            0o644,
        )
        try:
            self._lock(fd)
            # a crash mid-append leaves a torn last line: the next line appended would turn it
            # into a malformed line in the middle, which readers refuse
            intact = _intact_length(fd)
            if intact < os.fstat(fd).st_size:
                os.ftruncate(fd, intact)
            self._index_size = intact
            self._segment, self._segment_dir = self._new_segment(session, calibration_yaml)
            os.fsync(fd)
        except BaseException:
            os.close(fd)
            self._pool.shutdown(wait=False)
            raise
        self._fd = fd
        self._last_sync = time.monotonic()

    def _create(self, session: dict[str, Any], calibration_yaml: str | None) -> None:
        leftovers = [p.name for p in self.folder.iterdir() if not p.name.endswith(TMP_SUFFIX)]
        if leftovers:
            raise RecordingError(
                f"{self.folder} is not empty and holds no recording ({SESSION} is missing); "
                "record into a new or empty folder"
            )
        doc = {"format": self.format, **session, "created": now_iso()}
        write_atomic(self.folder / SESSION, _json_bytes(doc, indent=2), durable=True)
        if calibration_yaml is not None:
            write_atomic(self.folder / CALIBRATION, calibration_yaml.encode(), durable=True)
        fsync_dir(self.folder)

    def _lock(self, fd: int) -> None:
        if not lock_exclusive(fd):
            raise RecordingError(
                f"{self.folder}: another writer is recording into it; stop it or record into "
                "another folder"
            )

    def _new_segment(
        self, session: dict[str, Any], calibration_yaml: str | None
    ) -> tuple[int, Path]:
        numbers = _segment_numbers(self.folder)
        n = (numbers[-1] if numbers else 0) + 1
        seg_dir = self.folder / f"seg-{n:04d}"
        seg_dir.mkdir()  # never into an existing folder (the index lock keeps writers apart)
        doc = {"segment": n, "started": now_iso(), "session": session}
        write_atomic(seg_dir / SEGMENT, _json_bytes(doc, indent=2), durable=True)
        top = self.folder / CALIBRATION
        if calibration_yaml is not None and (
            not top.exists() or top.read_text(encoding="utf-8") != calibration_yaml
        ):
            # a resumed run with another calibration: the first stays, this one is documented
            write_atomic(seg_dir / CALIBRATION, calibration_yaml.encode(), durable=True)
        fsync_dir(seg_dir)
        fsync_dir(self.folder)
        return n, seg_dir

    @property
    def segment(self) -> int:
        return self._segment

    @property
    def codec(self) -> str:
        """What the images are written with: "zstd" (version 2) or "png" (version 1)."""
        return next(c for c, f in CODECS.items() if f == self.format)

    @property
    def sets_written(self) -> int:
        return self._sets_written

    def write_set(self, fs: FrameSet) -> int:
        """Write one set's images, then its index line; the bytes written (0: partial, skipped)."""
        if self._fd is None:
            raise ValueError(f"recording {self.folder} is closed")
        if fs.missing and not self.allow_partial:
            return 0
        if fs.set_id <= self._last_set_id:
            # its file names would replace the images of an indexed set
            raise ValueError(
                f"set {fs.set_id} after set {self._last_set_id}: set ids must increase "
                "within a segment; open a new RecordingWriter after restarting the sync"
            )
        seg = self._segment_dir.name
        written: list[Path] = []
        cameras: dict[str, Any] = {}
        n_bytes = 0
        try:
            jobs: list[tuple[str, str, npt.NDArray[Any]]] = []
            for name, frame in fs.frames.items():
                if not _CAMERA_NAME.fullmatch(name):
                    raise ValueError(f"camera name {name!r} must match {_CAMERA_NAME.pattern}")
                jobs += [(name, "depth", frame.depth), (name, "ir", frame.ir)]
                if frame.truth is not None and self.record_truth:
                    jobs.append((name, "truth", frame.truth))
                if frame.color is not None:
                    jobs.append((name, "color", frame.color.image))
            for name, kind, img in jobs:
                _check_image(name, kind, img)
            # encoding is most of the cost, and both zstd and OpenCV's PNG release the GIL
            # while they run: the images of one set are encoded side by side
            fmt, suffix = self.format, _SUFFIX[self.format]
            encoded = dict(zip(
                [(name, kind) for name, kind, _ in jobs],
                self._pool.map(lambda job: encode_image(job[2], fmt), jobs),
                strict=True,
            ))  # fmt: skip
            for name, frame in fs.frames.items():
                stem = f"{fs.set_id:08d}_{name}"
                rel: dict[str, str | None] = {"truth": None, "color": None}
                for kind in ("depth", "ir", "truth", "color"):
                    if (name, kind) not in encoded:
                        continue
                    data = encoded[(name, kind)]
                    path = self._segment_dir / f"{stem}_{kind}{suffix}"
                    write_atomic(path, data, durable=False)
                    written.append(path)
                    n_bytes += len(data)
                    rel[kind] = f"{seg}/{path.name}"
                # int()/float(): sources may hand numpy scalars, which json refuses
                cameras[name] = {
                    "frame": int(frame.frame_number),
                    "t_device_ns": int(frame.t_device_ns),
                    "t_global_ns": int(frame.t_global_ns),
                    "t_host_ns": int(frame.t_host_ns),
                    "depth_scale": float(frame.depth_scale),
                    "depth": rel["depth"],
                    "ir": rel["ir"],
                    "truth": rel["truth"],
                }
                if frame.ir.ndim == 3:
                    cameras[name]["ir_format"] = "rgb8"
                color = frame.color
                if color is not None:
                    cameras[name]["color"] = rel["color"]
                    cameras[name]["color_meta"] = {
                        "frame": int(color.frame_number),
                        "t_device_ns": int(color.t_device_ns),
                        "t_global_ns": int(color.t_global_ns),
                        "offset_ns": int(color.offset_ns),
                        "aligned": bool(color.aligned),
                    }
            entry = {
                "segment": self._segment,
                "set": int(fs.set_id),
                "t_sync_ns": int(fs.t_sync_ns),
                "skew_ns": int(fs.skew_ns),
                "partial": bool(fs.missing),
                "missing": list(fs.missing),
                "cameras": cameras,
            }
            n_bytes += self._append(_json_bytes(entry) + b"\n")
        except BaseException:
            # images no line refers to: nobody would ever read or delete them
            for path in written:
                with contextlib.suppress(OSError):
                    path.unlink()
            raise
        self._last_set_id = fs.set_id
        self._sets_written += 1
        if time.monotonic() - self._last_sync >= self.fsync_every_s:
            self._sync()
        return n_bytes

    def _append(self, line: bytes) -> int:
        assert self._fd is not None
        view = memoryview(line)
        try:
            while view:
                view = view[os.write(self._fd, view) :]
        except BaseException:
            # a short write (disk full) would leave a torn line for the next one to follow
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, self._index_size)
            raise
        self._index_size += len(line)
        return len(line)

    def _sync(self) -> None:
        assert self._fd is not None
        fsync_dir(self._segment_dir)
        os.fsync(self._fd)
        self._last_sync = time.monotonic()

    def flush(self) -> None:
        """Make every set written so far durable in the index."""
        if self._fd is not None:
            self._sync()

    def close(self) -> None:
        if self._fd is None:
            return
        fd = self._fd
        try:
            self._sync()
        finally:
            self._fd = None
            os.close(fd)  # releases the lock
            self._pool.shutdown(wait=True)

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _json_bytes(doc: Any, indent: int | None = None) -> bytes:
    if indent is None:
        return json.dumps(doc, separators=(",", ":")).encode()
    return (json.dumps(doc, indent=indent) + "\n").encode()


def _check_image(camera: str, kind: str, img: npt.NDArray[Any]) -> None:
    dtype = np.uint8 if kind in ("ir", "color") else np.uint16
    rgb = img.ndim == 3 and img.shape[2] == 3
    shape_ok = rgb if kind == "color" else img.ndim == 2 or (kind == "ir" and rgb)
    if img.dtype != dtype or not shape_ok:
        want = {"color": "(H, W, 3)", "ir": "(H, W) or (H, W, 3)"}.get(kind, "(H, W)")
        raise ValueError(
            f"camera {camera}: the {kind} image must be {want} {np.dtype(dtype)}, "
            f"got {img.dtype} {img.shape}"
        )


@dataclass
class RecordedSet:
    """One set of the index; `load()` reads its images."""

    segment: int
    set_id: int
    t_sync_ns: int
    skew_ns: int
    partial: bool
    missing: list[str]
    cameras: dict[str, dict[str, Any]]  # the index line's "cameras"
    folder: Path  # the recording's folder, which the image paths are relative to

    def load(self) -> ImageSet:
        """Per camera (depth uint16, ir uint8, truth uint16 or None); ir is (H, W), or (H, W, 3)
        RGB where the left imager recorded in its colour mode (`ir_format` rgb8)."""
        out: ImageSet = {}
        for name, cam in self.cameras.items():
            depth = self._image(cam.get("depth"), np.uint16)
            ir_channels = 3 if cam.get("ir_format") == "rgb8" else 1
            ir = self._image(cam.get("ir"), np.uint8, ir_channels)
            truth = None if cam.get("truth") is None else self._image(cam["truth"], np.uint16)
            out[name] = (depth, ir, truth)
        return out

    def load_color(self) -> dict[str, npt.NDArray[np.uint8]]:
        """The RGB camera's image `(H, W, 3)` of each camera that recorded one in this set."""
        return {
            name: self._image(cam["color"], np.uint8, 3)
            for name, cam in self.cameras.items()
            if cam.get("color") is not None
        }

    def color_meta(self, camera: str) -> dict[str, int] | None:
        """The RGB frame's counter, times and offset from its depth frame, and whether it is
        registered to depth (`aligned`, 0 or 1), as recorded."""
        meta = self.cameras.get(camera, {}).get("color_meta")
        keys = ("frame", "t_device_ns", "t_global_ns", "offset_ns")
        if not isinstance(meta, dict) or not all(_is_count(meta.get(k)) for k in keys[:3]) or not isinstance(meta.get("offset_ns"), int):  # fmt: skip
            return None
        return {**{k: int(meta[k]) for k in keys}, "aligned": int(bool(meta.get("aligned")))}

    def _image(self, rel: Any, dtype: type[np.generic], channels: int = 1) -> npt.NDArray[Any]:
        if not isinstance(rel, str) or not rel:
            raise RecordingError(
                f"{self.folder / INDEX}: set {self.set_id} names no image path ({rel!r}); "
                "the index is damaged, restore it from a backup"
            )
        return read_image(self.folder / rel, dtype, f"set {self.set_id}", channels)


def _is_count(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool) and x >= 0


class RecordingReader:
    """Reads a recording folder: its session, calibration and sets."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self.session = _read_session(self.folder)
        self.format: str = self.session["format"]
        cal = self.folder / CALIBRATION
        self.calibration_yaml: str | None = (
            cal.read_text(encoding="utf-8") if cal.exists() else None
        )

    def sets(self) -> Iterator[RecordedSet]:
        """The indexed sets in file order; a torn last line (a crash mid-append) is left out."""
        path = self.folder / INDEX
        if not path.exists():
            return
        with open(path, "rb") as f:
            number, line = 0, f.readline()
            while line:
                number += 1
                following = f.readline()
                last = not following
                if last and not line.endswith(b"\n"):
                    return
                try:
                    doc = json.loads(line)
                except ValueError:
                    if last:
                        return
                    raise RecordingError(
                        f"{path}:{number}: line {number} is not valid JSON; the index is damaged, "
                        "restore it from a backup or delete the line"
                    ) from None
                yield self._parse(doc, path, number)
                line = following

    def _parse(self, doc: Any, path: Path, number: int) -> RecordedSet:
        def bad(what: str) -> RecordingError:
            return RecordingError(
                f"{path}:{number}: line {number} {what}; the index is damaged, restore it from a "
                "backup or delete the line"
            )

        if not isinstance(doc, dict):
            raise bad("is not a JSON object")
        for key, kind in (
            ("segment", int),
            ("set", int),
            ("t_sync_ns", int),
            ("skew_ns", int),
            ("partial", bool),
            ("missing", list),
            ("cameras", dict),
        ):
            value = doc.get(key)
            # bool is an int in Python; a counter that is true/false is damage
            if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
                raise bad(f"has no {kind.__name__} {key!r}")
        for name, cam in doc["cameras"].items():
            if not isinstance(cam, dict):
                raise bad(f"camera {name!r} is not a JSON object")
        return RecordedSet(
            segment=doc["segment"],
            set_id=doc["set"],
            t_sync_ns=doc["t_sync_ns"],
            skew_ns=doc["skew_ns"],
            partial=doc["partial"],
            missing=doc["missing"],
            cameras=doc["cameras"],
            folder=self.folder,
        )

    @property
    def codec(self) -> str:
        """What the images are: "zstd" (format version 2) or "png" (version 1)."""
        return next(c for c, f in CODECS.items() if f == self.format)

    def info(self) -> dict[str, Any]:
        """Summary: format, version and codec, sets, segments, cameras, duration, partial
        sets, size on disk, skew."""
        count = partial = 0
        first = last = None
        cameras: set[str] = set()
        color: set[str] = set()
        ir_rgb: set[str] = set()
        skews: list[int] = []
        for s in self.sets():
            count += 1
            partial += s.partial
            first = s.t_sync_ns if first is None else first
            last = s.t_sync_ns
            cameras.update(s.cameras)
            color.update(c for c, cam in s.cameras.items() if cam.get("color") is not None)
            ir_rgb.update(c for c, cam in s.cameras.items() if cam.get("ir_format") == "rgb8")
            skews.append(s.skew_ns)
        size = 0
        for root, _dirs, files in os.walk(self.folder):
            for name in files:
                with contextlib.suppress(OSError):  # a temporary file renamed meanwhile
                    size += os.stat(os.path.join(root, name)).st_size
        return {
            "format": self.format,
            "version": int(self.format.rsplit("/", 1)[1]),
            "codec": self.codec,
            "sets": count,
            "segments": len(_segment_numbers(self.folder)),
            "cameras": sorted(cameras),
            "color": sorted(color),  # cameras whose RGB camera was recorded
            "ir_rgb": sorted(ir_rgb),  # cameras whose left imager recorded in colour
            "duration_s": (last - first) / 1e9 if first is not None and last is not None else 0.0,
            "partial": partial,
            "size_bytes": size,
            "skew_ns_p50": round(percentile(skews, 50) or 0),
            "skew_ns_max": max(skews) if skews else 0,
        }
