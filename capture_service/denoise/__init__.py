"""Depth denoising at run time: the ONNX model through OpenVINO or onnxruntime, and classical
filters. Never imports torch."""

from pathlib import Path
from typing import Final

__all__ = [
    "DEFAULT_ENGINE",
    "FULL_MODEL",
    "GPU_PROVIDERS",
    "MODELS_DIR",
    "SHIPPED_MODEL",
]


def _models_dir() -> Path:
    """Where the shipped models are: inside the package when installed from a wheel
    (`capture_service/models`), else `models/` at the top of the source tree."""
    package = Path(__file__).resolve().parents[1]
    installed = package / "models"
    return installed if installed.is_dir() else package.parent / "models"


MODELS_DIR = _models_dir()
# the model that ships with the project: what the service denoises with when a config names
# none, on a CPU: fast enough for every frame of a rig (see its model card beside it)
SHIPPED_MODEL = MODELS_DIR / "d415_fast.onnx"
# the full model, its teacher: the default where a GPU provider runs the network, and the
# one to name in denoiser.model where quality matters more than every frame
FULL_MODEL = MODELS_DIR / "d415_guarded.onnx"
# what runs the network where neither the config nor the command line says: the same output as
# onnxruntime, faster on CPUs for the shipped models
DEFAULT_ENGINE: Final = "openvino"
# onnxruntime's execution providers that run on a GPU; OpenVINO runs on the CPU here
GPU_PROVIDERS = ("tensorrt", "cuda")
