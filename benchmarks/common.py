"""What the benchmark scripts share: loopback ports, writing their JSON report, and the
options and region tables of the validation benchmarks.

The scripts run as `python benchmarks/NAME.py`, which puts this folder on the import path.
"""

from __future__ import annotations

import argparse
import json
import socket
from pathlib import Path
from typing import Any

ZENOH_DEFAULT_PORT = 7447  # a live service may be on it


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now, never Zenoh's default."""
    while True:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = int(s.getsockname()[1])
        if port != ZENOH_DEFAULT_PORT:
            return port


def write_report(report: dict[str, Any], out: Path | None) -> None:
    """Print the report as JSON, and write it to `out` when given."""
    text = json.dumps(report, indent=2)
    print(text)
    if out:
        out.write_text(text + "\n")


def write_results(report: dict[str, Any], text: str, out: Path | None) -> None:
    """Print the Markdown `text`; with `out`, write the report to OUT.json and the text to
    OUT.md."""
    print(text)
    if out:
        out.with_suffix(".json").write_text(json.dumps(report, indent=1) + "\n")
        out.with_suffix(".md").write_text(text)


def add_view_arguments(p: argparse.ArgumentParser, worlds: int = 3) -> None:
    """The validation views' options of the region benchmarks: how many worlds and cameras
    per noise setting, which settings, and where to write the results."""
    from capture_service.sources.mock.worlds import TRAIN_NOISE, VALIDATION_NOISE

    p.add_argument("--worlds", type=int, default=worlds, help="per setting")
    p.add_argument("--cameras", type=int, default=2)
    p.add_argument("--noise", nargs="*", default=[*TRAIN_NOISE, *VALIDATION_NOISE])
    p.add_argument("--out", type=Path, help="write OUT.json and OUT.md")


def region_tables(results: dict[str, dict[str, Any]]) -> list[str]:
    """Markdown lines: per noise setting, a table of each method's MAE and RMSE by region with
    its bootstrap interval (`RegionScores.summary` per method)."""
    from capture_service.denoise.regions import REGIONS

    lines: list[str] = []
    for setting, rows in results.items():
        lines += ["", f"## {setting}", "", "| method | MAE | " + " | ".join(REGIONS) + " |"]
        lines.append("|---" * (len(REGIONS) + 2) + "|")
        for name, r in rows.items():
            cells = [f"{r['all']['mae_mm']:.2f}"]
            for region in REGIONS:
                x = r[region]
                lo, hi = x["rmse_ci"]
                cells.append(f"{x['rmse_mm']:.2f} [{lo:.2f}, {hi:.2f}]")
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines
