"""The paper's ablation of the self-supervised loss, as fine-tuning from one supervised model:
the depth term alone (an autoencoder of its input), photometric alone (P), P + depth (P+D)
and P + D + surface (P+D+N). Each variant starts from the same checkpoint and trains the same
steps; the table gives each variant's validation curve (MAE against truth on the nine held-out
validation frames, beside raw's) and its last value against the start.

    python benchmarks/ssl_ablation.py --init runs/pre.pt --steps 150 --lr 2e-5 \\
        --work runs/ablation --out benchmarks/results/ssl_ablation.json

`--collect` only reads the curves of runs already in `--work` (named after their terms).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

VARIANTS = {
    "autoencoder (D)": "depth",
    "P": "photometric",
    "P+D": "photometric,depth",
    "P+D+N": "photometric,depth,normal",
    # not in the paper: the surface prior without the pull towards the noisy input
    "P+N": "photometric,normal",
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--init", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--lr", type=float, default=2e-5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--work", type=Path, default=Path("runs/ablation"))
    ap.add_argument("--collect", action="store_true")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    rows = []
    for name, terms in VARIANTS.items():
        ckpt = args.work / f"{terms.replace(',', '_')}.pt"
        if not args.collect:
            from capture_service.training.trainer import TrainSettings, train

            settings = TrainSettings(
                mode="self-supervised", steps=args.steps, lr=args.lr, threads=args.threads,
                terms=tuple(terms.split(",")), validate_every=max(1, args.steps // 3),
                init=str(args.init),
            )  # fmt: skip
            # recorded as the equivalent command (the run's card names how to repeat it)
            command = (
                f"capture-service train -o {ckpt} --mode self-supervised --init {args.init} "
                f"--steps {args.steps} --lr {args.lr:g} --threads {args.threads} "
                f"--terms {terms} --validate-every {settings.validate_every}"
                "  # run by benchmarks/ssl_ablation.py"
            )
            train(ckpt, settings, command=command)
        curve = json.loads(ckpt.with_name(ckpt.stem + ".curve.json").read_text())
        rows.append({
            "variant": name, "terms": terms, "curve": curve,
            "start_mae_mm": round(curve[0]["val_mae_mm"], 2),
            "end_mae_mm": round(curve[-1]["val_mae_mm"], 2),
            "end_rmse_mm": round(curve[-1]["val_rmse_mm"], 2),
            "raw_mae_mm": round(curve[0]["raw_mae_mm"], 2),
        })  # fmt: skip
    report = {
        "init": str(args.init),
        "steps": args.steps,
        "lr": args.lr,
        "date": time.strftime("%Y-%m-%d"),
        "variants": rows,
    }
    text = json.dumps(report, indent=1)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
        lines = [
            "# Self-supervised loss ablation",
            "",
            f"Fine-tuning from `{args.init}` for {args.steps} steps at lr {args.lr}; validation "
            "MAE (mm) against truth on the nine held-out validation frames.",
            "",
            "| variant | terms | start MAE | end MAE | end RMSE | raw MAE |",
            "|---|---|---|---|---|---|",
        ]
        lines += [
            f"| {r['variant']} | {r['terms']} | {r['start_mae_mm']} | {r['end_mae_mm']} | "
            f"{r['end_rmse_mm']} | {r['raw_mae_mm']} |"
            for r in rows
        ]
        args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
