"""Training speed: data generation against the training step, fp32 against bf16 autocast,
channels-last on and off, supervised and self-supervised.

- data: one procedural world's four 640x360 views rendered (per family; medians), the D415
  model on one view, and, as training draws them (means, world renders included), a supervised
  batch (4 crops of 160x160, fresh noise, a new world every fourth batch) and a
  self-supervised set (one 448x256 window of four 640x360 views);
- steps: forward + backward + Adam of the `filtered` network on a fixed batch, medians of
  `--repeats` steps after two warm-up steps, for each precision and memory format; the ratio
  is against fp32 without channels-last, measured in the same run.

    python benchmarks/training.py --out benchmarks/results/training.json
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch
from common import write_report

from capture_service.sources.mock.worlds import FAMILIES, WorldRenderer
from capture_service.training.data import WorldPool, world_batch
from capture_service.training.network import DenoiserNet
from capture_service.training.trainer import cpu_has_bf16, supervised_loss


def median_ms(fn: Callable[[], Any], repeats: int, warm: int = 1) -> float:
    for _ in range(warm):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return round(1000 * statistics.median(times), 2)


def mean_ms(fn: Callable[[], Any], repeats: int) -> float:
    fn()
    t = time.perf_counter()
    for _ in range(repeats):
        fn()
    return round(1000 * (time.perf_counter() - t) / repeats, 2)


def data_speed(repeats: int) -> dict[str, Any]:
    renderer = WorldRenderer()
    out: dict[str, Any] = {"render_4_views_ms": {}}
    seed = iter(range(10**6))
    for family in FAMILIES:
        out["render_4_views_ms"][family] = median_ms(
            lambda f=family: renderer.clean(f, next(seed) % 8 if f == "mock_room" else next(seed)),  # type: ignore[misc]
            repeats,
        )
    clean = renderer.clean("clutter_room", 0)
    rng = np.random.default_rng(0)
    out["sensor_model_one_view_ms"] = median_ms(
        lambda: renderer.noisy(clean[:1], "d415_random", rng), repeats
    )
    # as training draws them: the mean, since every fourth batch renders a new world
    pool = WorldPool(np.random.default_rng(1), refresh_every=16)
    out["supervised_batch_ms_mean"] = mean_ms(lambda: pool.crops(4, 160), 4 * repeats)
    ssl_pool = WorldPool(np.random.default_rng(2), refresh_every=2)
    rng = np.random.default_rng(3)
    out["self_supervised_set_ms_mean"] = mean_ms(
        lambda: world_batch(ssl_pool.draw(), (256, 448), rng), 2 * repeats
    )
    return out


def step_speed(repeats: int, threads: int) -> list[dict[str, Any]]:
    torch.set_num_threads(threads)
    pool = WorldPool(np.random.default_rng(3))
    batch = pool.crops(4, 160)
    rows = []
    configs = [(False, False), (False, True)]
    if cpu_has_bf16():
        configs += [(True, False), (True, True)]
    for bf16, channels_last in configs:
        torch.manual_seed(0)
        model = DenoiserNet(8, "filtered").train()
        depth, mask = batch.depth, batch.mask
        if channels_last:
            model = model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
            depth = depth.contiguous(memory_format=torch.channels_last)
            mask = mask.contiguous(memory_format=torch.channels_last)
        b = type(batch)(depth, mask, batch.truth, batch.images, batch.K, batch.T_rig_camera)
        opt = torch.optim.Adam(model.parameters(), lr=1e-4)

        def step(model: DenoiserNet = model, b: Any = b, opt: Any = opt, bf16: bool = bf16) -> None:
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                loss = supervised_loss(model, b)["total"]
            opt.zero_grad()
            loss.backward()
            opt.step()

        rows.append({
            "precision": "bf16 autocast" if bf16 else "fp32",
            "channels_last": channels_last,
            "step_ms": median_ms(step, repeats, warm=2),
        })  # fmt: skip
    base = rows[0]["step_ms"]
    for r in rows:
        r["ratio_to_fp32"] = round(r["step_ms"] / base, 3)
        r["steps_per_s"] = round(1000 / r["step_ms"], 2)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    report = {
        "machine": f"{platform.machine()}, torch {torch.__version__}",
        "cpu_bf16": cpu_has_bf16(),
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "data": data_speed(args.repeats),
        "supervised_step_batch4_160x160": step_speed(args.repeats, args.threads),
    }
    write_report(report, args.out)


if __name__ == "__main__":
    main()
