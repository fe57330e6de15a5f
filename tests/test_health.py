"""The typed status: what the service's status JSON parses into, what it keeps and refuses, the
stats line it gives, and that the contract documents every field of it."""

from __future__ import annotations

import copy
import re
from pathlib import Path

import pytest
from pydantic import BaseModel

from capture_service import health
from capture_service.health import ServiceStatus, stats_line

ROOT = Path(__file__).resolve().parents[1]

CAMERA = {
    "state": "streaming", "connected": True, "fps": 29.9, "published": 300, "dropped": 0,
    "late": 1, "missing_from_sets": 2, "restarts": 0, "reconnects": 0, "rejected": 0,
    "latency_ms": {"p50": 1.5, "p99": 4.0}, "ir_format": "y8",
}  # fmt: skip

WIRE = {
    "v": 1, "rig": "mock", "version": "0.1.0", "t_ns": 1_766_000_000_000_000_000,
    "uptime_s": 10.0,
    "cameras": {
        "cam0": CAMERA,
        "cam1": {**CAMERA, "state": "disconnected", "connected": False, "fps": 0.0, "color": {
            "published": 280, "unpaired": 20, "genlocked": False,
            "offset_ms": {"p50": 4.1, "min": -10.0, "max": 16.0},
        }},
    },
    "sets": {"rate": 30.0, "published": 300, "complete": 298, "partial": 2, "dropped": 0,
             "skew_ms_p50": 0.2, "skew_ms_max": 1.1},
    "sync": {"reference": "cam0", "cameras": {"cam0": {"offset_ms": 0.0, "drift_ppm": None}},
             "problems": [{"camera": "cam1", "kind": "free_running", "message": "cam1 free-runs"}]},
    "denoiser": {"enabled": True, "model": "d415@abc", "providers": ["cpu"], "sets_in": 300,
                 "sets_done": 120, "frames_done": 480, "skipped": 180, "errors": 0,
                 "latency_ms_p50": 61.0, "offered_fps": 30.0,
                 "fps_by_camera": {"cam0": 12.0, "cam1": 11.5}, "keeping_up": False,
                 "error_vs_truth": {"raw": {"mae_mm": 8.25, "rmse_mm": 12.0},
                                    "denoised": {"mae_mm": 3.5, "rmse_mm": 5.0}}},
    "ros2": {"enabled": False, "errors": 0},
    "recorder": {"state": "stopped", "folder": "/data/rec", "segment": 0, "codec": "zstd",
                 "sets_offered": 300, "sets_written": 290, "sets_dropped": 10,
                 "partial_skipped": 0, "refused": 0, "bytes": 123, "free_bytes": 456,
                 "error": "/data/rec: reached --max-gb 1 GB"},
    "viewer": {"mode": "none"},
}  # fmt: skip


def test_a_status_round_trips_and_a_camera_without_colour_stays_without():
    status = ServiceStatus.from_wire(WIRE)
    assert status.cameras["cam1"].color is not None
    assert status.cameras["cam1"].color.offset_ms.max == 16.0
    assert status.cameras["cam0"].color is None
    assert status.sync.problems[0].kind == "free_running"
    assert status.recorder.state == "stopped" and status.recorder.sets_written == 290
    assert status.to_wire() == WIRE  # nothing added (no "color": null), nothing lost


def test_fields_a_newer_service_adds_are_kept_and_a_broken_status_is_refused():
    newer = copy.deepcopy(WIRE)
    newer["power_w"] = 4.5
    newer["cameras"]["cam0"]["temperature_c"] = 41.0
    wire = ServiceStatus.from_wire(newer).to_wire()
    assert wire["power_w"] == 4.5 and wire["cameras"]["cam0"]["temperature_c"] == 41.0
    broken = copy.deepcopy(WIRE)
    broken["cameras"]["cam0"]["fps"] = "fast"
    with pytest.raises(ValueError, match=r"cameras\.cam0\.fps"):
        ServiceStatus.from_wire(broken)
    with pytest.raises(ValueError, match="sets"):
        ServiceStatus.from_wire({k: v for k, v in WIRE.items() if k != "sets"})
    with pytest.raises(ValueError, match=r"recorder\.state"):
        ServiceStatus.from_wire({**WIRE, "recorder": {"state": "paused"}})


def test_the_stats_line_says_what_each_stage_did():
    line = stats_line(ServiceStatus.from_wire(WIRE), [1.0, 2.0, 3.0])
    assert line.startswith("cam0 29.9 fps | cam1  0.0 fps (disconnected) | sets 30.0/s")
    assert "partial 2 dropped 0" in line and "publish latency p50/p99 2.0/" in line
    assert "recorded 290 sets, dropped 10 (stopped)" in line
    assert "denoised 120 sets, skipped 180, MAE vs truth raw 8.2 mm -> denoised 3.5 mm" in line
    assert "fps cam0 12.0 cam1 11.5 of 30.0 sets/s offered: cannot keep up" in line
    assert "viewer" not in line
    keeping = copy.deepcopy(WIRE)
    keeping["denoiser"].update(keeping_up=True, fps_by_camera={"cam0": 29.8, "cam1": 29.9})
    line = stats_line(ServiceStatus.from_wire(keeping), [])
    assert "fps cam0 29.8 cam1 29.9" in line and "keep up" not in line
    quiet = {**WIRE, "denoiser": {"enabled": False}, "recorder": {"state": "off"}}
    line = stats_line(ServiceStatus.from_wire(quiet), [])
    assert line.endswith("publish latency p50/p99 -")


def _fields(model: type[BaseModel]) -> set[str]:
    out = set(model.model_fields)
    for f in model.model_fields.values():
        for sub in re.findall(r"health\.(\w+)", repr(f.annotation)):
            out |= _fields(getattr(health, sub))
    return out


def test_the_contract_documents_every_field_of_the_status():
    doc = (ROOT / "docs" / "wire-format.md").read_text()
    section = doc[doc.index("## Status") : doc.index("## Reading it without this package")]
    documented = set(re.findall(r"`(\w+)`", section))
    missing = _fields(ServiceStatus) - documented
    assert not missing, f"fields of the status model not in docs/wire-format.md: {missing}"
    assert f"version `v` {health.STATUS_VERSION}" in section
