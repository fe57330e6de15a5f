# The built-in mock rig: four simulated D415s on the reference H-frame, hardware-synchronised
# (cam0 is the master). `capture-service run` without --config runs exactly this.
rig: mock
zenoh:
  mode: peer
  listen: [tcp/127.0.0.1:7447]   # loopback only; add an interface address to serve other hosts
  connect: []
  multicast_scouting: false
  shared_memory: true
  shm_pool_mb: 64      # frames to local subscribers; copies when readers hold it all
  prefix: capture
  congestion_control: drop
sync:
  tolerance_ms: null   # half a frame period
  deadline_ms: null    # 1.5 frame periods
  queue_sets: 4
cameras:
  - {name: cam0, serial: MOCK00000000, backend: mock, width: 640, height: 360, fps: 30, sync_role: master, preset: high_accuracy}
  - {name: cam1, serial: MOCK00000001, backend: mock, width: 640, height: 360, fps: 30, sync_role: slave, preset: high_accuracy}
  - {name: cam2, serial: MOCK00000002, backend: mock, width: 640, height: 360, fps: 30, sync_role: slave, preset: high_accuracy}
  - {name: cam3, serial: MOCK00000003, backend: mock, width: 640, height: 360, fps: 30, sync_role: slave, preset: high_accuracy}
calibration: null      # the built-in H-frame calibration
mock:
  seed: 0
  truth: false
  board: null          # a ChArUco board SPEC for `capture-service calibrate` (docs/calibration.md)
recorder:
  enabled: false       # `run --record DIR` turns it on
  # directory: recordings (the default, in the working directory; a path written here is taken from this file's folder)
  every: 1
  allow_partial: false
  codec: zstd          # images of a new recording: zstd (format 2) or png (format 1)
  queue_s: 1.0         # seconds of sets waiting for the encoders and the disk; the oldest is dropped beyond
  queue_sets: null     # or a fixed number of sets
  min_free_gb: 1
  max_gb: null
  max_write_mb_s: null
  allowed_roots: []    # where @control/record/start may record; the directory when empty
metrics:
  port: null           # Prometheus text on http://127.0.0.1:PORT/metrics; `run --metrics-port`
  bind: 127.0.0.1
ros2:
  enabled: false       # `run --ros2`: the ROS 2 topics as rmw_zenoh publishes them
  domain_id: 0
viewer:
  mode: none           # spawn | connect | serve | save; `run --rerun MODE` overrides
  target: null         # connect: rerun+http://HOST:PORT/proxy; spawn/serve: port; save: file
  every_nth: 3         # log one set in three (10 sets/s at 30 fps)
  bind: 127.0.0.1      # the viewer's gRPC server (spawn, serve): loopback only
  memory_limit: 2GiB   # a spawned viewer drops its oldest data beyond this
  server_memory_limit: 512MiB
  queue_sets: 4        # sets waiting for the logging thread; the oldest is dropped beyond
  cloud_step: 4        # point clouds from every 4th pixel in each direction
stats_interval_s: 5
status_interval_s: 1
