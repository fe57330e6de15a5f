"""Where the Rerun stream goes: the `--rerun` spec, the viewer process, the bound address.

Specs: `none`, `spawn[=PORT]`, `connect[=URL]`, `serve[=PORT]`, `save=PATH`.

The SDK's `serve_grpc`, `serve_web_viewer` and `spawn` bind every interface (0.0.0.0) and take
no address, so none of them is used: `serve` attaches a `GrpcServerSink` with an explicit bind
address, and `spawn` starts the viewer binary itself with `--bind`. Both use `viewer.bind`
(127.0.0.1 unless the config says otherwise) and warn when it is not a loopback address.
"""

from __future__ import annotations

import contextlib
import importlib.util
import ipaddress
import logging
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from capture_service.config import ViewerConfig
from capture_service.errors import UserError

__all__ = [
    "DEFAULT_PORT",
    "MODES",
    "SPEC_HELP",
    "STOP_TIMEOUT_S",
    "Mode",
    "OpenedSink",
    "SinkSpec",
    "check_writable",
    "connect_url",
    "disable_analytics",
    "is_loopback",
    "open_sink",
    "parse_spec",
    "port",
    "reachable_host",
    "spawn_viewer",
    "spec_from_config",
    "validate",
    "viewer_executable",
]

log = logging.getLogger(__name__)

Mode = Literal["none", "spawn", "connect", "serve", "save"]
MODES: tuple[Mode, ...] = ("none", "spawn", "connect", "serve", "save")
DEFAULT_PORT = 9876
SPEC_HELP = "none, spawn[=PORT], connect[=URL], serve[=PORT] or save=PATH"
_URL_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")
STOP_TIMEOUT_S = 2.0  # a viewer that did not start: from terminate() to kill()


def disable_analytics() -> None:
    """Keep Rerun from collecting usage analytics in this process and the viewers it starts.

    Rerun 0.41 has no dedicated switch: its analytics pipeline stays off when `CI` is set (see
    docs/viewer.md). `rerun analytics disable` turns it off for a user account instead.
    """
    os.environ.setdefault("CI", "1")


@dataclass(frozen=True)
class SinkSpec:
    mode: Mode
    target: str | None = None

    def __str__(self) -> str:
        return self.mode if self.target is None else f"{self.mode}={self.target}"


def parse_spec(text: str) -> SinkSpec:
    """`spawn`, `connect=URL`, `save=PATH`, ...; UserError for anything else."""
    mode, sep, target = text.strip().partition("=")
    mode = mode.strip().lower()
    if mode == "off":
        mode = "none"
    if mode not in MODES:
        raise UserError(f"--rerun {text!r}: unknown mode {mode!r}; use {SPEC_HELP}")
    if sep and not target.strip():
        raise UserError(f"--rerun {text!r}: nothing after '='; use {SPEC_HELP}")
    spec = SinkSpec(mode, target.strip() if sep else None)
    validate(spec)
    return spec


def spec_from_config(config: ViewerConfig) -> SinkSpec:
    spec = SinkSpec(config.mode, config.target)
    validate(spec)
    return spec


def validate(spec: SinkSpec) -> None:
    """Check the target's form (not yet whether it can be reached or written)."""
    if spec.mode == "none" and spec.target is not None:
        raise UserError(f"--rerun {spec}: mode none takes no target")
    if spec.mode == "save" and spec.target is None:
        raise UserError("--rerun save needs a file: save=PATH (e.g. save=capture.rrd)")
    if spec.mode in ("spawn", "serve") and spec.target is not None:
        port(spec)
    if spec.mode == "connect" and spec.target is not None:
        connect_url(spec)


def port(spec: SinkSpec) -> int:
    if spec.target is None:
        return DEFAULT_PORT
    try:
        value = int(spec.target)
    except ValueError:
        value = -1
    if not 0 < value < 65536:
        raise UserError(f"--rerun {spec}: {spec.target!r} is not a port number (1-65535)")
    return value


def connect_url(spec: SinkSpec) -> str:
    """The viewer URL: as given, or HOST:PORT / PORT expanded to rerun+http://HOST:PORT/proxy."""
    target = spec.target
    if target is None:
        return f"rerun+http://127.0.0.1:{DEFAULT_PORT}/proxy"
    if target.startswith(_URL_SCHEMES):
        return target
    if "://" in target:
        raise UserError(
            f"--rerun {spec}: a viewer URL starts with rerun+http://, rerun+https:// or rerun:// "
            f"(e.g. rerun+http://127.0.0.1:{DEFAULT_PORT}/proxy)"
        )
    host, _, port_text = target.rpartition(":")
    if not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise UserError(f"--rerun {spec}: expected URL, HOST:PORT or PORT, got {target!r}")
    return f"rerun+http://{host or '127.0.0.1'}:{port_text}/proxy"


def is_loopback(address: str) -> bool:
    if address == "localhost":
        return True
    try:
        return ipaddress.ip_address(address).is_loopback
    except ValueError:
        return False


@dataclass
class OpenedSink:
    """What `open_sink` attached: a description for the logs, and a viewer it started."""

    description: str
    viewer: subprocess.Popen[bytes] | None = None


def open_sink(
    recording: Any, spec: SinkSpec, config: ViewerConfig, blueprint: Any = None
) -> OpenedSink:
    """Attach the sink of `spec` to `recording` (an rr.RecordingStream). UserError if it cannot."""
    import rerun as rr

    if spec.mode == "save":
        assert spec.target is not None
        path = Path(spec.target)
        check_writable(path)
        # no footer: the SDK would keep an index entry per chunk in memory for the whole run
        # (it grows without bound); `rerun rrd optimize` can add one to the file afterwards
        file_sink = rr.FileSink(str(path), write_footer=False)
        recording.set_sinks(file_sink, default_blueprint=blueprint)
        return OpenedSink(f"saving to {path}")
    if spec.mode == "connect":
        url = connect_url(spec)
        recording.set_sinks(rr.GrpcSink(url), default_blueprint=blueprint)
        return OpenedSink(f"streaming to the viewer at {url}")
    if spec.mode == "serve":
        _warn_if_exposed(config.bind)
        p = port(spec)
        if _listening(config.bind, p):
            raise UserError(
                f"--rerun serve: port {p} on {config.bind} is taken; pick another with serve=PORT"
            )
        try:
            sink = rr.GrpcServerSink(
                bind_ip=config.bind, port=p, server_memory_limit=config.server_memory_limit
            )
        except Exception as exc:  # the bindings raise plain exceptions for bad addresses
            raise UserError(f"--rerun serve: cannot serve on {config.bind}:{p} ({exc})") from None
        recording.set_sinks(sink, default_blueprint=blueprint)
        host = f"[{config.bind}]" if ":" in config.bind else config.bind
        url = f"rerun+http://{host}:{p}/proxy"
        return OpenedSink(f"serving the viewer stream on {url} (open it with `rerun {url}`)")
    if spec.mode == "spawn":
        p = port(spec)
        viewer = None
        if _listening(config.bind, p):
            log.info("a Rerun viewer already listens on port %d: using it", p)
        else:
            viewer = spawn_viewer(p, config)
        url = f"rerun+http://{_url_host(reachable_host(config.bind))}:{p}/proxy"
        recording.set_sinks(rr.GrpcSink(url), default_blueprint=blueprint)
        return OpenedSink(f"streaming to a local viewer at {url}", viewer)
    raise UserError(f"--rerun {spec}: nothing to open")


def check_writable(path: Path) -> None:
    if path.is_dir():
        raise UserError(f"--rerun save={path}: is a folder; name a file (e.g. {path}/capture.rrd)")
    try:
        with open(path, "wb"):
            pass
    except OSError as exc:
        raise UserError(f"--rerun save={path}: cannot write there ({exc.strerror})") from None


def _warn_if_exposed(bind: str) -> None:
    if not is_loopback(bind):
        log.warning(
            "the Rerun viewer stream binds %s: anyone who can reach this host can watch it and "
            "it has no authentication; keep viewer.bind at 127.0.0.1 and tunnel (ssh -L) instead",
            bind,
        )


def reachable_host(bind: str) -> str:
    """The address to reach a server bound to `bind` from this host: the wildcard addresses
    (0.0.0.0, ::) map to loopback, any other address is used as it is."""
    if bind in ("", "0.0.0.0"):
        return "127.0.0.1"
    if bind in ("::", "[::]"):
        return "::1"
    return bind.strip("[]")


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


def _listening(host: str, port_number: int) -> bool:
    try:
        with socket.create_connection((reachable_host(host), port_number), timeout=0.2):
            return True
    except OSError:
        return False


def viewer_executable() -> str:
    """The real `rerun` binary shipped in the rerun-sdk wheel (not its Python wrapper script,
    which would orphan the binary when stopped)."""
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin is not None:
        binary = Path(spec.origin).parent / ("rerun.exe" if os.name == "nt" else "rerun")
        if binary.is_file():
            return str(binary)
    found = shutil.which("rerun")
    if found is None:
        raise UserError("the Rerun viewer binary is not installed: pip install rerun-sdk")
    return found


def spawn_viewer(
    port_number: int, config: ViewerConfig, timeout_s: float = 10.0
) -> subprocess.Popen[bytes]:
    """Start a native viewer listening on bind:port; it outlives this process."""
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        raise UserError(
            "--rerun spawn: no display here (DISPLAY and WAYLAND_DISPLAY are unset); "
            "use --rerun save=PATH or --rerun serve and view from another machine"
        )
    _warn_if_exposed(config.bind)
    disable_analytics()
    args = [
        viewer_executable(),
        "--port",
        str(port_number),
        "--bind",
        config.bind,
        "--memory-limit",
        config.memory_limit,
        "--server-memory-limit",
        config.server_memory_limit,
        "--expect-data-soon",
    ]
    # kept while the viewer runs (it writes there after we return); removed if it fails to start
    log_file = tempfile.NamedTemporaryFile(  # noqa: SIM115 - closed below, the viewer keeps it
        prefix="rerun-viewer-", suffix=".log", delete=False
    )
    log_path = Path(log_file.name)
    try:
        proc = subprocess.Popen(
            args,
            stdout=log_file,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            env=dict(os.environ),
        )
    except OSError as exc:
        log_file.close()
        log_path.unlink(missing_ok=True)
        raise UserError(f"--rerun spawn: cannot run {args[0]} ({exc.strerror})") from None
    log_file.close()
    deadline = time.monotonic() + timeout_s
    ready_since: float | None = None
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            break
        if _listening(config.bind, port_number):
            ready_since = ready_since or time.monotonic()
            if time.monotonic() - ready_since > 0.5:  # it also has to survive opening its window
                log.info("started the Rerun viewer (pid %d, log %s)", proc.pid, log_path)
                return proc
        time.sleep(0.05)
    _stop(proc)
    reason = _last_error_line(log_path) or f"no answer on port {port_number}"
    log_path.unlink(missing_ok=True)
    raise UserError(
        f"--rerun spawn: the Rerun viewer did not start ({reason}); "
        "use --rerun save=PATH or --rerun serve instead"
    )


def _stop(proc: subprocess.Popen[bytes]) -> None:
    """Terminate a viewer that did not start, kill it if it does not go, and reap it."""
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(STOP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(STOP_TIMEOUT_S)


def _last_error_line(path: Path) -> str | None:
    try:
        lines = [line.strip() for line in path.read_text(errors="replace").splitlines()]
    except OSError:
        return None
    lines = [line for line in lines if line]
    found = next((x for x in reversed(lines) if x.startswith("Error") or "ERROR" in x), None)
    found = found or (lines[-1] if lines else None)
    # the viewer names its own source files: keep the gist
    return re.sub(r"\s+at /\S+", "", found)[:200] if found else None
