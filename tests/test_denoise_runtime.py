"""Export to ONNX with a model card, and the round trip train -> export -> evaluate -> train
(the runtime itself, on the shipped model, is in test_runtime.py: no torch needed)."""

from __future__ import annotations

import json

import pytest

torch = pytest.importorskip("torch")

from capture_service.cli import main  # noqa: E402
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


def test_export_cli_reports_a_bad_checkpoint(tmp_path, capsys):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    assert main(["export", str(bad), "-o", str(tmp_path / "x.onnx")]) == 2
    assert "not a readable checkpoint" in capsys.readouterr().err


def test_train_export_evaluate_round_trip(tmp_path, capsys):
    ckpt, onnx_path = tmp_path / "t.pt", tmp_path / "t.onnx"
    train = ["train", "-o", str(ckpt), "--steps", "3", "--batch", "2", "--crop", "64"]
    assert main([*train, "--ndf", "2", "--threads", "1", "--validate-every", "1000"]) == 0
    assert main(["export", str(ckpt), "-o", str(onnx_path)]) == 0
    card = json.loads(onnx_path.with_suffix(".json").read_text())
    run = card["training"]["runs"][-1]
    assert run["steps"] == 3 and run["mode"] == "supervised" and card["form"] == "guarded"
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
