# The built-in mock rig with colour: every camera's RGB camera at 640x360 (cam0's at 1280x720,
# cam1's registered to its depth) and, on cam2 and cam3, the left imager's colour mode (the
# paper's colour: pixel-aligned and hardware-synced with depth). `run --color` turns the RGB
# camera on for every camera without a file; `--color ir` the left imager's mode, `--color both`
# both. Colour is off by default: 640x360 rgb8 is 1.5 times the bytes of the depth it goes with,
# 1280x720 six times (benchmarks/results/transport.md).
cameras:
  - {name: cam0, serial: MOCK00000000, sync_role: master, color: {rgb: true, width: 1280, height: 720}}
  - {name: cam1, serial: MOCK00000001, sync_role: slave, color: {rgb: true, align: true}}
  - {name: cam2, serial: MOCK00000002, sync_role: slave, color: {rgb: true, ir_rgb: true}}
  - {name: cam3, serial: MOCK00000003, sync_role: slave, color: {rgb: true, ir_rgb: true}}
