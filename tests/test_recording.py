"""Recording synchronised sets from the running service: what a subscriber saw is what was
recorded, a killed recorder leaves only complete sets, a second run resumes, and a full or
read-only disk stops recording while the service goes on publishing."""

from __future__ import annotations

import ast
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from conftest import endpoint, free_port, wait_until

from capture_service.client import CaptureClient, ImageMessage
from capture_service.recording.format import RecordingReader

pytestmark = pytest.mark.slow
CAMERAS = ["cam0", "cam1", "cam2", "cam3"]


def _index_lines(folder: Path) -> int:
    index = folder / "sets.jsonl"
    return index.read_bytes().count(b"\n") if index.exists() else 0


def test_the_recording_holds_what_subscribers_received(service_process, tmp_path: Path):
    folder, port = tmp_path / "rec", free_port()
    received: dict[tuple[str, int], np.ndarray] = {}
    service = service_process(
        "run", "--record", str(folder), "--no-denoise", "--truth", "--duration", "8",
        "--listen", endpoint(port),
    )  # fmt: skip
    assert wait_until(lambda: _index_lines(folder) > 0, 40), service.output[-2000:]
    # connected once the service listens (a peer retries a closed port only now and then)
    with CaptureClient(connect=[endpoint(port)]) as client:
        stream = client.subscribe("capture/mock/*/depth/raw", buffer=512)
        statuses = client.subscribe("capture/mock/status", buffer=8)
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline:
            msg = stream.get(timeout=0.2)
            if isinstance(msg, ImageMessage) and msg.meta["set"] % 5 == 0:  # a sample
                received[(msg.meta["camera"], msg.meta["set"])] = msg.image.copy()
        status = None
        while (m := statuses.get(timeout=2)) is not None:
            status = m.data
            if status["recorder"]["sets_written"] > 0:
                break
        assert service.wait(60) == 0, service.output[-3000:]
    assert status is not None and status["recorder"]["state"] == "recording"
    assert status["recorder"]["folder"] == str(folder)
    assert "recorded" in service.output and "Traceback" not in service.output

    reader = RecordingReader(folder)
    assert sorted(reader.session["cameras"]) == CAMERAS
    assert reader.calibration_yaml and "cam0" in reader.calibration_yaml
    sets = list(reader.sets())
    # the service's own account at the end: every set it published was offered to the
    # recorder (recording from the start), and each offered set is written, or counted as
    # dropped (a disk that fell behind) or skipped (partial); the folder holds those written
    stopped = re.search(r"stopped: (\d+) sets published", service.output)
    assert stopped, service.output[-2000:]
    published = int(stopped.group(1))
    final = ast.literal_eval(service.output.split(f"recording {folder}: ", 1)[1].splitlines()[0])
    assert final["state"] == "finished" and final["sets_offered"] == published > 0, final
    assert final["sets_written"] + final["sets_dropped"] + final["partial_skipped"] == published
    assert len(sets) == final["sets_written"] > 0
    compared = 0
    for s in sets:
        assert not s.partial and sorted(s.cameras) == CAMERAS
        for cam, (depth, ir, truth) in s.load().items():
            assert depth.dtype == np.uint16 and ir.dtype == np.uint8 and truth is not None
            seen = received.get((cam, s.set_id))
            if seen is not None:
                assert np.array_equal(depth, seen)  # the very pixels that were published
                compared += 1
    assert compared >= 10
    ids = [s.set_id for s in sets]
    assert ids == sorted(ids) and len(set(ids)) == len(ids)


def _start_recording(folder: Path, log: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "capture_service", "run", "--record", str(folder),
         "--no-denoise", "--duration", "60", "--listen", endpoint(free_port())],
        stdout=log.open("wb"), stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )  # fmt: skip


def test_a_killed_recorder_leaves_only_complete_sets_and_a_second_run_resumes(tmp_path: Path):
    folder = tmp_path / "rec"
    rng = np.random.default_rng(13)
    counts = []
    for trial in range(3):
        proc = _start_recording(folder, tmp_path / f"run{trial}.log")
        try:
            before = _index_lines(folder)

            def grew(before: int = before) -> bool:
                return _index_lines(folder) > before

            assert wait_until(grew, 60), (tmp_path / f"run{trial}.log").read_text()[-2000:]
            time.sleep(float(rng.uniform(0.1, 1.5)))  # a random moment of the writing
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(30)
        sets = list(RecordingReader(folder).sets())
        for s in sets:  # every listed set is whole and readable
            frames = s.load()
            assert sorted(frames) == CAMERAS
            assert all(
                d.shape == (360, 640) and i.shape == (360, 640) for d, i, _ in frames.values()
            )
        counts.append(len(sets))
    # each run appended its own segment, none overwrote the one before
    assert counts[0] > 0 and counts[0] < counts[1] < counts[2]
    segments = defaultdict(int)
    for s in RecordingReader(folder).sets():
        segments[s.segment] += 1
    assert sorted(segments) == [1, 2, 3]
    info = json.loads(
        subprocess.run(
            [sys.executable, "-m", "capture_service", "record", "info", str(folder)],
            capture_output=True, text=True, check=True, timeout=60,
        ).stdout
    )  # fmt: skip
    assert info["sets"] == counts[2] and info["segments"] == 3 and info["cameras"] == CAMERAS


@contextmanager
def _small_disk(path: Path, size: str, read_only: bool = False) -> Iterator[None]:
    """A tmpfs of `size` at `path` (root only; skipped elsewhere)."""
    path.mkdir()
    options = f"size={size}" + (",ro" if read_only else "")
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True)  # fmt: skip
    if result.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({result.stderr.decode().strip()})")
    try:
        yield
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


@pytest.mark.parametrize("disk", ["low-space guard", "full", "read-only"])
def test_a_full_or_read_only_disk_stops_recording_not_publishing(service_process, tmp_path: Path, disk: str):  # fmt: skip
    mount = tmp_path / "disk"
    size = "1m" if disk == "read-only" else "6m"
    with _small_disk(mount, size, read_only=disk == "read-only"):
        folder = mount / "rec"
        if disk != "read-only":
            folder.mkdir()
        port = free_port()
        args = ["run", "--record", str(folder), "--no-denoise", "--duration", "8",
                "--listen", endpoint(port)]  # fmt: skip
        if disk == "full":  # no guard: the disk fills up
            config = tmp_path / "no-guard.yaml"
            config.write_text("recorder: {min_free_gb: 0}\n")
            args += ["--config", str(config)]
        service = service_process(*args)
        assert wait_until(lambda: "publishing under" in service.output, 40), service.output[-2000:]  # fmt: skip
        with CaptureClient(connect=[endpoint(port)]) as client:
            statuses = client.subscribe("capture/mock/status", buffer=16)
            raw = client.subscribe("capture/mock/cam0/depth/raw", buffer=512)

            def stopped() -> bool:
                m = statuses.get(timeout=0.5)
                return m is not None and m.data["recorder"]["state"] in ("failed", "stopped")

            if disk == "read-only":
                # the folder cannot even be created: the service says so once and goes on
                assert wait_until(lambda: "recording stopped" in service.output, 40), service.output[-2000:]  # fmt: skip
            else:
                assert wait_until(stopped, 40), service.output[-2000:]
            # publishing goes on: frames keep coming after recording stopped, as many as the
            # service says it published meanwhile
            while raw.get(timeout=0) is not None:
                pass
            before = client.status("mock")[0]["cameras"]["cam0"]["published"]
            n = 0
            t_end = time.monotonic() + 2
            while time.monotonic() < t_end:
                n += raw.get(timeout=0.2) is not None
            published = client.status("mock")[0]["cameras"]["cam0"]["published"] - before
            assert published > 0 and n >= 0.9 * published - 2, (n, published)
            assert service.wait(60) == 0, service.output[-3000:]
    out = service.output
    assert "Traceback" not in out
    assert out.count("recording stopped") == 1
    expected = {"low-space guard": "GB free (the guard is 1 GB)", "full": "No space left",
                "read-only": "Read-only file system"}  # fmt: skip
    assert expected[disk] in out, out[-2000:]


def test_a_slow_disk_drops_whole_sets_counted_and_never_holds_up_publishing(service_process, tmp_path: Path):  # fmt: skip
    # the disk takes 3 MB/s where the rig makes about 40: most sets cannot be written
    folder, port, config = tmp_path / "rec", free_port(), tmp_path / "slow.yaml"
    config.write_text("recorder: {max_write_mb_s: 3, queue_sets: 4}\ndenoiser: {enabled: false}\n")
    service = service_process(
        "run", "--config", str(config), "--record", str(folder), "--duration", "9",
        "--listen", endpoint(port),
    )  # fmt: skip
    assert wait_until(lambda: "publishing under" in service.output, 40), service.output[-2000:]
    first = last = None
    with CaptureClient(connect=[endpoint(port)]) as client:
        statuses = client.subscribe("capture/mock/status", buffer=16)
        raw = client.subscribe("capture/mock/cam0/depth/raw", buffer=1024)
        received = 0  # raw frames of cam0 since the first status
        while service.proc.poll() is None:
            got = raw.get(timeout=0.1) is not None
            received += got and first is not None
            while (m := statuses.get(timeout=0)) is not None:
                first, last = first or m.data, m.data
        assert service.wait(60) == 0, service.output[-3000:]
    assert first is not None and last is not None and first is not last, service.output[-2000:]
    rec, sets = last["recorder"], last["sets"]
    assert rec["state"] == "recording" and rec["sets_written"] > 0
    assert rec["sets_dropped"] > rec["sets_written"]  # dropped, and counted
    # the publisher lost (almost) nothing: a writer that held it up would have it drop most
    # sets, as the recorder does; what it published reached the subscriber
    assert sets["published"] > 0 and sets["dropped"] <= 0.01 * sets["published"], sets
    published = last["cameras"]["cam0"]["published"] - first["cameras"]["cam0"]["published"]
    assert published > 0 and received >= 0.9 * published, (received, published)
    # the throttle holds: never more than 3 MB per second of recording
    elapsed = last["uptime_s"]
    assert rec["bytes"] <= 3e6 * elapsed * 1.1 + 3e6
    for s in RecordingReader(folder).sets():  # what was written is whole
        assert not s.partial and sorted(s.load()) == CAMERAS
