# The reference rig with real cameras: four D415s on the H-frame, cam0 the hardware-sync
# master. Put your cameras' serials in (`capture-service devices` lists them) and point
# `calibration` at your rig's calibration file.
rig: hframe
calibration: null     # the built-in H-frame's nominal poses
cameras:
  - {name: cam0, serial: "000000000000", backend: realsense, sync_role: master, preset: high_accuracy}
  - {name: cam1, serial: "000000000001", backend: realsense, sync_role: slave, preset: high_accuracy}
  - {name: cam2, serial: "000000000002", backend: realsense, sync_role: slave, preset: high_accuracy}
  - {name: cam3, serial: "000000000003", backend: realsense, sync_role: slave, preset: high_accuracy}
