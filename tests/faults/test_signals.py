"""Stopping a recording service by signal: SIGTERM and SIGINT end it cleanly (exit 0) with
every listed set complete and nothing queued lost. (SIGKILL at random moments, and resuming
after it: tests/test_recording.py.)"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from conftest import endpoint, free_port, wait_until

from capture_service.recording.format import RecordingReader

pytestmark = pytest.mark.slow
CAMERAS = ["cam0", "cam1", "cam2", "cam3"]


def _listed(folder: Path) -> int:
    index = folder / "sets.jsonl"
    return index.read_bytes().count(b"\n") if index.exists() else 0


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=lambda s: s.name)
def test_a_signal_during_recording_leaves_only_complete_sets(service_process, tmp_path: Path, sig):  # fmt: skip
    folder = tmp_path / "rec"
    service = service_process("record", str(folder), "--duration", "60", "--listen", endpoint(free_port()))  # fmt: skip
    assert wait_until(lambda: _listed(folder) >= 10, 60), service.output[-2000:]
    service.proc.send_signal(sig)
    code = service.proc.wait(60)
    sets = list(RecordingReader(folder).sets())
    for s in sets:
        frames = s.load()
        assert sorted(frames) == CAMERAS
        assert all(d.shape == (360, 640) and i.shape == (360, 640) for d, i, _ in frames.values())
    assert code == 0, service.output[-3000:]
    out = service.output
    assert f"received {sig.name}, shutting down" in out and "Traceback" not in out
    # what the recorder said it wrote is what the index lists: the queue was written out
    written = re.findall(r"'sets_written': (\d+)", out)
    assert written and int(written[-1]) == len(sets)


def test_sigusr1_prints_every_threads_stack_and_the_service_goes_on(service_process):
    """What an operator (and a test that finds the service hung) asks of a process that does
    not stop: where each thread is. The service keeps running and still stops cleanly."""
    service = service_process("run", "--no-denoise", "--duration", "60", "--listen", endpoint(free_port()))  # fmt: skip
    assert wait_until(lambda: "publishing under" in service.output, 60), service.output[-2000:]
    service.proc.send_signal(signal.SIGUSR1)
    # the dispatch thread's frames are among them (the dump is written a thread at a time)
    assert wait_until(lambda: "in _dispatch" in service.output, 10), service.output[-3000:]
    out = service.output
    assert re.search(r"Thread 0x[0-9a-f]+ \(most recent call first\)", out), out[-2000:]
    assert service.proc.poll() is None
    service.proc.send_signal(signal.SIGINT)
    assert service.proc.wait(30) == 0, service.output[-2000:]


def test_a_signal_that_reaches_another_thread_still_stops_the_service_at_once(tmp_path: Path):
    """The kernel may hand SIGINT to any thread that does not block it (Zenoh's, the render
    workers). Here the main thread blocks it, so it always lands elsewhere: the service must
    still stop within a second, not when its --duration of a minute is over."""
    script = tmp_path / "blocked_main.py"
    script.write_text(
        textwrap.dedent(f"""
        import signal, sys, time
        from capture_service.config import default_mock_config
        from capture_service.service import CaptureService

        config = default_mock_config(2)
        config.denoiser.enabled = False
        service = CaptureService(config, listen=["{endpoint(free_port())}"])
        signal.signal(signal.SIGINT, lambda signum, frame: service.stop())
        service.start()
        signal.pthread_sigmask(signal.SIG_BLOCK, {{signal.SIGINT}})  # threads started above keep it
        print("waiting", flush=True)
        t0 = time.monotonic()
        service.wait(60)
        print(f"stopped after {{time.monotonic() - t0:.2f}} s", flush=True)
        service.close()
    """)
    )
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "waiting"
        time.sleep(1.0)
        sent = time.monotonic()
        proc.send_signal(signal.SIGINT)
        line = proc.stdout.readline()
        took = time.monotonic() - sent
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert line.startswith("stopped after"), line
    assert took < 2.0, f"the signal waited {took:.1f} s for the main thread"
