"""The daemon: wires sources, the sync assembler, the publishers and the stages; starts them
as one (a failed start undoes what it opened), runs the dispatch thread, shuts down.

What it counts and reports lives in `health.py`; recording control in
`recording/controller.py`."""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from capture_service import __version__
from capture_service.config import ServiceConfig, dump_config
from capture_service.denoise.factory import build_denoiser
from capture_service.denoise.stage import DenoiseStage
from capture_service.errors import ConfigError
from capture_service.frames import CameraInfo, Frame, FrameSet
from capture_service.health import RigHealth, Ros2Status, ServiceStatus
from capture_service.queues import DropOldest
from capture_service.recording.controller import RecordingController
from capture_service.sources import CameraReader, create_sources
from capture_service.sources.base import CameraSource, CameraState
from capture_service.sync import SyncAssembler, SyncMonitor
from capture_service.systemd import Notifier
from capture_service.transport.keys import Keys
from capture_service.transport.publisher import RigPublisher
from capture_service.transport.session import (
    build_config,
    check_listen_ports,
    endpoints,
    exposure_warnings,
    open_session,
    shm_pool_bytes,
)
from capture_service.transport.wire import (
    Rejections,
    WireFormatError,
    decode_attachment,
    decode_image,
)
from capture_service.viewer.sink import SinkSpec, spec_from_config
from capture_service.waiting import wait_handling_signals

__all__ = [
    "CaptureService",
]

if TYPE_CHECKING:  # imported where they are used: each only with its feature on
    import zenoh

    from capture_service.denoise.supervisor import WorkerSupervisor
    from capture_service.metrics import MetricsServer
    from capture_service.transport.ros2 import Ros2Publisher
    from capture_service.viewer.rerun_log import RigLogger

log = logging.getLogger(__name__)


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
        self.health = RigHealth(config.rig, config.cameras)
        self._camera_configs = {c.name: c for c in config.cameras}
        self._threads: list[threading.Thread] = []
        self.readers: list[CameraReader] = []
        self.session: zenoh.Session | None = None
        self.publisher: RigPublisher | None = None
        self.denoise: DenoiseStage | None = None
        self.recording = RecordingController(
            config, running=lambda: not self._stop.is_set() and self.publisher is not None
        )
        self.metrics: MetricsServer | None = None  # with metrics.port set
        # a denoise.supervisor.WorkerSupervisor with denoiser.isolation process
        self.denoise_supervisor: WorkerSupervisor | None = None
        # with the worker in a process: its denoised frames, subscribed to for the viewer
        self._worker_output: zenoh.Subscriber[None] | None = None
        # camera -> IR of the newest set (cloud colours)
        self._worker_ir: dict[str, npt.NDArray[np.uint8]] = {}
        self._worker_rejections = Rejections(log, "the viewer feed of the denoise worker")
        self.ros2: Ros2Publisher | None = None  # with ros2.enabled
        self._ros2_errors = 0
        self.systemd = Notifier()
        self.viewer: RigLogger | None = None  # while logging to Rerun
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
        """Open every part and start the threads; a part that fails closes those opened
        before it (in reverse order) and the error goes to the caller."""
        check_listen_ports(self._zenoh_conf)
        sources = create_sources(self.config, self._devices)
        cam = self.config.cameras[0]
        dcfg = self.config.denoiser
        isolated = dcfg.enabled and dcfg.isolation == "process"
        worker_endpoint = self._worker_endpoint() if isolated else None
        denoiser = None if isolated else build_denoiser(dcfg, (cam.height, cam.width))
        with contextlib.ExitStack() as undo:
            if self.rerun_spec.mode != "none":
                self._start_viewer(sources, denoised=denoiser is not None or isolated)
                undo.callback(self._close_viewer)
            for warning in exposure_warnings(self._zenoh_conf):
                log.warning("zenoh: %s", warning)
            self.session = session = open_session(self._zenoh_conf)
            undo.callback(session.close)
            infos = [self._initial_info(s) for s in sources]
            self.publisher = RigPublisher(
                session,
                self.keys,
                infos,
                congestion=self.config.zenoh.congestion_control,
                truth=self.config.mock.truth,
                denoised=denoiser is not None,
                status_provider=lambda: self.status().to_wire(),
                config_provider=lambda: dump_config(self.config),
                record_control=(self.recording.remote_start, self.recording.remote_stop),
                shm_pool_bytes=shm_pool_bytes(self._zenoh_conf, self.config.zenoh),
            )
            undo.callback(self._close_part, "publisher")
            if self.config.ros2.enabled:
                self._start_ros2(session, infos, denoised=denoiser is not None or isolated)
                undo.callback(self._close_part, "ros2")
            if worker_endpoint is not None:
                self._start_worker(session, worker_endpoint)
                undo.callback(self._close_part, "denoise_supervisor")
                undo.callback(self._close_worker_output)
            if denoiser is not None:
                self.denoise = DenoiseStage(denoiser, self._publish_denoised, workers=dcfg.workers)
                undo.callback(self._close_part, "denoise")
            self.recording.open(infos)
            undo.callback(self.recording.close)
            if (port := self.config.metrics.port) is not None:
                from capture_service.metrics import MetricsServer

                self.metrics = MetricsServer(self.status, port, self.config.metrics.bind)
                undo.callback(self._close_part, "metrics")
            undo.pop_all()  # every part is open: they stay so until close()
        self.health.start()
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

    def _close_part(self, attr: str) -> None:
        """Close the part held in `attr` and forget it, so that a second close skips it (the
        undo of a failed start, and close())."""
        part = getattr(self, attr)
        setattr(self, attr, None)
        if part is not None:
            part.close()

    def _start_ros2(self, session: zenoh.Session, infos: list[CameraInfo], denoised: bool) -> None:
        from capture_service.transport.ros2 import Ros2Publisher

        r = self.config.ros2
        assert self.publisher is not None
        try:
            self.ros2 = Ros2Publisher(
                session, self.config.rig, infos, domain_id=r.domain_id, denoised=denoised,
                topics=set(r.topics), shm=self.publisher.shm,
            )  # fmt: skip
        except ValueError as exc:  # camera names that collide as ROS names
            raise ConfigError(f"ros2: {exc}") from None

    def _start_worker(self, session: zenoh.Session, endpoint: str) -> None:
        """The denoise worker as a supervised child process that joins the service at
        `endpoint`; the viewer and ROS 2 get its frames over Zenoh."""
        from capture_service.denoise.supervisor import WorkerSupervisor, worker_command

        argv = worker_command(self.config.denoiser, endpoint, self.keys.prefix, self.keys.rig)
        self.denoise_supervisor = WorkerSupervisor(argv)
        if self.viewer is not None or self.ros2 is not None:
            self._worker_output = session.declare_subscriber(
                self.keys.depth("*", "denoised"), self._on_worker_denoised
            )

    def _start_viewer(self, sources: list[CameraSource], denoised: bool) -> None:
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
    def _initial_info(source: CameraSource) -> CameraInfo:
        info = getattr(source, "info", None)
        if not isinstance(info, CameraInfo):
            raise TypeError(f"source {source.name} has no CameraInfo before connecting")
        return info

    def wait(self, duration_s: float | None = None) -> None:
        """Block until `stop()` (or a signal) or until `duration_s` has passed; signal
        handlers run meanwhile (see waiting.py)."""
        wait_handling_signals(self._stop, duration_s)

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
        self.recording.close()
        viewer = self.viewer
        self._close_viewer()
        # the logger's final counters (after its queue was drained), for callers and benchmarks
        self.viewer_status = viewer.status() if viewer is not None else None
        for part in ("metrics", "ros2", "publisher"):
            self._close_part(part)
        if self.session is not None and not self.session.is_closed():
            self.session.close()
        self.systemd.close()
        if not self.health.started_ns:
            return  # start() failed before anything ran: nothing to report
        log.info(
            "stopped: %d sets published (%d complete, %d partial), %d dropped; frames %s",
            self.health.sets_published,
            self.assembler.stats.complete,
            self.assembler.stats.partial,
            self.health.sets_dropped,
            " ".join(f"{name}={m.published}" for name, m in self.health.cameras.items()),
        )

    def __enter__(self) -> CaptureService:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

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

    # --- data path -------------------------------------------------------------------------

    def _enqueue(self, item: FrameSet | _Late) -> None:
        # called from reader threads: never block
        with self._wake:
            if self._queue.push(item):
                self.health.sets_dropped += 1
            self._wake.notify()

    def _on_frame(self, frame: Frame) -> None:
        # reader threads: all of it is short and never blocks
        problem = self._frame_problem(frame)
        if problem is not None:
            rejected = self.health.frame_rejected(frame.camera)
            if rejected == 1 or rejected % 1000 == 0:
                log.error("%s: frame %d rejected (%d so far): %s", frame.camera, frame.frame_number, rejected, problem)  # fmt: skip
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
                self.health.update_rates(now - last_rate)
                last_rate = now
            if now >= next_status:
                next_status = now + self.config.status_interval_s
                self._check_sync()
                status = self.status()
                if self.publisher is not None:
                    self.publisher.publish_status(status.to_wire())
                viewer = self.viewer
                if viewer is not None:
                    viewer.submit_stats(status)
            self.recording.poll(now)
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
            self.health.frame_published(frame, pub.publish_frame(frame, set_id, t_sync))
        if self.ros2 is not None:  # after the native topics: never delays them
            for frame in frames:
                self._to_ros2(self.ros2.publish_frame, frame, t_sync)
        if isinstance(item, FrameSet):
            pub.publish_frameset(item)
            self.health.set_published(item)
            # the recorder before the best-effort stages: its writer wakes first
            self.recording.submit(item)
            if self.denoise is not None:
                self.denoise.submit(item)
            viewer = self.viewer
            if viewer is not None:
                viewer.submit_set(item)  # after publishing: never delays the topics
                if self._worker_output is not None:
                    self._worker_ir.update((name, f.ir) for name, f in item.frames.items())

    def _publish_denoised(
        self, frame: Frame, depth: npt.NDArray[np.uint16], set_id: int, t_sync_ns: int, t_ms: float
    ) -> None:
        pub, stage = self.publisher, self.denoise
        if pub is not None and stage is not None:
            pub.publish_denoised(frame, depth, set_id, t_sync_ns, stage.denoiser.model_id, t_ms)
        if self.ros2 is not None:
            self._to_ros2(self.ros2.publish_denoised, frame.camera, depth, t_sync_ns)
        viewer = self.viewer
        if viewer is not None:
            viewer.submit_denoised(frame, depth, set_id, t_sync_ns, t_ms)

    def _on_worker_denoised(self, sample: zenoh.Sample) -> None:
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
            if camera not in self._camera_configs:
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

    def _to_ros2(self, publish: Callable[..., object], *args: Any) -> None:
        """A ROS 2 message that fails is counted and logged once; the native topics go on."""
        try:
            publish(*args)
        except Exception:
            self._ros2_errors += 1
            if self._ros2_errors == 1:
                log.exception("ros2: publishing failed (logged once; counted in the status)")

    # --- health ----------------------------------------------------------------------------

    def status(self) -> ServiceStatus:
        """The rig's health now (the status topic's JSON is its `to_wire()`)."""
        sync = self.assembler.stats
        cameras = {
            r.source.name: self.health.camera_status(r.source.name, r.state, r.reconnects, sync)
            for r in self.readers
        }
        viewer = self.viewer  # read once: close() may clear it from another thread
        return self.health.status(
            cameras,
            sync,
            self._sync_report,
            denoiser=self._denoiser_status(),
            ros2=Ros2Status(enabled=self.ros2 is not None, errors=self._ros2_errors),
            recorder=self.recording.status(),
            viewer=viewer.status() if viewer is not None else {"mode": "none"},
        )

    def stats_line(self) -> str:
        return self.health.stats_line(self.status())
