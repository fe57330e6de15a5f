"""The torch-free runtime on the shipped model: z16 in, z16 out, holes kept, bad input and
bad model files refused plainly, and no torch import anywhere on the serving path."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from capture_service.denoise import SHIPPED_MODEL
from capture_service.denoise.runtime import Denoiser, choose_providers
from capture_service.errors import ModelError

CLIP_MM = [1000 * v for v in json.loads(SHIPPED_MODEL.with_suffix(".json").read_text())["depth_clip_m"]]  # fmt: skip


@pytest.fixture(scope="module")
def den() -> Denoiser:
    return Denoiser(SHIPPED_MODEL)


def test_the_shipped_model_denoises_z16_and_keeps_holes_holes(den: Denoiser):
    assert den.providers[-1] == "CPUExecutionProvider"
    assert den.model_id.startswith(f"{SHIPPED_MODEL.stem}@")
    rng = np.random.default_rng(0)
    depth = rng.integers(500, 4000, (360, 640), dtype=np.uint16)
    depth[rng.random((360, 640)) < 0.6] = 0
    out = den.denoise(depth, 0.001)
    assert out.dtype == np.uint16 and out.shape == depth.shape
    assert np.array_equal(out == 0, depth == 0)  # zero exactly where the input is zero
    assert out[depth > 0].min() >= CLIP_MM[0] - 1 and out.max() <= CLIP_MM[1] + 1
    odd = den.denoise(depth[:101, :203].copy(), 0.001)  # sizes that are not multiples of 8
    assert odd.shape == (101, 203)
    # a flat wall with sensor-like noise comes out flatter
    wall = (2000 + rng.normal(0, 15, (120, 160))).astype(np.uint16)
    assert np.std(den.denoise(wall, 0.001).astype(float)) < 0.7 * np.std(wall.astype(float))


def test_the_runtime_rejects_bad_input(den: Denoiser):
    with pytest.raises(ValueError, match="uint16"):
        den.denoise(np.zeros((4, 4), np.float32), 0.001)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="NaN"):
        den.denoise_metres(np.full((8, 8), np.nan, np.float32))
    with pytest.raises(ValueError, match=r"\(N, 1, H, W\)"):
        den.denoise_metres(np.zeros((2, 3, 8, 8), np.float32))


def test_missing_truncated_or_mismatched_models_are_clear_errors(tmp_path):
    with pytest.raises(ModelError, match="model file not found"):
        Denoiser(tmp_path / "absent.onnx")
    lonely = tmp_path / "lonely.onnx"
    lonely.write_bytes(SHIPPED_MODEL.read_bytes())
    with pytest.raises(ModelError, match="model card not found"):
        Denoiser(lonely)
    truncated = tmp_path / "cut.onnx"
    truncated.write_bytes(SHIPPED_MODEL.read_bytes()[:1000])
    truncated.with_suffix(".json").write_text(SHIPPED_MODEL.with_suffix(".json").read_text())
    with pytest.raises(ModelError, match="does not match its model card"):
        Denoiser(truncated)
    with pytest.raises(ModelError, match="unknown execution provider"):
        choose_providers(["gpu"])


def test_unavailable_providers_fall_back_to_cpu():
    assert choose_providers(["tensorrt", "cuda"])[-1] == "CPUExecutionProvider"


def test_the_serving_path_never_imports_torch():
    code = (
        "import sys\n"
        "from capture_service.denoise import SHIPPED_MODEL\n"
        "from capture_service.denoise.runtime import Denoiser\n"
        "import numpy as np\n"
        "Denoiser(SHIPPED_MODEL).denoise(np.ones((16, 16), np.uint16) * 900, 0.001)\n"
        "import capture_service.service, capture_service.cli, capture_service.denoise.worker\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


def test_the_auto_engine_times_both_engines_and_keeps_the_faster():
    den = Denoiser(SHIPPED_MODEL, engine="auto", warmup_shape=(96, 128))
    assert set(den.engine_ms) == {"openvino", "onnxruntime"}
    assert all(ms > 0 for ms in den.engine_ms.values())
    faster = min(den.engine_ms, key=lambda k: den.engine_ms[k])
    on_openvino = den.providers[0].startswith("OpenVINO")
    assert on_openvino == (faster == "openvino"), (den.engine_ms, den.providers)
    reference = Denoiser(SHIPPED_MODEL, engine="onnxruntime", warmup_shape=(96, 128))
    depth = np.full((96, 128), 1500, np.uint16)
    depth[40:60, 50:80] = 0
    depth[::7] += 9  # something to smooth
    assert (
        np.abs(den.denoise(depth, 0.001).astype(int) - reference.denoise(depth, 0.001)).max() <= 1
    )


def test_bf16_or_a_gpu_provider_settles_the_auto_engine_without_timing():
    den = Denoiser(SHIPPED_MODEL, engine="auto", precision="bf16", warmup_shape=(96, 128))
    assert den.engine_ms == {} and den.providers[0].startswith("OpenVINO CPU")
