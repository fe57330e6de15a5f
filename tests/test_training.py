"""The training loop: checkpoints, exact resume, curves, progress, both modes."""

from __future__ import annotations

import json
import logging

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from capture_service.errors import UserError  # noqa: E402
from capture_service.sources.mock.worlds import WorldRenderer  # noqa: E402
from capture_service.training.data import world_batch  # noqa: E402
from capture_service.training.network import DenoiserNet  # noqa: E402
from capture_service.training.trainer import TrainSettings, self_supervised_step, train  # noqa: E402

TINY = dict(steps=6, batch=2, crop=48, threads=1, validate_every=3, validation_crop=(48, 64),
            checkpoint_every_s=1e9, ndf=4, bf16=False)  # fmt: skip


def weights(path):
    return torch.load(path, weights_only=False)["state_dict"]


def test_a_run_writes_its_checkpoint_curve_and_history(tmp_path, caplog):
    out = tmp_path / "run.pt"
    with caplog.at_level(logging.INFO, logger="capture_service.training.trainer"):
        history = train(out, TrainSettings(**TINY))
    run = history["runs"][-1]
    assert run["steps"] == 6 and run["mode"] == "supervised" and run["form"] == "guarded"
    assert run["command"].startswith("capture-service") and run["wall_time_s"] > 0
    assert "procedural worlds" in run["data"]
    curve = json.loads((tmp_path / "run.curve.json").read_text())
    assert [c["step"] for c in curve] == [0, 3, 6]
    assert [c["step"] for c in run["curve"]] == [0, 3, 6]  # the history keeps it too
    assert all(c["raw_mae_mm"] > 0 and np.isfinite(c["val_mae_mm"]) for c in curve)
    png = cv2.imread(str(tmp_path / "run.curve.png"))
    assert png is not None and png.shape[2] == 3
    assert any("steps/s" in r.message and "ETA" in r.message for r in caplog.records)
    with pytest.raises(UserError, match="--resume"):
        train(out, TrainSettings(**TINY))
    with pytest.raises(UserError, match="nothing to resume"):
        train(tmp_path / "none.pt", TrainSettings(**TINY), resume=True)


def test_a_stopped_run_resumes_exactly(tmp_path):
    """Stopping after 3 steps and resuming gives the weights of an uninterrupted run: the
    optimiser, schedule, random generators and data pool all come back."""
    straight, split = tmp_path / "straight.pt", tmp_path / "split.pt"
    train(straight, TrainSettings(**TINY))
    train(split, TrainSettings(**TINY), stop_at=3)
    assert torch.load(split, weights_only=False)["step"] == 3
    history = train(split, TrainSettings(**TINY), resume=True)
    a, b = weights(straight), weights(split)
    assert all(torch.equal(a[k], b[k]) for k in a)
    sessions = history["runs"][-1]["sessions"]
    assert [(x["from_step"], x["to_step"]) for x in sessions] == [(0, 3), (3, 6)]


def test_a_time_limit_stops_with_a_checkpoint(tmp_path):
    out = tmp_path / "limited.pt"
    train(out, TrainSettings(**{**TINY, "steps": 10_000}), time_limit_s=0.5)
    state = torch.load(out, weights_only=False)
    assert 0 < state["step"] < 10_000


def test_self_supervised_training_runs_without_the_truth(tmp_path):
    settings = TrainSettings(**{**TINY, "mode": "self-supervised", "steps": 2}, ssl_width=96, ssl_height=54)  # fmt: skip
    history = train(tmp_path / "ssl.pt", settings)
    assert history["runs"][-1]["mode"] == "self-supervised"
    # the loss is the same whatever the clean depth says
    world = WorldRenderer(96, 54).sample("clutter_room", "d415_random", 1)
    batch = world_batch(world)
    model = DenoiserNet(4, "filtered")
    step = self_supervised_step(("photometric", "depth", "normal"))
    first = step(model, batch)
    batch.truth = torch.rand_like(batch.truth) * 5
    second = step(model, batch)
    assert set(first) >= {"total", "photometric", "depth", "normal"}
    assert torch.equal(first["total"], second["total"])
    first["total"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())


def test_self_supervised_training_reads_a_recording(tmp_path):
    from test_export_ddd import frameset, record, rig, session

    doc = rig()
    rng = np.random.default_rng(3)
    record(tmp_path / "rec", [frameset(rng, i, w=96, h=54) for i in range(3)], doc, session(doc, 96, 54))  # fmt: skip
    settings = TrainSettings(**{**TINY, "mode": "self-supervised", "steps": 2}, ssl_crop=None, data=str(tmp_path / "rec"))  # fmt: skip
    history = train(tmp_path / "rec.pt", settings)
    run = history["runs"][-1]
    assert run["steps"] == 2 and "recorded sets of" in run["data"]
    assert run["photometric_images"] == "IR"  # recorded without colour
    assert run["settings"]["data"] == str(tmp_path / "rec")
    # it resumes on the same data
    history = train(tmp_path / "rec.pt", TrainSettings(**{**TINY, "steps": 3}), resume=True)
    assert history["runs"][-1]["steps"] == 3
    with pytest.raises(UserError, match="--mode self-supervised"):
        train(tmp_path / "sup.pt", TrainSettings(**TINY, data=str(tmp_path / "rec")))
    with pytest.raises(UserError, match="recording"):
        train(tmp_path / "none.pt", TrainSettings(**{**TINY, "mode": "self-supervised"}, data=str(tmp_path)))  # fmt: skip


from capture_service.training.data import Batch  # noqa: E402
from capture_service.training.trainer import loss_weights, supervised_loss  # noqa: E402


class _Returns(torch.nn.Module):
    """A 'model' that answers a fixed depth map."""

    def __init__(self, out):
        super().__init__()
        self.out = out

    def forward(self, depth, mask, full_width=None):
        return self.out


def _batch(depth, truth):
    mask = (depth > 0).float()
    z = torch.zeros(1, 1, 3, 3)
    return Batch(depth=depth, mask=mask, truth=truth, images=torch.zeros_like(depth), K=z[0], T_rig_camera=z)  # fmt: skip


def test_the_supervised_loss_weighs_rims_and_edges_and_keeps_flying_pixels_apart():
    truth = torch.full((1, 1, 16, 16), 2.0)
    truth[..., 8:] = 1.0  # a depth edge between columns 7 and 8
    depth = truth.clone()
    depth[..., 2, 2] = 0.0  # a hole
    w = loss_weights((depth > 0).float(), truth)
    assert w[0, 0, 2, 3] == 4.0 and w[0, 0, 5, 3] == 1.0  # rim, plain
    assert w[0, 0, 12, 7] == 3.0 and w[0, 0, 12, 8] == 3.0  # both sides of the edge band
    # a model 1 cm off everywhere; then also wrong at flying pixels of the input
    off = (truth + 0.01) * (depth > 0)
    base = supervised_loss(_Returns(off), _batch(depth, truth), flying_weight=0.2)["total"]
    flying = depth.clone()
    flying[..., 12, 7] = 1.5  # 0.5 m off the truth: flies
    worse = off.clone()
    worse[..., 12, 7] = 1.5
    with_fly = supervised_loss(_Returns(worse), _batch(flying, truth), flying_weight=0.2)["total"]
    # the flying pixel's own mean (Huber at 0.5 m, over its 0.05 m: 0.5 - 0.025) counts 0.2x,
    # and it no longer counts in the others' mean
    assert float(base) == pytest.approx(0.5 * 0.01**2 / 0.05, rel=1e-3)
    assert float(with_fly) == pytest.approx(float(base) + 0.2 * (0.5 - 0.025), rel=1e-3)


def test_a_run_can_start_from_a_network_of_another_form_with_the_same_weights(tmp_path):
    """`guarded` is `chain` with a fixed rule on its output: a chain run's weights start a
    guarded run as they are; a form whose weights do not fit is refused in one line."""
    chain = tmp_path / "chain.pt"
    train(chain, TrainSettings(**TINY | {"steps": 2, "form": "chain"}))
    guarded = tmp_path / "guarded.pt"
    history = train(
        guarded, TrainSettings(**TINY | {"steps": 0, "form": "guarded", "init": str(chain)})
    )
    assert [r["form"] for r in history["runs"]] == ["chain", "guarded"]
    a, b = weights(chain), weights(guarded)
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(UserError, match="pass --form chain"):
        train(tmp_path / "f.pt", TrainSettings(**TINY | {"form": "filtered", "init": str(chain)}))


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])
def test_a_training_run_started_in_the_background_stops_with_its_checkpoint(tmp_path, signame):
    """As a shell starts a background job, with SIGINT ignored: `kill -INT` and `kill` (TERM)
    still end the run through its final save, with a line saying how to go on."""
    import signal
    import subprocess
    import sys
    import time

    import torch

    out, log = tmp_path / "bg.pt", tmp_path / "bg.log"
    args = ["train", "-o", str(out), "--steps", "100000", "--batch", "1", "--crop", "64",
            "--ndf", "2", "--threads", "1", "--validate-every", "100000", "--checkpoint-every", "3600"]  # fmt: skip
    with log.open("w") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "capture_service", *args], stdout=subprocess.DEVNULL, stderr=err,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
        )  # fmt: skip
        try:
            deadline = time.monotonic() + 120
            while "step " not in log.read_text() and time.monotonic() < deadline:
                time.sleep(0.2)  # until its first progress line
            proc.send_signal(getattr(signal, signame))
            proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    text = log.read_text()
    assert proc.returncode == 130, text[-2000:]
    assert "--resume` goes on" in text and "Traceback" not in text
    assert torch.load(out, weights_only=False)["step"] > 0
