"""MultiViewDataset: a recording and its export in the paper's layout give the same sets."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_export_ddd import CAMERAS, SCALES, frameset, record, rig, session, stream_intrinsics

from capture_service.multiview import WorldSet
from capture_service.recording import format as recording_format
from capture_service.recording.dataset import DatasetError, MultiViewDataset, depth_to_mm
from capture_service.recording.device_repository import repository_matrix
from capture_service.recording.export_ddd import export_ddd
from capture_service.recording.format import RecordingError, RecordingWriter

W, H = 96, 54  # small: these tests are about bookkeeping, the export test uses 640x360


def _recording(folder: Path, truth: bool | None = None, seed: int = 0) -> list:
    """Five sets, the second missing cam1; truth in every set, none, or (None) only in some."""
    doc = rig()
    rng = np.random.default_rng(seed)
    sets = [
        frameset(
            rng, 20 + i, missing=("cam1",) if i == 1 else (),
            truth=(i % 2 == 0) if truth is None else truth, w=W, h=H,
        )
        for i in range(5)
    ]  # fmt: skip
    return record(folder, sets, doc, session(doc, W, H))


def _same(a: WorldSet, b: WorldSet) -> None:
    assert (a.family, a.noise, a.seed) == (b.family, b.noise, b.seed)
    assert [v.camera for v in a.views] == [v.camera for v in b.views]
    for va, vb in zip(a.views, b.views, strict=True):
        for field in ("depth", "ir", "truth"):
            x, y = getattr(va, field), getattr(vb, field)
            assert x.dtype == y.dtype and np.array_equal(x, y), field
        ka, kb = va.intrinsics, vb.intrinsics
        assert (ka.width, ka.height) == (kb.width, kb.height)
        assert np.allclose([ka.fx, ka.fy, ka.cx, ka.cy], [kb.fx, kb.fy, kb.cx, kb.cy], atol=1e-3)
        assert va.T_rig_camera.shape == (4, 4) and va.T_rig_camera.dtype == np.float64
        assert np.allclose(va.T_rig_camera, vb.T_rig_camera, rtol=0, atol=1e-9)


@pytest.mark.parametrize("truth", [None, False], ids=["truth-in-some-sets", "no-truth"])
def test_a_recording_and_its_export_give_the_same_sets(tmp_path: Path, truth: bool | None) -> None:
    sets = _recording(tmp_path / "lab1", truth)
    export_ddd(tmp_path / "lab1", tmp_path / "out")

    direct = MultiViewDataset(tmp_path / "lab1")
    assert direct.layout == "recording"
    assert direct.cameras == sorted(CAMERAS) and len(direct) == 4 and direct.skipped == 1
    doc = rig()
    for ws, position in zip(direct, [0, 2, 3, 4], strict=True):
        fs = sets[position]
        assert (ws.family, ws.noise, ws.seed) == ("recording", "recorded", position)
        for view in ws.views:
            frame = fs.frames[view.camera]
            assert view.depth.dtype == np.uint16 and view.ir.dtype == np.uint8
            mm = np.floor(frame.depth * (SCALES[view.camera] * 1000.0) + 0.5).astype(np.uint16)
            assert np.array_equal(view.depth, mm)
            assert np.array_equal(view.ir, frame.ir)
            if frame.truth is None:
                assert view.truth.dtype == np.uint16 and not view.truth.any()
            else:
                assert np.array_equal(view.truth, depth_to_mm(frame.truth, SCALES[view.camera]))
            assert view.intrinsics == stream_intrinsics(doc, view.camera, W, H)
            assert np.array_equal(view.T_rig_camera, doc["cameras"][view.camera]["T_rig_camera"])

    for path in (tmp_path / "out", tmp_path / "out" / "lab1"):  # the root, or one recording of it
        exported = MultiViewDataset(path)
        assert exported.layout == "ddd" and exported.cameras == direct.cameras
        assert (
            len(exported) == len(direct) and exported.skipped == 0
        )  # the export holds no partial set
        for i in range(len(direct)):
            _same(exported[i], direct[i])
    truths = list((tmp_path / "out" / "lab1" / "Data").glob("*_truth_.png"))
    assert len(truths) == (0 if truth is False else 3 * 4)


def test_an_export_of_another_tool_reads_with_device_names(tmp_path: Path) -> None:
    """The paper's own data: no export.json, ids that are not zero-padded, no truth."""
    _recording(tmp_path / "rec", truth=False)
    export_ddd(tmp_path / "rec", tmp_path / "out")
    (tmp_path / "out" / "rec" / "export.json").unlink()
    data = tmp_path / "out" / "rec" / "Data"
    for p in data.iterdir():
        set_id, rest = p.name.split("_", 1)
        p.rename(data / f"{int(set_id)}_{rest}")
    ds = MultiViewDataset(tmp_path / "out")
    assert ds.cameras == ["cam-2", "cam0", "cam1", "cam3"]  # the device names, sorted
    assert [ws.seed for ws in ds] == [0, 2, 3, 4]
    ws = ds[0]
    assert [v.camera for v in ws.views] == ds.cameras
    depth = cv2.imread(str(data / "0_cam-2_depth_.png"), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(ws.views[0].depth, depth)


def test_construction_reads_no_pixel(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _recording(tmp_path / "rec")
    export_ddd(tmp_path / "rec", tmp_path / "out")

    def no_reads(*args: object) -> None:
        raise AssertionError("an image was read")

    monkeypatch.setattr(cv2, "imread", no_reads)  # an export's PNGs
    monkeypatch.setattr(recording_format, "read_image", no_reads)  # a recording's images
    for path in (tmp_path / "rec", tmp_path / "out"):
        ds = MultiViewDataset(path)
        assert len(ds) == 4
        with pytest.raises(AssertionError, match="an image was read"):
            ds[0]
    monkeypatch.undo()
    ds = MultiViewDataset(tmp_path / "rec")
    assert ds[-1].seed == 4
    with pytest.raises(IndexError, match="set 4 of a dataset of 4"):
        ds[4]
    # a damaged image is found when its set is read, naming the file
    (tmp_path / "rec" / "seg-0001" / "00000023_cam0_ir.npy.zst").write_bytes(b"\x28\xb5\x2f\xfd")
    with pytest.raises(RecordingError, match=r"00000023_cam0_ir\.npy\.zst: not a readable image \(set 23\): truncated"):  # fmt: skip
        ds[2]


def test_folders_of_neither_layout_are_refused_clearly(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match=r"empty: neither a recording \(no session\.json\) nor an export in the paper's layout \(no device_repository\.json\); name a recording folder"):  # fmt: skip
        MultiViewDataset(tmp_path / "empty")
    with pytest.raises(DatasetError, match=r"nowhere: no such folder; name a recording folder"):
        MultiViewDataset(tmp_path / "nowhere")
    (tmp_path / "file").write_text("")
    with pytest.raises(DatasetError, match=r"file: not a folder"):
        MultiViewDataset(tmp_path / "file")

    _recording(tmp_path / "rec")
    export_ddd(tmp_path / "rec", tmp_path / "out")
    data = tmp_path / "out" / "rec" / "Data"
    (data / "00000000_cam0_depth.png").write_bytes(b"")
    with pytest.raises(DatasetError, match=r"not named <id>_<device>_<type>_\.png, which the paper's loader needs"):  # fmt: skip
        MultiViewDataset(tmp_path / "out")
    (data / "00000000_cam0_depth.png").unlink()
    extrinsics = tmp_path / "out" / "rec" / "Calibration" / "cam3.extrinsics"
    good = extrinsics.read_text()
    extrinsics.write_text("1 0 0\n0 1 0\n")
    with pytest.raises(DatasetError, match=r"cam3\.extrinsics: \(2, 3\) numbers where 4 rows of 3"):
        MultiViewDataset(tmp_path / "out")
    extrinsics.write_text(good)
    repository = tmp_path / "out" / "device_repository.json"
    good = repository.read_text()
    repository.write_text(json.dumps([{"Device": "cam0"}]))
    with pytest.raises(DatasetError, match=r"device_repository\.json: not a device repository"):
        MultiViewDataset(tmp_path / "out")
    repository.write_text(good)
    assert len(MultiViewDataset(tmp_path / "out")) == 4
    # an export killed before its Data/ was complete
    (tmp_path / "out" / "rec" / "Data").rename(tmp_path / "out" / "rec" / "Data.partial")
    for path in (tmp_path / "out", tmp_path / "out" / "rec"):
        with pytest.raises(DatasetError, match=r"rec: has no Data/ folder \(an unfinished export leaves Data\.partial/\); delete the folder"):  # fmt: skip
            MultiViewDataset(path)


def test_depth_in_millimetres_whatever_the_scale() -> None:
    z = np.array([[0, 1, 4, 5, 15, 65535]], dtype=np.uint16)
    assert np.array_equal(depth_to_mm(z, 0.001), z)
    assert depth_to_mm(z, 0.0001).tolist() == [[0, 0, 0, 1, 2, 6554]]
    assert depth_to_mm(z, 0.002).tolist() == [[0, 2, 8, 10, 30, 65535]]  # clipped
    assert repository_matrix(stream_intrinsics(rig(), "cam0", 640, 360))[0] == (
        pytest.approx(rig()["cameras"]["cam0"]["intrinsics"]["fx"])
    )


def test_a_recording_keeps_the_calibration_it_was_made_with(tmp_path: Path) -> None:
    """Poses written at 4 decimals: no longer what a rig config may hold, still this recording's."""
    doc = rig()
    for c in doc["cameras"].values():
        c["T_rig_camera"] = np.round(c["T_rig_camera"], 4).tolist()
    sess = {"rig": "test", "cameras": CAMERAS}  # no camera infos: the calibration is all there is
    record(tmp_path / "rec", [frameset(np.random.default_rng(1), 0, w=W, h=H)], doc, sess)
    (ws,) = MultiViewDataset(tmp_path / "rec")
    for view in ws.views:
        assert np.array_equal(view.T_rig_camera, doc["cameras"][view.camera]["T_rig_camera"])
        assert view.intrinsics == stream_intrinsics(doc, view.camera, W, H)
    export_ddd(tmp_path / "rec", tmp_path / "out")
    _same(MultiViewDataset(tmp_path / "out")[0], ws)

    with RecordingWriter(tmp_path / "bad", {"rig": "test"}, "cam0: {}\n") as w:
        w.write_set(frameset(np.random.default_rng(1), 0, w=W, h=H))
    with pytest.raises(RecordingError, match=r"calibration\.yaml: has no `cameras` mapping, so it is no rig calibration; restore it"):  # fmt: skip
        MultiViewDataset(tmp_path / "bad")
