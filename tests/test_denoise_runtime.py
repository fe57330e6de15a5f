"""Export to ONNX with a model card, and the torch-free runtime that loads it."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from capture_service.cli import main  # noqa: E402
from capture_service.denoise.runtime import Denoiser, choose_providers  # noqa: E402
from capture_service.errors import ModelError  # noqa: E402
from capture_service.training.export import save_checkpoint  # noqa: E402
from capture_service.training.network import DenoiserNet  # noqa: E402


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    torch.manual_seed(0)
    net = DenoiserNet(ndf=4).eval()
    folder = tmp_path_factory.mktemp("model")
    ckpt = folder / "net.pt"
    save_checkpoint(
        net, ckpt, training={"data": "none (test)", "steps": 0}, depth_clip_m=(0.2, 8.0)
    )
    assert main(["export", str(ckpt), "-o", str(folder / "tiny.onnx")]) == 0
    return folder / "tiny.onnx"


def test_export_writes_the_model_and_its_card(model_path):
    card = json.loads(model_path.with_suffix(".json").read_text())
    assert card["name"] == "tiny" and card["ndf"] == 4
    assert card["depth_clip_m"] == [0.2, 8.0]
    assert card["training"] == {"data": "none (test)", "steps": 0}
    assert card["onnx"]["bytes"] == model_path.stat().st_size
    assert len(card["onnx"]["sha256"]) == 64
    assert card["parameters"] > 0 and card["gmac_640x360"] > 0


def test_runtime_denoises_z16_and_keeps_holes_holes(model_path):
    den = Denoiser(model_path)
    assert den.providers[-1] == "CPUExecutionProvider"
    assert den.model_id.startswith("tiny@")
    rng = np.random.default_rng(0)
    depth = rng.integers(500, 4000, (360, 640), dtype=np.uint16)
    depth[rng.random((360, 640)) < 0.6] = 0
    out = den.denoise(depth, 0.001)
    assert out.dtype == np.uint16 and out.shape == depth.shape
    assert np.array_equal(out == 0, depth == 0)  # zero exactly where the input is zero
    assert out[depth > 0].min() >= 200 and out.max() <= 8000  # the model's depth clip, in mm
    odd = den.denoise(depth[:101, :203].copy(), 0.001)  # sizes that are not multiples of 8
    assert odd.shape == (101, 203)


def test_runtime_rejects_bad_input(model_path):
    den = Denoiser(model_path)
    with pytest.raises(ValueError, match="uint16"):
        den.denoise(np.zeros((4, 4), np.float32), 0.001)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="NaN"):
        den.denoise_metres(np.full((8, 8), np.nan, np.float32))
    with pytest.raises(ValueError, match=r"\(N, 1, H, W\)"):
        den.denoise_metres(np.zeros((2, 3, 8, 8), np.float32))


def test_missing_truncated_or_mismatched_models_are_clear_errors(model_path, tmp_path):
    with pytest.raises(ModelError, match="model file not found"):
        Denoiser(tmp_path / "absent.onnx")
    lonely = tmp_path / "lonely.onnx"
    lonely.write_bytes(model_path.read_bytes())
    with pytest.raises(ModelError, match="model card not found"):
        Denoiser(lonely)
    truncated = tmp_path / "cut.onnx"
    truncated.write_bytes(model_path.read_bytes()[:1000])
    truncated.with_suffix(".json").write_text(model_path.with_suffix(".json").read_text())
    with pytest.raises(ModelError, match="does not match its model card"):
        Denoiser(truncated)
    with pytest.raises(ModelError, match="unknown execution provider"):
        choose_providers(["gpu"])


def test_unavailable_providers_fall_back_to_cpu():
    assert choose_providers(["tensorrt", "cuda"])[-1] == "CPUExecutionProvider"


def test_export_cli_reports_a_bad_checkpoint(tmp_path, capsys):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    assert main(["export", str(bad), "-o", str(tmp_path / "x.onnx")]) == 2
    assert "not a readable checkpoint" in capsys.readouterr().err


def test_the_runtime_never_imports_torch(model_path):
    code = (
        "import sys\n"
        "from capture_service.denoise.runtime import Denoiser\n"
        "import numpy as np\n"
        f"Denoiser({str(model_path)!r}).denoise(np.ones((16, 16), np.uint16) * 900, 0.001)\n"
        "import capture_service.service, capture_service.cli\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


def test_train_export_evaluate_round_trip(tmp_path, capsys):
    ckpt, onnx_path = tmp_path / "t.pt", tmp_path / "t.onnx"
    train = ["train", "-o", str(ckpt), "--steps", "3", "--batch", "2", "--crop", "64"]
    assert main([*train, "--ndf", "2", "--threads", "1", "--validate-every", "1000"]) == 0
    assert main(["export", str(ckpt), "-o", str(onnx_path)]) == 0
    card = json.loads(onnx_path.with_suffix(".json").read_text())
    run = card["training"]["runs"][-1]
    assert run["steps"] == 3 and run["mode"] == "supervised" and card["form"] == "filtered"
    capsys.readouterr()
    args = ["evaluate", str(onnx_path), "--worlds", "1", "--cameras", "1", "--filters", ""]
    assert main([*args, "--out", str(tmp_path), "--update-card"]) == 0
    report = capsys.readouterr().out
    assert "## tabletop / d415_rough" in report and "| t |" in report
    metrics = json.loads(onnx_path.with_suffix(".json").read_text())["metrics"]
    assert set(metrics["overall"]) == {"raw", "t"}
    assert metrics["overall"]["raw"]["mae_mm"] > 0
    assert (tmp_path / "denoise_quality.json").is_file()

    # an exported model trains on without its checkpoint: the weights come back exactly
    from capture_service.training.export import load_checkpoint

    from_onnx, info = load_checkpoint(onnx_path)
    from_ckpt, _ = load_checkpoint(ckpt)
    for (k, a), b in zip(
        from_ckpt.state_dict().items(), from_onnx.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b), k
    assert info["training"]["runs"][-1]["steps"] == 3
    more = tmp_path / "more.pt"
    args = ["train", "-o", str(more), "--init", str(onnx_path), "--steps", "2", "--batch", "2"]
    assert main([*args, "--crop", "64", "--threads", "1", "--validate-every", "1000"]) == 0
    history = torch.load(more, weights_only=False)["training"]
    assert history["total_steps"] == 5 and len(history["runs"]) == 2
