"""Loads a denoiser model (`.onnx` + model card) and runs it with onnxruntime (the reference)
or the OpenVINO runtime (faster on CPUs, and bf16 where the CPU has it).

The model card is checked before the model is trusted: it must exist beside the `.onnx`, and
the file's sha256 must match it, so a truncated copy or a swapped file is a clear start-up
error instead of a wrong depth map.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
import numpy.typing as npt
import onnxruntime as ort

from capture_service.denoise import GPU_PROVIDERS
from capture_service.errors import ModelError
from capture_service.frames import check_z16
from capture_service.priority import lower_this_thread

__all__ = [
    "AUTO_CALLS",
    "ENGINES",
    "PRECISIONS",
    "PROVIDERS",
    "Denoiser",
    "ModelCard",
    "choose_providers",
    "file_sha256",
    "gpu_available",
]

if TYPE_CHECKING:
    from capture_service.denoise.openvino_engine import OpenVinoEngine

log = logging.getLogger(__name__)

T = TypeVar("T")

ENGINES = ("auto", "onnxruntime", "openvino")
AUTO_CALLS = 3  # timed calls per engine when `engine` is auto (after each one's warm-up)
PRECISIONS = ("fp32", "bf16")

# config names -> onnxruntime providers, in the order they are preferred
PROVIDERS = {
    "tensorrt": "TensorrtExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "openvino": "OpenVINOExecutionProvider",
    "cpu": "CPUExecutionProvider",
}


@dataclass(frozen=True)
class ModelCard:
    name: str
    ndf: int
    depth_clip_m: tuple[float, float]
    sha256: str
    raw: dict[str, Any]

    @staticmethod
    def load(onnx_path: Path) -> ModelCard:
        card_path = onnx_path.with_suffix(".json")
        try:
            raw = json.loads(card_path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ModelError(
                f"{card_path}: model card not found; a model is {onnx_path.stem}.onnx with its "
                f"{onnx_path.stem}.json beside it (`capture-service export` writes both)"
            ) from None
        except (OSError, ValueError) as exc:
            raise ModelError(f"{card_path}: unreadable model card ({exc})") from None
        try:
            lo, hi = raw["depth_clip_m"]
            return ModelCard(
                name=str(raw["name"]),
                ndf=int(raw["ndf"]),
                depth_clip_m=(float(lo), float(hi)),
                sha256=str(raw["onnx"]["sha256"]),
                raw=raw,
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelError(f"{card_path}: model card lacks or mangles {exc}") from None


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def gpu_available(wanted: list[str]) -> bool:
    """Whether this onnxruntime build has any of the `wanted` providers (names of
    `PROVIDERS`)."""
    available = set(ort.get_available_providers())
    return any(PROVIDERS.get(w) in available for w in wanted)


def choose_providers(wanted: list[str]) -> list[str]:
    """The wanted providers that this onnxruntime build has, in order; CPU always last."""
    unknown = [w for w in wanted if w not in PROVIDERS]
    if unknown:
        raise ModelError(f"unknown execution provider(s) {unknown}; choose from {list(PROVIDERS)}")
    available = set(ort.get_available_providers())
    chosen = [PROVIDERS[w] for w in wanted if PROVIDERS[w] in available]
    missing = [w for w in wanted if PROVIDERS[w] not in available]
    if missing:
        log.warning(
            "execution provider(s) %s not available in this onnxruntime; falling back", missing
        )
    if PROVIDERS["cpu"] not in chosen:
        chosen.append(PROVIDERS["cpu"])
    return chosen


class _OnnxRuntimeEngine:
    """The reference engine: one onnxruntime session, shared by every calling thread."""

    def __init__(self, path: Path, providers: list[str], threads: int | None) -> None:
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if threads:
            options.intra_op_num_threads = threads
        try:
            self.session = ort.InferenceSession(
                str(path), sess_options=options, providers=choose_providers(providers)
            )
        except Exception as exc:  # onnxruntime raises its own exception types
            raise ModelError(f"{path}: onnxruntime cannot load the model ({exc})") from None
        self.providers: list[str] = self.session.get_providers()
        self.precision = "fp32"
        self.input_names = {i.name for i in self.session.get_inputs()}

    def run(self, depth: npt.NDArray[np.float32], mask: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:  # fmt: skip
        (out,) = self.session.run(["denoised"], {"depth": depth, "mask": mask})
        return np.asarray(out, dtype=np.float32)


def _lowered(nice: int | None, build: Callable[[], T]) -> T:
    """`build()`, run in a thread of lowered priority when `nice` is given: the thread pools an
    engine starts inherit it, so inference does not compete with capture on a small host."""
    if nice is None:
        return build()
    result: list[T] = []
    error: list[BaseException] = []

    def target() -> None:
        lower_this_thread(nice, "the engine's threads")
        try:
            result.append(build())
        except BaseException as exc:
            error.append(exc)

    thread = threading.Thread(target=target, name="denoiser-load")
    thread.start()
    thread.join()
    if error:
        raise error[0]
    return result[0]


class Denoiser:
    """One loaded model. `denoise()` is safe to call from several threads.

    Engines: onnxruntime (the reference; execution providers from `providers`, so CUDA or
    TensorRT on a GPU host) or openvino (CPU; fp32 or bf16). `threads` is per concurrent
    caller; `streams` is how many callers the openvino engine runs at once.
    """

    def __init__(self, path: str | Path, providers: list[str] | None = None, threads: int | None = None,
                 warmup_shape: tuple[int, int] = (360, 640), engine: str = "onnxruntime",
                 precision: str = "fp32", streams: int = 1, nice: int | None = None) -> None:  # fmt: skip
        path = Path(path)
        if engine not in ENGINES:
            raise ModelError(f"unknown engine {engine!r}; choose from {list(ENGINES)}")
        if precision not in PRECISIONS:
            raise ModelError(f"unknown precision {precision!r}; choose from {list(PRECISIONS)}")
        if precision == "bf16" and engine == "onnxruntime":
            raise ModelError(
                "precision bf16 needs engine openvino (onnxruntime has no bf16 convolutions "
                "on CPUs); use precision fp32 or engine openvino"
            )
        gpu = [p for p in providers or [] if p in GPU_PROVIDERS]
        if gpu and engine == "openvino":
            raise ModelError(
                f"providers {', '.join(gpu)} are onnxruntime's: use engine onnxruntime (or auto)"
            )
        if not path.is_file():
            raise ModelError(f"{path}: model file not found")
        self.card = ModelCard.load(path)
        actual = file_sha256(path)
        if actual != self.card.sha256:
            raise ModelError(
                f"{path}: sha256 {actual[:12]}… does not match its model card ({self.card.sha256[:12]}…);"
                " the file is truncated or not the model the card describes: export it again"
            )

        batch = np.full((1, 1, *warmup_shape), 1.5, np.float32)
        self.engine_ms: dict[str, float] = {}  # engine: ms per call, where `auto` timed them

        def load(name: str) -> _OnnxRuntimeEngine | OpenVinoEngine:
            built: _OnnxRuntimeEngine | OpenVinoEngine
            if name == "openvino":
                from capture_service.denoise.openvino_engine import OpenVinoEngine

                built = OpenVinoEngine(path, precision, threads, streams)
            else:
                built = _OnnxRuntimeEngine(path, providers or ["cpu"], threads)
            if built.input_names != {"depth", "mask"}:
                raise ModelError(
                    f"{path}: model inputs are {sorted(built.input_names)}, expected depth and mask"
                )
            t0 = time.perf_counter()
            built.run(batch, np.ones_like(batch))  # warm-up (and, for openvino, compile)
            self.warmup_ms = 1000 * (time.perf_counter() - t0)
            return built

        def fastest() -> _OnnxRuntimeEngine | OpenVinoEngine:
            """Both engines timed on a frame of the warm-up size; the faster one kept. A GPU
            provider or bf16 decides without timing: only one engine has it."""
            if gpu or precision == "bf16":
                return load("onnxruntime" if gpu else "openvino")
            best: tuple[float, float, _OnnxRuntimeEngine | OpenVinoEngine] | None = None
            for name in ("openvino", "onnxruntime"):
                built = load(name)
                calls = []
                for _ in range(AUTO_CALLS):
                    t0 = time.perf_counter()
                    built.run(batch, np.ones_like(batch))
                    calls.append(1000 * (time.perf_counter() - t0))
                self.engine_ms[name] = float(np.median(calls))
                if best is None or self.engine_ms[name] < best[0]:
                    best = (self.engine_ms[name], self.warmup_ms, built)
            assert best is not None
            self.warmup_ms = best[1]  # the kept engine's
            return best[2]

        self._engine = _lowered(nice, fastest if engine == "auto" else lambda: load(engine))
        self.providers = self._engine.providers
        self.precision = self._engine.precision
        # bf16 changes the output (by millimetres): say so wherever the model is named
        suffix = "+bf16" if self.precision == "bf16" else ""
        self.model_id = f"{self.card.name}@{self.card.sha256[:12]}{suffix}"
        timed = ", ".join(f"{k} {v:.1f} ms" for k, v in self.engine_ms.items())
        log.info(
            "denoiser %s on %s (warm-up %.0f ms%s)",
            self.model_id,
            ", ".join(self.providers),
            self.warmup_ms,
            f"; the faster of {timed} per {warmup_shape[1]}x{warmup_shape[0]} call"
            if timed
            else "",
        )

    def denoise_metres(self, depth_m: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """`(N, 1, H, W)` or `(H, W)` float32 metres (0 = invalid) -> the same shape, zero
        exactly where the input is zero."""
        if depth_m.dtype != np.float32:
            raise ValueError(f"depth must be float32 metres, got {depth_m.dtype}")
        batch = depth_m if depth_m.ndim == 4 else depth_m[None, None]
        if batch.ndim != 4 or batch.shape[1] != 1:
            raise ValueError(f"depth must be (H, W) or (N, 1, H, W), got {depth_m.shape}")
        if not np.isfinite(batch).all():
            raise ValueError("depth has NaN or infinite values")
        out = self._run_metres(batch, batch > 0)
        return out if depth_m.ndim == 4 else out[0, 0]

    def _run_metres(self, batch: npt.NDArray[np.float32], valid: npt.NDArray[np.bool_]) -> npt.NDArray[np.float32]:  # fmt: skip
        """The engine on finite `(N, 1, H, W)` metres with `valid` = batch > 0, clipped to the
        card's range and zero where invalid."""
        lo, hi = self.card.depth_clip_m
        mask = valid.astype(np.float32)
        clipped = np.clip(batch, lo, hi)
        clipped *= mask
        out = self._engine.run(clipped, mask)
        np.clip(out, lo, hi, out=out)
        out *= mask
        return out

    def denoise(
        self, depth: npt.NDArray[np.uint16], depth_scale: float, camera: str = ""
    ) -> npt.NDArray[np.uint16]:
        """A z16 depth map `(H, W)` in units of `depth_scale` metres -> denoised z16 `(H, W)`,
        zero exactly where the input is zero. The network keeps no state: `camera` is unused."""
        check_z16(depth)
        valid = depth > 0
        metres = depth.astype(np.float32)
        metres *= np.float32(depth_scale)  # finite by construction: no check needed
        units = self._run_metres(metres[None, None], valid[None, None])[0, 0]
        units /= np.float32(depth_scale)
        np.rint(units, out=units)
        # a valid input pixel stays valid (a prediction that rounds to 0 becomes 1 unit), an
        # invalid one stays 0
        np.clip(units, 1, 65535, out=units)
        result = units.astype(np.uint16)
        result *= valid
        return result
