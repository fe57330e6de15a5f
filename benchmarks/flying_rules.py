"""Fixed flying-pixel rules on top of a model, on validation views, region by region: what
putting flying pixels back costs at depth edges, and in time. A rule takes the 3x3 masked
median of the input for each valid pixel that is unsupported: no valid neighbour within
`radius` pixels whose disparity is within `share` of its own, and (with `min_neighbours`)
at least that many valid 8-neighbours, so that the median has a majority to go by.

    python benchmarks/flying_rules.py models/d415_fast.onnx \
        --out benchmarks/results/flying_rules

Flying pixels sit between two surfaces; the true pixels beside a depth edge sit on one,
with a neighbour of their own surface close by. Support tells the two apart, but not
always: each true edge pixel the rule takes for a flying one lands on the other surface,
a whole depth jump off. About a minute on 2 cores with the defaults.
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

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import add_view_arguments, region_tables, write_results
from validation_regions import score_setting

from capture_service.sources.mock.worlds import VALIDATION_FAMILIES
from capture_service.training.export import load_checkpoint
from capture_service.training.network import masked_median3, window, window3

Net = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
# (radius, share, min_neighbours): the rules compared
RULES = ((1, 0.02, 0), (2, 0.02, 0), (3, 0.02, 0), (3, 0.04, 0), (2, 0.02, 4), (3, 0.02, 4))


def unsupported(depth: torch.Tensor, mask: torch.Tensor, radius: int, share: float) -> torch.Tensor:
    """Valid pixels with no valid neighbour within `radius` (a square window) whose disparity
    is within `share` of their own."""
    disp = mask / depth.clamp(min=0.05)
    near, valid = window(disp, radius), window(mask, radius)
    del near[len(near) // 2], valid[len(valid) // 2]  # not the pixel itself
    gap = torch.full_like(disp, 1e3)
    for n, m in zip(near, valid, strict=True):
        gap = torch.minimum(gap, torch.where(m > 0, (n - disp).abs(), 1e3))
    return (gap > share * disp) & (mask > 0)


def with_rule(net: Net, radius: int, share: float, min_neighbours: int) -> Net:
    def denoise(depth: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        out = net(depth, mask)
        fly = unsupported(depth, mask, radius, share)
        if min_neighbours:
            fly &= (sum(window3(mask)) - mask) >= min_neighbours
        return torch.where(fly, masked_median3(depth, mask), out)

    return denoise


def rule_name(radius: int, share: float, min_neighbours: int) -> str:
    name = f"+ rule r{radius} {share:.0%}"
    return name + (f" n>={min_neighbours}" if min_neighbours else "")


def median_ms(fn: Callable[[], Any], repeats: int = 15) -> float:
    fn()
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        fn()
        times.append((time.perf_counter() - started) * 1000)
    return statistics.median(times)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("model", type=Path, help="an exported model or a checkpoint")
    add_view_arguments(p)
    args = p.parse_args(argv)
    torch.set_num_threads(2)
    net = load_checkpoint(args.model)[0].eval()
    nets: dict[str, Net] = {args.model.stem: net}
    for rule in RULES:
        nets[rule_name(*rule)] = with_rule(net, *rule)
    started = time.time()
    results = {s: score_setting(nets, s, args.worlds, args.cameras) for s in args.noise}
    # time in torch on one 640x360 frame: the model, and each rule's own work beside it
    depth = torch.rand(1, 1, 360, 640) * 3 + 0.5
    mask = (torch.rand(1, 1, 360, 640) > 0.3).float()
    depth = depth * mask
    with torch.no_grad():
        model_ms = median_ms(lambda: net(depth, mask))
        timing = {
            rule_name(*rule): median_ms(lambda rule=rule: nets[rule_name(*rule)](depth, mask))
            - model_ms
            for rule in RULES
        }
    meta = {
        "model": str(args.model),
        "families": list(VALIDATION_FAMILIES),
        "views": f"{args.worlds} worlds x {args.cameras} cameras per setting, one frame each",
        "model_ms_torch_640x360": round(model_ms, 2),
        "rule_ms_torch_640x360": {k: round(v, 2) for k, v in timing.items()},
        "machine": f"{platform.machine()}, {platform.processor() or 'CPU'}",
        "command": " ".join(["python", "benchmarks/flying_rules.py", *(argv or sys.argv[1:])]),
        "date": time.strftime("%Y-%m-%d"),
        "seconds": round(time.time() - started, 1),
    }
    report = {"meta": meta, "results": results}
    write_results(report, markdown(results, meta), args.out)
    return report


def markdown(results: dict[str, dict[str, Any]], meta: dict[str, Any]) -> str:
    cost = ", ".join(f"{k} {v:.1f} ms" for k, v in meta["rule_ms_torch_640x360"].items())
    lines = [
        "# Flying-pixel rules on validation views",
        "",
        f"`{meta['model']}` alone and with each rule; family {', '.join(meta['families'])}; "
        f"{meta['views']}. RMSE in mm by region (flying pixels, raw over 100 mm off, scored "
        "apart; `all` is every other pixel), 95 % bootstrap intervals over worlds. In torch "
        f"on a 640x360 frame the model takes {meta['model_ms_torch_640x360']:.1f} ms and the "
        f"rules add (medians of 15): {cost}. {meta['machine']}, {meta['seconds']} s, "
        f"{meta['date']}, `{meta['command']}`.",
    ]
    lines += region_tables(results)
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
