"""The recording format: lossless round trip, partial sets, resume, torn index lines, kill -9."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from capture_service.frames import Frame, FrameSet, Intrinsics
from capture_service.recording.format import (
    FORMAT,
    FORMAT_V1,
    RecordingError,
    RecordingReader,
    RecordingWriter,
)

CAMERAS = ["cam0", "cam1"]
H, W = 48, 64
INTR = Intrinsics(width=W, height=H, fx=50.0, fy=50.0, cx=31.5, cy=23.5)
SESSION = {"rig": "test", "cameras": CAMERAS}


def _frameset(
    rng: np.random.Generator,
    set_id: int,
    truth: bool = True,
    missing: tuple[str, ...] = (),
) -> FrameSet:
    frames = {}
    for i, cam in enumerate(c for c in CAMERAS if c not in missing):
        depth = rng.integers(0, 65536, (H, W), dtype=np.uint16)
        depth[rng.random((H, W)) < 0.2] = 0  # invalid pixels
        depth[0, 0] = 65535
        t = 1_000_000_000 + set_id * 33_333_333
        frames[cam] = Frame(
            camera=cam,
            serial=f"SN{i}",
            depth=depth,
            ir=rng.integers(0, 256, (H, W), dtype=np.uint8),
            depth_scale=0.001,
            frame_number=100 + set_id,
            t_device_ns=t + 7,
            t_global_ns=t + i * 1_000 + set_id,
            t_host_ns=t + 5_000_000,
            intrinsics=INTR,
            truth=rng.integers(0, 65536, (H, W), dtype=np.uint16) if truth else None,
        )
    return FrameSet(
        set_id=set_id,
        t_sync_ns=1_000_000_000 + set_id * 33_333_333,
        frames=frames,
        missing=list(missing),
    )


def _files(folder: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


@pytest.mark.parametrize(("codec", "fmt", "ext"), [("zstd", FORMAT, ".npy.zst"), ("png", FORMAT_V1, ".png")])  # fmt: skip
def test_round_trip_is_pixel_exact_and_documents_every_field(tmp_path: Path, codec: str, fmt: str, ext: str) -> None:  # fmt: skip
    rng = np.random.default_rng(1)
    folder = tmp_path / "rec"
    written = [_frameset(rng, i, truth=i != 1) for i in (3, 4, 5)]
    with RecordingWriter(folder, SESSION, calibration_yaml="cam0: {}\n", codec=codec) as w:
        assert w.segment == 1 and w.codec == codec
        n_bytes = sum(w.write_set(fs) for fs in written)
        assert w.sets_written == 3
    reader = RecordingReader(folder)
    assert reader.session["format"] == fmt and reader.session["rig"] == "test"
    assert "created" in reader.session and reader.calibration_yaml == "cam0: {}\n"
    images = sum(p.stat().st_size for p in folder.glob(f"seg-0001/*{ext}"))
    assert n_bytes == images + (folder / "sets.jsonl").stat().st_size

    sets = list(reader.sets())
    assert [s.set_id for s in sets] == [3, 4, 5]
    for fs, rec in zip(written, sets, strict=True):
        assert (rec.segment, rec.t_sync_ns, rec.skew_ns) == (1, fs.t_sync_ns, fs.skew_ns)
        assert not rec.partial and rec.missing == []
        loaded = rec.load()
        assert sorted(loaded) == CAMERAS
        for cam, (depth, ir, truth) in loaded.items():
            frame = fs.frames[cam]
            assert depth.dtype == np.uint16 and ir.dtype == np.uint8
            assert np.array_equal(depth, frame.depth) and np.array_equal(ir, frame.ir)
            if frame.truth is None:
                assert truth is None and rec.cameras[cam]["truth"] is None
            else:
                assert truth is not None and truth.dtype == np.uint16
                assert np.array_equal(truth, frame.truth)
            meta = rec.cameras[cam]
            assert meta["frame"] == frame.frame_number and meta["depth_scale"] == 0.001
            assert (meta["t_device_ns"], meta["t_global_ns"], meta["t_host_ns"]) == (
                frame.t_device_ns,
                frame.t_global_ns,
                frame.t_host_ns,
            )
            assert meta["depth"] == f"seg-0001/{fs.set_id:08d}_{cam}_depth{ext}"
            assert meta["ir"] == f"seg-0001/{fs.set_id:08d}_{cam}_ir{ext}"

    info = reader.info()
    assert (info["format"], info["codec"]) == (fmt, codec)
    assert info["sets"] == 3 and info["segments"] == 1 and info["cameras"] == CAMERAS
    assert info["duration_s"] == pytest.approx(2 * 33_333_333 / 1e9)
    assert info["partial"] == 0 and info["size_bytes"] == sum(map(len, _files(folder).values()))
    assert info["skew_ns_p50"] == 1_000 and info["skew_ns_max"] == 1_000
    segment = json.loads((folder / "seg-0001" / "segment.json").read_text())
    assert segment["segment"] == 1 and segment["session"] == SESSION and "started" in segment


def test_partial_sets_are_skipped_unless_allowed(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    with RecordingWriter(tmp_path / "a", SESSION) as w:
        assert w.write_set(_frameset(rng, 0, missing=("cam1",))) == 0
        assert w.write_set(_frameset(rng, 1)) > 0
        assert w.sets_written == 1
    assert [s.set_id for s in RecordingReader(tmp_path / "a").sets()] == [1]
    assert not list((tmp_path / "a" / "seg-0001").glob("00000000_*"))

    with RecordingWriter(tmp_path / "b", SESSION, allow_partial=True) as w:
        fs = _frameset(rng, 0, missing=("cam1",))
        fs.frames["cam0"].frame_number = np.int64(7)  # type: ignore[assignment]  # what SDKs hand
        assert w.write_set(fs) > 0
    reader = RecordingReader(tmp_path / "b")
    (s,) = reader.sets()
    assert s.cameras["cam0"]["frame"] == 7
    assert s.partial and s.missing == ["cam1"] and sorted(s.cameras) == ["cam0"]
    assert sorted(s.load()) == ["cam0"] and reader.info()["partial"] == 1


def test_resume_appends_a_new_segment_and_keeps_the_old_one(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    folder = tmp_path / "rec"
    with RecordingWriter(folder, SESSION, calibration_yaml="a: 1\n") as w:
        for i in range(2):
            w.write_set(_frameset(rng, i))
    before = _files(folder)
    other = {**SESSION, "rig": "other", "format": "ignored"}  # reserved keys are the writer's
    with RecordingWriter(folder, other, calibration_yaml="a: 2\n") as w:
        assert w.segment == 2
        for i in range(2):  # set ids restart: another segment, other file names
            w.write_set(_frameset(rng, i))
    after = _files(folder)
    assert all(after[name] == data for name, data in before.items() if name != "sets.jsonl")
    assert after["sets.jsonl"].startswith(before["sets.jsonl"])

    reader = RecordingReader(folder)
    assert [(s.segment, s.set_id) for s in reader.sets()] == [(1, 0), (1, 1), (2, 0), (2, 1)]
    assert all(len(s.load()) == 2 for s in reader.sets())
    assert reader.session["rig"] == "test" and reader.calibration_yaml == "a: 1\n"
    seg2 = json.loads((folder / "seg-0002" / "segment.json").read_text())
    assert seg2["segment"] == 2 and seg2["session"] == {"rig": "other", "cameras": CAMERAS}
    assert (folder / "seg-0002" / "calibration.yaml").read_text() == "a: 2\n"
    assert reader.info()["segments"] == 2 and reader.info()["sets"] == 4


def test_temporary_files_are_never_listed_nor_left_behind(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    folder = tmp_path / "rec"
    with RecordingWriter(folder, SESSION) as w:
        w.write_set(_frameset(rng, 0))
        # what a writer killed mid-image leaves
        (folder / "seg-0001" / "00000001_cam0_depth.npy.zst.tmp").write_bytes(b"half")
    assert not [p for p in folder.rglob("*.tmp") if p.name != "00000001_cam0_depth.npy.zst.tmp"]
    for s in RecordingReader(folder).sets():
        for cam in s.cameras.values():
            assert not any(str(cam[k]).endswith(".tmp") for k in ("depth", "ir", "truth"))


def test_a_failed_write_leaves_no_trace_and_propagates(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    rng = np.random.default_rng(5)
    folder = tmp_path / "rec"
    w = RecordingWriter(folder, SESSION)
    w.write_set(_frameset(rng, 0))
    index = (folder / "sets.jsonl").read_bytes()
    real_replace, calls = os.replace, []

    def flaky_replace(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
        calls.append(dst)
        if len(calls) == 4:  # the second camera's depth image
            raise OSError(28, "No space left on device")
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", flaky_replace)
    with pytest.raises(OSError, match="No space"):
        w.write_set(_frameset(rng, 1))
    monkeypatch.undo()
    assert (folder / "sets.jsonl").read_bytes() == index
    assert not list(folder.rglob("00000001_*"))  # neither images nor temporary files
    w.write_set(_frameset(rng, 2))  # the writer goes on after the error
    w.close()
    w.close()  # idempotent
    assert [s.set_id for s in RecordingReader(folder).sets()] == [0, 2]
    with pytest.raises(ValueError, match="closed"):
        w.write_set(_frameset(rng, 3))


def test_a_torn_last_line_is_ignored_and_repaired_on_resume(tmp_path: Path) -> None:
    rng = np.random.default_rng(6)
    folder = tmp_path / "rec"
    with RecordingWriter(folder, SESSION) as w:
        for i in range(2):
            w.write_set(_frameset(rng, i))
    index = folder / "sets.jsonl"
    with index.open("ab") as f:
        f.write(b'{"segment": 1, "set": 2, "t_sync')  # a crash mid-append
    assert [s.set_id for s in RecordingReader(folder).sets()] == [0, 1]
    index.write_bytes(index.read_bytes() + b"\x00\x00\x00\n")  # a last line of garbage
    assert [s.set_id for s in RecordingReader(folder).sets()] == [0, 1]

    with RecordingWriter(folder, SESSION) as w:
        w.write_set(_frameset(rng, 0))
    sets = list(RecordingReader(folder).sets())
    assert [(s.segment, s.set_id) for s in sets] == [(1, 0), (1, 1), (2, 0)]


def test_a_malformed_middle_line_names_its_number(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    folder = tmp_path / "rec"
    with RecordingWriter(folder, SESSION) as w:
        for i in range(3):
            w.write_set(_frameset(rng, i))
    index = folder / "sets.jsonl"
    lines = index.read_bytes().splitlines(keepends=True)
    index.write_bytes(lines[0] + b"{not json\n" + lines[2])
    with pytest.raises(RecordingError, match=r"sets\.jsonl:2: line 2 is not valid JSON"):
        list(RecordingReader(folder).sets())
    index.write_bytes(lines[0] + b'{"segment": 1}\n' + lines[2])
    with pytest.raises(RecordingError, match="line 2 has no int 'set'"):
        list(RecordingReader(folder).sets())


def test_unreadable_recordings_are_errors_that_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match=r"no session\.json"):
        RecordingReader(tmp_path)
    (tmp_path / "session.json").write_text(json.dumps({"format": "capture-service/recording/9"}))
    with pytest.raises(RecordingError, match=r"session\.json: format .*recording/9"):
        RecordingReader(tmp_path)
    with pytest.raises(RecordingError, match="recording/9"):
        RecordingWriter(tmp_path, SESSION)  # never appends to another format

    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(RecordingError, match="not empty and holds no recording"):
        RecordingWriter(other, SESSION)

    rng = np.random.default_rng(8)
    folder = tmp_path / "rec"
    with RecordingWriter(folder, SESSION) as w:
        w.write_set(_frameset(rng, 0))
    (folder / "seg-0001" / "00000000_cam1_ir.npy.zst").unlink()
    (s,) = RecordingReader(folder).sets()
    with pytest.raises(RecordingError, match=r"00000000_cam1_ir\.npy\.zst: missing or not a readable"):  # fmt: skip
        s.load()


def test_writer_refuses_what_would_overwrite_or_mislabel(tmp_path: Path) -> None:
    rng = np.random.default_rng(9)
    folder = tmp_path / "rec"
    with RecordingWriter(folder, SESSION) as w:
        w.write_set(_frameset(rng, 5))
        with pytest.raises(ValueError, match="set ids must increase"):
            w.write_set(_frameset(rng, 5))
        bad = _frameset(rng, 6)
        bad.frames["cam0"].ir = bad.frames["cam0"].ir.astype(np.uint16)
        with pytest.raises(ValueError, match="ir image must be"):
            w.write_set(bad)
        if os.name == "posix":
            with pytest.raises(RecordingError, match="another writer is recording"):
                RecordingWriter(folder, SESSION)
    assert [s.set_id for s in RecordingReader(folder).sets()] == [5]


def test_fsync_is_rate_limited(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(10)
    real_fsync, synced = os.fsync, []

    def counting_fsync(fd: int) -> None:
        synced.append(fd)
        real_fsync(fd)

    w = RecordingWriter(tmp_path / "slow", SESSION, fsync_every_s=3600)
    monkeypatch.setattr(os, "fsync", counting_fsync)
    for i in range(5):
        w.write_set(_frameset(rng, i))
    assert not synced
    w.flush()
    assert synced
    w.close()

    w = RecordingWriter(tmp_path / "eager", SESSION, fsync_every_s=0)
    synced.clear()
    for i in range(3):
        w.write_set(_frameset(rng, i))
    assert len(synced) >= 3
    w.close()


# Writes sets as fast as it can until it is killed.
_WRITER = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    import numpy as np
    from capture_service.frames import Frame, FrameSet, Intrinsics
    from capture_service.recording.format import RecordingWriter

    rng = np.random.default_rng(int(sys.argv[2]))
    intr = Intrinsics(width=160, height=120, fx=100.0, fy=100.0, cx=79.5, cy=59.5)
    w = RecordingWriter(Path(sys.argv[1]), {"rig": "kill"}, fsync_every_s=0.05)
    i = 0
    while True:
        frames = {}
        for cam in ("cam0", "cam1"):
            frames[cam] = Frame(
                cam, "SN", rng.integers(0, 65536, (120, 160), dtype=np.uint16),
                rng.integers(0, 256, (120, 160), dtype=np.uint8), 0.001, i, i, i, i, intr,
                truth=rng.integers(0, 65536, (120, 160), dtype=np.uint16),
            )
        w.write_set(FrameSet(set_id=i, t_sync_ns=i, frames=frames))
        i += 1
    """
)


def _has_set_of(index: Path, segment: int) -> bool:
    if not index.exists():
        return False
    for line in index.read_bytes().split(b"\n")[:-1]:  # complete lines only
        try:
            if json.loads(line)["segment"] == segment:
                return True
        except ValueError:
            continue
    return False


@pytest.mark.skipif(os.name != "posix", reason="SIGKILL")
def test_kill_9_leaves_only_complete_sets(tmp_path: Path) -> None:
    rnd = random.Random(1234)
    folder = tmp_path / "rec"
    index = folder / "sets.jsonl"
    counts = []
    for trial in range(3):  # the second and third trial resume what the killed one left
        log = tmp_path / f"writer{trial}.log"
        with log.open("wb") as out:
            proc = subprocess.Popen(
                [sys.executable, "-c", _WRITER, str(folder), str(trial)],
                stdout=out,
                stderr=subprocess.STDOUT,
            )
        try:
            deadline = time.monotonic() + 30
            while not _has_set_of(index, trial + 1):
                assert proc.poll() is None, log.read_text()
                assert time.monotonic() < deadline, log.read_text()
                time.sleep(0.01)
            time.sleep(rnd.uniform(0.3, 1.5))  # a random moment of the writing
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
        sets = list(RecordingReader(folder).sets())
        for s in sets:  # every listed set is whole and decodes
            loaded = s.load()
            assert sorted(loaded) == ["cam0", "cam1"]
            for depth, ir, truth in loaded.values():
                assert depth.shape == ir.shape == (120, 160) and truth is not None
        counts.append(len(sets))
        assert sorted({s.segment for s in sets}) == list(range(1, trial + 2))
    assert 0 < counts[0] < counts[1] < counts[2]
