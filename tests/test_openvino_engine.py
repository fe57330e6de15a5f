"""The OpenVINO engine against the onnxruntime reference, on the shipped model."""

from __future__ import annotations

import subprocess
import sys
import threading

import cv2
import numpy as np
import pytest
from conftest import data_file

openvino = pytest.importorskip("openvino")

from capture_service.cli import DEFAULT_MODEL, main  # noqa: E402
from capture_service.config import DenoiserConfig  # noqa: E402
from capture_service.denoise.openvino_engine import (  # noqa: E402
    OpenVinoEngine,
    OpenVinoProgram,
    output_layer_inputs,
)
from capture_service.denoise.runtime import Denoiser  # noqa: E402
from capture_service.errors import ModelError  # noqa: E402

REAL_FRAME = "d415_real/0_M11_depth_0.png"
HAS_BF16 = "BF16" in openvino.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")


@pytest.fixture(scope="module")
def reference():
    return Denoiser(DEFAULT_MODEL)


@pytest.fixture(scope="module")
def fp32():
    return Denoiser(DEFAULT_MODEL, engine="openvino", threads=2)


def sparse_depth(shape, seed=0):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.4, 6.0, shape).astype(np.float32)
    depth[rng.random(shape) < 0.6] = 0  # 60 % invalid, as on a D415
    return depth


def real_frame_m():
    mm = cv2.imread(str(data_file(REAL_FRAME)), cv2.IMREAD_UNCHANGED)
    assert mm is not None and mm.dtype == np.uint16
    return mm.astype(np.float32) / 1000.0


@pytest.mark.parametrize("shape", [(360, 640), (1, 1, 120, 200), (2, 1, 96, 128), (37, 51)])
def test_fp32_matches_onnxruntime_on_sparse_depth(reference, fp32, shape):
    depth = sparse_depth(shape)
    ref, out = reference.denoise_metres(depth), fp32.denoise_metres(depth)
    assert out.shape == depth.shape
    assert np.abs(out - ref).max() < 1e-4
    assert np.array_equal(out == 0, depth == 0)
    assert fp32.providers == ["OpenVINO CPU (fp32)"] and fp32.precision == "fp32"
    assert fp32.model_id == reference.model_id  # the same output: the same name


def test_fp32_matches_onnxruntime_on_a_real_d415_frame(reference, fp32):
    depth = real_frame_m()
    ref, out = reference.denoise_metres(depth), fp32.denoise_metres(depth)
    assert np.abs(out - ref).max() < 1e-4
    # the model does change the frame: a match of two no-ops would prove nothing
    valid = depth > 0
    assert np.abs(out - depth)[valid].mean() > 1e-3


def test_concurrent_callers_each_get_their_own_answer(fp32):
    frames = [sparse_depth((96, 160), seed) for seed in range(4)]
    expected = [fp32.denoise_metres(f) for f in frames]
    got: dict[int, list[np.ndarray]] = {i: [] for i in range(4)}

    def work(i: int) -> None:
        for _ in range(3):
            got[i].append(fp32.denoise_metres(frames[i]))

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i in range(4):
        assert all(np.array_equal(g, expected[i]) for g in got[i])


@pytest.mark.skipif(not HAS_BF16, reason="this CPU has no bf16 arithmetic")
def test_bf16_is_close_to_fp32_and_says_what_it_is(reference, caplog):
    # the shipped (filtered) model runs all in bf16: its tail would read the inputs again
    bf16 = Denoiser(DEFAULT_MODEL, engine="openvino", precision="bf16", threads=2)
    assert bf16.precision == "bf16"
    assert bf16.providers == ["OpenVINO CPU (bf16)"]
    assert "cannot be cut out" in caplog.text
    assert bf16.model_id == reference.model_id + "+bf16"
    depth_mm = (real_frame_m() * 1000).astype(np.uint16)
    ref, out = reference.denoise(depth_mm, 0.001), bf16.denoise(depth_mm, 0.001)
    assert np.array_equal(out == 0, depth_mm == 0)
    valid = depth_mm > 0
    deviation = np.abs(out.astype(np.int32) - ref)[valid]
    # bf16 keeps 8 bits of mantissa: millimetres, not centimetres, and not nothing
    assert 0 < deviation.mean() < 10


@pytest.fixture(scope="module")
def direct_model(tmp_path_factory):
    """A model of the paper's direct form, whose output layer can be cut out."""
    torch = pytest.importorskip("torch")
    from capture_service.training.export import export_onnx, save_checkpoint
    from capture_service.training.network import DenoiserNet

    torch.manual_seed(0)
    net = DenoiserNet(ndf=8, form="direct").eval()
    metres = torch.from_numpy(real_frame_m())[None, None]
    with torch.no_grad():  # answers in metres, like a trained model
        peak = net(metres, (metres > 0).float()).abs().max()
        net.net.dec1_1.conv.weight.mul_(3.0 / peak)
    # (untrained, it says nothing about bf16's accuracy: only the cut's mechanics are tested)
    folder = tmp_path_factory.mktemp("direct")
    save_checkpoint(net, folder / "direct.pt", depth_clip_m=(0.3, 10.0))
    export_onnx(folder / "direct.pt", folder / "direct.onnx")
    return folder / "direct.onnx"


def test_the_cut_model_chained_computes_what_the_whole_one_does(direct_model):
    # in fp32 on any CPU: the cut, the chaining of head into tail, and their order
    engine = OpenVinoEngine(direct_model, "fp32", threads=2, streams=1)
    model = engine.fixed((1, 1, 96, 160))
    split = engine._split(model)
    assert split is not None
    head, tail = split
    assert [p.get_partial_shape()[1].get_length() for p in tail.get_parameters()] == [8, 1]
    chain = OpenVinoProgram(
        [engine._compile(head, "fp32"), engine._compile(tail, "fp32")], ""
    ).requests()
    whole = engine._compile(model, "fp32").create_infer_request()
    for seed in (0, 1):  # twice: the chain's shared tensors must carry the new frame through
        depth = sparse_depth((1, 1, 96, 160), seed)
        mask = (depth > 0).astype(np.float32)
        out = np.array(engine.infer(chain, depth, mask))
        expected = whole.infer({"depth": depth, "mask": mask})[0]
        assert np.abs(out - expected).max() < 1e-6


def test_a_filtered_model_is_not_cut():
    """Its tail would compute the filter again from the inputs, in fp32: another filter than
    the bf16 head saw."""
    engine = OpenVinoEngine(DEFAULT_MODEL, "fp32", threads=2, streams=1)
    assert engine._split(engine.fixed((1, 1, 96, 160))) is None


def test_a_model_without_the_networks_output_layer_runs_whole(tmp_path, caplog):
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    shape = ["N", 1, "H", "W"]
    graph = helper.make_graph(
        [helper.make_node("Mul", ["depth", "mask"], ["denoised"])],
        "identity",
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, shape) for n in ("depth", "mask")],
        [helper.make_tensor_value_info("denoised", TensorProto.FLOAT, shape)],
    )
    path = tmp_path / "identity.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)
    engine = OpenVinoEngine(path, "bf16", threads=1, streams=1)
    assert output_layer_inputs(engine.model) is None
    depth = sparse_depth((1, 1, 32, 48))
    mask = (depth > 0).astype(np.float32)
    with caplog.at_level("WARNING"):
        out = engine.run(depth, mask)
    assert np.allclose(out, depth, rtol=1e-2)  # bf16 keeps about 3 significant digits
    if HAS_BF16:
        assert engine.providers == ["OpenVINO CPU (bf16)"]
        assert "cannot be cut out" in caplog.text


def test_bf16_without_the_openvino_engine_is_refused():
    with pytest.raises(ModelError, match="bf16 needs engine openvino"):
        Denoiser(DEFAULT_MODEL, precision="bf16")
    with pytest.raises(ModelError, match="unknown engine"):
        Denoiser(DEFAULT_MODEL, engine="tensorflow")
    with pytest.raises(ValueError, match=r"bf16 needs denoiser\.engine openvino"):
        DenoiserConfig(enabled=True, model=DEFAULT_MODEL, engine="onnxruntime", precision="bf16")


def test_gpu_providers_with_the_openvino_engine_are_refused_not_ignored():
    with pytest.raises(
        ModelError, match="providers cuda are onnxruntime's: use engine onnxruntime"
    ):
        Denoiser(DEFAULT_MODEL, engine="openvino", providers=["cuda", "cpu"])
    with pytest.raises(ValueError, match=r"providers tensorrt, cuda are onnxruntime's: set denoiser\.engine onnxruntime"):  # fmt: skip
        DenoiserConfig(engine="openvino", providers=["tensorrt", "cuda", "cpu"])
    assert DenoiserConfig(engine="auto", providers=["cuda", "cpu"]).engine == "auto"
    # the command line's default engine is the config's
    from capture_service.cli import build_parser

    args = build_parser().parse_args(["denoise"])
    assert args.engine == DenoiserConfig().engine == "openvino"


def test_a_missing_openvino_package_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "openvino", None)  # what `import openvino` sees uninstalled
    with pytest.raises(ModelError, match=r"pip install 'capture-service\[openvino\]' puts it back"):
        Denoiser(DEFAULT_MODEL, engine="openvino")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread priority is Linux's")
def test_engine_threads_run_at_the_priority_asked_for():
    # a fresh process: the engine's thread pools are per process, and this one has them already
    code = f"""
import os, threading
import numpy as np
from capture_service.denoise.runtime import Denoiser

def nice_by_thread():
    out = {{}}
    for tid in os.listdir("/proc/self/task"):
        with open(f"/proc/self/task/{{tid}}/stat") as f:
            out[int(tid)] = int(f.read().rsplit(")", 1)[1].split()[16])
    return out

before = nice_by_thread()
den = Denoiser({str(DEFAULT_MODEL)!r}, engine="openvino", threads=2, nice=7, warmup_shape=(64, 64))
den.denoise_metres(np.ones((64, 64), np.float32))
started = {{t: n for t, n in nice_by_thread().items() if t not in before}}
assert started, "the engine started no threads of its own"
assert set(started.values()) == {{7}}, started
me = threading.get_native_id()
assert nice_by_thread()[me] == before[me]  # the caller's own priority is untouched
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-2000:]


def test_evaluate_runs_the_chosen_engine(capsys, tmp_path):
    model = tmp_path / DEFAULT_MODEL.name  # a copy: --update-card must not touch the shipped card
    model.write_bytes(DEFAULT_MODEL.read_bytes())
    card = DEFAULT_MODEL.with_suffix(".json").read_text()
    model.with_suffix(".json").write_text(card)
    args = ["evaluate", str(model), "--worlds", "1", "--cameras", "1", "--filters", ""]
    args += ["--out", str(tmp_path), "--engine", "openvino"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "OpenVINO CPU (fp32)" in out
    assert main([*args, "--precision", "bf16", "--update-card"]) == 2
    assert "--update-card records the model's own (fp32) errors" in capsys.readouterr().err
    assert model.with_suffix(".json").read_text() == card


def test_many_shapes_keep_a_bounded_number_compiled(fp32, reference):
    kept = fp32._engine.SHAPES_KEPT
    for k in range(kept + 3):
        depth = sparse_depth((16, 16 + 8 * k), seed=k)
        assert np.abs(fp32.denoise_metres(depth) - reference.denoise_metres(depth)).max() < 1e-4
    assert len(fp32._engine._programs) == kept
