"""Recording format v2 (zstd-compressed NPY images) and v1 (PNG): what the service's recorder
writes reads back pixel for pixel through every reader (replay, the dataset reader, export-ddd),
`record info` names the version, and a damaged image is one clear line naming the file."""

from __future__ import annotations

import io
import json
import logging
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import endpoint, free_port, wait_until

from capture_service import cli
from capture_service.config import RecorderConfig, default_mock_config, parse_config
from capture_service.denoise.stage import WORKER_NICE
from capture_service.errors import ConfigError
from capture_service.frames import FrameSet
from capture_service.recording.dataset import MultiViewDataset
from capture_service.recording.export_ddd import export_ddd
from capture_service.recording.format import (
    FORMAT_V1,
    FORMAT_V2,
    RecordingError,
    RecordingReader,
    RecordingWriter,
    encode_image,
    read_image,
    zstd,
)
from capture_service.recording.recorder import (
    MAX_QUEUE_BYTES,
    MIN_QUEUE_SETS,
    RECORDER_NICE,
    Recorder,
    queue_length,
)
from capture_service.service import CaptureService
from capture_service.sources.base import SourceFinished
from capture_service.sources.replay import ReplayConductor

CAMERAS = ["cam0", "cam1", "cam2", "cam3"]
SETS = 6


class Rig:
    """One short run of the service on the mock rig (truth on, denoiser off), recording in
    format 2; the sets it handed its recorder; and the same sets through a v1 (PNG) Recorder."""

    def __init__(self, root: Path) -> None:
        self.v2, self.v1 = root / "v2", root / "v1"
        self.offered: dict[int, FrameSet] = {}
        self.encoder_nice: list[int] = []
        config = default_mock_config()
        config.mock.truth = True
        config.denoiser.enabled = False
        config.recorder.enabled, config.recorder.directory = True, self.v2
        service = CaptureService(config, listen=[endpoint(free_port())])
        original = Recorder.submit

        def submit(recorder: Recorder, fs: FrameSet) -> None:
            if not fs.missing:  # the sets a recorder records (no allow_partial)
                self.offered[fs.set_id] = fs
            original(recorder, fs)

        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(Recorder, "submit", submit)
            service.start()
            try:
                rec = service.recording.recorder
                assert rec is not None
                self.queue_sets, self.codec = rec.queue_sets, rec.codec
                self.record_truth = rec._writer.record_truth
                assert wait_until(lambda: rec.status()["sets_written"] >= SETS, 90)
                # the writer's encoder threads, at their priority
                pool = rec._writer._pool
                self.encoder_nice = [
                    os.getpriority(os.PRIO_PROCESS, t.native_id)
                    for t in list(pool._threads)
                    if t.native_id is not None
                ]
            finally:
                service.close()
        self.session = RecordingReader(self.v2).session
        # the same sets, in format 1, by the real recorder
        v1 = Recorder(
            self.v1, {"rig": "mock", "cameras": self.session["cameras"]}, codec="png",
            queue_sets=len(self.offered),
        )  # fmt: skip
        for set_id in sorted(self.offered):
            v1.submit(self.offered[set_id])
        v1.close()
        assert v1.status()["sets_written"] == len(self.offered), str(v1.status())


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Rig:
    return Rig(tmp_path_factory.mktemp("codec"))


def _same_as_offered(rig: Rig, folder: Path) -> int:
    """Every set of `folder` holds the very pixels the service offered its recorder."""
    n = 0
    for s in RecordingReader(folder).sets():
        fs = rig.offered[s.set_id]
        for cam, (depth, ir, truth) in s.load().items():
            frame = fs.frames[cam]
            assert depth.dtype == np.uint16 and ir.dtype == np.uint8 and truth is not None
            assert depth.flags.writeable and ir.flags.writeable
            assert np.array_equal(depth, frame.depth) and np.array_equal(ir, frame.ir)
            assert np.array_equal(truth, frame.truth)
        n += 1
    return n


def test_the_service_records_format_2_by_default_and_it_reads_back_pixel_for_pixel(rig: Rig):
    assert rig.codec == "zstd" and RecorderConfig().codec == "zstd"
    reader = RecordingReader(rig.v2)
    assert reader.format == FORMAT_V2 and reader.codec == "zstd"
    names = {p.name.split("_", 2)[2] for p in rig.v2.glob("seg-0001/0*")}
    assert names == {"depth.npy.zst", "ir.npy.zst", "truth.npy.zst"}
    assert _same_as_offered(rig, rig.v2) >= SETS
    # each file is a standard zstd frame of a standard NPY file: no reader of ours needed
    first = next(reader.sets())
    path = rig.v2 / first.cameras["cam1"]["depth"]
    array = np.load(io.BytesIO(zstd.decompress(path.read_bytes())), allow_pickle=False)
    assert array.dtype == np.dtype("<u2") and array.shape == (360, 640)
    assert np.array_equal(array, rig.offered[first.set_id].frames["cam1"].depth)


def test_format_1_png_still_reads_and_resumes_in_its_own_version(rig: Rig, tmp_path: Path):
    reader = RecordingReader(rig.v1)
    assert reader.format == FORMAT_V1 and reader.codec == "png"
    assert all(p.suffix == ".png" for p in rig.v1.glob("seg-0001/0*"))
    assert cv2.imread(str(next(rig.v1.glob("seg-0001/*_depth.png"))), cv2.IMREAD_UNCHANGED) is not None  # fmt: skip
    assert _same_as_offered(rig, rig.v1) == len(rig.offered)
    # a writer asked for zstd goes on in the folder's version: one folder, one image format
    sets = sorted(rig.offered)
    folder = tmp_path / "resumed"
    with RecordingWriter(folder, {"rig": "mock"}, codec="png") as w:
        w.write_set(rig.offered[sets[0]])
    with RecordingWriter(folder, {"rig": "mock"}, codec="zstd") as w:
        assert (w.format, w.codec) == (FORMAT_V1, "png")
        w.write_set(rig.offered[sets[1]])
    assert not list(folder.rglob("*.zst"))
    assert [s.segment for s in RecordingReader(folder).sets()] == [1, 2]


def test_the_clean_depth_is_recorded_only_when_it_is_asked_for(rig: Rig, tmp_path: Path):
    assert rig.record_truth  # mock.truth (--truth) was on
    # the mock's frames always carry it (the live denoising error); without --truth the
    # service's recorder leaves it out, a third less to encode
    with RecordingWriter(tmp_path / "rec", {"rig": "mock"}, record_truth=False) as w:
        w.write_set(rig.offered[min(rig.offered)])
    assert not list((tmp_path / "rec").rglob("*truth*"))
    (s,) = RecordingReader(tmp_path / "rec").sets()
    assert all(truth is None for _, _, truth in s.load().values())


def test_replay_reads_both_versions_pixel_for_pixel(rig: Rig):
    for folder in (rig.v2, rig.v1):
        expected = [s.set_id for s in RecordingReader(folder).sets()]
        conductor = ReplayConductor(folder, CAMERAS, speed=0, loop=False)
        played = []
        try:
            conductor.start()
            while True:
                try:
                    frames = {cam: conductor.take(cam, 10.0) for cam in CAMERAS}
                except SourceFinished:
                    break
                set_id = frames["cam0"].recorded_set
                assert set_id is not None
                fs = rig.offered[set_id]
                for cam, frame in frames.items():
                    assert np.array_equal(frame.depth, fs.frames[cam].depth)
                    assert np.array_equal(frame.ir, fs.frames[cam].ir)
                    assert np.array_equal(frame.truth, fs.frames[cam].truth)
                played.append(set_id)
        finally:
            conductor.close()
        assert played == expected


def test_the_dataset_reader_and_export_ddd_read_both_versions(rig: Rig, tmp_path: Path):
    for folder in (rig.v2, rig.v1):
        ds = MultiViewDataset(folder)
        ids = [s.set_id for s in RecordingReader(folder).sets()]
        assert len(ds) == len(ids)
        for i, set_id in enumerate(ids):
            fs = rig.offered[set_id]
            for view in ds[i].views:
                frame = fs.frames[view.camera]
                # the mock's depth is in millimetres already: the same values
                assert np.array_equal(view.depth, frame.depth)
                assert np.array_equal(view.ir, frame.ir)
                assert np.array_equal(view.truth, frame.truth)
        out = tmp_path / f"ddd-{folder.name}"
        summary = export_ddd(folder, out)
        assert summary.sets_written == len(ids)
        data = out / folder.name / "Data"
        assert {p.suffix for p in data.iterdir()} == {".png"}  # the paper's layout: PNG
        for position, set_id in enumerate(ids):
            fs = rig.offered[set_id]
            for cam in CAMERAS:
                stem = data / f"{position:08d}_{cam}"
                depth = cv2.imread(f"{stem}_depth_.png", cv2.IMREAD_UNCHANGED)
                color = cv2.imread(f"{stem}_color_.png", cv2.IMREAD_UNCHANGED)
                truth = cv2.imread(f"{stem}_truth_.png", cv2.IMREAD_UNCHANGED)
                assert np.array_equal(depth, fs.frames[cam].depth)
                assert color.shape == (360, 640, 3)
                assert all(np.array_equal(color[..., c], fs.frames[cam].ir) for c in range(3))
                assert np.array_equal(truth, fs.frames[cam].truth)


def test_record_info_names_the_version_and_codec(rig: Rig, capsys: pytest.CaptureFixture[str]):
    for folder, version, codec in ((rig.v2, 2, "zstd"), (rig.v1, 1, "png")):
        assert cli.main(["record", "info", str(folder)]) == 0
        info = json.loads(capsys.readouterr().out)
        assert (info["format"], info["version"], info["codec"]) == (
            f"capture-service/recording/{version}", version, codec,
        )  # fmt: skip
        assert info["sets"] == len(list(RecordingReader(folder).sets())) and info["cameras"] == CAMERAS  # fmt: skip


def _damaged_copy(rig: Rig, tmp_path: Path) -> tuple[Path, Path, int]:
    """A copy of the v2 recording whose second set has a truncated depth image of cam2."""
    folder = tmp_path / "damaged"
    shutil.copytree(rig.v2, folder)
    sets = list(RecordingReader(folder).sets())
    bad = sets[1]
    path = folder / bad.cameras["cam2"]["depth"]
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # what a power loss mid-writeback can leave
    return folder, path, bad.set_id


def test_a_truncated_image_is_one_line_naming_the_file_and_other_sets_still_read(
    rig: Rig, tmp_path: Path, caplog: pytest.LogCaptureFixture, capsys: pytest.CaptureFixture[str]
):
    folder, path, bad_id = _damaged_copy(rig, tmp_path)
    sets = list(RecordingReader(folder).sets())
    with pytest.raises(RecordingError) as err:
        sets[1].load()
    message = str(err.value)
    assert "\n" not in message and message.startswith(f"{path}: not a readable image")
    assert f"set {bad_id}" in message and "truncated" in message
    for s in sets[:1] + sets[2:]:  # the others are whole
        assert sorted(s.load()) == CAMERAS

    # replay skips that set with a warning naming the file, and plays every other
    caplog.set_level(logging.WARNING, logger="capture_service.sources.replay")
    conductor = ReplayConductor(folder, CAMERAS, speed=0, loop=False)
    played = []
    try:
        conductor.start()
        while True:
            try:
                played.append(conductor.take("cam0", 10.0).recorded_set)
                for cam in CAMERAS[1:]:
                    conductor.take(cam, 10.0)
            except SourceFinished:
                break
    finally:
        conductor.close()
    assert played == [s.set_id for s in sets if s.set_id != bad_id]
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and str(path) in warnings[0] and "truncated" in warnings[0]

    # the dataset reader names it when that set is read
    ds = MultiViewDataset(folder)
    with pytest.raises(RecordingError, match="truncated"):
        ds[1]
    assert len(ds[0].views) == len(ds[2].views) == 4

    # export-ddd stops with one line naming the file, no traceback, and leaves nothing
    out = tmp_path / "ddd"
    assert cli.main(["export-ddd", str(folder), str(out)]) == 2
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if "error:" in line]
    assert len(errors) == 1 and str(path) in errors[0] and "truncated" in errors[0], err
    assert "Traceback" not in err
    assert not (out / folder.name).exists()


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        (b"", "truncated"),
        (b"not an image at all", "not zstd data"),
        (encode_image(np.zeros((4, 5), np.uint16)) + b"x", "1 bytes follow the zstd frame"),
        (encode_image(np.zeros((4, 5), np.uint8)), r"a uint8 \(4, 5\) image where \(H, W\) uint16"),
        (encode_image(np.zeros((2, 4, 5), np.uint16)), r"\(2, 4, 5\) array, not \(H, W\)"),
    ],
)
def test_every_kind_of_damage_is_named(tmp_path: Path, content: bytes, problem: str):
    path = tmp_path / "00000001_cam0_depth.npy.zst"
    path.write_bytes(content)
    with pytest.raises(RecordingError, match=problem) as err:
        read_image(path, np.uint16, "set 1")
    assert str(err.value).startswith(str(path)) and "\n" not in str(err.value)
    with pytest.raises(RecordingError, match="missing or not a readable image"):
        read_image(tmp_path / "00000002_cam0_depth.npy.zst", np.uint16)


def test_the_queue_holds_a_second_of_sets_and_the_encoders_outrank_the_denoiser(rig: Rig):
    # 4 cameras at 30 fps, every set: one second of sets
    assert rig.queue_sets == 30
    assert queue_length(1.0, 30 / 2, 10**6) == 15  # --every 2
    assert queue_length(0.01, 30, 10**6) == MIN_QUEUE_SETS
    assert queue_length(1.0, 90, MAX_QUEUE_BYTES // 20) == 20  # a memory bound for big sets
    assert queue_length(1.0, 30, 10**6, fixed=16) == 16  # recorder.queue_sets
    # the recorder's threads run below capture and above the denoise workers
    assert 0 < RECORDER_NICE < WORKER_NICE
    if os.getpriority(os.PRIO_PROCESS, 0) <= RECORDER_NICE:  # not where the tests run niced
        assert rig.encoder_nice and set(rig.encoder_nice) == {RECORDER_NICE}


def test_the_codec_option_is_checked():
    assert parse_config("recorder: {codec: png}\n").recorder.codec == "png"
    with pytest.raises(ConfigError, match="codec"):
        parse_config("recorder: {codec: lz4}\n")
