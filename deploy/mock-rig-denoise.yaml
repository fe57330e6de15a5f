# The mock rig with the network denoising in the service (as by default), its settings spelled
# out, and the clean depth published for comparison (depth/truth). Workers take the newest set
# and skip what they cannot keep up with.
rig: mock
cameras:
  - {name: cam0, serial: MOCK00000000, sync_role: master}
  - {name: cam1, serial: MOCK00000001, sync_role: slave}
  - {name: cam2, serial: MOCK00000002, sync_role: slave}
  - {name: cam3, serial: MOCK00000003, sync_role: slave}
mock:
  truth: true
denoiser:
  enabled: true
  kind: onnx              # or bilateral, or realsense (librealsense's filters; no model)
  model: ../models/d415_filtered.onnx
  engine: openvino        # or onnxruntime: the reference, and GPU providers
  precision: fp32         # bf16: no faster for this model, and less accurate
  providers: [cpu]        # onnxruntime's: e.g. [tensorrt, cuda, cpu] on a GPU host
  threads: 1
  workers: 1
