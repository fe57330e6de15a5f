# The mock rig with the network denoising in the service (as by default), its settings spelled
# out, and the clean depth published for comparison (depth/truth). Workers take the newest set
# and skip what they cannot keep up with. No cameras section: a partial config layers on the
# built-in defaults, so this runs the built-in mock rig of four D415s.
mock:
  truth: true
denoiser:
  enabled: true
  kind: onnx              # or bilateral, or realsense (librealsense's filters; no model)
  model: null             # the shipped d415_fast.onnx (d415_guarded.onnx on a GPU host); or a path (relative to this file)
  engine: openvino        # or onnxruntime: the reference, and GPU providers; or auto
  precision: fp32         # bf16: no faster for this model, and less accurate
  providers: [cpu]        # onnxruntime's: e.g. [tensorrt, cuda, cpu] on a GPU host
  threads: 1
  workers: 2              # sharing each set's frames; niced, so capture keeps its rate
