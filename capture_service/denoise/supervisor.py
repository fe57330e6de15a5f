"""The denoiser in its own process (`denoiser.isolation: process`), supervised by the service.

An inference engine is native code: a crash there (a segfault in a GPU driver or an engine
bug) would take capture, publishing and recording down with it if it ran in the service's
process. Isolated, the network runs in a stand-alone denoise worker (`capture-service
denoise`) that the service starts, connected to the service's own endpoint; when it dies the
service logs its exit status, starts it again after a back-off, and counts the restarts in
its status. Raw streams never notice.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from capture_service.config import DenoiserConfig
from capture_service.denoise import SHIPPED_MODEL
from capture_service.denoise.stage import WORKER_NICE

__all__ = [
    "BACKOFF_INITIAL_S",
    "BACKOFF_MAX_S",
    "HEALTHY_AFTER_S",
    "WorkerSupervisor",
    "worker_command",
]

log = logging.getLogger(__name__)

BACKOFF_INITIAL_S = 1.0
BACKOFF_MAX_S = 30.0
HEALTHY_AFTER_S = 60.0  # a worker that ran this long starts the back-off afresh


def worker_command(config: DenoiserConfig, endpoint: str, prefix: str, rig: str) -> list[str]:
    """The stand-alone worker's command line for a denoiser config."""
    model = Path(config.model) if config.model is not None else SHIPPED_MODEL
    argv = [
        sys.executable, "-m", "capture_service", "denoise", "--connect", endpoint,
        "--prefix", prefix, "--rig", rig, "--model", str(model), "--engine", config.engine,
        "--precision", config.precision, "--providers", ",".join(config.providers),
        "--threads", str(config.threads or 1), "--nice", str(WORKER_NICE),
        "--parent-pid", str(os.getpid()),
    ]  # fmt: skip
    return argv


class WorkerSupervisor:
    """Runs `argv` and starts it again whenever it exits, until `close()`."""

    def __init__(self, argv: list[str], log_path: Path | None = None) -> None:
        self.argv = argv
        self.restarts = 0
        self.last_exit: int | None = None
        self.pid: int | None = None
        self._proc: subprocess.Popen[bytes] | None = None
        self._started = 0.0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._log_path = log_path
        self._thread = threading.Thread(target=self._run, name="denoise-supervisor", daemon=True)
        self._thread.start()

    def _spawn(self) -> subprocess.Popen[bytes]:
        # the worker logs to the service's stderr (its lines name their logger), unless a
        # file is given
        out: Any = open(self._log_path, "ab") if self._log_path else None  # noqa: SIM115
        try:
            return subprocess.Popen(
                self.argv, stdin=subprocess.DEVNULL, stdout=out, stderr=out,
                env=dict(os.environ, PYTHONUNBUFFERED="1"),
            )  # fmt: skip
        finally:
            if out is not None:
                out.close()

    def _run(self) -> None:
        delay = BACKOFF_INITIAL_S
        while not self._stop.is_set():
            with self._lock:
                if self._stop.is_set():
                    return
                try:
                    self._proc = self._spawn()
                except OSError as exc:
                    log.error("denoise worker: cannot start %s: %s", self.argv[0], exc)
                    self._proc = None
                self.pid = self._proc.pid if self._proc else None
                self._started = time.monotonic()
            if self._proc is not None:
                log.info("denoise worker started (pid %d)", self._proc.pid)
                code = self._proc.wait()
                self.last_exit = code
                if self._stop.is_set():
                    return
                how = f"signal {signal.Signals(-code).name}" if code < 0 else f"status {code}"
                log.error("denoise worker (pid %d) ended with %s; raw streams go on, restarting it in %.0f s", self._proc.pid, how, delay)  # fmt: skip
            if time.monotonic() - self._started >= HEALTHY_AFTER_S:
                delay = BACKOFF_INITIAL_S
            if self._stop.wait(delay):
                return
            delay = min(delay * 2, BACKOFF_MAX_S)
            self.restarts += 1

    def status(self) -> dict[str, Any]:
        proc = self._proc
        running = proc is not None and proc.poll() is None
        return {
            "pid": self.pid if running else None,
            "running": running,
            "restarts": self.restarts,
            "last_exit": self.last_exit,
            "uptime_s": round(time.monotonic() - self._started, 1) if running else 0.0,
        }

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop the worker (SIGTERM, then SIGKILL) and the supervision."""
        with self._lock:
            self._stop.set()
            proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        self._thread.join(timeout_s)
