"""A supervised starting point for the denoiser: mock-rig frames against the mock's clean depth.

The self-supervised multi-view training of the paper will fine-tune or replace this; until
then it gives a fresh install a model that denoises out of the box.
"""

from __future__ import annotations

import logging
import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from capture_service.denoise.evaluation import mock_rig
from capture_service.sources.mock.rig import MockRig
from capture_service.training.export import load_checkpoint, save_checkpoint
from capture_service.training.network import DenoiserNet

log = logging.getLogger(__name__)

DEPTH_CLIP_M = (0.3, 10.0)
TRAIN_SEEDS = (101, 102, 103)


@dataclass
class TrainSettings:
    steps: int = 1500
    batch: int = 4
    crop: int = 128
    lr: float = 1e-3
    ndf: int = 8
    threads: int = 2
    seed: int = 0
    init: Path | None = None  # continue from this checkpoint


def _rigs(seeds: tuple[int, ...]) -> list[MockRig]:
    return [mock_rig(seed) for seed in seeds]


def _batch(
    rigs: list[MockRig], rng: np.random.Generator, s: TrainSettings
) -> tuple[torch.Tensor, ...]:
    depth, truth = [], []
    for _ in range(s.batch):
        rig = rigs[rng.integers(len(rigs))]
        cam = rig.cameras[rng.integers(len(rig.cameras))]
        shot = cam.capture(int(rng.integers(0, 9000)))
        h, w = shot.depth.shape
        y, x = rng.integers(0, h - s.crop + 1), rng.integers(0, w - s.crop + 1)
        depth.append(shot.depth[y : y + s.crop, x : x + s.crop])
        truth.append(shot.truth[y : y + s.crop, x : x + s.crop])
    d = torch.from_numpy(np.stack(depth)[:, None].astype(np.float32) / 1000.0)
    t = torch.from_numpy(np.stack(truth)[:, None].astype(np.float32) / 1000.0)
    return d, (d > 0).float(), t


def train(out: Path, s: TrainSettings) -> dict[str, Any]:
    torch.manual_seed(s.seed)
    torch.set_num_threads(s.threads)
    rng = np.random.default_rng(s.seed)
    rigs = _rigs(TRAIN_SEEDS)
    previous: dict[str, Any] | None = None
    if s.init is not None:
        model, ckpt = load_checkpoint(s.init)
        model.train()
        previous = ckpt["training"]
    else:
        model = DenoiserNet(s.ndf)
    opt = torch.optim.Adam(model.parameters(), lr=s.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=s.steps)
    started = time.perf_counter()
    losses: list[float] = []
    for step in range(1, s.steps + 1):
        depth, mask, truth = _batch(rigs, rng, s)
        pred = model(depth, mask)
        valid = mask * (truth > 0).float()
        loss = ((pred - truth).abs() * valid).sum() / valid.sum().clamp(min=1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss))
        if step % 50 == 0 or step == s.steps:
            log.info(
                "step %d/%d  L1 %.4f m  (%.1f s)",
                step,
                s.steps,
                np.mean(losses[-50:]),
                time.perf_counter() - started,
            )
    wall = time.perf_counter() - started
    training = {
        "kind": "supervised on mock-rig frames against the mock's clean depth (a starting point)",
        "data": f"mock rig seeds {list(TRAIN_SEEDS)}, 4 cameras, random {s.crop}x{s.crop} crops",
        "loss": "L1 over pixels valid in input and truth, metres",
        "steps": s.steps,
        "batch": s.batch,
        "lr": s.lr,
        "wall_time_s": round(wall, 1),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, CPU, torch {torch.__version__}",
        "final_loss_m": round(float(np.mean(losses[-50:])), 5),
    }
    if previous is not None:
        training["continued_from"] = previous
        training["total_steps"] = (
            int(previous.get("total_steps", previous.get("steps", 0))) + s.steps
        )
        training["total_wall_time_s"] = round(
            float(previous.get("total_wall_time_s", previous.get("wall_time_s", 0.0))) + wall, 1
        )
    save_checkpoint(model.eval(), out, training=training, depth_clip_m=DEPTH_CLIP_M)
    return training
