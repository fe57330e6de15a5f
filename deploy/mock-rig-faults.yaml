# The mock rig with faults switched on, to see how the service copes: cam1 loses 5 % of its
# frames on the link, cam2 delivers 5 % of its frames 80 ms late, cam3 is unplugged 4 s after
# start and plugged back in 3 s later.
rig: mock
cameras:
  - {name: cam0, serial: MOCK00000000, sync_role: master}
  - {name: cam1, serial: MOCK00000001, sync_role: slave, mock: {drop_probability: 0.05}}
  - {name: cam2, serial: MOCK00000002, sync_role: slave, mock: {late_probability: 0.05, late_ms: 80}}
  - {name: cam3, serial: MOCK00000003, sync_role: slave, mock: {disconnect_at_s: 4, disconnect_for_s: 3}}
mock:
  seed: 1
  truth: true
