"""What the benchmark scripts share: loopback ports and writing their JSON report.

The scripts run as `python benchmarks/NAME.py`, which puts this folder on the import path.
"""

from __future__ import annotations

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
