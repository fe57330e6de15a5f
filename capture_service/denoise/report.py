"""Evaluation reports of depth denoisers: JSON, Markdown tables and a comparison figure
(torch-free; the figure is drawn with OpenCV only).

`evaluate_synthetic` and `evaluate_real` build the parts of a results dict; `write_report` writes
it. The results dict (also what `<stem>.json` holds, unchanged):

    {
      "meta": {...},                      # free-form: data, splits, versions, timings
      "tuning": {                         # optional: tuning.TunedFilter of each baseline
        "<name>": {"params": {...}, "score": RMSE mm, "table": [row, ...]}
      },
      "synthetic": [                      # one group per (family, noise) setting
        {"family": str, "noise": str, "frames": int,
         "methods": [                     # rows, in report order
           {"name": str, "kind": "raw" | "filter" | "model", "params": {...},
            "ms_per_frame": float | None,
            "metrics": quality.ErrorAccumulator.result()}
         ]}
      ],
      "real": [                           # real frames, no truth
        {"frame": str, "methods": [
           {"name": str, "kind": str, "params": {...}, "ms_per_frame": float | None,
            "checks": quality.real_frame_checks(...)}
        ]}
      ]
    }

Every key but "synthetic" may be absent. The Markdown file has one table per synthetic group
(rows: methods; columns: MAE, RMSE, edge-band RMSE, elsewhere RMSE, mean normal angle, shares
of normals within 10/20/30 degrees, flying share, invalid->valid count, ms per frame), the tuning
summary and one table per real frame.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from capture_service.denoise.quality import (
    EvalFrame,
    IntrinsicsLike,
    prepare_reference,
    real_frame_checks,
)
from capture_service.denoise.stage import DepthDenoiser, close_denoiser
from capture_service.denoise.tuning import (
    DEPTH_SCALE_MM,
    MAKERS,
    TunedFilter,
    run_denoiser,
)

__all__ = [
    "LABEL_H",
    "RAW",
    "REAL_HEADER",
    "SYNTHETIC_HEADER",
    "TILE_W",
    "FigureFrame",
    "Method",
    "evaluate_real",
    "evaluate_synthetic",
    "figure",
    "markdown",
    "tuned_method",
    "write_report",
]

log = logging.getLogger(__name__)

U16 = npt.NDArray[np.uint16]
U8 = npt.NDArray[np.uint8]


# --- building results -------------------------------------------------------------------------


@dataclass(frozen=True)
class Method:
    """One row of the report. `make` builds a fresh denoiser (None: the raw input itself), so
    that temporal state never carries over from one group or frame set to the next."""

    name: str
    kind: str  # "raw", "filter" or "model"
    make: Callable[[], DepthDenoiser] | None = None
    params: dict[str, Any] = field(default_factory=dict)


RAW = Method("raw", "raw")


def tuned_method(tuned: TunedFilter) -> Method:
    """The report row of a tuned default baseline (see tuning.MAKERS), at its best params."""
    make = MAKERS[tuned.name]
    params = dict(tuned.params)
    return Method(tuned.name, "filter", lambda: make(params), params)


def evaluate_synthetic(frames: Sequence[EvalFrame], methods: Sequence[Method]) -> list[dict[str, Any]]:  # fmt: skip
    """The "synthetic" part of the results: every method on every (family, noise) group of
    `frames`, each sequence fed in order to a fresh denoiser per group."""
    groups: dict[tuple[str, str], list[EvalFrame]] = {}
    for f in frames:
        groups.setdefault((f.family, f.noise), []).append(f)
    out = []
    for (family, noise), members in groups.items():
        refs = {id(f): prepare_reference(f.raw, f.truth, f.intrinsics) for f in members}
        rows = []
        for m in methods:
            if m.make is None:
                acc, ms = run_denoiser(_Identity(), members, refs)
                ms_out: float | None = None
            else:
                denoiser = m.make()
                try:
                    acc, ms = run_denoiser(denoiser, members, refs)
                finally:
                    close_denoiser(denoiser)
                ms_out = round(ms, 2)
            rows.append(_row(m, ms_out, metrics=acc.result()))
        out.append({"family": family, "noise": noise, "frames": len(members), "methods": rows})
    return out


def evaluate_real(
    frame: str,
    raw_mm: U16,
    k: IntrinsicsLike,
    methods: Sequence[Method],
    history: Sequence[U16] = (),
) -> dict[str, Any]:
    """One entry of the "real" part: `real_frame_checks` of every method on `raw_mm`. A
    temporal method first gets the frames of `history` (the ones before, in order); its
    ms_per_frame includes its setup when there is no history."""
    rows = []
    for m in methods:
        if m.make is None:
            rows.append(_row(m, None, checks=real_frame_checks(raw_mm, raw_mm, k)))
            continue
        denoiser = m.make()
        try:
            # a stateless filter gets a discarded first call, so that setup (the SDK's software
            # device) is not timed; a temporal one gets the history instead
            warm_up = history if getattr(denoiser, "temporal", False) else [raw_mm]
            for prev in warm_up:
                denoiser.denoise(prev, DEPTH_SCALE_MM, frame)
            t0 = time.perf_counter()
            est = denoiser.denoise(raw_mm, DEPTH_SCALE_MM, frame)
            ms = 1000 * (time.perf_counter() - t0)
        finally:
            close_denoiser(denoiser)
        rows.append(_row(m, round(ms, 2), checks=real_frame_checks(est, raw_mm, k)))
    return {"frame": frame, "methods": rows}


def _row(m: Method, ms: float | None, **result: Any) -> dict[str, Any]:
    return {"name": m.name, "kind": m.kind, "params": m.params, "ms_per_frame": ms, **result}


class _Identity:
    model_id = "raw"
    providers: list[str] = []  # noqa: RUF012 - never mutated

    def denoise(self, depth: U16, depth_scale: float, camera: str = "") -> U16:
        return depth


# --- writing ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class FigureFrame:
    """One frame of the figure: the input, the truth where known, and each method's output."""

    title: str
    raw: U16  # (H, W) mm
    truth: U16 | None  # (H, W) mm, or None for a real frame
    outputs: Mapping[str, U16]  # method name -> (H, W) mm, in column order


TILE_W = 320
LABEL_H = 18


def write_report(
    results: Mapping[str, Any],
    out_dir: Path,
    stem: str,
    figure_frames: Sequence[FigureFrame] = (),
    error_max_mm: float | None = None,
) -> list[Path]:
    """Write `<stem>.json`, `<stem>.md` and (when there are figure frames) `<stem>.png` into
    `out_dir`; returns the paths written. See `figure` for the picture's layout."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / f"{stem}.json", out_dir / f"{stem}.md"]
    text = json.dumps(results, indent=2, default=_json_default)
    paths[0].write_text(text + "\n")
    paths[1].write_text(markdown(json.loads(text)))  # plain data: TunedFilter etc. as dicts
    if figure_frames:
        png = out_dir / f"{stem}.png"
        if not cv2.imwrite(str(png), figure(figure_frames, error_max_mm)):
            raise OSError(f"could not write {png}")
        paths.append(png)
    log.info("wrote %s", ", ".join(str(p) for p in paths))
    return paths


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


# --- Markdown ---------------------------------------------------------------------------------


def _num(v: float | None, digits: int = 2) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def _pct(v: float | None, digits: int = 1) -> str:
    return "–" if v is None else f"{100 * v:.{digits}f}"


def _params(p: Mapping[str, Any]) -> str:
    return ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in p.items())


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return lines


SYNTHETIC_HEADER = (
    "method", "params", "MAE mm", "RMSE mm", "edge-band RMSE mm", "elsewhere RMSE mm",
    "normal ° mean", "<10° %", "<20° %", "<30° %", "flying %", "invalid→valid", "ms/frame",
)  # fmt: skip
REAL_HEADER = (
    "method", "params", "valid kept %", "invalid→valid", "plane RMS mm", "raw plane RMS mm",
    "ratio", "windows", "ms/frame",
)  # fmt: skip


def markdown(results: Mapping[str, Any]) -> str:
    """The report's Markdown: synthetic tables, the tuning summary, real-frame tables. Takes
    plain JSON data (what `<stem>.json` holds)."""
    lines = ["# Depth denoiser evaluation", ""]
    meta = results.get("meta")
    if meta:
        lines += [f"- {k}: {v}" for k, v in meta.items()] + [""]
    overall = results.get("overall")
    if overall:
        lines += ["## All held-out families and noise settings", ""]
        rows = [
            [name, _num(o["mae_mm"]), _num(o["rmse_mm"]), _num(o["normal_mean_deg"], 1),
             _pct(o["flying_share"], 2)]
            for name, o in overall.items()
        ]  # fmt: skip
        lines += _table(("method", "MAE mm", "RMSE mm", "normal ° mean", "flying %"), rows)
        lines += ["", "Pixel-weighted over every table below.", ""]
    for v in (results.get("verdicts") or {}).values():
        if not v.get("checks"):
            continue
        lines += [f"### Acceptance criteria: {v['model']}", ""]
        lines += [f"- {'holds' if ok else 'FAILS'}: {name}" for name, ok in v["checks"].items()]
        lines += [
            f"- RMSE / best tuned filter's ({v['best_filter']['rmse']}): {v['rmse_ratio_to_best_filter']}",
            f"- worse than raw in: {', '.join(v['worse_than_raw_in']) or 'none'}",
            f"- flying pixels added in: {', '.join(v['flying_added_in']) or 'none'}",
            "",
        ]
    for group in results.get("synthetic", []):
        lines += [f"## {group['family']} / {group['noise']} ({group['frames']} frames)", ""]
        lines += _table(SYNTHETIC_HEADER, [_synthetic_row(m) for m in group["methods"]])
        band = group["methods"][0]["metrics"]["edge_band"]["share"] if group["methods"] else None
        lines += [
            "",
            f"Edge band: within 2 px of a true depth edge ({_pct(band)} % of the pixels).",
            "Flying: more than 10 cm from the true depth along z. Normals: angle to the truth's,"
            " off true edges.",
            "",
        ]
    tuning = results.get("tuning")
    if tuning:
        lines += ["## Tuning (validation split)", ""]
        rows = [
            [name, _params(t["params"]), _num(t["score"]), str(len(t.get("table", [])))]
            for name, t in tuning.items()
        ]
        lines += _table(("filter", "best params", "RMSE mm", "grid points"), rows) + [""]
    for real in results.get("real", []):
        lines += [f"## Real frame {real['frame']}", ""]
        lines += _table(REAL_HEADER, [_real_row(m) for m in real["methods"]])
        if real["methods"]:
            criterion = real["methods"][0]["checks"]["plane_fit"]["criterion"]
            lines += ["", f"Plane fits: {criterion}; the same windows for every row.", ""]
    return "\n".join(lines).rstrip() + "\n"


def _synthetic_row(m: Mapping[str, Any]) -> list[str]:
    r = m["metrics"]
    n = r["normals"]
    return [
        m["name"],
        _params(m.get("params", {})),
        _num(r["mae_mm"]),
        _num(r["rmse_mm"]),
        _num(r["edge_band"]["rmse_mm"]),
        _num(r["elsewhere"]["rmse_mm"]),
        _num(n["mean_deg"], 1),
        _pct(n["under_10"]),
        _pct(n["under_20"]),
        _pct(n["under_30"]),
        _pct(r["flying_share"], 2),
        str(r["invalid_stays_invalid"]["violations"]),
        _num(m.get("ms_per_frame"), 1),
    ]


def _real_row(m: Mapping[str, Any]) -> list[str]:
    c = m["checks"]
    p = c["plane_fit"]
    est, raw = p["estimate_rms_mm"], p["raw_rms_mm"]
    return [
        m["name"],
        _params(m.get("params", {})),
        _pct(c["valid_kept"], 2),
        str(c["invalid_stays_invalid"]["violations"]),
        _num(est),
        _num(raw),
        _num(est / raw if est is not None and raw else None),
        str(p["windows"]),
        _num(m.get("ms_per_frame"), 1),
    ]


# --- the figure -------------------------------------------------------------------------------


def figure(frames: Sequence[FigureFrame], error_max_mm: float | None = None) -> U8:
    """(H, W, 3) BGR comparison picture.

    Columns: raw input, truth, then every method of the first frame's outputs, in order; each
    tile is TILE_W wide (the frame's aspect kept, every frame resized to the first one's tile
    height) under a LABEL_H label band. Each frame gives a depth row (turbo colour map, one
    depth range per frame: raw's 2nd to 98th percentile; black = no depth) and, where it has a
    truth, an error row below: |x - truth| of raw (under raw) and of each method (inferno, one
    scale shared by every error tile of the figure: `error_max_mm`, by default the 95th
    percentile of raw's error over all frames; black = not measured). The truth column of an
    error row holds the scale's legend. So the picture is (2 + methods) * TILE_W wide and
    (depth rows + error rows) * (tile height + LABEL_H) high.
    """
    if not frames:
        raise ValueError("figure() needs at least one frame")
    names = list(frames[0].outputs)
    h0, w0 = frames[0].raw.shape
    tile_h = max(1, round(TILE_W * h0 / w0))
    if error_max_mm is None:
        errs = [
            np.abs(f.raw.astype(np.float32) - f.truth)[(f.raw > 0) & (f.truth > 0)]
            for f in frames
            if f.truth is not None
        ]
        pooled = np.concatenate(errs) if errs else np.zeros(0, np.float32)
        error_max_mm = max(1.0, float(np.percentile(pooled, 95))) if pooled.size else 100.0
    rows: list[U8] = []
    for f in frames:
        depths = [f.raw, f.truth, *(f.outputs.get(n) for n in names)]
        labels = [f"{f.title}: raw", "truth" if f.truth is not None else "no truth", *names]
        lo, hi = _depth_range(f.raw)
        rows.append(
            np.hstack(
                [
                    _tile(_depth_colour(d, lo, hi) if d is not None else None, lab, tile_h)
                    for d, lab in zip(depths, labels, strict=True)
                ]
            )
        )
        if f.truth is not None:
            truth = f.truth
            tiles = [_tile(_error_colour(f.raw, truth, error_max_mm), "|raw - truth|", tile_h)]
            tiles.append(_tile(_legend(tile_h, error_max_mm), "error scale", tile_h))
            for n in names:
                out = f.outputs.get(n)
                img = _error_colour(out, truth, error_max_mm) if out is not None else None
                tiles.append(_tile(img, f"|{n} - truth|", tile_h))
            rows.append(np.hstack(tiles))
    return np.vstack(rows)


def _depth_range(raw: U16) -> tuple[float, float]:
    valid = raw[raw > 0]
    if not valid.size:
        return 0.0, 1.0
    lo, hi = (float(v) for v in np.percentile(valid, [2, 98]))
    return lo, max(hi, lo + 1.0)


def _depth_colour(depth: U16, lo: float, hi: float) -> U8:
    scaled = np.clip((depth.astype(np.float32) - lo) * (255.0 / (hi - lo)), 0, 255)
    # opencv's stubs (5.x) type the result as any integer or float array
    img = np.asarray(cv2.applyColorMap(scaled.astype(np.uint8), cv2.COLORMAP_TURBO), np.uint8)
    img[depth == 0] = 0
    return img


def _error_colour(est: U16, truth: U16, error_max_mm: float) -> U8:
    err = np.abs(est.astype(np.float32) - truth.astype(np.float32))
    scaled = np.clip(err * (255.0 / error_max_mm), 0, 255).astype(np.uint8)
    img = cv2.applyColorMap(scaled, cv2.COLORMAP_INFERNO)
    img[(est == 0) | (truth == 0)] = 0
    return img.astype(np.uint8, copy=False)


def _legend(tile_h: int, error_max_mm: float) -> U8:
    ramp = np.tile(np.linspace(0, 255, TILE_W).astype(np.uint8), (max(1, tile_h // 3), 1))
    img = np.zeros((tile_h, TILE_W, 3), np.uint8)
    img[: ramp.shape[0]] = cv2.applyColorMap(ramp, cv2.COLORMAP_INFERNO)
    _text(img, "0 mm", (4, ramp.shape[0] + 16))
    _text(img, f"{error_max_mm:.0f} mm and more", (TILE_W // 2, ramp.shape[0] + 16))
    return img


def _tile(img: U8 | None, label: str, tile_h: int) -> U8:
    tile = np.full((tile_h + LABEL_H, TILE_W, 3), 40, np.uint8)
    if img is not None:
        tile[LABEL_H:] = cv2.resize(img, (TILE_W, tile_h), interpolation=cv2.INTER_NEAREST)
    else:
        tile[LABEL_H:] = 0
    _text(tile, label, (4, LABEL_H - 5))
    return tile


def _text(img: U8, text: str, origin: tuple[int, int]) -> None:
    cv2.putText(img, text, origin, cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
