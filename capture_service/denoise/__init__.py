"""Depth denoising at run time: the ONNX model through OpenVINO or onnxruntime, and classical
filters. Never imports torch."""

from pathlib import Path

# the model that ships with the project: what the service denoises with when a config names
# none (models/ of the checkout; see its model card)
SHIPPED_MODEL = Path(__file__).resolve().parents[2] / "models" / "d415_filtered.onnx"
