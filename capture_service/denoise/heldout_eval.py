"""The held-out evaluation by region: tuned baselines, static sequences, bootstrap intervals
(torch-free). What `benchmarks/quality_regions.py` runs.

Splits, each with world seeds of its own:

* test: the test families (`worlds.TEST_FAMILIES`) under every test noise setting
  (`TEST_NOISE`): three settings of the mock D415 model training never drew, and the two
  settings of `heldout_noise`, a sensor simulator written apart from the mock and never used
  for training or tuning of the network;
* tuning: other worlds of the same families and settings, on which every baseline is tuned
  per noise setting (`tune_widening`): more than fair to the baselines.

Every view is static for `SEQUENCE_FRAMES` frames with fresh noise in each, so temporal filters
get that much history; errors are scored on the last frame (`region_masks` regions) and
flicker over all of them.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from capture_service.denoise import heldout_noise
from capture_service.denoise.baselines import BilateralDenoiser, MedianDenoiser
from capture_service.denoise.quality import real_frame_checks
from capture_service.denoise.regions import (
    Flicker,
    RegionScores,
    paired_ratio_ci,
    region_masks,
)
from capture_service.denoise.stage import DepthDenoiser, close_denoiser
from capture_service.denoise.tuning import EdgeAwareMeanDenoiser, RealSenseDisparityChain
from capture_service.sources.mock.worlds import TEST_FAMILIES, WorldRenderer

__all__ = [
    "BASELINES",
    "FILTER_KINDS",
    "MAX_EXTENSIONS",
    "MOCK_TEST_NOISE",
    "RATIOS",
    "SDK_SPATIAL",
    "SDK_TEMPORAL",
    "SEQUENCE_FRAMES",
    "TEMPORAL_BASELINES",
    "TEST_NOISE",
    "TEST_SEED_BASE",
    "TUNING_SEED_BASE",
    "Axis",
    "Memo",
    "Params",
    "Raw",
    "Scores",
    "StaticView",
    "Then",
    "Tuned",
    "checks",
    "evaluate",
    "markdown",
    "plain",
    "real_frames",
    "score",
    "sdk_temporal",
    "tune_widening",
    "views",
]

log = logging.getLogger(__name__)

U16 = npt.NDArray[np.uint16]
Params = dict[str, Any]

MOCK_TEST_NOISE = ("d415_high_accuracy", "d415_rough", "wide_baseline_coarse")
TEST_NOISE = MOCK_TEST_NOISE + tuple(heldout_noise.SETTINGS)
SEQUENCE_FRAMES = 10
MAX_EXTENSIONS = 6  # past an end of an axis, per round
# baselines that use earlier frames of the view (the network sees one frame)
TEMPORAL_BASELINES = ("rs-chain", "median+rs-chain")
FILTER_KINDS = ("filter", "temporal filter")
TUNING_SEED_BASE = 4_000_000_000
TEST_SEED_BASE = 4_100_000_000


@dataclass(frozen=True)
class StaticView:
    """One camera's static view: `frames` noisy captures of one clean depth, and its truth."""

    world: str  # family/seed: the unit the bootstrap resamples
    family: str
    noise: str
    camera: str
    frames: list[U16]  # (H, W) z16 mm each
    truth: U16  # (H, W) z16 mm, 0 = unknown


def views(
    split: str,
    worlds: int,
    cameras: int,
    noise: Sequence[str] = TEST_NOISE,
    families: Sequence[str] = TEST_FAMILIES,
    frames: int = SEQUENCE_FRAMES,
) -> list[StaticView]:
    """The `split` ("tuning" or "test") views: `worlds` worlds of every family under every
    noise setting, `cameras` cameras of each, `frames` captures of each."""
    base = {"tuning": TUNING_SEED_BASE, "test": TEST_SEED_BASE}[split]
    renderer = WorldRenderer()
    out: list[StaticView] = []
    for fi, family in enumerate(families):
        for w in range(worlds):
            seed = base + 1000 * fi + w
            clean = renderer.clean(family, seed)[:cameras]
            for ni, setting in enumerate(noise):
                rng = np.random.default_rng([seed, ni, 0x2E610])
                captures: list[list[U16]] = [[] for _ in clean]
                truths: list[U16] = [c.depth for c in clean]
                for _ in range(frames):
                    if setting in heldout_noise.SETTINGS:
                        for i, c in enumerate(clean):
                            depth, truths[i] = heldout_noise.apply(c.depth, c.intrinsics.fx, setting, rng)  # fmt: skip
                            captures[i].append(depth)
                    else:
                        world = renderer.noisy(clean, setting, rng, family, seed)
                        for i, v in enumerate(world.views):
                            captures[i].append(v.depth)
                            truths[i] = v.truth
                for i, c in enumerate(clean):
                    out.append(StaticView(f"{family}/{seed}", family, setting, c.camera, captures[i], truths[i]))  # fmt: skip
    return out


# --- scoring ------------------------------------------------------------------------------------


@dataclass
class Scores:
    """One method's scores on a set of views: by region, and flicker with raw's beside it."""

    regions: RegionScores = field(default_factory=RegionScores)
    flicker: Flicker = field(default_factory=Flicker)
    raw_flicker: Flicker = field(default_factory=Flicker)
    ms: list[float] = field(default_factory=list)


def score(denoiser: DepthDenoiser, views_: Sequence[StaticView], last_only: bool = False) -> Scores:
    """Run `denoiser` over every view's frames in order (the view as its camera key, so
    temporal state never crosses views) and score the last frame by region. `last_only`
    feeds only the last frame (for stateless denoisers during tuning: no flicker then)."""
    out = Scores()
    temporal = bool(getattr(denoiser, "temporal", False))
    for n, v in enumerate(views_):
        key = f"{v.world}/{v.noise}/{v.camera}/{n}"
        frames = v.frames[-1:] if last_only and not temporal else v.frames
        outputs = []
        for f in frames:
            t0 = time.perf_counter()
            outputs.append(denoiser.denoise(f, 0.001, key))
            out.ms.append(1000 * (time.perf_counter() - t0))
        masks = region_masks(v.frames[-1], v.truth)
        out.regions.add(v.world, outputs[-1], v.truth, masks)
        if len(outputs) == len(v.frames) and len(outputs) > 1:
            interior = masks["interior"]
            out.flicker.add(outputs, interior)
            out.raw_flicker.add(v.frames, interior)
    return out


class Raw:
    """The input itself, as a method."""

    temporal = False
    model_id = "raw"

    def __init__(self) -> None:
        self.providers = ["none"]

    def denoise(self, depth: U16, depth_scale: float, camera: str = "") -> U16:
        return depth


class Then:
    """One denoiser's output fed to another (a single-frame model, then a temporal filter)."""

    temporal = True

    def __init__(self, first: DepthDenoiser, second: DepthDenoiser) -> None:
        self.first, self.second = first, second
        self.model_id = f"{first.model_id}+{second.model_id}"
        self.providers = [*first.providers, *second.providers]

    def denoise(self, depth: U16, depth_scale: float, camera: str = "") -> U16:
        return self.second.denoise(self.first.denoise(depth, depth_scale, camera), depth_scale, camera)  # fmt: skip

    def close(self) -> None:
        for d in (self.first, self.second):
            close_denoiser(d)


class Memo:
    """A stateless denoiser loaded once whose outputs are kept by input array, so that a
    second method built on it (`Then`) does not run it again over the same frames."""

    def __init__(self, load: Callable[[], DepthDenoiser]) -> None:
        self._load = load
        self._denoiser: DepthDenoiser | None = None
        self._outputs: dict[int, tuple[U16, U16]] = {}  # id(input) -> (input, output)

    def user(self) -> DepthDenoiser:
        return _MemoUser(self)

    def denoise(self, depth: U16, depth_scale: float, camera: str = "") -> U16:
        kept = self._outputs.get(id(depth))
        if kept is not None and kept[0] is depth:
            return kept[1]
        if self._denoiser is None:
            self._denoiser = self._load()
        out = self._denoiser.denoise(depth, depth_scale, camera)
        self._outputs[id(depth)] = (depth, out)  # the input kept alive: its id stays its own
        return out


class _MemoUser:
    """What `Memo.user` hands out: the memo's model id and outputs; closing it is a no-op
    (the memo's outputs serve the next user)."""

    temporal = False

    def __init__(self, memo: Memo) -> None:
        self._memo = memo
        self.model_id = "memo"
        self.providers = ["memo"]

    def denoise(self, depth: U16, depth_scale: float, camera: str = "") -> U16:
        return self._memo.denoise(depth, depth_scale, camera)


def sdk_temporal(alpha: float, delta: float) -> RealSenseDisparityChain:
    """librealsense's temporal filter alone, in the disparity domain (the spatial filter at
    alpha 1, magnitude 1: the pixel keeps its own value)."""
    return RealSenseDisparityChain(
        magnitude=1, spatial_alpha=1.0, temporal_alpha=alpha, temporal_delta=delta
    )


# --- tuning that widens its grid ----------------------------------------------------------------


@dataclass(frozen=True)
class Axis:
    """One parameter's search: start values, how to extend past the ends, and the library's
    own limits (None: unbounded)."""

    values: tuple[Any, ...]
    lo: float | None = None
    hi: float | None = None
    step: float = 2.0  # past an end: multiply (x step) or, for integers, add
    integer: bool = False

    def extend(self, value: Any, up: bool) -> Any | None:
        """The next value past `value` (towards `up`), or None at the library's limit."""
        if self.integer:
            nxt = value + int(self.step) if up else value - int(self.step)
        else:
            nxt = value * self.step if up else value / self.step
        if (self.hi is not None and nxt > self.hi) or (self.lo is not None and nxt < self.lo):
            edge = self.hi if up else self.lo
            return edge if edge is not None and edge != value else None
        return nxt


@dataclass
class Tuned:
    """A baseline's best point, every point tried, and where the optimum stands on each axis:
    "inside" the values tried, or at the library's "limit"."""

    name: str
    params: Params
    rmse_mm: float
    table: list[dict[str, Any]]
    position: dict[str, str]


def tune_widening(
    name: str,
    make: Callable[[Params], DepthDenoiser],
    axes: Mapping[str, Axis],
    views_: Sequence[StaticView],
    rounds: int = 2,
    objective: str = "all",
) -> Tuned:
    """Coordinate search on the RMSE in region `objective` (ties by MAE): each axis in turn
    over its values, then past whichever end the optimum sits on until it is inside or at
    the library's limit; `rounds` times over all axes. Every point is scored once (cached)."""
    tried: dict[tuple[Any, ...], dict[str, Any]] = {}
    keys = list(axes)

    def evaluate(p: Params) -> dict[str, Any]:
        key = tuple(p[k] for k in keys)
        if key not in tried:
            d = make(p)
            try:
                s = score(d, views_, last_only=True)
            finally:
                close_denoiser(d)
            r = s.regions.summary(bootstrap=1)[objective]
            tried[key] = {"params": dict(p), "rmse_mm": r["rmse_mm"], "mae_mm": r["mae_mm"]}
        return tried[key]

    def rank(row: dict[str, Any]) -> tuple[float, float]:
        return (round(row["rmse_mm"], 2), row["mae_mm"])

    best: Params = {k: a.values[len(a.values) // 2] for k, a in axes.items()}
    position: dict[str, str] = {}
    for _ in range(rounds):
        for k, axis in axes.items():
            values = sorted(set(axis.values) | {best[k]})
            for _ in range(MAX_EXTENSIONS + 1):
                rows = [evaluate(best | {k: v}) for v in values]
                i = min(range(len(values)), key=lambda j: rank(rows[j]))
                best = best | {k: values[i]}
                position[k] = "edge"  # unless the loop finds better below
                if 0 < i < len(values) - 1:
                    position[k] = "inside"
                    break
                nxt = axis.extend(values[i], up=i == len(values) - 1)
                if nxt is None or nxt in values or len(values) == 1:
                    position[k] = "limit" if len(values) > 1 else "fixed"
                    break
                values = sorted(values + [nxt])
    table = sorted(tried.values(), key=rank)
    log.info("%s: %d points; best %s (RMSE %.3f mm)", name, len(table), best, table[0]["rmse_mm"])
    return Tuned(name, best, float(evaluate(best)["rmse_mm"]), table, position)


# librealsense's filter options, with the SDK's own ranges as limits
SDK_SPATIAL = {
    "spatial_delta": Axis((4.0, 8.0, 16.0), lo=1.0, hi=50.0),
    "spatial_alpha": Axis((0.35, 0.5, 0.7), lo=0.25, hi=1.0, step=1.4),
    "magnitude": Axis((1, 2, 3), lo=1, hi=5, integer=True, step=1),
}
SDK_TEMPORAL = {
    "temporal_alpha": Axis((0.1, 0.2, 0.4), lo=0.0, hi=1.0),
    "temporal_delta": Axis((10.0, 20.0, 40.0), lo=1.0, hi=100.0),
}
# the baselines and their search axes; limits are the libraries' own option ranges
BASELINES: dict[str, tuple[Callable[[Params], DepthDenoiser], dict[str, Axis]]] = {
    "median": (
        lambda p: MedianDenoiser(**p),
        {"size": Axis((3, 5), lo=3, hi=7, integer=True, step=2)},
    ),
    "rs-spatial": (  # librealsense on one frame: disparity, spatial, depth (SDK ranges)
        lambda p: RealSenseDisparityChain(**p),
        dict(SDK_SPATIAL),
    ),
    "rs-chain": (  # librealsense: disparity, spatial, temporal, depth (SDK ranges)
        lambda p: RealSenseDisparityChain(**p),
        {**SDK_SPATIAL, **SDK_TEMPORAL},
    ),
    "median+rs-chain": (
        lambda p: RealSenseDisparityChain(median=3, **p),
        {**SDK_SPATIAL, **SDK_TEMPORAL},
    ),
    "bilateral": (
        lambda p: BilateralDenoiser(**p),
        {
            "sigma_depth_m": Axis((0.01, 0.02, 0.04), lo=1e-4),
            "sigma_space_px": Axis((2.0, 4.0, 8.0), lo=0.5, hi=64.0),
            "diameter": Axis((5, 9, 13), lo=3, hi=31, integer=True, step=4),
        },
    ),
    "edge-aware-mean": (
        lambda p: EdgeAwareMeanDenoiser(**p),
        {
            "relative_range": Axis((0.005, 0.01, 0.02), lo=1e-4),
            "passes": Axis((2, 4, 6), lo=1, hi=16, integer=True, step=2),
            "radius": Axis((1, 2, 3), lo=1, hi=6, integer=True, step=1),
        },
    ),
}


# --- the whole evaluation -----------------------------------------------------------------------


def evaluate(
    models: Mapping[str, Callable[[], DepthDenoiser]],
    test_worlds: int = 4,
    test_cameras: int = 2,
    tuning_worlds: int = 2,
    tuning_cameras: int = 1,
    noise: Sequence[str] = TEST_NOISE,
    baselines: Sequence[str] = tuple(BASELINES),
) -> dict[str, Any]:
    """Tune every baseline per noise setting, score raw, the baselines and `models` (name ->
    loader) on the test split; results per setting, pooled per simulator, and the checks."""
    started = time.perf_counter()
    results: dict[str, Any] = {"settings": {}, "tuning": {}}
    for setting in noise:
        log.info("%s: rendering", setting)
        tuning = views("tuning", tuning_worlds, tuning_cameras, noise=(setting,))
        test = views("test", test_worlds, test_cameras, noise=(setting,))
        methods: dict[str, tuple[str, Callable[[], DepthDenoiser]]] = {"raw": ("raw", Raw)}
        results["tuning"][setting] = {}
        for name in baselines:
            make, axes = BASELINES[name]
            t = tune_widening(name, make, axes, tuning)
            results["tuning"][setting][name] = {
                "params": t.params, "rmse_mm": t.rmse_mm, "position": t.position,
                "points": len(t.table), "table": t.table,
            }  # fmt: skip
            kind = "temporal filter" if name in TEMPORAL_BASELINES else "filter"
            methods[name] = (kind, _bound(make, t.params))
        temporal = results["tuning"][setting].get("rs-chain", {}).get("params")
        for name, load in models.items():
            # one run of the model serves both rows: its outputs are kept for the second
            memo = Memo(load)
            methods[name] = ("model", memo.user)
            if temporal is not None:  # the same outputs, then the SDK's temporal filter
                a, d = temporal["temporal_alpha"], temporal["temporal_delta"]
                methods[f"{name}+sdk-temporal"] = ("model then temporal filter", _then(memo.user, a, d))  # fmt: skip
        rows: dict[str, Any] = {}
        scores: dict[str, Scores] = {}
        for name, (kind, load) in methods.items():
            log.info("%s: scoring %s", setting, name)
            d = load()
            try:
                s = score(d, test)
            finally:
                close_denoiser(d)
            scores[name] = s
            raw_flicker = s.raw_flicker.mean_mm()
            flicker = s.flicker.mean_mm()
            ratio = round(flicker / raw_flicker, 4) if flicker and raw_flicker else None
            rows[name] = {
                "kind": kind,
                "regions": s.regions.summary(),
                "flicker_mm": flicker,
                "flicker_ratio_to_raw": ratio,
                "ms_per_frame": round(float(np.median(s.ms)), 2),
            }
        best, single = _best_filter(rows), _best_filter(rows, ("filter",))
        _ratios(rows, {n: sc.regions for n, sc in scores.items()}, best, single)
        results["settings"][setting] = {
            "views": len(test),
            "worlds": len({v.world for v in test}),
            "best_filter": best,
            "best_single_frame_filter": single,
            "methods": rows,
            "_scores": scores,
        }
    results["pooled"] = _pooled(results["settings"])
    results["checks"] = checks(results)
    for s in results["settings"].values():
        s.pop("_scores")
    results["meta"] = {
        "families": list(TEST_FAMILIES),
        "noise": list(noise),
        "frames_per_view": SEQUENCE_FRAMES,
        "test": f"{test_worlds} worlds x {len(TEST_FAMILIES)} families x {test_cameras} cameras per setting, seeds from {TEST_SEED_BASE}",
        "tuning": f"{tuning_worlds} worlds x {len(TEST_FAMILIES)} families x {tuning_cameras} camera per setting, seeds from {TUNING_SEED_BASE}",
        "seconds": round(time.perf_counter() - started, 1),
        "date": time.strftime("%Y-%m-%d"),
    }
    return results


def real_frames(
    paths: Sequence[Path],
    models: Mapping[str, Callable[[], DepthDenoiser]],
    tuning: Mapping[str, Any],
    setting: str = "d415_high_accuracy",
) -> list[dict[str, Any]]:
    """`quality.real_frame_checks` (plane residuals on flat tiles; holes kept) of raw, the
    single-frame baselines at their optimum for the D415 `setting`, and `models`, on real
    D415 frames (which have no truth)."""
    from capture_service.denoise.benchmark import read_real_frame

    tuned: Mapping[str, Any] = tuning.get(setting) or next(iter(tuning.values()), {})
    methods: dict[str, Callable[[], DepthDenoiser]] = {"raw": Raw}
    for name, t in tuned.items():
        if name not in TEMPORAL_BASELINES:
            methods[name] = _bound(BASELINES[name][0], t["params"])
    methods.update(models)
    out = []
    for path in paths:
        depth, k = read_real_frame(path)
        rows = {}
        for name, load in methods.items():
            d = load()
            try:
                est = d.denoise(depth, 0.001, path.name)
            finally:
                close_denoiser(d)
            c = real_frame_checks(est, depth, k)
            rows[name] = {
                "plane_rms_mm": c["plane_fit"]["estimate_rms_mm"],
                "invalid_stays_invalid": c["invalid_stays_invalid"],
                "valid_kept": c["valid_kept"],
            }
        out.append({"frame": path.name, "tuned_for": setting, "methods": rows})
    return out


def _bound(make: Callable[[Params], DepthDenoiser], params: Params) -> Callable[[], DepthDenoiser]:  # fmt: skip
    return lambda: make(params)


def _then(load: Callable[[], DepthDenoiser], alpha: float, delta: float) -> Callable[[], DepthDenoiser]:  # fmt: skip
    return lambda: Then(load(), sdk_temporal(alpha, delta))


def _best_filter(rows: Mapping[str, Any], kinds: Sequence[str] = FILTER_KINDS) -> str | None:
    """The baseline of one of `kinds` with the lowest RMSE (flying pixels apart)."""
    filters = [n for n, r in rows.items() if r["kind"] in kinds]
    if not filters:
        return None
    return min(filters, key=lambda n: rows[n]["regions"]["all"]["rmse_mm"])


def _pooled(settings: Mapping[str, Any]) -> dict[str, Any]:
    """Per simulator (the mock D415's settings, the held-out sensor's): each method's scores
    merged over its settings; the best filter of the pool by RMSE."""
    pools = {"mock_d415": MOCK_TEST_NOISE, "heldout_sensor": tuple(heldout_noise.SETTINGS)}
    out: dict[str, Any] = {}
    for pool, members in pools.items():
        present = [settings[m] for m in members if m in settings]
        if not present:
            continue
        names = list(present[0]["methods"])
        merged: dict[str, RegionScores] = {}
        kinds = {}
        for name in names:
            acc = RegionScores()
            for s in present:
                acc.merge(_prefixed(s["_scores"][name].regions, s))
            merged[name] = acc
            kinds[name] = present[0]["methods"][name]["kind"]
        rows = {n: {"kind": kinds[n], "regions": merged[n].summary()} for n in names}
        best, single = _best_filter(rows), _best_filter(rows, ("filter",))
        _ratios(rows, merged, best, single)
        out[pool] = {
            "settings": list(members),
            "best_filter": best,
            "best_single_frame_filter": single,
            "methods": rows,
        }
    return out


def _ratios(
    rows: dict[str, Any], scores: Mapping[str, RegionScores], best: str | None, single: str | None
) -> None:
    """Each model's RMSE over the best filter's and over the best single-frame filter's,
    with paired bootstrap intervals, into its row."""
    for name, row in rows.items():
        if row["kind"] != "model":
            continue
        if best is not None:
            row["rmse_ratio_to_best_filter"] = paired_ratio_ci(scores[name], scores[best], "all")
        if single is not None:
            row["rmse_ratio_to_best_single_frame_filter"] = paired_ratio_ci(
                scores[name], scores[single], "all"
            )


def _prefixed(r: RegionScores, setting: Mapping[str, Any]) -> RegionScores:
    """`r` with its worlds told apart by setting (the same world under two settings is two
    units of the bootstrap: the noise differs)."""
    tag = id(setting)
    return RegionScores({f"{tag}/{w}": s for w, s in r.sums.items()})


def checks(results: Mapping[str, Any]) -> dict[str, Any]:
    """Each model against the issue's rules, per pool: RMSE <= 0.8x and MAE below the best
    filter's, every region no worse than raw in every setting, flying pixels no worse than
    the median chain's, flicker <= 0.5x raw's."""
    out: dict[str, Any] = {}
    models = [n for s in results["settings"].values() for n, r in s["methods"].items() if r["kind"] == "model"]  # fmt: skip
    for model in dict.fromkeys(models):
        c: dict[str, Any] = {}
        for pool, p in results["pooled"].items():
            me = p["methods"][model]["regions"]
            best = p["methods"][p["best_filter"]]["regions"]
            best_mae = min(
                r["regions"]["all"]["mae_mm"]
                for r in p["methods"].values()
                if r["kind"] in FILTER_KINDS
            )
            c[f"{pool}: rmse <= 0.8x best filter"] = (
                me["all"]["rmse_mm"] <= 0.8 * best["all"]["rmse_mm"]
            )
            single = p["methods"][p["best_single_frame_filter"]]["regions"]
            c[f"{pool}: rmse <= 0.8x best single-frame filter"] = (
                me["all"]["rmse_mm"] <= 0.8 * single["all"]["rmse_mm"]
            )
            c[f"{pool}: mae below best filter"] = me["all"]["mae_mm"] < best_mae
            med = p["methods"].get("median+rs-chain", {}).get("regions", {}).get("flying")
            if med and me["flying"]:
                c[f"{pool}: flying no worse than median+rs-chain"] = (
                    me["flying"]["rmse_mm"] <= med["rmse_mm"]
                )
        worse: list[str] = []
        flicker_bad: list[str] = []
        for setting, s in results["settings"].items():
            mine, raw = s["methods"][model], s["methods"]["raw"]
            for region in ("edge_band", "hole_rim", "interior"):
                a, b = mine["regions"][region], raw["regions"][region]
                if a and b and a["rmse_mm"] > b["rmse_mm"]:
                    worse.append(f"{setting}/{region}")
            ratio = mine["flicker_ratio_to_raw"]
            if ratio is not None and ratio > 0.5:
                flicker_bad.append(f"{setting} ({ratio:.2f})")
        c["no region worse than raw"] = not worse
        c["flicker <= 0.5x raw"] = not flicker_bad
        out[model] = {"checks": c, "worse_than_raw_in": worse, "flicker_over_half_in": flicker_bad,
                      "all_hold": all(c.values())}  # fmt: skip
    return out


RATIOS = (
    ("rmse_ratio_to_best_filter", "best_filter"),
    ("rmse_ratio_to_best_single_frame_filter", "best_single_frame_filter"),
)


def markdown(results: Mapping[str, Any]) -> str:
    """The report: pooled tables per simulator, per-setting tables, the tuned optima."""
    lines = ["# Held-out quality by region", ""]
    m = results["meta"]
    lines += [
        f"Test families {', '.join(m['families'])}; test: {m['test']}; tuning: {m['tuning']}; "
        f"{m['frames_per_view']} frames per static view, scored on the last (temporal filters "
        f"get the rest as history). RMSE in mm with 95 % bootstrap intervals over worlds. "
        f"Flying pixels (raw over 100 mm off) are scored apart; the other regions exclude them. "
        f"ms: per frame, on this machine, beside whatever else ran; for a model then the "
        f"temporal filter, the filter's alone (the model's outputs are reused). "
        f"{m['seconds']:.0f} s, {m['date']}.",
        "",
    ]

    def cell(r: Mapping[str, Any] | None, key: str = "rmse_mm") -> str:
        if not r:
            return "-"
        ci = r.get(key.replace("_mm", "_ci"))
        return f"{r[key]:.2f} [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else f"{r[key]:.2f}"

    def table(rows: Mapping[str, Any], extra: bool) -> list[str]:
        head = "| method | MAE | RMSE | edge band | hole rim | interior | flying |"
        sep = "|---|---|---|---|---|---|---|"
        if extra:
            head += " flicker / raw | ms |"
            sep += "---|---|"
        out = [head, sep]
        for name, r in rows.items():
            g = r["regions"]
            row = f"| {name} | {cell(g['all'], 'mae_mm')} | {cell(g['all'])} | {cell(g['edge_band'])} | {cell(g['hole_rim'])} | {cell(g['interior'])} | {cell(g['flying'])} |"  # fmt: skip
            if extra:
                fr = r.get("flicker_ratio_to_raw")
                row += f" {fr:.2f} |" if fr is not None else " - |"
                row += f" {r['ms_per_frame']:.1f} |"
            out.append(row)
        return out

    for pool, p in results["pooled"].items():
        lines += [
            f"## Pooled: {pool} ({', '.join(p['settings'])})",
            "",
            *table(p["methods"], False),
            "",
        ]
        for name, r in p["methods"].items():
            for key, which in RATIOS:
                ratio = r.get(key)
                if ratio:
                    lines.append(f"- {name}: RMSE {ratio['ratio']:.3f}x that of {p[which]} ({which.replace('_', ' ')}), 95 % interval [{ratio['ci'][0]:.3f}, {ratio['ci'][1]:.3f}]")  # fmt: skip
        lines.append("")
    lines += ["## Checks", ""]
    for model, c in results["checks"].items():
        lines.append(f"**{model}**: {'all hold' if c['all_hold'] else 'not all hold'}")
        lines += [f"- {k}: {'yes' if v else 'NO'}" for k, v in c["checks"].items()]
        if c["worse_than_raw_in"]:
            lines.append(f"- worse than raw in: {', '.join(c['worse_than_raw_in'])}")
        if c["flicker_over_half_in"]:
            lines.append(f"- flicker over 0.5x raw in: {', '.join(c['flicker_over_half_in'])}")
        lines.append("")
    for setting, s in results["settings"].items():
        lines += [f"## {setting} ({s['views']} views, {s['worlds']} worlds; best filter {s['best_filter']})", ""]  # fmt: skip
        lines += [*table(s["methods"], True), ""]
    for real in results.get("real", []):
        lines += [f"## Real D415 frame {real['frame']} (no truth; baselines as tuned for {real['tuned_for']})", ""]  # fmt: skip
        lines += ["| method | plane RMS on flat tiles (mm) | holes filled | valid kept |", "|---|---|---|---|"]  # fmt: skip
        for name, r in real["methods"].items():
            lines.append(f"| {name} | {r['plane_rms_mm']} | {r['invalid_stays_invalid']['violations']} | {r['valid_kept']} |")  # fmt: skip
        lines.append("")
    lines += ["## Tuned baselines (optimum; where it stands on each axis)", ""]
    lines += ["| setting | baseline | optimum | position | points | RMSE (tuning) |", "|---|---|---|---|---|---|"]  # fmt: skip
    for setting, t in results["tuning"].items():
        for name, r in t.items():
            params = ", ".join(f"{k} {v:g}" if isinstance(v, float) else f"{k} {v}" for k, v in r["params"].items())  # fmt: skip
            pos = ", ".join(f"{k} {v}" for k, v in r["position"].items())
            lines.append(f"| {setting} | {name} | {params} | {pos} | {r['points']} | {r['rmse_mm']:.2f} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def plain(obj: Any) -> Any:
    """JSON for numpy scalars."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and math.isnan(obj):
        return None
    raise TypeError(f"not JSON: {type(obj).__name__}")
