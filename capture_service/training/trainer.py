"""The denoiser's training loop: supervised on synthetic truth, or self-supervised on
synchronised multi-view sets as in the paper; resumable across sessions.

A run is one checkpoint file, rewritten in place (written aside, then renamed) every few
minutes and at the end. It holds the weights, the optimiser and schedule, the random
generators, the learning curve and the run's history, so `--resume` continues exactly where
the last write left off, in this session or the next. Beside it: the curve as JSON and PNG.
"""

from __future__ import annotations

import functools
import io
import itertools
import json
import logging
import math
import os
import platform
import shlex
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from capture_service.errors import UserError
from capture_service.fileio import write_atomic
from capture_service.sources.mock.worlds import VALIDATION_FAMILIES, WorldRenderer
from capture_service.training.data import Batch, WorldPool, world_batch
from capture_service.training.export import load_checkpoint
from capture_service.training.network import DenoiserNet

__all__ = [
    "CHECKPOINT_FORMAT",
    "DEPTH_CLIP_M",
    "EDGE_WEIGHT",
    "FLYING_M",
    "MODES",
    "RIM_WEIGHT",
    "VALIDATION_NOISE",
    "VALIDATION_SEED_BASE",
    "Progress",
    "TrainSettings",
    "Validation",
    "cpu_has_bf16",
    "loss_weights",
    "self_supervised_step",
    "supervised_loss",
    "train",
    "write_curve",
]

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "capture-service/denoiser-checkpoint/1"
DEPTH_CLIP_M = (0.3, 10.0)
VALIDATION_SEED_BASE = 2_000_000_000  # worlds for the learning curve; never trained on
MODES = ("supervised", "self-supervised")
VALIDATION_NOISE = ("d415_random", "d415_high_accuracy")
# the supervised loss (`supervised_loss`), with more weight where denoisers do harm
RIM_WEIGHT = 3.0  # valid pixels touching an invalid one (3x3)
EDGE_WEIGHT = 2.0  # within 2 px of a true depth edge
FLYING_M = 0.1  # an input pixel this far off the truth flies


@dataclass
class TrainSettings:
    mode: str = "supervised"
    form: str = "guarded"
    steps: int = 20_000  # the run's total, across resumes
    batch: int = 4
    crop: int = 160  # supervised: square crops of 640x360 views
    ssl_width: int = 640  # self-supervised: sets rendered at this resolution
    ssl_height: int = 360
    ssl_crop: tuple[int, int] | None = (256, 448)  # (H, W): one window of every view
    lr: float = 3e-4
    ndf: int = 8
    threads: int = 2
    seed: int = 0
    bf16: bool | None = None  # None: on CPUs with bf16 arithmetic (AMX, AVX-512 BF16)
    channels_last: bool = True
    checkpoint_every_s: float = 180.0
    validate_every: int = 500
    terms: tuple[str, ...] = ("photometric", "depth", "normal")  # self-supervised loss terms
    init: str | None = None  # start from this checkpoint or exported model
    # self-supervised: the recorded sets (a recording, or an export in the paper's layout)
    # instead of procedural worlds
    data: str | None = None
    validation_crop: tuple[int, int] = (256, 320)  # (H, W) of each held-out frame's centre
    # supervised: Huber quadratic up to this error (m), so the model aims at the mean (the
    # RMSE) where it cannot tell which side of an edge a pixel is on, linear beyond
    huber_m: float = 0.05
    # supervised: the flying pixels' mean loss counts this much beside the others' (each set
    # normalised on its own: a few per cent of the pixels would otherwise set what the model
    # does at every edge)
    flying_weight: float = 0.2


def cpu_has_bf16() -> bool:
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


@dataclass
class Progress:
    """A progress line: on a terminal redrawn in place, otherwise a log line now and then."""

    total: int
    start_step: int
    started: float = field(default_factory=time.perf_counter)
    last_print: float = 0.0
    tty: bool = field(default_factory=lambda: sys.stderr.isatty())

    def update(self, step: int, text: str, force: bool = False) -> None:
        now = time.perf_counter()
        if not force and now - self.last_print < (1.0 if self.tty else 30.0):
            return
        self.last_print = now
        done = step - self.start_step
        rate = done / max(now - self.started, 1e-9)
        eta = (self.total - step) / rate if rate > 0 else math.inf
        eta_text = time.strftime("%H:%M:%S", time.gmtime(eta)) if math.isfinite(eta) else "?"
        line = f"step {step}/{self.total}  {text}  {rate:.2f} steps/s  ETA {eta_text}"
        if self.tty:
            sys.stderr.write("\r" + line[:160].ljust(100))
            sys.stderr.flush()
        else:
            log.info("%s", line)

    def close(self) -> None:
        if self.tty:
            sys.stderr.write("\n")


class Validation:
    """A fixed set of frames of the validation family (which training never uses, and
    which is not one of the test families): the learning curve's error against truth, and
    raw's error on the same pixels."""

    def __init__(self, crop: tuple[int, int] = (256, 320)) -> None:
        renderer = WorldRenderer()
        self.frames: list[tuple[str, torch.Tensor, torch.Tensor, int]] = []
        seed = VALIDATION_SEED_BASE
        for family in VALIDATION_FAMILIES:
            for noise in VALIDATION_NOISE * 3:
                world = renderer.sample(family, noise, seed)
                seed += 1
                view = world.views[seed % len(world.views)]
                h, w = view.depth.shape
                y, x = (h - crop[0]) // 2, (w - crop[1]) // 2
                d = view.depth[y : y + crop[0], x : x + crop[1]].astype(np.float32) / 1000
                t = view.truth[y : y + crop[0], x : x + crop[1]].astype(np.float32) / 1000
                self.frames.append(
                    (
                        f"{family}/{noise}",
                        torch.from_numpy(d)[None, None],
                        torch.from_numpy(t)[None, None],
                        w,
                    )
                )

    def __call__(self, model: DenoiserNet) -> dict[str, float]:
        abs_m = abs_r = sq_m = sq_r = 0.0
        pixels = 0
        model.eval()
        with torch.no_grad():
            for _, d, t, full_width in self.frames:
                m = (d > 0).float()
                out = model(d, m, full_width) * m
                valid = (m > 0) & (t > 0)
                em, er = (out - t)[valid].double(), (d - t)[valid].double()
                abs_m += float(em.abs().sum())
                abs_r += float(er.abs().sum())
                sq_m += float(em.square().sum())
                sq_r += float(er.square().sum())
                pixels += int(valid.sum())
        model.train()
        n = max(pixels, 1)
        return {
            "val_mae_mm": 1000 * abs_m / n,
            "val_rmse_mm": 1000 * math.sqrt(sq_m / n),
            "raw_mae_mm": 1000 * abs_r / n,
            "raw_rmse_mm": 1000 * math.sqrt(sq_r / n),
        }


def supervised_loss(
    model: DenoiserNet, b: Batch, huber_m: float = 0.05, flying_weight: float = 0.2
) -> dict[str, torch.Tensor]:
    """Weighted Huber loss against the synthetic truth over pixels valid in input and truth
    (weights: `loss_weights`): the mean over pixels that do not fly in the input, plus
    `flying_weight` times the mean over those that do (more than `FLYING_M` off). Errors are
    divided by `huber_m`, so one flying pixel pulls no harder than any pixel that is off by
    more than that. Also the plain L1, for the log."""
    pred = model(b.depth, b.mask, b.full_width).float()
    valid = b.mask * (b.truth > 0).float()
    weight = loss_weights(b.mask, b.truth) * valid
    flying = ((b.depth - b.truth).abs() > FLYING_M).float()
    huber = F.huber_loss(pred, b.truth, reduction="none", delta=huber_m) / huber_m
    rest, fly = weight * (1.0 - flying), weight * flying
    total = (huber * rest).sum() / rest.sum().clamp(min=1.0)
    total = total + flying_weight * (huber * fly).sum() / fly.sum().clamp(min=1.0)
    l1 = ((pred - b.truth).abs() * valid).sum() / valid.sum().clamp(min=1.0)
    return {"total": total, "l1": l1.detach()}


def loss_weights(mask: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """`(B, 1, H, W)`: 1, plus `RIM_WEIGHT` on the hole rim (valid pixels with an invalid
    3x3 neighbour), plus `EDGE_WEIGHT` within 2 px of a true depth edge (a 3x3 span over 4 %
    of the depth, as `quality.depth_edges`). There a denoiser must not mix the two sides."""
    rim = mask * F.max_pool2d(1.0 - mask, 3, stride=1, padding=1)
    known = (truth > 0).float()
    z_max = F.max_pool2d(truth, 3, stride=1, padding=1)
    z_min = -F.max_pool2d(-torch.where(known > 0, truth, torch.full_like(truth, 1e3)), 3, 1, 1)
    edges = ((z_max - z_min) > 0.04 * z_min).float() * known
    band = F.max_pool2d(edges, 5, stride=1, padding=2)
    return 1.0 + RIM_WEIGHT * rim + EDGE_WEIGHT * band


def self_supervised_step(terms: tuple[str, ...]) -> Callable[[DenoiserNet, Batch], dict[str, torch.Tensor]]:  # fmt: skip
    from capture_service.training.losses import SelfSupervisedLoss

    loss = SelfSupervisedLoss(
        photometric="photometric" in terms, depth="depth" in terms, normal="normal" in terms
    )

    def step(model: DenoiserNet, b: Batch) -> dict[str, torch.Tensor]:
        pred = model(b.depth, b.mask, b.full_width).float() * b.mask
        return dict(loss(pred, b.depth, b.mask, b.images, b.K, b.T_rig_camera))

    return step


def _atomic_save(obj: Any, path: Path) -> None:
    buffer = io.BytesIO()  # a checkpoint is a few MB: whole in memory, then one atomic write
    torch.save(obj, buffer)
    write_atomic(path, buffer.getvalue())


def _machine() -> str:
    return f"{platform.machine()}, {os.cpu_count()} cores, CPU, torch {torch.__version__}"


def _reformed(model: DenoiserNet, form: str, init: str) -> DenoiserNet:
    """`model`'s weights in a network of another form with the same parameters (`chain` and
    `guarded`); a clear error for forms whose weights do not fit."""
    other = DenoiserNet(model.net.ndf, form)
    try:
        other.load_state_dict(model.state_dict())
    except RuntimeError:
        raise UserError(f"{init} is a {model.form!r} network; pass --form {model.form}") from None
    return other


def _describe_data(s: TrainSettings) -> str:
    from capture_service.sources.mock.worlds import TRAIN_FAMILIES, TRAIN_NOISE

    if s.data is not None:
        window = f"one {s.ssl_crop[1]}x{s.ssl_crop[0]} window of " if s.ssl_crop else "whole "
        return f"recorded sets of {s.data}: {window}every camera's view; no truth used"
    if s.mode == "supervised":
        how = f"random {s.crop}x{s.crop} crops of 640x360 views, against the clean depth"
    else:
        window = f"one {s.ssl_crop[1]}x{s.ssl_crop[0]} window of " if s.ssl_crop else "whole "
        how = f"{window}4-camera sets at {s.ssl_width}x{s.ssl_height}; clean depth unused"
    return (
        f"procedural worlds {list(TRAIN_FAMILIES)}, noise {list(TRAIN_NOISE)} (D415 model, "
        f"parameters drawn per sample), {how}"
    )


def train(
    out: Path,
    s: TrainSettings,
    resume: bool = False,
    time_limit_s: float | None = None,
    stop_at: int | None = None,
    command: str | None = None,
) -> dict[str, Any]:
    """Train into the checkpoint `out` (resuming it with `resume`) until the run's total
    steps, or for at most `time_limit_s` seconds of this session, or up to step `stop_at`;
    the checkpoint is written in each case. Returns the run's history."""
    if s.mode not in MODES:
        raise UserError(f"unknown training mode {s.mode!r}; choose from {', '.join(MODES)}")
    if s.data is not None and s.mode != "self-supervised":
        raise UserError(
            "--data trains from recorded sets, which have no truth: pass --mode self-supervised"
        )
    # what the run's record says it was: the command line, unless a caller names its own
    command = command or shlex.join(["capture-service", *sys.argv[1:]])
    torch.set_num_threads(s.threads)
    bf16 = cpu_has_bf16() if s.bf16 is None else s.bf16
    state: dict[str, Any] | None = None
    if resume:
        if not out.exists():
            raise UserError(
                f"{out}: nothing to resume (no such checkpoint); drop --resume to start"
            )
        state = torch.load(out, map_location="cpu", weights_only=False)
        if state.get("format") != CHECKPOINT_FORMAT or "optimizer" not in state:
            raise UserError(f"{out}: not a resumable training checkpoint")
        saved = state["settings"]
        saved["terms"] = tuple(saved.get("terms", ()))
        saved["validation_crop"] = tuple(saved.get("validation_crop", (256, 320)))
        if saved.get("ssl_crop") is not None:
            saved["ssl_crop"] = tuple(saved["ssl_crop"])
        s = replace(TrainSettings(**saved), steps=s.steps, threads=s.threads,
                    checkpoint_every_s=s.checkpoint_every_s)  # fmt: skip
        model = DenoiserNet(s.ndf, s.form)
        model.load_state_dict(state["state_dict"])
        history = state["training"]
    else:
        if out.exists():
            raise UserError(f"{out} exists; pass --resume to continue it, or choose another name")
        torch.manual_seed(s.seed)
        history = {"runs": []}
        if s.init:
            model, init_ckpt = load_checkpoint(Path(s.init))
            if model.form != s.form:
                model = _reformed(model, s.form, s.init)
            previous = init_ckpt["training"]
            history = {"runs": [dict(r) for r in previous.get("runs", [previous])]}
            if "curve" in init_ckpt and "curve" not in history["runs"][-1]:
                history["runs"][-1]["curve"] = init_ckpt["curve"]
        else:
            model = DenoiserNet(s.ndf, s.form)
        history["runs"].append({
            "mode": s.mode, "form": s.form, "command": command,
            "data": _describe_data(s), "settings": asdict(s) | {"bf16": bf16},
            "steps": 0, "wall_time_s": 0.0, "sessions": [],
        })  # fmt: skip
    model.train()
    if s.channels_last:
        model = model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    opt = torch.optim.Adam(model.parameters(), lr=s.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _schedule(s.steps))
    rng = np.random.default_rng(s.seed)
    step = 0
    curve: list[dict[str, float]] = []
    # the saved pool, rendered again (checkpoints from before pools were saved: a fresh one)
    saved_pool = state.get("pool") if state is not None else None
    run = history["runs"][-1]
    pool: WorldPool | None = None
    if s.data is not None:
        from capture_service.recording.dataset import MultiViewDataset

        dataset = MultiViewDataset(Path(s.data))
        if len(dataset) == 0:
            raise UserError(f"{s.data}: holds no complete set to train on; record some first")
        # the paper's photometric term on colour where the recording has it for every camera
        # (registered to depth), on IR otherwise; a set without colour falls back to its IR
        use_color = any(dataset.with_color(i)[1] is not None for i in range(min(len(dataset), 8)))
        run["photometric_images"] = "colour registered to depth" if use_color else "IR"
        log.info("training on %d recorded sets of %s (cameras %s), photometric term on %s",
                 len(dataset), s.data, ", ".join(dataset.cameras),
                 run["photometric_images"])  # fmt: skip
        loss_fn: Callable[[DenoiserNet, Batch], dict[str, torch.Tensor]] = self_supervised_step(
            s.terms
        )

        def next_batch() -> Batch:
            i = int(rng.integers(len(dataset)))
            world, color = dataset.with_color(i) if use_color else (dataset[i], None)
            return world_batch(world, s.ssl_crop, rng, color)
    elif s.mode == "supervised":
        # a new world every fourth step (four crops a step): rendering one costs a step's time
        crops = pool = WorldPool(rng, refresh_every=16, state=saved_pool)
        loss_fn = functools.partial(
            supervised_loss, huber_m=s.huber_m, flying_weight=s.flying_weight
        )

        def next_batch() -> Batch:
            return crops.crops(s.batch, s.crop)
    else:
        worlds = pool = WorldPool(
            rng, width=s.ssl_width, height=s.ssl_height, refresh_every=2, state=saved_pool
        )
        loss_fn = self_supervised_step(s.terms)
        run["photometric_images"] = "IR"

        def next_batch() -> Batch:
            return world_batch(worlds.draw(), s.ssl_crop, rng)

    if state is not None:
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        # loading a schedule does not set the optimiser's rate for the next step: do it here
        factor = _schedule(s.steps)(int(state["step"]))
        for group, base in zip(opt.param_groups, sched.base_lrs, strict=True):
            group["lr"] = base * factor
        rng.bit_generator.state = state["rng"]["numpy"]
        torch.set_rng_state(state["rng"]["torch"])
        step = int(state["step"])
        curve = state["curve"]
    validate = Validation(s.validation_crop)
    progress = Progress(s.steps, step)
    session = {
        "from_step": step, "machine": _machine(), "started": time.strftime("%Y-%m-%d %H:%M"),
        "command": command,
    }  # fmt: skip
    run["sessions"].append(session)
    session_start = time.perf_counter()
    wall_before = float(run["wall_time_s"])
    last_save = time.perf_counter()
    recent: list[float] = []
    last_val = validate(model) if step == 0 else (curve[-1] if curve else {})
    if step == 0:
        curve.append({"step": 0, "loss": math.nan, **last_val})

    def save() -> None:
        wall = time.perf_counter() - session_start
        session.update(to_step=step, wall_time_s=round(wall, 1))
        run.update(steps=step, wall_time_s=round(wall_before + wall, 1), curve=curve)
        history["total_steps"] = sum(int(r["steps"]) for r in history["runs"])
        history["total_wall_time_s"] = round(sum(float(r["wall_time_s"]) for r in history["runs"]), 1)  # fmt: skip
        _atomic_save({
            "format": CHECKPOINT_FORMAT, "ndf": s.ndf, "form": s.form,
            "depth_clip_m": list(DEPTH_CLIP_M), "training": history,
            "state_dict": {k: v.contiguous() for k, v in model.state_dict().items()},
            "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "step": step,
            "rng": {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state()},
            "pool": pool.state() if pool is not None else None,
            "curve": curve, "settings": asdict(s),
        }, out)  # fmt: skip
        write_curve(out, curve, f"{s.mode}, {s.form} form")

    deadline = math.inf if time_limit_s is None else time.perf_counter() + time_limit_s
    last = s.steps if stop_at is None else min(s.steps, stop_at)
    try:
        while step < last and time.perf_counter() < deadline:
            b = next_batch()
            if s.channels_last:
                b.depth = b.depth.contiguous(memory_format=torch.channels_last)
                b.mask = b.mask.contiguous(memory_format=torch.channels_last)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                losses = loss_fn(model, b)
            opt.zero_grad(set_to_none=True)
            losses["total"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            sched.step()
            step += 1
            recent.append(float(losses["total"].detach()))
            if step % s.validate_every == 0 or step == s.steps:
                last_val = validate(model)
                curve.append({"step": step, "loss": float(np.mean(recent)), **last_val})
                recent = []
            text = " ".join(f"{k} {float(v.detach()):.4g}" for k, v in losses.items())
            if last_val:
                text += f"  val MAE {last_val['val_mae_mm']:.2f} mm (raw {last_val['raw_mae_mm']:.2f})"  # fmt: skip
            progress.update(step, text, force=step == s.steps)
            if time.perf_counter() - last_save > s.checkpoint_every_s:
                save()
                last_save = time.perf_counter()
    finally:
        progress.close()
        save()
    return history


def _schedule(total: int) -> Callable[[int], float]:
    """A short warm-up, then cosine decay to a tenth over the run's total steps."""
    warm = min(200, max(1, total // 50))

    def factor(step: int) -> float:
        if step < warm:
            return (step + 1) / warm
        return 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warm) / max(1, total - warm))))  # fmt: skip

    return factor


def write_curve(checkpoint: Path, curve: list[dict[str, float]], title: str) -> tuple[Path, Path]:
    """The learning curve beside the checkpoint: `NAME.curve.json` and `NAME.curve.png`
    (training loss, and validation MAE of the model and of raw depth, against steps)."""
    json_path = checkpoint.with_name(checkpoint.stem + ".curve.json")
    png_path = checkpoint.with_name(checkpoint.stem + ".curve.png")
    write_atomic(json_path, (json.dumps(curve, indent=1) + "\n").encode(), durable=False)
    cv2.imwrite(str(png_path), _plot(curve, title))
    return json_path, png_path


def _plot(curve: list[dict[str, float]], title: str) -> np.ndarray:
    w, h, pad = 900, 420, 60
    img = np.full((h, w, 3), 255, np.uint8)
    steps = [c["step"] for c in curve]
    x_max = max(max(steps, default=1), 1)
    series = [
        ("val MAE mm", [c.get("val_mae_mm", math.nan) for c in curve], (200, 60, 20)),
        ("raw MAE mm", [c.get("raw_mae_mm", math.nan) for c in curve], (120, 120, 120)),
        ("train loss x1000", [1000 * c.get("loss", math.nan) for c in curve], (30, 140, 30)),
    ]
    values = [v for _, ys, _ in series for v in ys if math.isfinite(v)]
    y_max = max(values, default=1.0) * 1.1 or 1.0

    def pt(x: float, y: float) -> tuple[int, int]:
        return int(pad + (w - 2 * pad) * x / x_max), int(h - pad - (h - 2 * pad) * y / y_max)

    cv2.rectangle(img, (pad, pad), (w - pad, h - pad), (0, 0, 0), 1)
    for frac in (0.0, 0.25, 0.5, 0.75, 1.0):
        yv = y_max * frac
        cv2.putText(img, f"{yv:.1f}", (5, pt(0, yv)[1] + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)  # fmt: skip
        xv = x_max * frac
        cv2.putText(img, f"{xv:.0f}", (pt(xv, 0)[0] - 15, h - pad + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)  # fmt: skip
    for i, (name, ys, colour) in enumerate(series):
        pts = [pt(x, y) for x, y in zip(steps, ys, strict=True) if math.isfinite(y)]
        for a, b in itertools.pairwise(pts):
            cv2.line(img, a, b, colour, 2, cv2.LINE_AA)
        cv2.putText(img, name, (pad + 10 + 200 * i, pad - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA)  # fmt: skip
    cv2.putText(img, f"{title} (steps)", (pad, h - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)  # fmt: skip
    return img
