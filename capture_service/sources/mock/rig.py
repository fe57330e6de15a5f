"""The mock rig: simulated D415 cameras watching the synthetic scene, with realistic timing.

Each camera has its own clock (offset, drift, jitter) and a USB link with latency. A hardware-
synchronised rig (one `master`, the others `slave`) triggers every camera from the master's frame
clock, so frame boundaries agree within tens of microseconds even though the cameras' timestamps
drift apart; free-running cameras (`none`) run at their own slightly different rates.

Every random choice of frame j of camera i comes from a generator seeded by (seed, i, j), so a
frame's pixels, timing jitter and faults are reproducible from the seed alone.

With colour on (`cameras[].color`), each camera also has its RGB camera: its own lens and pose
from the calibration, rolling shutter, and a free-running frame clock of the camera's own rate
and a phase of its own, so it is not in step with the sync pulse; each depth frame is paired
with the RGB frame that started nearest to it (each RGB frame once at most). The left imager's
colour mode renders the depth camera's own view in colour, in step with depth.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from capture_service.calibration import CameraCalibration, load_rig_calibration
from capture_service.calibration.board import BoardSpec
from capture_service.color import DepthToColor
from capture_service.config import MockCameraConfig, ServiceConfig
from capture_service.frames import CameraInfo, ColorFrame, ColorInfo, Frame
from capture_service.sources.base import CameraSource, DeviceLost, DeviceUnavailable, GlobalClock
from capture_service.sources.mock.board import MockBoard
from capture_service.sources.mock.d415 import D415DepthModel
from capture_service.sources.mock.render import (
    RGB_READOUT_S,
    CameraRenderer,
    ColorRenderer,
    add_read_noise,
)
from capture_service.sources.mock.scene import Scene

__all__ = [
    "DEPTH_SCALE",
    "HOST_BACKLOG_NS",
    "READOUT_NS",
    "RENDER_BATCH",
    "RENDER_WORKERS",
    "START_LEAD_NS",
    "TRIGGER_JITTER_NS",
    "USB_BASE_NS",
    "USB_JITTER_NS",
    "MockCamera",
    "MockColor",
    "MockFrame",
    "MockRig",
    "create_mock_sources",
]

log = logging.getLogger(__name__)

START_LEAD_NS = 200_000_000  # from the first camera connecting to the first trigger
READOUT_NS = 8_000_000  # from the start of exposure until the frame leaves the camera
USB_BASE_NS = 900_000  # fastest USB transfer + driver hand-over
USB_JITTER_NS = 400_000  # mean of the exponential extra delay
TRIGGER_JITTER_NS = 15_000  # a slave's response to the sync pulse (one sigma)
DEPTH_SCALE = 0.001
RENDER_WORKERS = 2
RENDER_BATCH = 6  # frames rendered ahead per camera, in one go
# A real camera captures on its own clock whether or not the host keeps up, and frames the host
# has not taken in time are lost. The simulator does the same when it renders behind real time
# (a machine overloaded for good, or a host that stops reading): it skips the triggers older
# than this, so the service sees lost frames (frame numbers jump) and a bounded latency, not a
# backlog that grows for as long as the overload lasts. The bound is longer than a real
# camera's queue because the simulator's rendering takes the host's own cores, which a real
# camera's would not: a stall of a second or so is absorbed, as the camera would have.
HOST_BACKLOG_NS = 2_000_000_000


@dataclass(frozen=True)
class MockColor:
    """The RGB camera's frame k paired with a depth frame."""

    image: npt.NDArray[np.uint8]  # (H, W, 3), the depth's size when aligned
    k: int  # the RGB camera's frame number
    t_capture_ns: int  # start of its exposure (first row), host monotonic clock


@dataclass(frozen=True)
class MockFrame:
    """What a mock camera captures for trigger j, before delivery."""

    depth: npt.NDArray[np.uint16]  # (H, W) z16 millimetres
    ir: npt.NDArray[np.uint8]  # (H, W), or (H, W, 3) in the left imager's colour mode
    truth: npt.NDArray[np.uint16]  # (H, W) clean depth, millimetres
    t_capture_ns: int  # true trigger time, host monotonic clock
    dropped: bool  # lost on the link
    late_ns: int  # extra delivery delay
    color: MockColor | None = None  # the RGB camera's frame nearest in time, if any


class MockRig:
    """Shared world, clock and calibration of all mock cameras of one service config."""

    def __init__(self, config: ServiceConfig) -> None:
        self.config = config
        self.seed = config.mock.seed
        self.calibration = load_rig_calibration(config.calibration)
        self.scene = Scene(self.seed)
        # a calibration board in front of the scene (mock.board); the emitters are off then
        self.board = (
            MockBoard(BoardSpec.parse(config.mock.board), self.seed)
            if config.mock.board is not None
            else None
        )
        self.period_ns = 1e9 / config.fps
        self._render_cond = threading.Condition()
        self._render_threads: list[threading.Thread] = []
        self._render_stop = False
        self._users = 0
        self.skip_floor = 0  # no camera renders a trigger before this one (see HOST_BACKLOG_NS)
        self.start_ns = time.monotonic_ns() + START_LEAD_NS  # trigger 0 (reset once prepared)
        cams = config.cameras
        self.synchronised = any(c.sync_role == "master" for c in cams)
        self.cameras = [
            MockCamera(self, cam, index, self.calibration.camera(cam.name))
            for index, cam in enumerate(cams)
            if isinstance(cam, MockCameraConfig)
        ]
        master = next((c for c in self.cameras if c.config.sync_role == "master"), None)
        self.master_drift = master.drift if master is not None else 0.0
        for cam in self.cameras:  # the slow part (casting the static room) before the clock starts
            cam.prepare()
        self._clock_lock = threading.Lock()
        self._clock_started = False
        self.start_ns = time.monotonic_ns() + START_LEAD_NS  # trigger 0, moved by start_clock()
        self.wall_minus_mono_ns = time.time_ns() - time.monotonic_ns()

    def start_clock(self) -> None:
        """Power the rig on: trigger 0 comes START_LEAD_NS after the first camera connects, so
        every camera of a rig opened together sees it, however long the service took to start."""
        with self._clock_lock:
            if not self._clock_started:
                self._clock_started = True
                self.start_ns = time.monotonic_ns() + START_LEAD_NS

    # --- rendering --------------------------------------------------------------------------
    # Render workers (one per core, at most two) produce the cameras' frames ahead of their
    # triggers, each for a fixed share of the cameras, back to back. On a small machine this
    # costs far less CPU than one thread per camera waking to render: a core that wakes from
    # idle runs its first milliseconds of work at a fraction of its speed.

    def acquire(self) -> None:
        with self._render_cond:
            self._users += 1
            if not self._render_threads:
                self._render_stop = False
                workers = max(1, min(RENDER_WORKERS, os.cpu_count() or 1, len(self.cameras)))
                self._render_threads = [
                    threading.Thread(
                        target=self._render_loop,
                        args=(self.cameras[i::workers],),
                        name=f"mock-render-{i}",
                        daemon=True,
                    )
                    for i in range(workers)
                ]
                for thread in self._render_threads:
                    thread.start()

    def release(self) -> None:
        with self._render_cond:
            self._users -= 1
            if self._users > 0 or not self._render_threads:
                return
            threads, self._render_threads = self._render_threads, []
            self._render_stop = True
            self._render_cond.notify_all()
        for thread in threads:
            thread.join(5.0)

    def wake_renderer(self) -> None:
        with self._render_cond:
            self._render_cond.notify_all()

    def _render_loop(self, cameras: list[MockCamera]) -> None:
        # Sleep until some camera is down to its last rendered frame, then fill every camera's
        # buffer, earliest trigger first: fewer, longer bursts of work, and no camera waits for
        # another's batch.
        lookahead = int(self.period_ns)
        while True:
            with self._render_cond:
                if self._render_stop:
                    return
                todo = [c for c in cameras if c.wants_render()]
                due = min((c.next_render_time_ns() for c in todo), default=None)
                now = time.monotonic_ns()
                if due is None or due - now > lookahead:
                    wait = 0.05 if due is None else (due - now - lookahead) / 1e9
                    self._render_cond.wait(wait)
                    continue
                # every camera's buffer is filled up to the same trigger, fixed when the batch
                # opens: a camera read while the batch runs does not get one frame more than
                # the others, so a host that stops reading finds the same frames buffered in
                # every camera and, after them, loses the same triggers
                end = max(c.next_trigger() for c in todo) + RENDER_BATCH
                for c in self.cameras:
                    c.extend_batch(end)
            while not self._render_stop:
                open_ = [c for c in cameras if c.batch_open()]
                if not open_:
                    break
                cam = min(open_, key=lambda c: c.next_render_time_ns())
                # Keep pace with the other workers' cameras: a trigger is rendered only once
                # every camera still rendering has reached it. On a host too slow to render
                # ahead of real time the cameras then fall behind together, as the frames of
                # hardware-synchronised cameras arrive together, instead of one worker's
                # cameras lagging the other's beyond the sync deadline (every set partial).
                lagging = min(c.next_render_time_ns() for c in self.cameras if c.batch_open())
                if cam.next_render_time_ns() > lagging + self.period_ns / 2:
                    with self._render_cond:
                        self._render_cond.wait(0.002)
                    continue
                cam.render_next()
                with self._render_cond:
                    self._render_cond.notify_all()

    def wall_ns(self, mono_ns: int) -> int:
        return mono_ns + self.wall_minus_mono_ns

    def scene_time_s(self, t_capture_ns: int) -> float:
        return (t_capture_ns - self.start_ns) / 1e9

    def board_pose(self, t_capture_ns: int) -> npt.NDArray[np.float64] | None:
        """T_rig_board `(4, 4)` of the calibration board at a capture time (host monotonic
        ns, as in `MockFrame.t_capture_ns`); None without a board. The board frame is OpenCV's
        ChArUco frame (origin at the pattern's top-left corner, x right, y down, z into it)."""
        if self.board is None:
            return None
        return self.board.pose(self.scene_time_s(t_capture_ns))


class MockCamera(CameraSource):
    """One simulated D415."""

    def __init__(
        self, rig: MockRig, config: MockCameraConfig, index: int, calib: CameraCalibration
    ) -> None:
        super().__init__(config.name)
        self.rig = rig
        self.config = config
        self.index = index
        clock_rng = np.random.default_rng([rig.seed, index, 0xC10C])
        self.drift = (
            config.mock.clock_drift_ppm
            if config.mock.clock_drift_ppm is not None
            else clock_rng.uniform(-40, 40)
        ) * 1e-6
        self.clock_offset_ns = int(
            (
                config.mock.clock_offset_ms
                if config.mock.clock_offset_ms is not None
                else clock_rng.uniform(500, 5000)
            )
            * 1e6
        )
        self.phase_ns = float(clock_rng.uniform(0, rig.period_ns))  # free-running start offset
        intr = calib.intrinsics.scaled(config.width, config.height)
        color = config.color
        color_info = None
        if color.rgb:
            # the RGB camera's frame clock: the camera's own rate, a phase of its own
            color_rng = np.random.default_rng([rig.seed, index, 0xC0102])
            self.color_phase_ns = float(color_rng.uniform(0, rig.period_ns))
            color_info = ColorInfo(
                width=color.width,
                height=color.height,
                fps=config.fps,
                intrinsics=calib.color.intrinsics.scaled(color.width, color.height),
                T_color_depth=calib.color.T_color_depth,
                aligned=color.align,
                genlocked=False,
                readout_ms=RGB_READOUT_S * 1e3,
            )
        max_offset_ms = color.max_offset_ms
        self.color_max_offset_ns = (
            int(max_offset_ms * 1e6) if max_offset_ms is not None else int(rig.period_ns / 2)
        )
        self.info = CameraInfo(
            name=config.name,
            serial=config.serial,
            width=config.width,
            height=config.height,
            fps=config.fps,
            depth_scale=DEPTH_SCALE,
            intrinsics=intr,
            T_rig_camera=calib.T_rig_camera,
            sync_role=config.sync_role,
            firmware=calib.firmware,
            backend="mock",
            calibration=rig.calibration.source,
            color=color_info,
            ir_format="rgb8" if color.ir_rgb else "y8",
        )
        self._renderer: CameraRenderer | None = None
        self._color_renderer: ColorRenderer | None = None  # the RGB camera
        self._ir_color_renderer: ColorRenderer | None = None  # the left imager in colour
        self._align: DepthToColor | None = None
        self._model: D415DepthModel | None = None
        self._interrupt = threading.Event()
        self._rendered: dict[int, MockFrame] = {}  # by trigger index, filled by the rig's renderer
        self._render_j = 0
        self._batch_end = 0  # the running batch renders triggers before this one
        self._frame_ready = threading.Condition()
        self._acquired = False
        self._connected = False
        self._epoch = 0
        self._next_j = 0
        self._first_j = 0
        self._connect_ns = 0
        self._clock = GlobalClock()

    # --- the simulated hardware ---------------------------------------------------------------

    @property
    def triggered(self) -> bool:
        """Whether the master's sync pulse drives this camera's frame timing."""
        return (
            self.rig.synchronised
            and self.config.sync_role in ("master", "slave")
            and self.config.mock.sync_cable
        )

    def trigger_time_ns(self, j: int) -> int:
        """Nominal start of exposure of frame j (host monotonic clock), without jitter."""
        if self.triggered:
            return self.rig.start_ns + round(j * self.rig.period_ns * (1 + self.rig.master_drift))
        return self.rig.start_ns + round(self.phase_ns + j * self.rig.period_ns * (1 + self.drift))

    def unplugged(self, mono_ns: int) -> bool:
        """Whether the fault config has this camera unplugged at host monotonic time `mono_ns`."""
        faults = self.config.mock
        if faults.disconnect_at_s is None:
            return False
        t = (mono_ns - self.rig.start_ns) / 1e9
        return faults.disconnect_at_s <= t < faults.disconnect_at_s + faults.disconnect_for_s

    def prepare(self) -> None:
        """Cast the static scene and set up the sensor model (a few hundred ms per camera)."""
        intr = self.info.intrinsics
        board = self.rig.board
        self._renderer = CameraRenderer(
            self.rig.scene, intr, self.info.T_rig_camera, board=board, emitter=board is None
        )
        self._model = D415DepthModel(intr.fx, intr.width, intr.height, self.config.preset)
        color = self.info.color
        if color is not None:
            # the RGB camera's pose in the rig: T_rig_color = T_rig_depth @ T_depth_color
            T_rig_color = self.info.T_rig_camera @ np.linalg.inv(color.T_color_depth)
            self._color_renderer = ColorRenderer(
                self.rig.scene, color.intrinsics, T_rig_color, board=board,
                emitter=False, readout_s=color.readout_ms / 1e3,
            )  # fmt: skip
            if color.aligned:
                self._align = DepthToColor(intr, color.intrinsics, color.T_color_depth)
        if self.info.ir_format == "rgb8":
            # the left imager itself: the depth's lens and pose, its IR exposure, the dots
            self._ir_color_renderer = ColorRenderer(
                self.rig.scene, intr, self.info.T_rig_camera, board=board,
                emitter=board is None, gain=1.0, gamma=1.0,
            )  # fmt: skip
        self.capture(0)  # compiles the kernels on first use

    def board_pose(self, j: int) -> npt.NDArray[np.float64] | None:
        """T_rig_board `(4, 4)` as frame j shows it (the board is drawn at the nominal trigger
        time, like the rest of the scene); None without a board."""
        if self.rig.board is None:
            return None
        return self.rig.board.pose(self.rig.scene_time_s(self.trigger_time_ns(j)))

    def capture(self, j: int) -> MockFrame:
        """Simulate trigger j: the frame's pixels, its exact capture time and its faults."""
        renderer, model = self._renderer, self._model
        if renderer is None or model is None:
            raise RuntimeError("MockCamera.prepare() has not run")
        rng = np.random.default_rng([self.rig.seed, self.index, j])
        jitter = rng.normal(0, TRIGGER_JITTER_NS) if self.config.sync_role == "slave" else 0.0
        t_capture = self.trigger_time_ns(j) + int(jitter)
        scene_t = self.rig.scene_time_s(self.trigger_time_ns(j))
        clean, ir = renderer.render(scene_t)
        depth, truth = model.apply(clean, ir, rng)
        faults = self.config.mock
        dropped = bool(rng.random() < faults.drop_probability)
        late = int(faults.late_ms * 1e6) if rng.random() < faults.late_probability else 0
        # colour after every draw the depth makes: turning colour on changes no depth pixel
        if self._ir_color_renderer is not None:
            ir = self._ir_color_renderer.render(scene_t)
            add_read_noise(ir, np.random.default_rng([self.rig.seed, self.index, j, 0x1C0]))
        color = self._capture_color(j, depth)
        return MockFrame(depth, ir, truth, t_capture, dropped, late, color)

    def color_time_ns(self, k: int) -> int:
        """Start of exposure (first row) of the RGB camera's frame k, host monotonic clock:
        it free-runs at the camera's own clock rate, from a phase of its own."""
        return self.rig.start_ns + round(self.color_phase_ns + k * self.rig.period_ns * (1 + self.drift))  # fmt: skip

    def _nearest_color(self, j: int) -> int:
        """The RGB frame that started nearest to depth trigger j."""
        t = self.trigger_time_ns(j) - self.rig.start_ns - self.color_phase_ns
        return round(t / (self.rig.period_ns * (1 + self.drift)))

    def _capture_color(self, j: int, depth: npt.NDArray[np.uint16]) -> MockColor | None:
        """The RGB frame paired with depth frame j: the nearest in time, unless the previous
        depth frame took it already (their clocks slide apart) or it is further than
        color.max_offset_ms (then frame j goes without colour)."""
        renderer = self._color_renderer
        if renderer is None:
            return None
        k = self._nearest_color(j)
        t_color = self.color_time_ns(k)
        if k < 0 or (j > 0 and self._nearest_color(j - 1) == k):
            return None
        if abs(t_color - self.trigger_time_ns(j)) > self.color_max_offset_ns:
            return None
        rng = np.random.default_rng([self.rig.seed, self.index, k, 0xC0105])
        image = renderer.render(self.rig.scene_time_s(t_color), rng)
        if self._align is not None:
            image = self._align.align(depth, DEPTH_SCALE, image)
        return MockColor(image, k, t_color)

    def next_trigger(self) -> int:
        """The trigger the host takes next."""
        return self._next_j

    def wants_render(self) -> bool:
        """Whether the renderer should start a batch: at most one rendered frame is left."""
        return self._connected and self._render_j <= self._next_j + 1

    def batch_open(self) -> bool:
        """Whether the running batch may render one more frame: up to the trigger the batch
        was opened for, and never more than `RENDER_BATCH` ahead of what the host took."""
        return (
            self._connected
            and self._render_j < self._batch_end
            and self._render_j < self._next_j + RENDER_BATCH
        )

    def extend_batch(self, end: int) -> None:
        self._batch_end = max(self._batch_end, end)

    def next_render_time_ns(self) -> int:
        return self.trigger_time_ns(self._render_j)

    def render_next(self) -> None:
        first = self._render_j
        j = self._deliverable_from(first)
        shot = self.capture(j)
        with self._frame_ready:
            if first == self._render_j:  # unless a reconnect moved on meanwhile
                self._rendered[j] = shot
                self._render_j = j + 1
                self._frame_ready.notify_all()

    def _deliverable_from(self, j: int) -> int:
        """The first trigger from j on that is still within the host's backlog. The triggers
        one camera skips, every camera skips (the rig's skip floor): on a rig that falls
        behind as a whole, sets lose whole members rather than all becoming partial."""
        j = max(j, self.rig.skip_floor)
        now = time.monotonic_ns()
        if self.trigger_time_ns(j) >= now - HOST_BACKLOG_NS:
            return j
        # land half a backlog behind: the other cameras, a moment later, take the same trigger
        target = now - HOST_BACKLOG_NS // 2
        while self.trigger_time_ns(j) < target:
            j += max(1, int((target - self.trigger_time_ns(j)) / self.rig.period_ns))
        self.rig.skip_floor = max(self.rig.skip_floor, j)
        return j

    def _take(self, j: int, deadline_ns: int) -> tuple[int, MockFrame] | None:
        """The first rendered frame from trigger j on (later ones where the renderer had to
        skip), with its trigger."""
        with self._frame_ready:
            while not (ready := [k for k in self._rendered if k >= j]):
                left = (deadline_ns - time.monotonic_ns()) / 1e9
                if left <= 0 or self._interrupt.is_set():
                    return None
                self._frame_ready.wait(min(left, 0.05))
            first = min(ready)
            for old in [k for k in self._rendered if k < first]:
                del self._rendered[old]
            return first, self._rendered.pop(first)

    # --- CameraSource ------------------------------------------------------------------------

    def connect(self) -> CameraInfo:
        self.rig.start_clock()
        now = time.monotonic_ns()
        if self.unplugged(now):
            raise DeviceUnavailable(f"mock camera {self.name} ({self.config.serial}) is unplugged")
        self._interrupt.clear()
        self._epoch += 1
        self._connect_ns = now
        self._clock.reset()
        # the first trigger this connection sees; before the rig starts, that is trigger 0
        j = 0
        while self.trigger_time_ns(j) < now:
            j += max(1, int((now - self.trigger_time_ns(j)) / self.rig.period_ns))
        with self._frame_ready:
            self._next_j = self._first_j = self._render_j = j
            self._rendered.clear()
        self._connected = True
        if not self._acquired:
            self._acquired = True
            self.rig.acquire()
        self.rig.wake_renderer()
        return self.info

    def _device_time_ns(self, t_capture_ns: int) -> int:
        """The camera's own timestamp: its clock starts at power-on and runs at its own rate."""
        offset = (
            self.clock_offset_ns if self._epoch == 1 else self.clock_offset_ns // 7 * self._epoch
        )
        return offset + round((t_capture_ns - self._connect_ns) * (1 + self.drift))

    def read(self, timeout_s: float) -> Frame:
        if not self._connected:
            raise DeviceLost("not connected")
        deadline = time.monotonic_ns() + int(timeout_s * 1e9)
        while True:
            j = self._next_j
            t_nominal = self.trigger_time_ns(j)
            if self.unplugged(t_nominal):
                # the camera is gone: nothing arrives until the read times out
                self._sleep_until(deadline)
                self._connected = False
                raise DeviceLost(f"no frame for {timeout_s:.1f} s")
            if t_nominal + READOUT_NS > deadline:
                self._sleep_until(deadline)
                raise DeviceLost(f"no frame for {timeout_s:.1f} s")
            taken = self._take(j, deadline)
            if taken is None:
                raise DeviceLost("interrupted" if self._interrupt.is_set() else "renderer stalled")
            j, shot = taken
            self._next_j = j + 1
            self.rig.wake_renderer()
            if shot.dropped:
                continue
            rng = np.random.default_rng([self.rig.seed, self.index, j, 0x05B])
            latency = USB_BASE_NS + int(rng.exponential(USB_JITTER_NS)) + shot.late_ns
            arrival = shot.t_capture_ns + READOUT_NS + latency
            if not self._sleep_until(arrival):
                raise DeviceLost("interrupted")
            # the simulated USB arrival time: when the simulator itself runs late (a busy host),
            # that lag shows in the service's latency figures but does not disturb the device's
            # clock mapping, just as it would not on real hardware
            t_host = self.rig.wall_ns(arrival)
            t_device = self._device_time_ns(shot.t_capture_ns)
            t_global = self._clock.to_host(t_device, t_host)
            color = None
            if shot.color is not None:
                # the same device clock stamps both sensors' frames
                t_color = self._device_time_ns(shot.color.t_capture_ns)
                color = ColorFrame(
                    image=shot.color.image,
                    frame_number=shot.color.k,
                    t_device_ns=t_color,
                    t_global_ns=t_global + t_color - t_device,
                    offset_ns=t_color - t_device,
                    aligned=self._align is not None,
                )
            return Frame(
                camera=self.name,
                serial=self.config.serial,
                depth=shot.depth,
                ir=shot.ir,
                depth_scale=DEPTH_SCALE,
                frame_number=j - self._first_j if self._epoch > 1 else j,
                t_device_ns=t_device,
                t_global_ns=t_global,
                t_host_ns=t_host,
                intrinsics=self.info.intrinsics,
                truth=shot.truth,  # always: the live denoising error is measured against it
                color=color,
            )

    def disconnect(self) -> None:
        self._connected = False

    def interrupt(self) -> None:
        self._interrupt.set()
        with self._frame_ready:
            self._frame_ready.notify_all()

    def close(self) -> None:
        self._connected = False
        if self._acquired:
            self._acquired = False
            self.rig.release()

    def _sleep_until(self, mono_ns: int) -> bool:
        """Sleep until the host monotonic time `mono_ns`; False if interrupted."""
        delay = (mono_ns - time.monotonic_ns()) / 1e9
        if delay > 0:
            return not self._interrupt.wait(delay)
        return not self._interrupt.is_set()


def create_mock_sources(config: ServiceConfig) -> list[CameraSource]:
    return list(MockRig(config).cameras)
