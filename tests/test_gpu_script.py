"""The GPU latency script (benchmarks/gpu_latency.py) runs where there is no GPU, so it is
ready for a GPU host: the model rebuilt in torch matches onnxruntime, every batch and
precision asked for is timed."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")

from capture_service.denoise import FULL_MODEL, SHIPPED_MODEL

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_latency.py"


def load_script():
    spec = importlib.util.spec_from_file_location("gpu_latency", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["gpu_latency"] = module
    spec.loader.exec_module(module)
    return module


def test_the_gpu_script_times_the_fast_and_the_full_model_on_a_cpu(tmp_path):
    script = load_script()
    out = tmp_path / "gpu"
    report = script.main([
        str(SHIPPED_MODEL), str(FULL_MODEL), "--device", "cpu", "--size", "96x64",
        "--batches", "1,4", "--precisions", "fp32,bf16", "--repeats", "3", "--out", str(out),
    ])  # fmt: skip
    for model in (SHIPPED_MODEL, FULL_MODEL):
        entry = report["models"][model.stem]
        assert entry["parity_max_abs_m"] < 1e-4
        runs = {(r["batch"], r["precision"]) for r in entry["runs"]}
        assert runs == {(1, "fp32"), (1, "bf16"), (4, "fp32"), (4, "bf16")}
        for r in entry["runs"]:
            assert 0 < r["ms_per_call_p50"] <= r["ms_per_call_p99"]
            assert r["ms_per_frame_p50"] == pytest.approx(r["ms_per_call_p50"] / r["batch"], abs=1e-3)  # fmt: skip
        assert model.stem in out.with_suffix(".md").read_text()
    assert json.loads(out.with_suffix(".json").read_text()) == report
