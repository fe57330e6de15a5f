"""Depth denoising at run time: the ONNX model through onnxruntime. Never imports torch."""
