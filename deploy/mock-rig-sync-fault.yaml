# The reference rig with cam2's sync cable loose: configured as a slave, it free-runs. The
# service finds it within a few seconds and says so in the log and the status topic.
rig: mock
cameras:
  - {name: cam0, serial: MOCK00000000, sync_role: master}
  - {name: cam1, serial: MOCK00000001, sync_role: slave}
  - {name: cam2, serial: MOCK00000002, sync_role: slave, mock: {sync_cable: false}}
  - {name: cam3, serial: MOCK00000003, sync_role: slave}
