"""The denoiser's OpenVINO engine: the same ONNX model run by the OpenVINO runtime on the CPU.

Faster than onnxruntime on x86 CPUs, and the only engine here with bf16 convolutions (AMX,
AVX-512 BF16). A model is compiled once per input shape (a quarter of a second), because
fixed shapes run markedly faster than dynamic ones (at 640x360 on two cores: 156 against
224 ms in fp32, 73 against 162 in bf16); the last `SHAPES_KEPT` shapes stay compiled. Each
calling thread has its own infer requests, and `streams` calls run at once.

In bf16 the network's output layer runs apart, in fp32. The network outputs depth itself, and
bf16's 8-bit mantissa in that last convolution alone costs about 1.5 mm of held-out MAE
(18.1 against 15.6 mm in fp32; 16.6 with the output layer in fp32), for 2–5 ms. OpenVINO
has no per-layer precision that its Python API can set, so the model is cut in two: a bf16
head up to the output layer's inputs and an fp32 tail, chained through shared tensors.
(Those figures are of the earlier, direct-form model.) A model whose tail would read the
model inputs again, like the filtered form's, is not cut: its tail would correct an fp32
filter that differs from the bf16 one its head saw, which measured worse than all in bf16.
"""

from __future__ import annotations

import itertools
import logging
import os
import threading
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt

from capture_service.errors import ModelError

__all__ = [
    "OpenVinoEngine",
    "OpenVinoProgram",
    "output_layer_inputs",
]

log = logging.getLogger(__name__)

K = TypeVar("K")
V = TypeVar("V")


def _import_openvino() -> Any:
    # the runtime sends nothing, but its package ships a telemetry client: keep it off
    os.environ.setdefault("OPENVINO_TELEMETRY_OPTOUT", "1")
    try:
        import openvino
        import openvino.opset13
        import openvino.passes
    except ImportError:
        raise ModelError(
            "engine openvino needs the openvino package, a dependency of capture-service: "
            "pip install 'capture-service[openvino]' puts it back (or choose engine onnxruntime)"
        ) from None
    return openvino


def output_layer_inputs(model: Any) -> list[Any] | None:
    """The two tensors the network's output layer reads: its features and its validity mask.

    Walking back from the output, the first convolutions met are the output layer's: the
    feature convolution (more than one input channel) and the mask's coverage count (one).
    None when the graph is not shaped like that.
    """
    convs: list[Any] = []
    seen: set[int] = set()
    frontier = [r.input(0).get_source_output().get_node() for r in model.get_results()]
    while frontier:
        node = frontier.pop()
        if node.get_instance_id() in seen:
            continue
        seen.add(node.get_instance_id())
        if node.get_type_name() == "Convolution":
            convs.append(node)
            continue
        frontier.extend(i.get_source_output().get_node() for i in node.inputs())

    def channels(conv: Any, axis: int) -> int:
        shape = conv.input(1).get_partial_shape()  # the weights: (out, in, kh, kw)
        return shape[axis].get_length() if shape[axis].is_static else -1

    # the output layer reads features (several channels); its coverage count is 1 -> 1. Other
    # convolutions on the way back (a filter's one-hot windows, 1 -> many) stay in the tail.
    features = [c for c in convs if channels(c, 1) > 1]
    coverage = [c for c in convs if channels(c, 1) == 1 and channels(c, 0) == 1]
    if len(features) != 1 or len(coverage) != 1:
        return None
    return [features[0].input(0).get_source_output(), coverage[0].input(0).get_source_output()]


def _reached(model: Any) -> set[int]:
    """Instance ids of the nodes that `model`'s results depend on."""
    seen: set[int] = set()
    frontier = [r for r in model.get_results()]
    while frontier:
        node = frontier.pop()
        if node.get_instance_id() in seen:
            continue
        seen.add(node.get_instance_id())
        frontier.extend(i.get_source_output().get_node() for i in node.inputs())
    return seen


def _recent(cache: OrderedDict[K, V], key: K, make: Callable[[], V], keep: int) -> V:
    """`cache[key]`, made on first use; only the `keep` most recently used stay."""
    value = cache.get(key)
    if value is not None:
        cache.move_to_end(key)
        return value
    value = cache[key] = make()
    while len(cache) > keep:
        cache.popitem(last=False)
    return value


class OpenVinoProgram:
    """What runs one input shape: one compiled model, or a bf16 head and an fp32 tail."""

    def __init__(self, parts: list[Any], label: str) -> None:
        self.parts = parts
        self.label = label

    def requests(self) -> list[Any]:
        """A fresh chain of infer requests, each part reading its predecessor's outputs."""
        chain = [part.create_infer_request() for part in self.parts]
        for before, after in itertools.pairwise(chain):
            for k in range(len(after.model_inputs)):
                after.set_input_tensor(k, before.get_output_tensor(k))
        return chain


class OpenVinoEngine:
    SHAPES_KEPT = 8

    def __init__(self, path: Path, precision: str, threads: int | None, streams: int) -> None:
        self._ov = _import_openvino()
        self.core = self._ov.Core()
        try:
            # the ONNX front end alone: read_model would try every framework's parser on a
            # damaged file (each logging its own complaint) before giving up
            from openvino.frontend import FrontEndManager

            onnx = FrontEndManager().load_by_framework("onnx")
            self.model = onnx.convert(onnx.load(str(path)))
        except Exception as exc:  # OpenVINO raises RuntimeError subclasses of its own
            # its messages span lines and name its own sources: keep the last real line
            lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip() and not ln.startswith(("Check ", "Exception from"))]  # fmt: skip
            detail = lines[-1] if lines else type(exc).__name__
            raise ModelError(f"{path}: not a readable ONNX model ({detail}); export it again with `capture-service export`") from None  # fmt: skip
        self.input_names = {i.get_any_name() for i in self.model.inputs}
        self.config: dict[str, Any] = {"PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": streams}
        if threads:
            self.config["INFERENCE_NUM_THREADS"] = threads * streams
        if precision == "bf16" and "BF16" not in self.core.get_property(
            "CPU", "OPTIMIZATION_CAPABILITIES"
        ):
            log.warning("this CPU has no bf16 arithmetic: OpenVINO runs the model in fp32")
            precision = "fp32"
        self.precision = precision
        self.providers = [f"OpenVINO CPU ({precision})"]  # the bf16 label is settled by _build
        self._programs: OrderedDict[tuple[int, ...], OpenVinoProgram] = OrderedDict()
        self._lock = threading.Lock()
        self._local = threading.local()

    def _compile(self, model: Any, precision: str) -> Any:
        hint = "bf16" if precision == "bf16" else "f32"
        return self.core.compile_model(
            model, "CPU", {**self.config, "INFERENCE_PRECISION_HINT": hint}
        )

    def _split(self, model: Any) -> tuple[Any, Any] | None:
        """`model` cut before its output layer: (head, tail), or None where it cannot be."""
        ov = self._ov
        head_src, tail_src = model.clone(), model.clone()
        head_cut, tail_cut = output_layer_inputs(head_src), output_layer_inputs(tail_src)
        if head_cut is None or tail_cut is None:
            return None
        try:
            head = ov.Model(head_cut, head_src.get_parameters(), "head")
            params = []
            for k, tensor in enumerate(tail_cut):
                param = ov.opset13.parameter(
                    tensor.get_partial_shape(), tensor.get_element_type(), name=f"cut{k}"
                )
                tensor.replace(param.output(0))
                params.append(param)
            reached = _reached(tail_src)
            if any(p.get_instance_id() in reached for p in tail_src.get_parameters()):
                # the tail reads the model's inputs too (the filtered form's filter): in fp32
                # there it corrects another filter than the one the bf16 head saw, which
                # measured worse than all in bf16 (5.1 against 1.5 mm on the real frame)
                return None
            tail = ov.Model([r.output(0) for r in tail_src.get_results()], params, "tail")
        except RuntimeError:
            return None
        return head, tail

    def fixed(self, shape: tuple[int, ...]) -> Any:
        """A copy of the model for inputs of this one shape, its shape arithmetic folded away
        (so that the crop at the end no longer reaches back to the depth input)."""
        model = self.model.clone()
        model.reshape({"depth": list(shape), "mask": list(shape)})
        manager = self._ov.passes.Manager()
        manager.register_pass(self._ov.passes.ConstantFolding())
        manager.run_passes(model)
        return model

    def _program_for(self, shape: tuple[int, ...]) -> OpenVinoProgram:
        def build() -> OpenVinoProgram:
            program = self._build(self.fixed(shape))
            self.providers = [f"OpenVINO CPU ({program.label})"]
            return program

        with self._lock:
            return _recent(self._programs, shape, build, self.SHAPES_KEPT)

    def _build(self, model: Any) -> OpenVinoProgram:
        if self.precision != "bf16":
            return OpenVinoProgram([self._compile(model, "fp32")], "fp32")
        split = self._split(model)
        if split is None:
            log.warning("the output layer cannot be cut out of this model: all of it runs in bf16")
            return OpenVinoProgram([self._compile(model, "bf16")], "bf16")
        head, tail = split
        return OpenVinoProgram(
            [self._compile(head, "bf16"), self._compile(tail, "fp32")], "bf16, output layer fp32"
        )

    def run(self, depth: npt.NDArray[np.float32], mask: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:  # fmt: skip
        chains: OrderedDict[tuple[int, ...], list[Any]] = self._local.__dict__.setdefault(
            "chains", OrderedDict()
        )
        shape = depth.shape
        chain = _recent(
            chains, shape, lambda: self._program_for(shape).requests(), self.SHAPES_KEPT
        )
        # a copy: the request reuses its output buffer
        return np.array(self.infer(chain, depth, mask), dtype=np.float32)

    def infer(self, chain: list[Any], depth: npt.NDArray[np.float32], mask: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:  # fmt: skip
        """Run a chain of requests (`OpenVinoProgram.requests`) on one input; the last request's
        output buffer, valid until the chain runs again."""
        # shared: no copies in or out of the requests
        chain[0].infer({"depth": depth, "mask": mask}, share_inputs=True, share_outputs=True)
        for request in chain[1:]:
            request.infer(share_outputs=True)
        return chain[-1].get_output_tensor(0).data
