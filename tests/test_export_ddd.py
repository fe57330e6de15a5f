"""export_ddd: a recording read back the way the paper's loader reads it, and the refusals.

The reader below is written from the loader's behaviour (VCL3D/DeepDepthDenoising
`dataset/dataloader.py`, `importers/`): it lists `Data/`, splits names on `_` into four parts,
groups by id, reads depth with IMREAD_ANYDEPTH times 0.001, unpacks the color image's h, w, c,
loads the extrinsics with numpy.loadtxt and divides the 1280x720 intrinsics by 2.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import yaml

from capture_service.calibration import load_rig_calibration
from capture_service.frames import CameraInfo, Frame, FrameSet, Intrinsics
from capture_service.recording.export_ddd import ExportError, export_ddd
from capture_service.recording.format import RecordingError, RecordingWriter

CAMERAS = ["cam0", "cam1", "cam_2", "cam3"]
DEVICES = {"cam0": "cam0", "cam1": "cam1", "cam_2": "cam-2", "cam3": "cam3"}
# cam3 records in the D415's 100 µm units: the export must turn them into millimetres
SCALES = {"cam0": 0.001, "cam1": 0.001, "cam_2": 0.001, "cam3": 0.0001}
W, H = 640, 360


def rig(cameras: list[str] = CAMERAS, fx_offset: float = 0.0) -> dict[str, Any]:
    """The built-in rig's four calibrations under `cameras`' names (as a calibration.yaml doc)."""
    builtin = list(load_rig_calibration().cameras.values())
    doc: dict[str, Any] = {"rig": "test", "cameras": {}}
    for name, c in zip(cameras, builtin, strict=False):
        k = c.intrinsics
        doc["cameras"][name] = {
            "intrinsics": {"width": k.width, "height": k.height, "fx": k.fx + fx_offset,
                           "fy": k.fy + fx_offset, "cx": k.cx, "cy": k.cy},
            "T_rig_camera": c.T_rig_camera.tolist(),
        }  # fmt: skip
    return doc


def stream_intrinsics(doc: dict[str, Any], camera: str, w: int = W, h: int = H) -> Intrinsics:
    k = doc["cameras"][camera]["intrinsics"]
    full = Intrinsics(k["width"], k["height"], k["fx"], k["fy"], k["cx"], k["cy"])
    return full.scaled(w, h)


def session(doc: dict[str, Any], w: int = W, h: int = H) -> dict[str, Any]:
    """What the service records: each camera's info JSON, intrinsics at the stream's mode."""
    infos = {}
    for i, (name, c) in enumerate(doc["cameras"].items()):
        infos[name] = CameraInfo(
            name=name, serial=f"80521206{i:04d}", width=w, height=h, fps=30,
            depth_scale=SCALES.get(name, 0.001), intrinsics=stream_intrinsics(doc, name, w, h),
            T_rig_camera=np.array(c["T_rig_camera"]), sync_role="slave" if i else "master",
            firmware="05.16.00.00", backend="mock",
        ).to_json()  # fmt: skip
    return {"rig": "test", "cameras": infos}


def frameset(
    rng: np.random.Generator,
    set_id: int,
    cameras: list[str] = CAMERAS,
    missing: tuple[str, ...] = (),
    truth: bool = True,
    w: int = W,
    h: int = H,
) -> FrameSet:
    frames = {}
    for cam in cameras:
        if cam in missing:
            continue
        scale = SCALES.get(cam, 0.001)
        top = round(6.0 / scale)  # up to 6 m
        depth = rng.integers(1, top, (h, w), dtype=np.uint16)
        depth[rng.random((h, w)) < 0.1] = 0
        depth[0, :4] = [0, 1, 5, 15]  # sub-millimetre and half-millimetre steps at 100 µm
        t = 1_000_000_000 + set_id * 33_333_333
        frames[cam] = Frame(
            camera=cam, serial="SN", depth=depth,
            ir=rng.integers(0, 256, (h, w), dtype=np.uint8), depth_scale=scale,
            frame_number=set_id, t_device_ns=t, t_global_ns=t, t_host_ns=t,
            intrinsics=Intrinsics(w, h, 1.0, 1.0, 0.0, 0.0),
            truth=rng.integers(1, top, (h, w), dtype=np.uint16) if truth else None,
        )  # fmt: skip
    return FrameSet(set_id, 1_000_000_000 + set_id * 33_333_333, frames, list(missing))


def record(
    folder: Path,
    sets: list[FrameSet],
    doc: dict[str, Any] | None = None,
    sess: dict[str, Any] | None = None,
) -> list[FrameSet]:
    """Write `sets` (partial ones too) as one run; what was written, in index order."""
    doc = rig() if doc is None else doc
    sess = session(doc) if sess is None else sess
    with RecordingWriter(folder, sess, yaml.safe_dump(doc), allow_partial=True) as w:
        for fs in sets:
            w.write_set(fs)
    return sets


def make_recording(folder: Path, n: int = 3, seed: int = 0, **kw: Any) -> list[FrameSet]:
    rng = np.random.default_rng(seed)
    return record(folder, [frameset(rng, 10 + i, **kw) for i in range(n)])


def paper_loader(root: Path, device_list: list[str]) -> dict[str, dict[str, Any]]:
    """Every set under `root` as the paper's loader sees it, by `<recording>-<id>`."""
    intrinsics = {
        d["Device"]: d["Depth Intrinsics"][0]["1280x720"]
        for d in json.loads((root / "device_repository.json").read_text())
    }
    index: dict[str, dict[str, Any]] = {}
    for recording in os.listdir(root):
        folder = root / recording
        if not folder.is_dir() or not (folder / "Data").exists():
            continue
        if not (folder / "Calibration").exists():
            continue
        for file in os.listdir(folder / "Data"):
            if os.path.splitext(file)[1] != ".png":
                continue
            set_id, device, kind, rest = file.split("_")  # exactly four parts
            assert rest == ".png"  # the fourth part is empty but for the extension
            if device not in device_list:
                continue
            entry = index.setdefault(
                f"{recording}-{set_id}", {"calibration": folder / "Calibration"}
            )
            entry.setdefault(device, {})[kind] = folder / "Data" / file
    out: dict[str, dict[str, Any]] = {}
    for key, entry in index.items():
        out[key] = {}
        for device in device_list:
            color = cv2.imread(str(entry[device]["color"]), cv2.IMREAD_ANYCOLOR)
            h, w, c = color.shape
            depth = cv2.imread(str(entry[device]["depth"]), cv2.IMREAD_ANYDEPTH)
            K = np.array(intrinsics[device], dtype=np.float64).reshape(3, 3)
            K[0, 0] /= 2
            K[0, 2] /= 2
            K[1, 1] /= 2
            K[1, 2] /= 2
            ext = np.loadtxt(entry["calibration"] / f"{device}.extrinsics")
            assert ext.shape == (4, 3)
            pose = np.eye(4)
            pose[:3, :3] = ext[:3]
            pose[:3, 3] = ext[3]
            out[key][device] = {
                "color": color, "hwc": (h, w, c), "depth": depth.astype(np.float32) * 0.001,
                "raw_depth": depth, "K": K, "pose": pose, "kinds": sorted(entry[device]),
            }  # fmt: skip
    return out


def test_an_export_loads_like_the_papers_data(tmp_path: Path) -> None:
    doc = rig()
    sets = make_recording(tmp_path / "lab1", n=3)
    calls: list[tuple[int, int]] = []
    summary = export_ddd(tmp_path / "lab1", tmp_path / "out", progress=lambda *a: calls.append(a))

    assert (summary.sets_written, summary.sets_skipped) == (3, 0)
    assert summary.devices == DEVICES
    assert summary.folder == tmp_path / "out" / "lab1" and summary.root == tmp_path / "out"
    assert calls == [(1, 3), (2, 3), (3, 3)]

    data = tmp_path / "out" / "lab1" / "Data"
    expected = {
        f"{i:08d}_{DEVICES[c]}_{kind}_.png"
        for i in range(3)
        for c in CAMERAS
        for kind in ("depth", "color", "truth")
    }
    assert {p.name for p in data.iterdir()} == expected
    assert {p.name for p in (tmp_path / "out" / "lab1" / "Calibration").iterdir()} == {
        f"{d}.extrinsics" for d in DEVICES.values()
    }
    assert not (tmp_path / "out" / "lab1" / "Data.partial").exists()
    repo = json.loads((tmp_path / "out" / "device_repository.json").read_text())
    assert [e["Device"] for e in repo] == [DEVICES[c] for c in sorted(CAMERAS)]
    assert all("_" not in e["Device"] for e in repo)

    loaded = paper_loader(tmp_path / "out", list(DEVICES.values()))
    assert sorted(loaded) == [f"lab1-{i:08d}" for i in range(3)]
    for i, fs in enumerate(sets):
        got = loaded[f"lab1-{i:08d}"]
        for cam in CAMERAS:
            frame, view = fs.frames[cam], got[DEVICES[cam]]
            assert view["hwc"] == (H, W, 3)
            assert view["kinds"] == ["color", "depth", "truth"]
            metres = frame.depth.astype(np.float64) * SCALES[cam]
            assert np.abs(view["depth"] - metres).max() <= 0.0005 + 1e-6  # to the millimetre
            assert np.array_equal(view["depth"] == 0, metres < 0.0005)  # invalid stays invalid
            if SCALES[cam] == 0.001:  # millimetres already: bit for bit
                assert np.array_equal(view["raw_depth"], frame.depth)
            for ch in range(3):
                assert np.array_equal(view["color"][..., ch], frame.ir)
            k = stream_intrinsics(doc, cam)
            assert np.allclose(view["K"], k.matrix(), rtol=0, atol=1e-9)
            T = np.array(doc["cameras"][cam]["T_rig_camera"])
            assert np.allclose(view["pose"], T, rtol=0, atol=1e-12)
        truth = cv2.imread(str(data / f"{i:08d}_cam-2_truth_.png"), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(truth, fs.frames["cam_2"].truth)

    # the 100 µm camera: rounded to the nearest millimetre, half up
    first = cv2.imread(str(data / "00000000_cam3_depth_.png"), cv2.IMREAD_UNCHANGED)
    assert first[0, :4].tolist() == [0, 0, 1, 2]
    manifest = json.loads((tmp_path / "out" / "lab1" / "export.json").read_text())
    assert manifest["cameras"] == {d: c for c, d in DEVICES.items()}
    assert [(s["id"], s["set"]) for s in manifest["sets"]] == [
        (f"{i:08d}", 10 + i) for i in range(3)
    ]


def test_partial_sets_are_skipped_and_counted(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    sets = [frameset(rng, i, missing=("cam1",) if i in (1, 3) else ()) for i in range(5)]
    record(tmp_path / "rec", sets)
    calls: list[tuple[int, int]] = []
    summary = export_ddd(tmp_path / "rec", tmp_path / "out", lambda *a: calls.append(a))
    assert (summary.sets_written, summary.sets_skipped) == (3, 2)
    assert calls[-1] == (3, 3)
    loaded = paper_loader(tmp_path / "out", list(DEVICES.values()))
    # ids are positions in the recording's index: the skipped ones leave gaps
    assert sorted(loaded) == ["rec-00000000", "rec-00000002", "rec-00000004"]
    assert not list((tmp_path / "out" / "rec" / "Data").glob("00000001_*"))
    got = loaded["rec-00000004"]["cam1"]["raw_depth"]
    assert np.array_equal(got, sets[4].frames["cam1"].depth)

    # a recording in which no set has every camera has nothing the loader could use
    record(tmp_path / "never", [frameset(rng, i, missing=("cam3",)) for i in range(2)])
    with pytest.raises(ExportError, match=r"none of its 2 sets has every camera .*record with every camera"):  # fmt: skip
        export_ddd(tmp_path / "never", tmp_path / "out")
    assert not (tmp_path / "out" / "never").exists()


def test_refusals_name_the_problem_and_the_way_on(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(RecordingError, match=r"is not a recording: it has no session\.json"):
        export_ddd(tmp_path / "empty", tmp_path / "out")
    assert not (tmp_path / "out").exists()

    make_recording(tmp_path / "rec", n=2)
    out = tmp_path / "out"
    export_ddd(tmp_path / "rec", out)
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    with pytest.raises(ExportError, match=r"out/rec: already holds the export of .*rec and an export never overwrites; delete it to export again"):  # fmt: skip
        export_ddd(tmp_path / "rec", out)
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before

    # another recording of the same name
    make_recording(tmp_path / "other" / "rec", n=1)
    with pytest.raises(ExportError, match=r"holds the export of another recording of that name"):
        export_ddd(tmp_path / "other" / "rec", out)

    # what a killed export, or anything else, left under that name
    (tmp_path / "out2" / "rec" / "Data.partial").mkdir(parents=True)
    with pytest.raises(ExportError, match=r"already exists \(an unfinished export, or another folder of that name\).*delete or move it"):  # fmt: skip
        export_ddd(tmp_path / "rec", tmp_path / "out2")

    (tmp_path / "file").write_text("x")
    with pytest.raises(ExportError, match=r"file: is a file, not a folder; name a folder"):
        export_ddd(tmp_path / "rec", tmp_path / "file")
    with pytest.raises(ExportError, match=r"cannot write to .*file/sub: Not a directory; choose a folder you can write to"):  # fmt: skip
        export_ddd(tmp_path / "rec", tmp_path / "file" / "sub")
    with pytest.raises(ExportError, match=r"is inside the recording .*; export into a folder outside it"):  # fmt: skip
        export_ddd(tmp_path / "rec", tmp_path / "rec" / "ddd")
    with pytest.raises(ExportError, match=r"holds the recording rec itself"):
        export_ddd(tmp_path / "rec", tmp_path)
    if os.geteuid() != 0:  # root writes anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        with pytest.raises(ExportError, match=r"locked: not writable; choose a folder you can write to"):  # fmt: skip
            export_ddd(tmp_path / "rec", locked)


def test_camera_names_that_would_collide_as_device_names_are_refused(tmp_path: Path) -> None:
    cameras = ["cam_1", "cam-1", "cam2", "cam3"]
    rng = np.random.default_rng(2)
    doc = rig(cameras)
    record(tmp_path / "rec", [frameset(rng, 0, cameras=cameras, w=64, h=36)], doc, session(doc, 64, 36))  # fmt: skip
    with pytest.raises(ExportError, match=r"cameras 'cam-1' and 'cam_1' would both be device 'cam-1' .*rename one of them"):  # fmt: skip
        export_ddd(tmp_path / "rec", tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_an_interrupted_export_leaves_no_image_under_a_final_name(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    make_recording(tmp_path / "rec", n=4)
    out = tmp_path / "out"
    seen: list[set[str]] = []

    def look(done: int, total: int) -> None:
        # mid-way: only Data.partial exists, which the loader skips, and no temporary file of
        # a finished image is left
        partial = out / "rec" / "Data.partial"
        assert not (out / "rec" / "Data").exists() and partial.is_dir()
        seen.append({p.suffix for p in partial.iterdir()})
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        export_ddd(tmp_path / "rec", out, look, workers=1)
    assert seen and all(s <= {".png", ".tmp"} for s in seen)
    assert not (out / "rec").exists()  # what the failed export wrote is gone
    assert not (out / "device_repository.json").exists()

    real_replace, calls = os.replace, []

    def flaky_replace(src: Any, dst: Any) -> None:
        calls.append(dst)
        if len(calls) == 9:
            raise OSError(28, "No space left on device")
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", flaky_replace)
    with pytest.raises(ExportError, match=r"cannot write the export to .*out/rec: No space left on device; free space"):  # fmt: skip
        export_ddd(tmp_path / "rec", out, workers=1)
    monkeypatch.undo()
    assert not (out / "rec").exists() and not list(out.rglob("*.tmp"))
    summary = export_ddd(tmp_path / "rec", out)  # and it can be exported again
    assert summary.sets_written == 4


def test_several_recordings_share_one_device_repository(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "out"
    make_recording(tmp_path / "a", n=2, seed=1)
    make_recording(tmp_path / "b", n=3, seed=2)
    export_ddd(tmp_path / "a", out)
    export_ddd(tmp_path / "b", out)
    repo = json.loads((out / "device_repository.json").read_text())
    assert [e["Device"] for e in repo] == [DEVICES[c] for c in sorted(CAMERAS)]  # each device once
    loaded = paper_loader(out, list(DEVICES.values()))
    assert len(loaded) == 5 and {k.split("-")[0] for k in loaded} == {"a", "b"}

    # other cameras under the same names: one device name has one set of intrinsics
    doc = rig(fx_offset=5.0)
    record(tmp_path / "c", [frameset(np.random.default_rng(3), 0)], doc)
    with pytest.raises(ExportError, match=r"device_repository\.json: already lists device 'cam0' with other intrinsics .*export into another folder"):  # fmt: skip
        export_ddd(tmp_path / "c", out)
    assert not (out / "c").exists()
    assert json.loads((out / "device_repository.json").read_text()) == repo

    # new devices, then a failure at the very end: the repository is as it was
    cameras = ["cam4", "cam5", "cam6", "cam7"]
    doc = rig(cameras)
    record(tmp_path / "d", [frameset(np.random.default_rng(4), 0, cameras=cameras)], doc)
    before = (out / "device_repository.json").read_bytes()
    real_replace = os.replace

    def fail_on_data(src: Any, dst: Any) -> None:
        if Path(dst).name == "Data":
            raise OSError(5, "Input/output error")
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", fail_on_data)
    with pytest.raises(ExportError, match=r"cannot write the export to .*d: Input/output error"):
        export_ddd(tmp_path / "d", out)
    monkeypatch.undo()
    assert (out / "device_repository.json").read_bytes() == before and not (out / "d").exists()
    export_ddd(tmp_path / "d", out)
    repo = json.loads((out / "device_repository.json").read_text())
    assert [e["Device"] for e in repo][-4:] == cameras and len(repo) == 8


def test_resumed_recordings_get_one_id_per_set_and_one_calibration(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    record(tmp_path / "rec", [frameset(rng, i) for i in range(2)])
    record(tmp_path / "rec", [frameset(rng, i) for i in range(2)])  # set ids restart
    summary = export_ddd(tmp_path / "rec", tmp_path / "out")
    assert summary.sets_written == 4
    assert len(paper_loader(tmp_path / "out", list(DEVICES.values()))) == 4

    record(tmp_path / "rec", [frameset(rng, 0)], rig(fx_offset=1.0))  # another calibration
    with pytest.raises(ExportError, match=r"camera 'cam0' is calibrated differently in segment 3 than in segment 1.*separate recordings"):  # fmt: skip
        export_ddd(tmp_path / "rec", tmp_path / "out3")


def test_recordings_without_camera_infos_use_the_calibration(tmp_path: Path) -> None:
    doc = rig()
    rng = np.random.default_rng(5)
    record(tmp_path / "rec", [frameset(rng, 0)], doc, {"rig": "test", "cameras": CAMERAS})
    export_ddd(tmp_path / "rec", tmp_path / "out")
    (got,) = paper_loader(tmp_path / "out", list(DEVICES.values())).values()
    for cam in CAMERAS:
        assert np.allclose(got[DEVICES[cam]]["K"], stream_intrinsics(doc, cam).matrix(), atol=1e-9)

    # neither a calibration nor camera infos: nothing says where the cameras were
    with RecordingWriter(tmp_path / "bare", {"rig": "test"}) as w:
        w.write_set(frameset(rng, 0))
    with pytest.raises(RecordingError, match=r"no pose for camera 'cam0' .*add the camera's T_rig_camera to"):  # fmt: skip
        export_ddd(tmp_path / "bare", tmp_path / "out")
