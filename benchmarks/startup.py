"""How long `capture-service run` takes to publish, with numba's compile cache cold and warm.

The mock rig's ray casters are compiled by numba on first use; `cache=True` keeps the machine
code on disk (next to the sources, or in NUMBA_CACHE_DIR). Each start runs the mock rig
without denoising until its "publishing under" line, in a fresh process; the cold starts get
an empty cache folder each, the warm ones share one filled by a first start.

    python benchmarks/startup.py --runs 3 --out benchmarks/results/startup.json
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from common import free_port, write_report


def time_to_publishing(cache_dir: str) -> float:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir, PYTHONUNBUFFERED="1")
    args = [sys.executable, "-m", "capture_service", "run", "--no-denoise", "--duration", "30",
            "--listen", f"tcp/127.0.0.1:{free_port()}"]  # fmt: skip
    t0 = time.perf_counter()
    proc = subprocess.Popen(args, env=env, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stderr is not None
        for line in proc.stderr:
            if "publishing under" in line:
                elapsed = time.perf_counter() - t0
                # keep reading: a full pipe would block the service's logging, and with it
                # its shutdown
                threading.Thread(target=proc.stderr.read, daemon=True).start()
                return elapsed
        raise RuntimeError("the service ended before publishing")
    finally:
        proc.terminate()
        proc.wait(30)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    cold = []
    for _ in range(args.runs):
        with tempfile.TemporaryDirectory() as empty:
            cold.append(time_to_publishing(empty))
    with tempfile.TemporaryDirectory() as shared:
        time_to_publishing(shared)  # fills it
        warm = [time_to_publishing(shared) for _ in range(args.runs)]
    write_report({
        "what": "seconds from starting `capture-service run --no-denoise` (mock rig) to its publishing line",
        "machine": f"{os.cpu_count()} cores",
        "date": time.strftime("%Y-%m-%d"),
        "cold_cache_s": [round(t, 2) for t in cold],
        "warm_cache_s": [round(t, 2) for t in warm],
        "cold_median_s": round(statistics.median(cold), 2),
        "warm_median_s": round(statistics.median(warm), 2),
    }, args.out)  # fmt: skip


if __name__ == "__main__":
    main()
