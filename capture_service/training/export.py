"""Checkpoints and their export to ONNX with a model card (`models/<name>.onnx` + `.json`)."""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path
from typing import Any

import torch

from capture_service.denoise.runtime import ModelCard, file_sha256
from capture_service.errors import UserError
from capture_service.fileio import write_atomic
from capture_service.training.network import DenoiserNet, count_macs, count_parameters

__all__ = [
    "ARCHITECTURE",
    "FORM_DESCRIPTIONS",
    "OPSET",
    "export_onnx",
    "load_checkpoint",
    "save_checkpoint",
]

OPSET = 17
ARCHITECTURE = "partial-convolution U-Net (Sterzentsenko et al., ICCV 2019)"
FORM_DESCRIPTIONS = {
    "direct": "the network's output is the depth (the paper's form)",
    "residual": "depth + mask * mean_depth * 0.02 * f(depth / mean_depth); f starts at zero",
    "filtered": (
        "a 5x5 edge-aware weighted mean over valid pixels (range 2 % of depth, two passes) "
        "inside the graph, plus a learned correction: gates on the differences to the 24 "
        "neighbours in the filtered image and a residual; the correction starts at zero"
    ),
    "chain": (
        "an edge-stopping smoother inside the graph (8 passes of a 3x3 weighted mean in the "
        "disparity domain, 0.25 px range, over adjacent valid pixels only, so never across an "
        "invalid gap), plus a learned correction that sees the input, the smoother's output, "
        "a masked 3x3 median and the distance to the nearest invalid pixel: gates on the "
        "differences to the 8 neighbours of the smoothed depth, blends towards the input and "
        "towards the median, and a residual; the correction starts at zero"
    ),
}
FORM_DESCRIPTIONS["guarded"] = FORM_DESCRIPTIONS["chain"] + (
    "; then a fixed rule: at a depth edge (valid 3x3 range over 4 % of the depth), a pixel "
    "with a valid neighbour within 2 % of its depth stays within 2 % of the smoothed depth"
)
FORM_DESCRIPTIONS["fast"] = (
    "each 2x2 block's median valid disparity, smoothed in the disparity domain "
    "(2 passes of the chain's smoother, at half resolution); a small network of plain "
    "convolutions at 1/4, 1/8 and 1/16 of the resolution corrects that estimate; an "
    "edge-aware upsampling brings back full resolution: each pixel takes a softmax-weighted "
    "mean of the 4 half-resolution estimates around it, weighted by closeness to its own "
    "disparity and by the network's logits, and keeps a learned share of its own "
    "measurement; the correction starts at zero"
)
ARCHITECTURES = {form: ARCHITECTURE for form in FORM_DESCRIPTIONS}
ARCHITECTURES["fast"] = (
    "U-Net of plain convolutions at a quarter of the resolution, inside a half-resolution "
    "disparity smoother and an edge-aware upsampling"
)


def save_checkpoint(model: DenoiserNet, path: Path, training: dict[str, Any] | None = None,
                    depth_clip_m: tuple[float, float] = (0.0, 10.0)) -> None:  # fmt: skip
    """Weights plus what the model card needs: width, depth clip and how it was trained."""
    torch.save(
        {
            "format": "capture-service/denoiser-checkpoint/1",
            "ndf": model.net.ndf,
            "form": model.form,
            "depth_clip_m": list(depth_clip_m),
            "training": training or {"data": "none (untrained)", "steps": 0},
            "state_dict": model.state_dict(),
        },
        path,
    )


def load_checkpoint(path: Path) -> tuple[DenoiserNet, dict[str, Any]]:
    """A model and its checkpoint dict, from a checkpoint or from an exported model (.onnx with
    its model card), so a shipped model can be trained further without its checkpoint."""
    if Path(path).suffix == ".onnx":
        return _from_onnx(Path(path))
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise UserError(f"{path}: checkpoint not found") from None
    except Exception as exc:
        raise UserError(f"{path}: not a readable checkpoint ({exc})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != "capture-service/denoiser-checkpoint/1":
        raise UserError(f"{path}: not a capture-service denoiser checkpoint")
    model = DenoiserNet(int(ckpt["ndf"]), str(ckpt.get("form", "direct")))
    model.load_state_dict(ckpt["state_dict"])
    return model.eval(), ckpt


def export_onnx(
    checkpoint: Path, out: Path, metrics: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Write `out` (.onnx) and its model card `out.with_suffix('.json')`; return the card."""
    if out.suffix != ".onnx":
        raise UserError(f"{out}: the output must be a .onnx file")
    model, ckpt = load_checkpoint(checkpoint)
    out.parent.mkdir(parents=True, exist_ok=True)
    depth = torch.rand(1, 1, 64, 64) * 4
    mask = (depth > 1).float()
    axes = {0: "batch", 2: "height", 3: "width"}
    started = time.perf_counter()
    torch.onnx.export(
        model, (depth * mask, mask), str(out), input_names=["depth", "mask"],
        output_names=["denoised"], dynamic_axes={"depth": axes, "mask": axes, "denoised": axes},
        opset_version=OPSET, dynamo=False,
    )  # fmt: skip
    card = {
        "format": "capture-service/model-card/1",
        "name": out.stem,
        "architecture": ARCHITECTURES[model.form],
        "ndf": model.net.ndf,
        "form": model.form,
        "form_description": FORM_DESCRIPTIONS[model.form],
        "parameters": count_parameters(model),
        "gmac_640x360": round(count_macs(model, 360, 640) / 1e9, 3),
        "inputs": {
            "depth": "float32 (N, 1, H, W), metres, 0 = invalid",
            "mask": "float32 (N, 1, H, W), 1 where depth > 0",
        },
        "outputs": {"denoised": "float32 (N, 1, H, W), metres; multiply by mask"},
        "input_normalisation": (
            "none: depth in metres"
            if model.form == "direct"
            else "inside the graph: depth divided by the image's mean valid depth"
        ),
        "depth_clip_m": ckpt["depth_clip_m"],
        "training": _with_curve(ckpt),
        "metrics": metrics or {},
        "onnx": {
            "file": out.name,
            "opset": OPSET,
            "bytes": out.stat().st_size,
            "sha256": file_sha256(out),
        },
        "exported": {
            "date": time.strftime("%Y-%m-%d"),
            "torch": torch.__version__,
            "machine": f"{platform.machine()}, {os.cpu_count()} cores",
            "seconds": round(time.perf_counter() - started, 2),
        },
    }
    write_atomic(out.with_suffix(".json"), (json.dumps(card, indent=2) + "\n").encode())
    return card


def _with_curve(ckpt: dict[str, Any]) -> dict[str, Any]:
    """The training history, its last run carrying the checkpoint's learning curve (runs
    saved before runs kept their own curve have it only at the checkpoint's top level)."""
    training = dict(ckpt["training"])
    runs = [dict(r) for r in training.get("runs", [])]
    if runs and "curve" not in runs[-1] and "curve" in ckpt:
        runs[-1]["curve"] = ckpt["curve"]
    if runs:
        training["runs"] = runs
    return training


def _from_onnx(path: Path) -> tuple[DenoiserNet, dict[str, Any]]:
    import numpy as np
    import onnx
    from onnx import numpy_helper

    card = ModelCard.load(path).raw  # the runtime's reader: one reader of a model card
    try:
        graph = onnx.load(str(path)).graph
    except (OSError, ValueError) as exc:
        raise UserError(f"{path}: cannot read the model ({exc})") from None
    model = DenoiserNet(int(card["ndf"]), str(card.get("form", "direct")))
    weights = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    state = model.state_dict()
    missing = sorted(set(state) - set(weights))
    if missing:
        raise UserError(f"{path}: not this network's export (no {missing[0]} among its weights)")
    model.load_state_dict({k: torch.from_numpy(np.array(weights[k])) for k in state})
    ckpt = {
        "format": "capture-service/denoiser-checkpoint/1",
        "ndf": card["ndf"],
        "form": card.get("form", "direct"),
        "depth_clip_m": card["depth_clip_m"],
        "training": card["training"],
        "state_dict": model.state_dict(),
    }
    return model.eval(), ckpt
