"""Multi-view sets for training, read from a recording or from an export in the paper's layout.

Training code wants one thing from real data: every camera's depth (millimetres), IR, clean depth
where there is one, intrinsics and camera-to-rig pose of one synchronised instant, the same
`WorldSet` the procedural worlds give. Lab data comes in two forms: a recording folder
(docs/recording-format.md) and the layout of Sterzentsenko et al.'s loader (VCL3D/
DeepDepthDenoising), which `export_ddd` writes and in which the paper's own data sets come.
`MultiViewDataset` reads either, so the same training code runs on both, and a recording read
directly or through its export gives the same sets.

Constructing a dataset reads only the indexes (a recording's `sets.jsonl`, an export's file
names, calibrations); pixels are read by `__getitem__`, so a data set of thousands of sets opens
at once and can be sampled by index. Nothing here needs torch.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import numpy.typing as npt
import yaml

from capture_service.color import DepthToColor
from capture_service.errors import UserError
from capture_service.frames import Intrinsics
from capture_service.multiview import View, WorldSet
from capture_service.recording.device_repository import FILENAME as REPOSITORY
from capture_service.recording.device_repository import (
    RepositoryError,
    read_repository,
    repository_intrinsics,
)
from capture_service.recording.format import (
    CALIBRATION,
    SEGMENT,
    SESSION,
    RecordedSet,
    RecordingError,
    RecordingReader,
)

__all__ = [
    "CALIBRATION_DIR",
    "DATA",
    "DATA_PARTIAL",
    "EXTRINSICS_SUFFIX",
    "FAMILY",
    "MANIFEST",
    "MANIFEST_FORMAT",
    "NOISE",
    "CameraModel",
    "DDDSets",
    "DatasetError",
    "Layout",
    "MultiViewDataset",
    "RecordingSets",
    "depth_to_mm",
    "detect_layout",
    "device_names",
    "grey",
    "read_extrinsics",
    "recording_models",
]

F64 = npt.NDArray[np.float64]
U16 = npt.NDArray[np.uint16]
U8 = npt.NDArray[np.uint8]

Layout = Literal["recording", "ddd"]

# the paper's layout (the contract's "Export to the paper's training layout"): REPOSITORY, and
DATA = "Data"
# where export_ddd writes the images until every set is there (the loader skips such a folder)
DATA_PARTIAL = DATA + ".partial"
CALIBRATION_DIR = "Calibration"
EXTRINSICS_SUFFIX = ".extrinsics"
# written by export_ddd beside Data/ and Calibration/ (the loader reads neither this nor any other
# file there): the source, and the camera behind each device name, which cannot hold `_`
MANIFEST = "export.json"
MANIFEST_FORMAT = "capture-service/export-ddd/1"

FAMILY = "recording"
NOISE = "recorded"


class DatasetError(UserError):
    """A folder that holds neither a recording nor an export in the paper's layout, or a damaged one."""


def depth_to_mm(z16: U16, depth_scale: float) -> U16:
    """z16 values in units of `depth_scale` metres as uint16 millimetres (rounded, clipped).

    Most D415 recordings are in millimetres already (scale 0.001): those come back unchanged,
    bit for bit. Other scales (the D415's 100 µm mode) are rounded to the nearest millimetre and
    clipped to the uint16 range; 0 (invalid) stays 0.
    """
    factor = depth_scale * 1000.0
    if abs(factor - 1.0) < 1e-9:
        return z16.copy()
    mm = np.floor(z16.astype(np.float64) * factor + 0.5)
    return np.clip(mm, 0, 65535).astype(np.uint16)


def device_names(cameras: list[str]) -> dict[str, str]:
    """The paper's device name for each camera: `_` becomes `-`.

    The loader splits file names on `_` into exactly four parts, so a device name must not hold
    one; `-` is the nearest character camera names may also hold. Two cameras that would get
    the same device name (`cam_1` and `cam-1`) are refused rather than merged.
    """
    names: dict[str, str] = {}
    taken: dict[str, str] = {}
    for camera in cameras:
        device = camera.replace("_", "-")
        if device in taken:
            raise DatasetError(
                f"cameras {taken[device]!r} and {camera!r} would both be device {device!r} in the "
                "paper's layout (its names cannot hold '_'); rename one of them in the rig config "
                "before recording"
            )
        taken[device] = camera
        names[camera] = device
    return names


# --- recordings -------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraModel:
    """What places one camera's pixels in the rig during one recording run (segment)."""

    T_rig_camera: F64  # (4, 4) camera-to-rig, metres
    streamed: Intrinsics | None  # the camera info's: the stream's own, at its resolution
    calibrated: Intrinsics | None  # the calibration file's, at the resolution it states

    def intrinsics_at(self, width: int, height: int) -> Intrinsics:
        """The intrinsics of a `width` x `height` image of this camera."""
        for intr in (self.streamed, self.calibrated):
            if intr is None:
                continue
            if (intr.width, intr.height) == (width, height):
                return intr
            return intr.scaled(width, height)
        raise AssertionError("a CameraModel has intrinsics")  # checked when it is made


def _parse_intrinsics(info: Any) -> Intrinsics | None:
    """A camera info JSON's intrinsics (docs/wire-format.md), or None where it has none."""
    if not isinstance(info, Mapping):
        return None
    k = info.get("intrinsics")
    if not isinstance(k, Mapping):
        return None
    try:
        width, height = info["width"], info["height"]
        if not isinstance(width, int) or not isinstance(height, int) or width <= 0 or height <= 0:
            return None
        values = [float(k[key]) for key in ("fx", "fy", "cx", "cy")]
        coeffs = tuple(float(c) for c in k.get("coeffs", (0.0,) * 5))
        model = str(k.get("model", "brown_conrady"))
    except (KeyError, TypeError, ValueError, AttributeError):
        return None
    if not all(math.isfinite(v) for v in values):
        return None
    fx, fy, cx, cy = values
    return Intrinsics(width, height, fx, fy, cx, cy, model=model, coeffs=coeffs)


def _pose(values: Any) -> F64 | None:
    """A camera-to-rig pose from 16 numbers (4 rows of 4, or flat), or None where it is not one.

    Loose on purpose: a recording keeps the calibration it was made with, whatever precision
    that file had, and its poses are what they were; only what cannot be a pose is refused.
    """
    try:
        T = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if T.size != 16 or not np.all(np.isfinite(T)):
        return None
    T = T.reshape(4, 4)
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or np.linalg.det(R) <= 0:
        return None
    return T


def _info_pose(info: Any) -> F64 | None:
    """A camera info JSON's camera-to-rig pose, or None where it has none."""
    if not isinstance(info, Mapping) or not isinstance(info.get("extrinsics"), Mapping):
        return None
    return _pose(info["extrinsics"].get("T_rig_camera"))


def _read_calibration(path: Path) -> dict[str, tuple[Intrinsics | None, F64 | None]]:
    """A recording's calibration.yaml: per camera (intrinsics at the stated size, pose).

    Read here rather than with the rig-config loader, whose checks are for files about to be
    used: a recording's copy is a record, and a check tightened since it was written must not
    make old recordings unreadable.
    """
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise RecordingError(
            f"{path}: cannot be read as a rig calibration ({exc}); restore it from a backup of "
            "the recording"
        ) from None
    cameras = data.get("cameras") if isinstance(data, dict) else None
    if not isinstance(cameras, dict):
        raise RecordingError(
            f"{path}: has no `cameras` mapping, so it is no rig calibration; restore it from a "
            "backup of the recording"
        )
    out: dict[str, tuple[Intrinsics | None, F64 | None]] = {}
    for name, entry in cameras.items():
        if not isinstance(entry, dict):
            continue
        k = entry.get("intrinsics")
        size = {"width": k.get("width"), "height": k.get("height")} if isinstance(k, dict) else {}
        out[str(name)] = (
            _parse_intrinsics({**size, "intrinsics": k}),
            _pose(entry.get("T_rig_camera")),
        )
    return out


def _camera_infos(folder: Path, segment: int, session: dict[str, Any]) -> Mapping[str, Any]:
    """The camera info JSONs of one run: its segment.json's session, else the recording's."""
    path = folder / f"seg-{segment:04d}" / SEGMENT
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        cameras = doc["session"]["cameras"]
    except (OSError, ValueError, KeyError, TypeError):
        cameras = session.get("cameras")
    return cameras if isinstance(cameras, Mapping) else {}


def recording_models(
    reader: RecordingReader, cameras: list[str], segments: set[int]
) -> dict[int, dict[str, CameraModel]]:
    """Per segment, each camera's pose and intrinsics.

    A run's calibration is its own `seg-NNNN/calibration.yaml` where it differed from the first
    run's, else the recording's `calibration.yaml`: the rig calibration the run was given, which
    is where the service took the poses from. A camera it does not name takes the pose from the
    run's camera info. Intrinsics are the camera info's (what the camera reported for the mode
    it streamed), else the calibration's scaled to the images.
    """
    folder = reader.folder
    models: dict[int, dict[str, CameraModel]] = {}
    for segment in sorted(segments):
        cal_path = folder / f"seg-{segment:04d}" / CALIBRATION
        if not cal_path.exists():
            cal_path = folder / CALIBRATION
        calibration = _read_calibration(cal_path) if cal_path.exists() else {}
        infos = _camera_infos(folder, segment, reader.session)
        models[segment] = {}
        for camera in cameras:
            info = infos.get(camera)
            calibrated, pose = calibration.get(camera, (None, None))
            if pose is None:
                pose = _info_pose(info)
            if pose is None:
                raise RecordingError(
                    f"{folder}: no pose for camera {camera!r} in segment {segment} (neither "
                    f"{CALIBRATION} nor the camera info in {SESSION} has one); add the camera's "
                    f"T_rig_camera to {folder / CALIBRATION}"
                )
            streamed = _parse_intrinsics(info)
            if streamed is None and calibrated is None:
                raise RecordingError(
                    f"{folder}: no intrinsics for camera {camera!r} in segment {segment} (neither "
                    f"the camera info in {SESSION} nor {CALIBRATION} has them); add the camera's "
                    f"intrinsics to {folder / CALIBRATION}"
                )
            models[segment][camera] = CameraModel(
                np.array(pose, dtype=np.float64), streamed, calibrated
            )
    return models


def _depth_scale(s: RecordedSet, camera: str, folder: Path) -> float:
    scale = s.cameras[camera].get("depth_scale")
    if isinstance(scale, bool) or not isinstance(scale, int | float) or not scale > 0:
        raise RecordingError(
            f"{folder / 'sets.jsonl'}: set {s.set_id} of segment {s.segment} has no valid "
            f"depth_scale for camera {camera!r} ({scale!r}); the index is damaged, restore it "
            "from a backup"
        )
    return float(scale)


class RecordingSets:
    """The complete sets of a recording folder, as `WorldSet`s (index only until `load`)."""

    def __init__(self, folder: Path) -> None:
        self.reader = RecordingReader(Path(folder))
        self.folder = self.reader.folder
        everything = list(self.reader.sets())
        cameras: set[str] = set()
        for s in everything:
            cameras.update(s.cameras)
            cameras.update(str(m) for m in s.missing)
        self.cameras = sorted(cameras)
        self.total = len(everything)
        # (position in the index, set): the position names a set across segments, whose set ids
        # restart with each run
        self.entries = [
            (position, s)
            for position, s in enumerate(everything)
            if sorted(s.cameras) == self.cameras and not s.partial
        ]
        for _, s in self.entries:
            for camera in self.cameras:
                _depth_scale(s, camera, self.folder)
        self.models = recording_models(
            self.reader, self.cameras, {s.segment for _, s in self.entries}
        )

    def __len__(self) -> int:
        return len(self.entries)

    def load(self, i: int) -> WorldSet:
        return self._world(i, self.entries[i][1].load())

    def load_color(self, i: int) -> dict[str, U8]:
        """Set i's colour registered to its depth, per camera that has one: the left imager's
        colour where it recorded in that mode (pixel-aligned by construction), else the RGB
        camera's image registered with the camera's extrinsics, as `export-ddd` writes it."""
        s = self.entries[i][1]
        return self._colors(s, s.load())

    def load_with_color(self, i: int) -> tuple[WorldSet, dict[str, U8]]:
        """`load` and `load_color` of set i from one read of its images."""
        s = self.entries[i][1]
        images = s.load()
        return self._world(i, images), self._colors(s, images)

    def _world(self, i: int, images: Mapping[str, Any]) -> WorldSet:
        position, s = self.entries[i]
        views = []
        for camera in self.cameras:
            depth, ir, truth = images[camera]
            if ir.shape[:2] != depth.shape or (truth is not None and truth.shape != depth.shape):
                raise RecordingError(
                    f"{self.folder}: set {s.set_id} of segment {s.segment}, camera {camera!r}: "
                    f"depth {depth.shape}, IR {ir.shape} and truth "
                    f"{None if truth is None else truth.shape} differ in size; restore the files, "
                    "or skip the set"
                )
            scale = _depth_scale(s, camera, self.folder)
            h, w = depth.shape
            views.append(
                View(
                    camera=camera,
                    depth=depth_to_mm(depth, scale),
                    ir=grey(ir),
                    truth=np.zeros_like(depth) if truth is None else depth_to_mm(truth, scale),
                    intrinsics=self.models[s.segment][camera].intrinsics_at(w, h),
                    T_rig_camera=self.models[s.segment][camera].T_rig_camera.copy(),
                )
            )
        return WorldSet(family=FAMILY, noise=NOISE, seed=position, views=views)

    def _colors(self, s: RecordedSet, images: Mapping[str, Any]) -> dict[str, U8]:
        colors = s.load_color()
        out: dict[str, U8] = {}
        for camera in self.cameras:
            depth, ir, _ = images[camera]
            if ir.ndim == 3:
                out[camera] = ir
            elif camera in colors:
                out[camera] = self._register(s, camera, depth, colors[camera])
        return out

    def _register(self, s: RecordedSet, camera: str, depth: U16, color: U8) -> U8:
        meta = s.color_meta(camera)
        if meta is not None and meta["aligned"]:
            return color  # recorded registered to depth (color.align)
        info = _camera_infos(self.folder, s.segment, self.reader.session).get(camera)
        try:
            from capture_service.sources.replay import color_info_from_json

            ci = color_info_from_json(info.get("color") if isinstance(info, dict) else None)
        except (KeyError, TypeError, ValueError):
            ci = None
        if ci is None:
            raise RecordingError(
                f"{self.folder}: camera {camera!r} recorded colour but its info in {SESSION} has "
                "no RGB camera intrinsics and extrinsics (color); restore session.json"
            )
        h, w = depth.shape
        align = DepthToColor(self.models[s.segment][camera].intrinsics_at(w, h), ci.intrinsics, ci.T_color_depth)  # fmt: skip
        return align.align(depth, _depth_scale(s, camera, self.folder), color)


def grey(ir: U8) -> U8:
    """The IR image as one channel: the left imager's colour mode as its luminance."""
    if ir.ndim == 2:
        return ir
    return np.asarray(cv2.cvtColor(ir, cv2.COLOR_RGB2GRAY), dtype=np.uint8)


# --- the paper's layout -----------------------------------------------------------------------


def read_extrinsics(path: Path) -> F64:
    """A `<device>.extrinsics` file as a 4x4 camera-to-rig pose (rows 1-3 R, row 4 t)."""
    try:
        data = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as exc:
        raise DatasetError(
            f"{path}: cannot be read ({exc}); restore it, or export the recording again"
        ) from None
    if data.shape != (4, 3) or not np.all(np.isfinite(data)):
        raise DatasetError(
            f"{path}: {data.shape} numbers where 4 rows of 3 are expected (rotation rows, then "
            "the translation); restore it, or export the recording again"
        )
    pose = np.eye(4)
    pose[:3, :3] = data[:3]
    pose[:3, 3] = data[3]
    return pose


@dataclass(frozen=True)
class _DDDSet:
    seed: int
    files: dict[str, dict[str, Path]]  # device -> type -> PNG


@dataclass(frozen=True)
class _DDDRecording:
    folder: Path
    cameras: dict[str, str]  # device -> camera
    poses: dict[str, F64]  # device -> T_rig_camera


def _ddd_name(path: Path) -> tuple[str, str, str]:
    parts = path.name[: -len(".png")].split("_")
    if len(parts) != 4 or parts[3] != "" or not all(parts[:3]):
        raise DatasetError(
            f"{path}: not named <id>_<device>_<type>_.png, which the paper's loader needs; "
            "rename or remove it"
        )
    return parts[0], parts[1], parts[2]


class DDDSets:
    """The complete sets of an export in the paper's layout (index only until `load`).

    `root` is the folder holding `device_repository.json`; `only` limits it to one recording
    folder of it (else every recording folder there, as the loader reads them all).
    """

    def __init__(self, root: Path, only: Path | None = None) -> None:
        self.root = Path(root)
        try:
            self.repository = read_repository(self.root / REPOSITORY)
        except RepositoryError as exc:
            raise DatasetError(f"{exc}; restore it, or export again into a new folder") from None
        if only is not None:
            folders = [Path(only)]
        else:
            folders = sorted(
                p
                for p in self.root.iterdir()
                if p.is_dir() and ((p / DATA).is_dir() or (p / DATA_PARTIAL).is_dir())
            )
        if not folders:
            raise DatasetError(
                f"{self.root}: has {REPOSITORY} but no recording folder with a {DATA}/ folder; "
                "export a recording into it first"
            )
        self.recordings: list[_DDDRecording] = []
        self.entries: list[tuple[_DDDRecording, _DDDSet]] = []
        self.total = 0
        cameras: list[str] | None = None
        for folder in folders:
            rec, sets, total = self._index(folder)
            names = sorted(rec.cameras.values())
            if cameras is not None and names != cameras:
                raise DatasetError(
                    f"{folder}: cameras {', '.join(names)} where {folders[0]} has "
                    f"{', '.join(cameras)}; name one recording folder of {self.root} instead"
                )
            cameras = names
            self.recordings.append(rec)
            self.entries += [(rec, s) for s in sets]
            self.total += total
        assert cameras is not None
        self.cameras = cameras

    def _index(self, folder: Path) -> tuple[_DDDRecording, list[_DDDSet], int]:
        data = folder / DATA
        if not data.is_dir():
            raise DatasetError(
                f"{folder}: has no {DATA}/ folder (an unfinished export leaves {DATA_PARTIAL}/); "
                "delete the folder and export the recording again"
            )
        grouped: dict[str, dict[str, dict[str, Path]]] = {}
        for path in data.iterdir():
            if path.suffix != ".png" or not path.is_file():
                continue  # the loader reads only PNGs (not the .tmp of an unfinished write)
            set_id, device, kind = _ddd_name(path)
            grouped.setdefault(set_id, {}).setdefault(device, {})[kind] = path
        devices = sorted({d for files in grouped.values() for d in files})
        if not devices:
            raise DatasetError(f"{data}: holds no images; export the recording again")
        cameras = self._manifest_cameras(folder, devices)
        poses = {}
        for device in devices:
            if device not in self.repository:
                raise DatasetError(
                    f"{self.root / REPOSITORY}: has no device {device!r}, whose images are in "
                    f"{data}; add its intrinsics, or export the recording again"
                )
            poses[device] = read_extrinsics(
                folder / CALIBRATION_DIR / f"{device}{EXTRINSICS_SUFFIX}"
            )
        complete = sorted(
            set_id
            for set_id, files in grouped.items()
            if sorted(files) == devices
            and all({"depth", "color"} <= set(f) for f in files.values())
        )
        sets = [
            _DDDSet(int(set_id) if set_id.isdigit() else position, grouped[set_id])
            for position, set_id in enumerate(sorted(complete, key=_id_order))
        ]
        return _DDDRecording(folder, cameras, poses), sets, len(grouped)

    @staticmethod
    def _manifest_cameras(folder: Path, devices: list[str]) -> dict[str, str]:
        """Device -> camera: the recording's camera names where export_ddd wrote them."""
        try:
            doc = json.loads((folder / MANIFEST).read_text(encoding="utf-8"))
            mapping = doc["cameras"]
            if doc.get("format") == MANIFEST_FORMAT and isinstance(mapping, dict):
                cameras = {str(d): str(c) for d, c in mapping.items()}
                if sorted(cameras) == devices:
                    return cameras
        except (OSError, ValueError, KeyError, TypeError):
            pass
        return {d: d for d in devices}  # another tool's export: the device names are the cameras

    def __len__(self) -> int:
        return len(self.entries)

    def load(self, i: int) -> WorldSet:
        rec, s = self.entries[i]
        views = []
        for device in sorted(rec.cameras, key=rec.cameras.__getitem__):
            files = s.files[device]
            depth = _read_png(files["depth"], cv2.IMREAD_ANYDEPTH, np.uint16)
            color = _read_png(files["color"], cv2.IMREAD_UNCHANGED, np.uint8)
            # the grey IR written three times, or real colour: its luminance either way
            ir = (
                np.asarray(cv2.cvtColor(color, cv2.COLOR_BGR2GRAY), np.uint8)
                if color.ndim == 3
                else color
            )
            truth = (
                _read_png(files["truth"], cv2.IMREAD_ANYDEPTH, np.uint16)
                if "truth" in files
                else np.zeros_like(depth)
            )
            if ir.shape != depth.shape or truth.shape != depth.shape:
                raise DatasetError(
                    f"{files['depth']}: {depth.shape} where its color image is {color.shape} "
                    f"and its truth {truth.shape}; restore the files, or export again"
                )
            h, w = depth.shape
            views.append(
                View(
                    camera=rec.cameras[device],
                    depth=depth,
                    ir=ir,
                    truth=truth,
                    intrinsics=repository_intrinsics(self.repository, device, w, h),
                    T_rig_camera=rec.poses[device].copy(),
                )
            )
        return WorldSet(family=FAMILY, noise=NOISE, seed=s.seed, views=views)


def _id_order(set_id: str) -> tuple[int, str]:
    return (int(set_id), set_id) if set_id.isdigit() else (-1, set_id)


def _read_png(path: Path, flags: int, dtype: type[np.generic]) -> npt.NDArray[Any]:
    img = cv2.imread(str(path), flags)
    if img is None or img.dtype != dtype or img.ndim not in (2, 3):
        got = "unreadable" if img is None else f"{img.dtype} {img.shape}"
        raise DatasetError(
            f"{path}: {got} where a {np.dtype(dtype)} image is expected; restore it, or export "
            "the recording again"
        )
    return np.ascontiguousarray(img)


# --- either -----------------------------------------------------------------------------------


def detect_layout(path: Path) -> tuple[Layout, Path, Path | None]:
    """Which layout `path` holds: (layout, its root, the one export recording folder or None)."""
    path = Path(path)
    if not path.is_dir():
        raise DatasetError(
            f"{path}: {'no such folder' if not path.exists() else 'not a folder'}; name a "
            "recording folder or the output folder of an export to the paper's layout"
        )
    if (path / SESSION).exists():
        return "recording", path, None
    if (path / REPOSITORY).exists():
        return "ddd", path, None
    if ((path / DATA).is_dir() or (path / DATA_PARTIAL).is_dir()) and (
        path.parent / REPOSITORY
    ).exists():
        return "ddd", path.parent, path
    raise DatasetError(
        f"{path}: neither a recording (no {SESSION}) nor an export in the paper's layout (no "
        f"{REPOSITORY}); name a recording folder or the output folder of an export"
    )


class MultiViewDataset:
    """Synchronised multi-view sets of a recording or of an export in the paper's layout.

    `path`: a recording folder (docs/recording-format.md), an export's output folder (the one
    holding `device_repository.json`: every recording exported into it) or one recording folder
    of an export. Item `i` is a `WorldSet` (family "recording", noise "recorded"); its views are
    in camera-name order, with depth and truth in uint16 millimetres whatever the recording's
    depth scale (truth is zeros where there was no clean depth), IR uint8, intrinsics at the
    image's resolution and the camera-to-rig pose. `seed` is the set's position in the
    recording's index, which is also its id in an export, so both layouts number a set alike.

    Only complete sets are listed: a set that misses any camera is left out (`skipped`).
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        layout, root, only = detect_layout(self.path)
        self.layout: Layout = layout
        self._source: RecordingSets | DDDSets = (
            RecordingSets(root) if layout == "recording" else DDDSets(root, only)
        )

    @property
    def cameras(self) -> list[str]:
        """The camera names, in the order of every set's views."""
        return list(self._source.cameras)

    @property
    def skipped(self) -> int:
        """Sets left out because a camera is missing from them."""
        return self._source.total - len(self._source)

    def __len__(self) -> int:
        return len(self._source)

    def __getitem__(self, i: int) -> WorldSet:
        n = len(self._source)
        if not -n <= i < n:
            raise IndexError(f"set {i} of a dataset of {n}")
        return self._source.load(i % n)

    def __iter__(self) -> Iterator[WorldSet]:
        for i in range(len(self)):
            yield self[i]

    def with_color(self, i: int) -> tuple[WorldSet, list[U8] | None]:
        """Set i (as `self[i]`) and its colour registered to its depth, `(H, W, 3)` RGB per
        view in camera order (`RecordingSets.load_color`), from one read of its images; None
        unless every camera of the set has colour. An export's colour may be the IR written
        three times, so only recordings give colour."""
        if not isinstance(self._source, RecordingSets):
            return self[i], None
        n = len(self._source)
        if not -n <= i < n:
            raise IndexError(f"set {i} of a dataset of {n}")
        world, colors = self._source.load_with_color(i % n)
        if set(colors) != set(self.cameras):
            return world, None
        return world, [colors[c] for c in self.cameras]
