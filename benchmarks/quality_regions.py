"""Held-out denoising quality by region (`capture_service.denoise.heldout_eval`): every model
named against raw depth and the baselines, each tuned per noise setting until its optimum is
inside its grid or at its library's limit; 95 % bootstrap intervals over worlds.

    python benchmarks/quality_regions.py models/d415_guarded.onnx models/d415_chain.onnx \
        --out benchmarks/results/quality_regions

writes `quality_regions.json` and `quality_regions.md`. About 15 minutes on 2 cores with the
defaults (two models); `--test-worlds 1 --noise stereo_plain` for a quick look.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from capture_service.denoise import heldout_eval
from capture_service.denoise.runtime import Denoiser

REAL_FRAME = Path(__file__).resolve().parents[1] / "tests/data/d415_real/0_M11_depth_0.png"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("models", nargs="*", type=Path, help="ONNX models (with their cards)")
    p.add_argument("--out", type=Path, help="write OUT.json and OUT.md")
    p.add_argument("--test-worlds", type=int, default=4, help="per family and setting")
    p.add_argument("--test-cameras", type=int, default=2)
    p.add_argument("--tuning-worlds", type=int, default=2)
    p.add_argument("--noise", nargs="*", default=list(heldout_eval.TEST_NOISE))
    p.add_argument("--baselines", nargs="*", default=list(heldout_eval.BASELINES))
    p.add_argument("--threads", type=int, default=2, help="the models' engine threads")
    p.add_argument(
        "--real", nargs="*", type=Path, default=[REAL_FRAME],
        help="real D415 depth PNGs with device_repository.json beside them",
    )  # fmt: skip
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")

    def loader(path: Path):  # type: ignore[no-untyped-def]
        return lambda: Denoiser(path, threads=args.threads)

    models = {path.stem: loader(path) for path in args.models}
    results = heldout_eval.evaluate(
        models,
        test_worlds=args.test_worlds,
        test_cameras=args.test_cameras,
        tuning_worlds=args.tuning_worlds,
        noise=args.noise,
        baselines=args.baselines,
    )
    results["real"] = heldout_eval.real_frames(args.real, models, results["tuning"])
    results["meta"]["machine"] = f"{platform.machine()}, {platform.processor() or 'CPU'}"
    results["meta"]["command"] = " ".join(["python", *sys.argv])
    text = heldout_eval.markdown(results)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.with_suffix(".json").write_text(
            json.dumps(results, indent=1, default=heldout_eval.plain) + "\n"
        )
        args.out.with_suffix(".md").write_text(text)


if __name__ == "__main__":
    main()
