"""Rerun's usage analytics stay off: a viewer started the service's way records nothing.

Rerun 0.41 writes its analytics config and queues events under the user's config and data
folders as soon as a viewer starts, before it opens a window (and sends them later). The
control run shows that, so the check cannot pass by looking in the wrong place."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from conftest import free_port

from capture_service.viewer.sink import viewer_executable


def _clean_env(home: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("CI", "XDG_CONFIG_HOME", "XDG_DATA_HOME")}  # fmt: skip
    # a display the viewer cannot open: it gets as far as starting, then exits
    return env | {"HOME": str(home), "DISPLAY": ":97"}


def _analytics_files(home: Path) -> list[Path]:
    return [p for p in home.rglob("*") if p.is_file() and "rerun" in p.parts]


def test_a_viewer_spawned_by_the_service_records_no_analytics(tmp_path: Path):
    control, ours = tmp_path / "control", tmp_path / "ours"
    control.mkdir()
    ours.mkdir()
    # control: the viewer as Rerun ships it, analytics at its default
    subprocess.run(
        [viewer_executable(), "--port", str(free_port()), "--bind", "127.0.0.1"],
        env=_clean_env(control), capture_output=True, timeout=60,
    )  # fmt: skip
    assert any(p.name == "analytics.json" for p in _analytics_files(control))
    # the service's way: spawn_viewer in a process whose environment did not set CI
    script = (
        "from capture_service.config import ViewerConfig\n"
        "from capture_service.errors import UserError\n"
        "from capture_service.viewer.sink import spawn_viewer\n"
        f"try:\n    spawn_viewer({free_port()}, ViewerConfig(), timeout_s=10)\n"
        "except UserError as exc:\n    print(exc)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", script], env=_clean_env(ours), capture_output=True, text=True,
        timeout=60,
    )  # fmt: skip
    assert "did not start" in result.stdout, result.stdout + result.stderr
    assert _analytics_files(ours) == []
