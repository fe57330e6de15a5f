# The mock rig with the network denoising in the service, and the clean depth published for
# comparison (depth/truth). Workers take the newest set and skip what they cannot keep up with.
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
  engine: onnxruntime     # or openvino: faster on CPUs (pip install -e '.[openvino]')
  precision: fp32         # or bf16 with engine openvino, on CPUs with AMX / AVX-512 BF16
  providers: [cpu]        # onnxruntime's; e.g. [tensorrt, cuda, cpu] on a GPU host
  threads: 1
  workers: 1
