"""The deployment files say what the service accepts: the systemd unit's command line parses
with the real CLI, it runs unprivileged with the watchdog the service feeds, and the
container's entry point is a real command."""

from __future__ import annotations

import configparser
import json
import shlex
from pathlib import Path

from capture_service.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]


def _unit() -> configparser.ConfigParser:
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str  # type: ignore[assignment,method-assign]
    unit.read_string((ROOT / "deploy/systemd/capture-service.service").read_text())
    return unit


def test_the_systemd_unit_runs_the_service_unprivileged_under_its_watchdog():
    service = _unit()["Service"]
    assert service["Type"] == "notify" and int(service["WatchdogSec"]) >= 5
    assert service["Restart"] == "on-failure" and service["KillSignal"] == "SIGTERM"
    assert service["User"] not in ("root", "0") and "plugdev" in service["SupplementaryGroups"]
    assert service["NoNewPrivileges"] == "yes" and service["ProtectSystem"] == "strict"
    argv = shlex.split(service["ExecStart"])
    assert Path(argv[0]).name == "capture-service"
    args = build_parser().parse_args(argv[1:])
    assert args.command == "run" and args.config == Path("/etc/capture-service/rig.yaml")
    # the service writes only where the unit lets it
    assert service["ReadWritePaths"] == "/var/lib/capture-service"
    assert service["WorkingDirectory"] == "/var/lib/capture-service"


def test_the_container_runs_the_denoise_worker_as_a_user():
    text = (ROOT / "deploy/container/denoise-worker.Containerfile").read_text()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]
    user = [ln for ln in lines if ln.startswith("USER ")]
    assert user and user[-1] != "USER root"
    entry = next(ln for ln in lines if ln.startswith("ENTRYPOINT"))
    cmd = next(ln for ln in lines if ln.startswith("CMD"))

    argv = json.loads(entry.split(" ", 1)[1]) + json.loads(cmd.split(" ", 1)[1])
    assert argv[0] == "capture-service"
    args = build_parser().parse_args(argv[1:])
    assert args.command == "denoise" and args.zenoh_config is not None
