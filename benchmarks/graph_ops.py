"""The classical operators inside the chain and guarded forms' graph, as the engines run them:
the formulation the models export now (slices of one padded copy, a sorting network, each
symmetric smoother weight computed once) against the one they exported before (a one-hot
convolution to 9 channels, a sort over them), per operator and for a whole model, at
640x360, one frame, one and two engine threads.

    python benchmarks/graph_ops.py models/d415_guarded.onnx --out benchmarks/results/graph_ops

writes `graph_ops.json` and `graph_ops.md`. Both graphs of a model carry the same weights;
the report gives how far their outputs lie apart. About 3 minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import contextlib
import platform
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import write_results

from capture_service.denoise.runtime import Denoiser
from capture_service.training import network
from capture_service.training.export import export_onnx, load_checkpoint, save_checkpoint

HEIGHT, WIDTH = 360, 640


# --- the formulation the models exported before ----------------------------------------------


def _window_by_conv(x: Tensor) -> list[Tensor]:
    return list(network.neighbours(x, 1).split(1, dim=1))


def _median_by_sort(depth: Tensor, mask: Tensor) -> Tensor:
    d_n, m_n = network.neighbours(depth, 1), network.neighbours(mask, 1)
    ordered, _ = torch.sort(torch.where(m_n > 0, d_n, torch.full_like(d_n, 1e4)), dim=1)
    count = m_n.sum(1, keepdim=True)
    low = torch.div(count - 1, 2, rounding_mode="floor").clamp(min=0).long()
    high = torch.div(count, 2, rounding_mode="floor").clamp(min=0, max=8).long()
    return 0.5 * (torch.gather(ordered, 1, low) + torch.gather(ordered, 1, high)) * mask


def _smooth_by_conv(
    depth: Tensor, mask: Tensor, fb: Tensor, passes: int = network.CHAIN_PASSES,
    sigma_px: float = network.CHAIN_SIGMA_PX,
) -> Tensor:  # fmt: skip
    disp = fb / depth.clamp(min=0.05) * mask
    m_n = network.neighbours(mask, 1)
    for _ in range(passes):
        d_n = network.neighbours(disp, 1)
        weight = m_n * torch.exp(-torch.square((d_n - disp) / sigma_px))
        disp = (weight * d_n).sum(1, keepdim=True) / weight.sum(1, keepdim=True).clamp(min=1e-6)
        disp = disp * mask
    return fb / disp.clamp(min=1e-6) * mask


@contextlib.contextmanager
def before() -> Iterator[None]:
    """The network module with its operators as they were formulated before."""
    saved = network.window3, network.masked_median3, network.disparity_smooth
    network.window3 = _window_by_conv
    network.masked_median3 = _median_by_sort
    network.disparity_smooth = _smooth_by_conv
    try:
        yield
    finally:
        network.window3, network.masked_median3, network.disparity_smooth = saved


# --- timing --------------------------------------------------------------------------------------


class _Op(torch.nn.Module):
    def __init__(self, f: Callable[[Tensor, Tensor], Tensor]) -> None:
        super().__init__()
        self.f = f

    def forward(self, depth: Tensor, mask: Tensor) -> Tensor:
        return self.f(depth, mask)


OPERATORS: dict[str, Callable[[Tensor, Tensor], Tensor]] = {
    "disparity smoother (8 passes)": lambda d, m: network.disparity_smooth(d, m, network._fb(d)),
    "masked 3x3 median": lambda d, m: network.masked_median3(d, m),
    "edge rule": lambda d, m: network.edge_guard(d * 1.01, d, d, m),
}


def _sample() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    depth = (0.5 + 3 * rng.random((1, 1, HEIGHT, WIDTH))).astype(np.float32)
    mask = (rng.random(depth.shape) > 0.3).astype(np.float32)
    return depth * mask, mask


def _median_ms(call: Callable[[], object], repeats: int) -> float:
    """The median wall time of `call` in ms, after one warm-up call."""
    call()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        call()
        times.append(time.perf_counter() - t0)
    return 1000 * float(np.median(times))


def _time_onnx(path: Path, threads: int, repeats: int) -> float:
    import openvino as ov

    depth, mask = _sample()
    core = ov.Core()
    model = core.read_model(str(path))
    model.reshape({i.get_any_name(): list(depth.shape) for i in model.inputs})
    request = core.compile_model(model, "CPU", {"INFERENCE_NUM_THREADS": threads}).create_infer_request()  # fmt: skip
    feed = dict(zip([i.get_any_name() for i in model.inputs], (depth, mask), strict=True))
    return _median_ms(lambda: request.infer(feed), repeats)


def _time_model(path: Path, threads: int, repeats: int, frame: np.ndarray) -> tuple[float, np.ndarray]:  # fmt: skip
    den = Denoiser(path, threads=threads)
    return _median_ms(lambda: den.denoise(frame, 0.001), repeats), den.denoise(frame, 0.001)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("model", type=Path, help="an exported chain or guarded model")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--rounds", type=int, default=2, help="alternate before/now this often")
    p.add_argument("--out", type=Path)
    args = p.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="graph_ops-"))
    depth, mask = (torch.from_numpy(a) for a in _sample())
    axes = {0: "batch", 2: "height", 3: "width"}
    graphs: dict[str, dict[str, Path]] = {}
    for name, f in OPERATORS.items():
        for version, ctx in (("before", before), ("now", contextlib.nullcontext)):
            path = tmp / f"{len(graphs)}-{version}.onnx"
            with ctx():
                torch.onnx.export(
                    _Op(f), (depth, mask), str(path), input_names=["depth", "mask"],
                    output_names=["out"], dynamic_axes={"depth": axes, "mask": axes, "out": axes},
                    opset_version=17, dynamo=False,
                )  # fmt: skip
            graphs.setdefault(name, {})[version] = path
    model, ckpt = load_checkpoint(args.model)
    checkpoint = tmp / "model.pt"
    save_checkpoint(model, checkpoint, ckpt["training"], tuple(ckpt["depth_clip_m"]))
    models = {}
    for version, ctx in (("before", before), ("now", contextlib.nullcontext)):
        models[version] = tmp / version / f"{args.model.stem}.onnx"
        with ctx():
            export_onnx(checkpoint, models[version])
    frame = np.rint(depth[0, 0].numpy() * 1000).astype(np.uint16)
    rows: dict[str, dict[str, list[float]]] = {}
    outputs: dict[str, np.ndarray] = {}
    for _ in range(args.rounds):  # alternate, so that a busy host slows both alike
        for threads in (1, 2):
            for name, versions in graphs.items():
                for version, path in versions.items():
                    ms = _time_onnx(path, threads, args.repeats)
                    rows.setdefault(f"{name}|{threads}", {}).setdefault(version, []).append(ms)
            for version, path in models.items():
                ms, outputs[version] = _time_model(path, threads, args.repeats, frame)
                key = f"whole model {args.model.stem}|{threads}"
                rows.setdefault(key, {}).setdefault(version, []).append(ms)
    diff = np.abs(outputs["now"].astype(int) - outputs["before"].astype(int))
    report: dict[str, Any] = {
        "model": str(args.model),
        "size": f"{WIDTH}x{HEIGHT}",
        "engine": "OpenVINO CPU (the operators: compiled for the frame's shape; the model: the "
        "service's engine)",
        "machine": f"{platform.machine()}, {platform.processor() or 'CPU'}",
        "command": " ".join(["python", *sys.argv]),
        "date": time.strftime("%Y-%m-%d"),
        "rows": {
            key: {v: float(np.median(ms)) for v, ms in versions.items()}
            for key, versions in rows.items()
        },
        "model_outputs_differ": {
            "max_mm": int(diff.max()),
            "pixels": int((diff > 0).sum()),
            "of": int(diff.size),
        },
    }
    write_results(report, markdown(report), args.out)


def markdown(report: dict[str, Any]) -> str:
    d = report["model_outputs_differ"]
    lines = [
        "# In-graph operators: before and now",
        "",
        f"{report['size']}, one frame (30 % invalid), {report['engine']}; medians, before and "
        f"now alternated. {report['machine']}, {report['date']}, `{report['command']}`. The "
        f"two exports of the model give the same depth but on {d['pixels']} of {d['of']} "
        f"pixels, which differ by at most {d['max_mm']} mm (the smoother's sums in another "
        "order).",
        "",
        "| operator | threads | before ms | now ms | now / before |",
        "|---|---|---|---|---|",
    ]
    for key, r in report["rows"].items():
        name, threads = key.split("|")
        lines.append(
            f"| {name} | {threads} | {r['before']:.1f} | {r['now']:.1f} | "
            f"{r['now'] / r['before']:.2f} |"
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
