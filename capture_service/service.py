"""The daemon: wires sources, the sync assembler and the publishers; threads, stats, shutdown."""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from capture_service import __version__
from capture_service.config import ServiceConfig, dump_config
from capture_service.denoise.factory import build_denoiser
from capture_service.denoise.stage import DenoiseStage
from capture_service.errors import ConfigError
from capture_service.frames import CameraInfo, Frame, FrameSet
from capture_service.queues import DropOldest
from capture_service.recording.recorder import Recorder, queue_length
from capture_service.sources import CameraReader, create_sources
from capture_service.sources.base import CameraState
from capture_service.stats import percentile
from capture_service.sync import SyncAssembler, SyncMonitor
from capture_service.systemd import Notifier
from capture_service.transport.keys import Keys
from capture_service.transport.publisher import RigPublisher
from capture_service.transport.session import (
    build_config,
    check_listen_ports,
    config_value,
    endpoints,
    exposure_warnings,
    open_session,
)
from capture_service.transport.wire import (
    Rejections,
    WireFormatError,
    decode_attachment,
    decode_image,
)
from capture_service.viewer.sink import SinkSpec, spec_from_config

log = logging.getLogger(__name__)


@dataclass
class _CameraMetrics:
    published: int = 0
    last_published: int = 0  # at the previous rate sample
    fps: float = 0.0
    latency_ms: deque[float] = field(default_factory=lambda: deque(maxlen=300))
    rejected: int = 0  # frames a source handed over in a shape the camera does not have
    color_published: int = 0  # the RGB camera's images published
    color_unpaired: int = 0  # depth frames published without one (none near enough in time)
    color_offset_ms: deque[float] = field(default_factory=lambda: deque(maxlen=300))


@dataclass
class _Late:
    frame: Frame
    set_id: int
    t_sync_ns: int


class CaptureService:
    """One rig: `start()`, then `wait()` or `stop()`. Safe to stop from a signal handler."""

    def __init__(
        self,
        config: ServiceConfig,
        listen: list[str] | None = None,
        connect: list[str] | None = None,
        zenoh_config: Path | None = None,
        rerun: SinkSpec | None = None,
        devices: Any = None,
    ) -> None:
        self.config = config
        self._devices = devices  # RealSense device directory; the attached cameras when None
        # the viewer sink: --rerun, else the config's viewer section (checked here, opened in start)
        self.rerun_spec = rerun if rerun is not None else spec_from_config(config.viewer)
        self.keys = Keys(config.zenoh.prefix, config.rig)
        self._zenoh_conf = build_config(
            config.zenoh, listen=listen, connect=connect, config_file=zenoh_config
        )
        self._stop = threading.Event()
        self._closing = False  # set once readers are stopped: the dispatcher drains and exits
        self._wake = threading.Condition()
        self._queue: DropOldest[FrameSet | _Late] = DropOldest(config.sync.queue_sets)
        self._sets_dropped = 0
        self._sets_published = 0
        self._sets_last = 0
        self._set_rate = 0.0
        self._skew_ms: deque[float] = deque(maxlen=300)
        self._metrics = {c.name: _CameraMetrics() for c in config.cameras}
        self._camera_configs = {c.name: c for c in config.cameras}
        self._started_ns = 0
        self._threads: list[threading.Thread] = []
        self.readers: list[CameraReader] = []
        self.session: Any = None
        self.publisher: RigPublisher | None = None
        self.denoise: DenoiseStage | None = None
        self.recorder: Recorder | None = None
        self._recorder_error: str | None = None
        self._recorder_folder: Path = config.recorder.directory
        self._recorder_lock = threading.Lock()  # remote start/stop against each other and close
        self._recording_until: float | None = None  # monotonic end of a timed remote recording
        self._infos: list[CameraInfo] = []
        self.metrics: Any = None  # a metrics.MetricsServer with metrics.port set
        # a denoise.supervisor.WorkerSupervisor with denoiser.isolation process
        self.denoise_supervisor: Any = None
        # with the worker in a process: its denoised frames, subscribed to for the viewer
        self._worker_output: Any = None
        self._worker_ir: dict[str, Any] = {}  # camera -> IR of the newest set (cloud colours)
        self._worker_rejections = Rejections(log, "the viewer feed of the denoise worker")
        self.ros2: Any = None  # transport.ros2.Ros2Publisher with ros2.enabled
        self._ros2_errors = 0
        self.systemd = Notifier()
        self.viewer: Any = None  # a viewer.rerun_log.RigLogger while logging to Rerun
        self.viewer_status: dict[str, Any] | None = None
        self.assembler = SyncAssembler(
            [c.name for c in config.cameras],
            config.tolerance_ns(),
            config.deadline_ns(),
            on_set=self._enqueue,
            on_late=lambda frame, set_id, t_sync: self._enqueue(_Late(frame, set_id, t_sync)),
        )
        self.sync_monitor = SyncMonitor(
            {c.name: c.sync_role for c in config.cameras},
            round(1e9 / config.fps),
            config.tolerance_ns(),
        )
        self._sync_problems: set[tuple[str, str]] = set()
        self._sync_report: dict[str, Any] = self.sync_monitor.report()

    # --- life cycle ------------------------------------------------------------------------

    def start(self) -> None:
        check_listen_ports(self._zenoh_conf)
        sources = create_sources(self.config, self._devices)
        cam = self.config.cameras[0]
        dcfg = self.config.denoiser
        isolated = dcfg.enabled and dcfg.isolation == "process"
        worker_endpoint = self._worker_endpoint() if isolated else None
        denoiser = None if isolated else build_denoiser(dcfg, (cam.height, cam.width))
        if self.rerun_spec.mode != "none":
            self._start_viewer(sources, denoised=denoiser is not None or isolated)
        for warning in exposure_warnings(self._zenoh_conf):
            log.warning("zenoh: %s", warning)
        try:
            self.session = open_session(self._zenoh_conf)
        except BaseException:
            self._close_viewer()
            raise
        try:
            infos = [self._initial_info(s) for s in sources]
            self.publisher = RigPublisher(
                self.session,
                self.keys,
                infos,
                congestion=self.config.zenoh.congestion_control,
                truth=self.config.mock.truth,
                denoised=denoiser is not None,
                status_provider=self.status,
                config_provider=lambda: dump_config(self.config),
                record_control=(self.remote_start, self.remote_stop),
                shm_pool_bytes=self._shm_pool_bytes(),
            )
        except BaseException:
            self.session.close()
            self._close_viewer()
            raise
        if self.config.ros2.enabled:
            from capture_service.transport.ros2 import Ros2Publisher

            r = self.config.ros2
            try:
                self.ros2 = Ros2Publisher(
                    self.session, self.config.rig, infos, domain_id=r.domain_id,
                    denoised=denoiser is not None or isolated, topics=set(r.topics),
                    shm=self.publisher.shm,
                )  # fmt: skip
            except ValueError as exc:  # camera names that collide as ROS names
                self._undo_start()
                raise ConfigError(f"ros2: {exc}") from None
        if worker_endpoint is not None:
            from capture_service.denoise.supervisor import WorkerSupervisor, worker_command

            argv = worker_command(dcfg, worker_endpoint, self.keys.prefix, self.keys.rig)
            self.denoise_supervisor = WorkerSupervisor(argv)
            if self.viewer is not None or self.ros2 is not None:
                # the in-thread stage hands the viewer and ROS 2 its frames; the worker's come
                # over Zenoh
                self._worker_output = self.session.declare_subscriber(
                    self.keys.depth("*", "denoised"), self._on_worker_denoised
                )
        if denoiser is not None:
            self.denoise = DenoiseStage(
                denoiser, self._publish_denoised, workers=self.config.denoiser.workers
            )
        self._infos = infos
        if self.config.recorder.enabled:
            try:
                self.recorder = self._start_recorder(self.config.recorder.directory)
            except OSError as exc:  # the service publishes on without recording
                folder = self.config.recorder.directory
                self._recorder_error = f"cannot record to {folder}: {exc.strerror or exc}"
                log.error("recording stopped: %s; publishing goes on", self._recorder_error)
        if self.config.metrics.port is not None:
            from capture_service.metrics import MetricsServer

            try:
                self.metrics = MetricsServer(self.status, self.config.metrics.port, self.config.metrics.bind)  # fmt: skip
            except BaseException:
                self._undo_start()
                raise
        self._started_ns = time.monotonic_ns()
        self.readers = [CameraReader(s, self._on_frame, self._on_state) for s in sources]
        dispatcher = threading.Thread(target=self._dispatch, name="dispatch", daemon=True)
        self._threads = [dispatcher]
        dispatcher.start()
        for reader in self.readers:
            reader.start()
        endpoints = self._zenoh_conf.get_json("listen/endpoints")
        self.systemd.notify("READY=1", f"STATUS=publishing {len(self.readers)} cameras of rig {self.config.rig}")  # fmt: skip
        log.info(
            "capture-service %s: rig %s, %d cameras, publishing under %s/%s/ (listening on %s)",
            __version__,
            self.config.rig,
            len(self.readers),
            self.keys.prefix,
            self.keys.rig,
            endpoints,
        )

    def _start_viewer(self, sources: list[Any], denoised: bool) -> None:
        # imported here: rerun loads only when a viewer is asked for
        from capture_service.viewer.rerun_log import RigLogger

        infos = [self._initial_info(s) for s in sources]
        self.viewer = RigLogger(
            self.config.rig,
            self.rerun_spec,
            self.config.viewer,
            cameras=[i.name for i in infos],
            denoised=denoised,
        )
        for info in infos:
            self.viewer.submit_info(info.to_json())

    def _close_viewer(self) -> None:
        if self.viewer is not None:
            self.viewer.close()
            self.viewer = None

    @staticmethod
    def _initial_info(source: Any) -> CameraInfo:
        info = getattr(source, "info", None)
        if not isinstance(info, CameraInfo):
            raise TypeError(f"source {source.name} has no CameraInfo before connecting")
        return info

    def wait(self, duration_s: float | None = None) -> None:
        """Block until `stop()` (or a signal) or until `duration_s` has passed."""
        self._stop.wait(duration_s)

    def _undo_start(self) -> None:
        """What start() opened before a later step failed (nothing runs yet)."""
        self._close_worker_output()
        for part in (self.ros2, self.denoise_supervisor, self.denoise, self.recorder, self.publisher):  # fmt: skip
            if part is not None:
                part.close()
        self.ros2 = self.denoise_supervisor = self.denoise = self.recorder = self.publisher = None
        self.session.close()
        self._close_viewer()

    def stop(self) -> None:
        """Ask the service to stop; `close()` does the work. Signal-handler safe."""
        self._stop.set()

    def close(self) -> None:
        """Stop readers, publish what is pending, join every thread, close the session."""
        self._stop.set()
        self.systemd.notify("STOPPING=1")
        for reader in self.readers:
            reader.request_stop()
        for reader in self.readers:
            reader.stop()
        self.assembler.flush()
        with self._wake:
            self._closing = True
            self._wake.notify_all()
        for thread in self._threads:
            thread.join(10.0)
        if self.denoise is not None:
            self.denoise.close()
        if self.denoise_supervisor is not None:
            self.denoise_supervisor.close()
        self._close_worker_output()
        with self._recorder_lock:
            if self.recorder is not None:
                self.recorder.close()
        viewer = self.viewer
        self._close_viewer()
        # the logger's final counters (after its queue was drained), for callers and benchmarks
        self.viewer_status = viewer.status() if viewer is not None else None
        if self.metrics is not None:
            self.metrics.close()
            self.metrics = None
        if self.ros2 is not None:
            self.ros2.close()
            self.ros2 = None
        if self.publisher is not None:
            self.publisher.close()
            self.publisher = None
        if self.session is not None and not self.session.is_closed():
            self.session.close()
        self.systemd.close()
        if not self._started_ns:
            return  # start() failed before anything ran: nothing to report
        log.info(
            "stopped: %d sets published (%d complete, %d partial), %d dropped; frames %s",
            self._sets_published,
            self.assembler.stats.complete,
            self.assembler.stats.partial,
            self._sets_dropped,
            " ".join(f"{name}={m.published}" for name, m in self._metrics.items()),
        )

    def __enter__(self) -> CaptureService:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _recorder_status(self) -> dict[str, Any]:
        recorder = self.recorder
        if recorder is not None:
            return recorder.status()
        if self._recorder_error is not None:
            folder = str(self._recorder_folder)
            return {"state": "failed", "folder": folder, "error": self._recorder_error}
        return {"state": "off"}

    # --- remote recording control (@control/record/start, record/stop) ----------------------

    def start_recording(
        self,
        folder: Path,
        duration_s: float | None = None,
        every: int | None = None,
        max_gb: float | None = None,
    ) -> dict[str, Any]:
        """Start recording into `folder` (resumed when it holds a recording); the recorder's
        status. Raises ControlError when refused: already recording, or the folder unusable."""
        from capture_service.recording.control import ControlError
        from capture_service.recording.format import RecordingError

        with self._recorder_lock:
            if self._stop.is_set() or self.publisher is None:
                raise ControlError("the service is not running")
            current = self.recorder
            if current is not None and current.state == "recording":
                raise ControlError(f"already recording to {current.folder}; stop that first")
            if current is not None:
                current.close()  # a recording that stopped by itself: its files are closed
            try:
                Path(folder).mkdir(parents=True, exist_ok=True)
                recorder = self._start_recorder(Path(folder), every=every, max_gb=max_gb)
            except RecordingError as exc:
                raise ControlError(str(exc)) from None
            except OSError as exc:
                raise ControlError(f"cannot record to {folder}: {exc.strerror or exc}") from None
            self.recorder, self._recorder_error = recorder, None
            self._recorder_folder = Path(folder)
            self._recording_until = None if duration_s is None else time.monotonic() + duration_s
            return recorder.status()

    def stop_recording(self) -> dict[str, Any]:
        """Stop recording (what is queued is written first); the final status. Raises
        ControlError when nothing is being recorded."""
        from capture_service.recording.control import ControlError

        with self._recorder_lock:
            recorder = self.recorder
            if recorder is None or recorder.state != "recording":
                raise ControlError("not recording")
            recorder.close()
            self._recording_until = None
            return recorder.status()

    def _shm_pool_bytes(self) -> int | None:
        """The publishers' shared-memory pool: none when the effective Zenoh config turns
        shared memory off (a config file may)."""
        enabled = config_value(self._zenoh_conf, "transport/shared_memory/enabled")
        return self.config.zenoh.shm_pool_mb << 20 if enabled else None

    def _denoiser_status(self) -> dict[str, Any]:
        if self.denoise is not None:
            return self.denoise.status()
        if self.denoise_supervisor is not None:
            return {"enabled": True, "isolation": "process", "worker": self.denoise_supervisor.status()}  # fmt: skip
        return {"enabled": False}

    def _worker_endpoint(self) -> str:
        """Where an isolated denoise worker connects: the service's first listen endpoint
        (on this host, so through loopback), else the router the service connects to."""
        for ep in endpoints(self._zenoh_conf, "listen"):
            proto, _, rest = ep.partition("/")
            host, _, port = rest.rpartition(":")
            if proto in ("tcp", "udp", "tls", "quic") and port not in ("", "0"):
                if host in ("0.0.0.0", "[::]", ""):
                    host = "127.0.0.1"
                return f"{proto}/{host}:{port}"
        connect = endpoints(self._zenoh_conf, "connect")
        if connect:
            return connect[0]
        raise ConfigError(
            "denoiser.isolation process: the worker connects to the service's endpoint, and "
            "the service listens on none with a fixed port; set zenoh.listen (or connect to a "
            "router)"
        )

    def _end_timed_recording(self) -> None:
        from capture_service.recording.control import ControlError

        try:
            status = self.stop_recording()
            log.info("recording %s: its duration is over (%d sets)", status["folder"], status["sets_written"])  # fmt: skip
        except ControlError:
            pass  # stopped meanwhile

    def remote_start(self, payload: bytes) -> dict[str, Any]:
        """`@control/record/start`: JSON request in, JSON reply out; refusals change nothing."""
        from capture_service.recording.control import ControlError, parse_start, resolve_folder

        try:
            request = parse_start(payload)
            roots = self.config.recorder.allowed_roots or [self.config.recorder.directory]
            folder = resolve_folder(request.path, roots)
            status = self.start_recording(folder, request.duration_s, request.every, request.max_gb)
        except ControlError as exc:
            log.warning("refused a remote recording start: %s", exc)
            return {"ok": False, "error": str(exc)}
        log.info("recording to %s, started remotely", folder)
        return {"ok": True, "folder": str(folder), "recorder": status}

    def remote_stop(self, payload: bytes) -> dict[str, Any]:
        """`@control/record/stop`: stops the recording; the reply has its final counters."""
        from capture_service.recording.control import ControlError

        try:
            status = self.stop_recording()
        except ControlError as exc:
            return {"ok": False, "error": str(exc)}
        return {"ok": True, "folder": status["folder"], "recorder": status}

    def _start_recorder(
        self, folder: Path, every: int | None = None, max_gb: float | None = None
    ) -> Recorder:
        from capture_service.calibration import builtin_calibration_text

        rec = self.config.recorder
        infos = self._infos
        calibration = self.config.calibration
        session = {
            "rig": self.config.rig,
            "software": f"capture-service {__version__}",
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "cameras": {i.name: i.to_json() for i in infos},
            "config": dump_config(self.config),
        }
        text = (
            calibration.read_text(encoding="utf-8") if calibration else builtin_calibration_text()
        )
        every = every or rec.every
        # the queue holds queue_s seconds of the sets the recorder is offered
        cams = self.config.cameras
        sets_per_s = max((c.fps for c in cams), default=30) / every
        # the clean depth is part of the output only when asked for (--truth; a replay of a
        # recording that holds it): the mock's frames always carry it, for the live error
        truth = self.config.mock.truth
        set_bytes = sum(
            c.width * c.height * (3 + 2 * truth + 2 * c.color.ir_rgb)
            + 3
            * c.color.rgb
            * (c.width * c.height if c.color.align else c.color.width * c.color.height)
            for c in cams
        )
        queue_sets = queue_length(rec.queue_s, sets_per_s, set_bytes, rec.queue_sets)
        return Recorder(
            folder, session, text, every=every, allow_partial=rec.allow_partial,
            queue_sets=queue_sets, min_free_gb=rec.min_free_gb, max_gb=max_gb or rec.max_gb,
            max_write_mb_s=rec.max_write_mb_s, codec=rec.codec, record_truth=truth,
        )  # fmt: skip

    # --- data path -------------------------------------------------------------------------

    def _enqueue(self, item: FrameSet | _Late) -> None:
        # called from reader threads: never block
        with self._wake:
            if self._queue.push(item):
                self._sets_dropped += 1
            self._wake.notify()

    def _on_frame(self, frame: Frame) -> None:
        # reader threads: all of it is short and never blocks
        problem = self._frame_problem(frame)
        if problem is not None:
            m = self._metrics[frame.camera]
            m.rejected += 1
            if m.rejected == 1 or m.rejected % 1000 == 0:
                log.error("%s: frame %d rejected (%d so far): %s", frame.camera, frame.frame_number, m.rejected, problem)  # fmt: skip
            return
        self.sync_monitor.observe(frame)
        self.assembler.push(frame)

    def _frame_problem(self, frame: Frame) -> str | None:
        """What is wrong with a frame's images for its camera (a source's bug or a damaged
        recording), or None: such a frame would break every consumer of the set."""
        cam = self._camera_configs.get(frame.camera)
        if cam is None:
            return f"from a camera the config does not name ({frame.camera!r})"
        want: tuple[int, ...] = (cam.height, cam.width)
        ir_shape = (*want, 3) if cam.color.ir_rgb else want
        images = [("depth", frame.depth, np.uint16, want), ("ir", frame.ir, np.uint8, ir_shape)]
        if frame.truth is not None:
            images.append(("truth", frame.truth, np.uint16, want))
        if frame.color is not None:
            if not cam.color.rgb:
                return "it carries a colour image, and the camera's colour is off"
            size = want if cam.color.align else (cam.color.height, cam.color.width)
            images.append(("color", frame.color.image, np.uint8, (*size, 3)))
        for name, img, dtype, shape in images:
            if not isinstance(img, np.ndarray) or img.dtype != dtype or img.shape != shape:
                got = f"{img.dtype} {img.shape}" if isinstance(img, np.ndarray) else type(img).__name__  # fmt: skip
                return f"{name} is {got}, the camera's mode is {np.dtype(dtype)} {shape}"
        return None

    def _check_sync(self) -> None:
        self._sync_report = self.sync_monitor.report()
        problems = {(p["camera"], p["kind"]): p["message"] for p in self._sync_report["problems"]}
        for key in sorted(problems.keys() - self._sync_problems):
            log.warning("sync: %s", problems[key])
        for camera, kind in sorted(self._sync_problems - problems.keys()):
            log.info("sync: %s is in step with the rig again (was %s)", camera, kind)
        self._sync_problems = set(problems)

    def _on_state(self, camera: str, state: CameraState, info: CameraInfo | None) -> None:
        if state == "streaming":
            self.sync_monitor.reset(camera)
        if self.publisher is not None and info is not None:
            self.publisher.publish_info(info, connected=state == "streaming")
        viewer = self.viewer  # read once: close() may clear it from another thread
        if viewer is not None and info is not None:
            viewer.submit_info(info.to_json(connected=state == "streaming"))
        if state == "finished" and all(r.state == "finished" for r in self.readers):
            log.info("every recording has played to its end; stopping")
            self._stop.set()

    def _dispatch(self) -> None:
        next_status = time.monotonic() + self.config.status_interval_s
        next_stats = time.monotonic() + self.config.stats_interval_s
        last_rate = time.monotonic()
        # systemd's watchdog is fed from here: a dispatcher that hangs stops feeding it
        watchdog_s = self.systemd.watchdog_s
        next_watchdog = time.monotonic()
        while True:
            with self._wake:
                if not self._queue:
                    if self._closing:
                        break
                    self._wake.wait(0.005)
                items = self._queue.drain()
            self.assembler.poll()
            for item in items:
                try:
                    self._publish(item)
                except Exception:  # one bad set must not stop the stream
                    log.exception("publishing failed")
            now = time.monotonic()
            if now - last_rate >= 1.0:
                self._update_rates(now - last_rate)
                last_rate = now
            if now >= next_status:
                next_status = now + self.config.status_interval_s
                self._check_sync()
                status = self.status()
                if self.publisher is not None:
                    self.publisher.publish_status(status)
                viewer = self.viewer
                if viewer is not None:
                    viewer.submit_stats(status)
            until = self._recording_until
            if until is not None and now >= until:
                self._recording_until = None
                # closing waits for the disk: never in the dispatcher
                threading.Thread(target=self._end_timed_recording, name="record-stop", daemon=True).start()  # fmt: skip
            if watchdog_s is not None and now >= next_watchdog:
                next_watchdog = now + watchdog_s / 3
                self.systemd.notify("WATCHDOG=1")
            if now >= next_stats:
                next_stats = now + self.config.stats_interval_s
                line = self.stats_line()
                log.info("%s", line)
                self.systemd.notify(f"STATUS={line}")

    def _publish(self, item: FrameSet | _Late) -> None:
        pub = self.publisher
        if pub is None:
            return
        if isinstance(item, _Late):
            frames, set_id, t_sync = [item.frame], item.set_id, item.t_sync_ns
        else:
            frames, set_id, t_sync = list(item.frames.values()), item.set_id, item.t_sync_ns
        for frame in frames:
            t_pub = pub.publish_frame(frame, set_id, t_sync)
            m = self._metrics[frame.camera]
            m.published += 1
            m.latency_ms.append((t_pub - frame.t_host_ns) / 1e6)
            if frame.color is not None:
                m.color_published += 1
                m.color_offset_ms.append(frame.color.offset_ns / 1e6)
            elif self._camera_configs[frame.camera].color.rgb:
                m.color_unpaired += 1
        if self.ros2 is not None:  # after the native topics: never delays them
            for frame in frames:
                self._to_ros2(self.ros2.publish_frame, frame, t_sync)
        if isinstance(item, FrameSet):
            pub.publish_frameset(item)
            self._sets_published += 1
            self._skew_ms.append(item.skew_ns / 1e6)
            # the recorder before the best-effort stages: its writer wakes first
            recorder = self.recorder  # read once: a remote stop may replace it
            if recorder is not None:
                recorder.submit(item)
            if self.denoise is not None:
                self.denoise.submit(item)
            viewer = self.viewer
            if viewer is not None:
                viewer.submit_set(item)  # after publishing: never delays the topics
                if self._worker_output is not None:
                    self._worker_ir.update((name, f.ir) for name, f in item.frames.items())

    def _publish_denoised(
        self, frame: Frame, depth: Any, set_id: int, t_sync_ns: int, t_ms: float
    ) -> None:
        pub, stage = self.publisher, self.denoise
        if pub is not None and stage is not None:
            pub.publish_denoised(frame, depth, set_id, t_sync_ns, stage.denoiser.model_id, t_ms)
        if self.ros2 is not None:
            self._to_ros2(self.ros2.publish_denoised, frame.camera, depth, t_sync_ns)
        viewer = self.viewer
        if viewer is not None:
            viewer.submit_denoised(frame, depth, set_id, t_sync_ns, t_ms)

    def _on_worker_denoised(self, sample: Any) -> None:
        """A denoised frame of the supervised worker (Zenoh's thread): to ROS 2 and the viewer,
        as the in-thread stage hands over its own (`_publish_denoised`). What does not decode
        is skipped and counted."""
        viewer, ros2 = self.viewer, self.ros2  # read once: close() may clear them meanwhile
        if viewer is None and ros2 is None:
            return
        key = str(sample.key_expr)
        try:
            if sample.attachment is None:
                raise WireFormatError("no attachment")
            meta = decode_attachment(sample.attachment.to_bytes())
            if meta["stream"] != "depth" or meta["stage"] != "denoised":
                raise WireFormatError(f"a {meta['stage']} {meta['stream']} image on a denoised depth key")  # fmt: skip
            camera = str(meta["camera"])
            if camera not in self._metrics:
                raise WireFormatError(f"camera {camera!r:.40} is not one of the rig's")
            depth = decode_image(sample.payload.to_bytes(), meta)
            set_id, t_sync_ns, scale = int(meta["set"]), int(meta["t_sync_ns"]), float(meta["depth_scale"])  # fmt: skip
            t_ms = meta.get("t_denoise_ms")
        except (WireFormatError, KeyError, TypeError, ValueError) as exc:
            self._worker_rejections.add(key, exc)
            return
        if ros2 is not None:
            self._to_ros2(ros2.publish_denoised, camera, depth, t_sync_ns)
        if viewer is None:
            return
        from capture_service.viewer.rerun_log import CameraFrame

        frame = CameraFrame(camera, None, scale, self._worker_ir.get(camera))
        viewer.submit_denoised(frame, depth, set_id, t_sync_ns, t_ms if isinstance(t_ms, (int, float)) else None)  # fmt: skip

    def _close_worker_output(self) -> None:
        if self._worker_output is not None:
            self._worker_output.undeclare()
            self._worker_output = None

    def _to_ros2(self, publish: Any, *args: Any) -> None:
        """A ROS 2 message that fails is counted and logged once; the native topics go on."""
        try:
            publish(*args)
        except Exception:
            self._ros2_errors += 1
            if self._ros2_errors == 1:
                log.exception("ros2: publishing failed (logged once; counted in the status)")

    def _update_rates(self, dt: float) -> None:
        for m in self._metrics.values():
            m.fps = (m.published - m.last_published) / dt
            m.last_published = m.published
        self._set_rate = (self._sets_published - self._sets_last) / dt
        self._sets_last = self._sets_published

    # --- health ----------------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        sync = self.assembler.stats
        cameras = {}
        for reader in self.readers:
            name = reader.source.name
            m = self._metrics[name]
            s = sync.cameras[name]
            cameras[name] = {
                "state": reader.state,
                "connected": reader.state == "streaming",
                "fps": round(m.fps, 2),
                "published": m.published,
                "dropped": s.dropped,
                "late": s.late,
                "missing_from_sets": s.missing,
                "restarts": s.restarts,
                "reconnects": reader.reconnects,
                "rejected": m.rejected,
                "latency_ms": {
                    "p50": percentile(m.latency_ms, 50),
                    "p99": percentile(m.latency_ms, 99),
                },
                "ir_format": "rgb8" if self._camera_configs[name].color.ir_rgb else "y8",
            }
            if self._camera_configs[name].color.rgb:
                cameras[name]["color"] = self._color_status(m)
        return {
            "v": 1,
            "rig": self.config.rig,
            "version": __version__,
            "t_ns": time.time_ns(),
            "uptime_s": round((time.monotonic_ns() - self._started_ns) / 1e9, 3),
            "cameras": cameras,
            "sets": {
                "rate": round(self._set_rate, 2),
                "published": self._sets_published,
                "complete": sync.complete,
                "partial": sync.partial,
                "dropped": self._sets_dropped,
                "skew_ms_p50": percentile(self._skew_ms, 50),
                "skew_ms_max": max(self._skew_ms) if self._skew_ms else None,
            },
            "sync": self._sync_report,
            "denoiser": self._denoiser_status(),
            "ros2": {"enabled": self.ros2 is not None, "errors": self._ros2_errors},
            "recorder": self._recorder_status(),
            "viewer": viewer.status() if (viewer := self.viewer) is not None else {"mode": "none"},
        }

    @staticmethod
    def _color_status(m: _CameraMetrics) -> dict[str, Any]:
        """The RGB camera's frames: how many, and how far from their depth frames in time
        (colour minus depth, over the last 300): it is not triggered by the rig's sync, so
        the offset is its own phase, drifting with its clock."""
        offsets = list(m.color_offset_ms)
        return {
            "published": m.color_published,
            "unpaired": m.color_unpaired,
            "genlocked": False,
            "offset_ms": {
                "p50": percentile(offsets, 50),
                "min": min(offsets) if offsets else None,
                "max": max(offsets) if offsets else None,
            },
        }

    def stats_line(self) -> str:
        cams = " | ".join(
            f"{r.source.name} {self._metrics[r.source.name].fps:4.1f} fps"
            + ("" if r.state == "streaming" else f" ({r.state})")
            for r in self.readers
        )
        lat = [v for m in self._metrics.values() for v in m.latency_ms]
        p50, p99 = percentile(lat, 50), percentile(lat, 99)
        sync = self.assembler.stats
        lat_txt = f"{p50:.1f}/{p99:.1f} ms" if p50 is not None and p99 is not None else "-"
        line = (
            f"{cams} | sets {self._set_rate:4.1f}/s partial {sync.partial} dropped {self._sets_dropped}"
            f" | publish latency p50/p99 {lat_txt}"
        )
        if self.viewer is not None:
            v = self.viewer.counters
            line += f" | viewer logged {v.logged} sets, dropped {v.dropped}"
        r = self.recorder
        if r is not None:
            line += f" | recorded {r.written} sets, dropped {r.dropped}"
            if r.state != "recording":
                line += f" ({r.state})"
        if self.denoise is not None:
            d = self.denoise.status()
            err = d["error_vs_truth"]
            assert isinstance(err, dict)
            raw, den = err["raw"]["mae_mm"], err["denoised"]["mae_mm"]
            line += f" | denoised {d['sets_done']} sets, skipped {d['skipped']}"
            if raw is not None:
                line += f", MAE vs truth raw {raw:.1f} mm -> denoised {den:.1f} mm"
        return line
