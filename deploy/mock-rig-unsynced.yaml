# Four mock D415s without hardware sync: each free-runs on its own clock, so their frame
# boundaries drift apart and the sync assembler pairs the nearest frames.
rig: mock
cameras:
  - {name: cam0, serial: MOCK00000000, sync_role: none}
  - {name: cam1, serial: MOCK00000001, sync_role: none}
  - {name: cam2, serial: MOCK00000002, sync_role: none}
  - {name: cam3, serial: MOCK00000003, sync_role: none}
