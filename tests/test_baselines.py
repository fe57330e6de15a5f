"""Classical denoisers on the mock rig's frames, measured against its clean depth."""

from __future__ import annotations

import numpy as np
import pytest

from capture_service.config import default_mock_config, parse_config
from capture_service.denoise.baselines import BilateralDenoiser
from capture_service.errors import ConfigError
from capture_service.sources.mock.rig import MockRig


def test_bilateral_keeps_holes_and_reduces_the_error_against_truth():
    rig = MockRig(default_mock_config())
    den = BilateralDenoiser()
    raw_err, den_err = [], []
    for j in (0, 10, 20):
        shot = rig.cameras[1].capture(j)
        out = den.denoise(shot.depth, 0.001)
        assert out.dtype == np.uint16 and np.array_equal(out == 0, shot.depth == 0)
        valid = (shot.depth > 0) & (shot.truth > 0)
        truth = shot.truth[valid].astype(np.float64)
        raw_err.append(np.abs(shot.depth[valid] - truth).mean())
        den_err.append(np.abs(out[valid] - truth).mean())
    assert np.mean(den_err) < 0.95 * np.mean(raw_err)


def test_bilateral_rejects_bad_input():
    with pytest.raises(ValueError, match="uint16"):
        BilateralDenoiser().denoise(np.zeros((3, 3), np.float32), 0.001)  # type: ignore[arg-type]


def test_denoiser_config_kinds():
    ok = parse_config(
        "cameras: [{name: a, serial: '1'}]\ndenoiser: {enabled: true, kind: bilateral}\n"
    )
    assert ok.denoiser.kind == "bilateral"
    # denoising is on by default, with the shipped model on the OpenVINO engine
    default = parse_config("cameras: [{name: a, serial: '1'}]\n").denoiser
    assert default.enabled and default.kind == "onnx" and default.model is None
    assert default.engine == "openvino" and default.precision == "fp32"
    with pytest.raises(ConfigError, match=r"bf16 needs denoiser\.engine openvino"):
        parse_config(
            "cameras: [{name: a, serial: '1'}]\ndenoiser: {engine: onnxruntime, precision: bf16}\n"
        )


def test_realsense_filters_keep_holes_and_reduce_the_error_against_truth():
    from capture_service.denoise.realsense_filters import RealSenseFilterDenoiser

    rig = MockRig(default_mock_config())
    den = RealSenseFilterDenoiser()
    raw_err, den_err = [], []
    for j in range(8):  # consecutive frames: the temporal filter builds up its history
        for cam in rig.cameras[:2]:
            shot = cam.capture(j)
            out = den.denoise(shot.depth, 0.001, cam.name)
            assert out.dtype == np.uint16 and np.array_equal(out == 0, shot.depth == 0)
            if j >= 3:
                valid = (shot.depth > 0) & (shot.truth > 0)
                truth = shot.truth[valid].astype(np.float64)
                raw_err.append(np.abs(shot.depth[valid] - truth).mean())
                den_err.append(np.abs(out[valid] - truth).mean())
    assert np.mean(den_err) < 0.95 * np.mean(raw_err)
    # each camera has its own temporal history: cam3 is new to `den`, so its output does not
    # depend on the frames cam0 and cam1 passed through; under cam0's history it does
    fresh = RealSenseFilterDenoiser()
    shot = rig.cameras[3].capture(0)
    first = fresh.denoise(shot.depth, 0.001, "cam3")
    np.testing.assert_array_equal(den.denoise(shot.depth, 0.001, "cam3"), first)
    assert not np.array_equal(den.denoise(shot.depth, 0.001, "cam0"), first)
    den.close()
    fresh.close()


def test_realsense_filters_in_the_config():
    ok = parse_config(
        "cameras: [{name: a, serial: '1'}]\ndenoiser: {enabled: true, kind: realsense}\n"
    )
    assert ok.denoiser.kind == "realsense"


def test_a_missing_shipped_model_means_no_denoising_not_a_crash(monkeypatch, tmp_path, caplog):
    from capture_service.denoise import factory
    from capture_service.errors import ModelError

    monkeypatch.setattr(factory, "SHIPPED_MODEL", tmp_path / "absent.onnx")
    config = parse_config("cameras: [{name: a, serial: '1'}]\n").denoiser
    assert factory.build_denoiser(config, (360, 640)) is None
    assert "no denoising" in caplog.text and "--no-denoise" in caplog.text
    config.model = tmp_path / "absent.onnx"  # one named on purpose must be there
    with pytest.raises(ModelError, match="model file not found"):
        factory.build_denoiser(config, (360, 640))
    config.enabled = False
    assert factory.build_denoiser(config, (360, 640)) is None


def test_a_config_that_names_no_model_gets_the_fast_one_unless_a_gpu_provider_runs():
    """On a CPU the default is the fast model, also when the config asks for GPU providers
    this onnxruntime does not have (they fall back to the CPU); the full model is the
    default only where one of them is there."""
    import onnxruntime as ort

    from capture_service.denoise import FULL_MODEL, SHIPPED_MODEL
    from capture_service.denoise.factory import build_denoiser, default_model

    cpu = parse_config("cameras: [{name: a, serial: '1'}]\n").denoiser
    assert default_model(cpu) == SHIPPED_MODEL and SHIPPED_MODEL.stem == "d415_fast"
    gpu = parse_config(
        "cameras: [{name: a, serial: '1'}]\n"
        "denoiser: {engine: onnxruntime, providers: [cuda, cpu]}\n"
    ).denoiser
    has_cuda = "CUDAExecutionProvider" in ort.get_available_providers()
    assert default_model(gpu) == (FULL_MODEL if has_cuda else SHIPPED_MODEL)
    denoiser = build_denoiser(cpu, (96, 128))
    assert denoiser is not None and denoiser.model_id.startswith("d415_fast@")
