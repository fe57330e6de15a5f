"""Typed service configuration, loaded from YAML.

Every model forbids unknown keys and describes its fields. Validation errors name the file, the
line and the key, so an operator can fix a config without reading code.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationError,
    model_validator,
)

from capture_service.denoise import DEFAULT_ENGINE, GPU_PROVIDERS
from capture_service.errors import ConfigError
from capture_service.frames import Backend, SyncRole
from capture_service.yaml_lines import load_with_lines, where

__all__ = [
    "BACKENDS",
    "CAMERA_CLASSES",
    "COLOR_MODES",
    "KEY_CHUNK",
    "REALSENSE_MODES",
    "CameraConfig",
    "ColorConfig",
    "DenoiserConfig",
    "MetricsConfig",
    "MockCameraConfig",
    "MockFaults",
    "MockRigConfig",
    "RealSenseCameraConfig",
    "RealSenseDeviceConfig",
    "RealSenseOptions",
    "RealSensePlaybackCameraConfig",
    "RecorderConfig",
    "ReplayCameraConfig",
    "ReplayConfig",
    "Ros2Config",
    "Ros2Topic",
    "ServiceConfig",
    "SyncConfig",
    "ViewerConfig",
    "ZenohConfig",
    "default_mock_config",
    "dump_config",
    "enable_color",
    "load_config",
    "parse_config",
]

# A Zenoh key chunk: rig and camera names become parts of key expressions.
KEY_CHUNK = r"^[A-Za-z0-9_\-]+$"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_default=True)


class ZenohConfig(_Model):
    mode: Literal["peer", "client", "router"] = Field("peer", description="Zenoh session mode.")
    listen: list[str] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:7447"],
        description="Endpoints to listen on. Loopback only by default.",
    )
    connect: list[str] = Field(default_factory=list, description="Endpoints to connect to.")
    multicast_scouting: bool = Field(False, description="Discover peers by UDP multicast.")
    shared_memory: bool = Field(True, description="Zero-copy transport between local sessions.")
    shm_pool_mb: int = Field(
        64,
        ge=4,
        le=4096,
        description="Shared-memory pool for frames to local subscribers; when readers hold "
        "it all, frames go as copies (never waiting).",
    )
    config_file: Path | None = Field(
        None, description="A Zenoh JSON5 config used as is instead of the settings above."
    )
    prefix: str = Field("capture", pattern=KEY_CHUNK, description="First chunk of every key.")
    congestion_control: Literal["drop", "block"] = Field(
        "drop",
        description="What image publishers do when a link is congested: drop the message "
        "(live view stays live) or block the publishing thread (nothing lost on the wire).",
    )


class SyncConfig(_Model):
    tolerance_ms: float | None = Field(
        None,
        gt=0,
        description="Max distance of a frame from its set's time. Default: half a period.",
    )
    deadline_ms: float | None = Field(
        None, gt=0, description="How long a set waits for late cameras. Default: 1.5 periods."
    )
    queue_sets: int = Field(
        4, ge=1, description="Sets buffered for the publisher; the oldest is dropped beyond this."
    )


class MockFaults(_Model):
    """Simulation knobs of one mock camera: faults to exercise the pipeline."""

    drop_probability: float = Field(0.0, ge=0, le=1, description="Chance a frame is lost on USB.")
    late_probability: float = Field(0.0, ge=0, le=1, description="Chance a frame arrives late.")
    late_ms: float = Field(80.0, ge=0, description="Extra delivery delay of a late frame.")
    disconnect_at_s: float | None = Field(
        None, ge=0, description="Seconds after start at which the camera is unplugged."
    )
    disconnect_for_s: float = Field(3.0, gt=0, description="How long it stays unplugged.")
    clock_offset_ms: float | None = Field(
        None, description="Device clock offset; random (seeded) when unset."
    )
    clock_drift_ppm: float | None = Field(
        None, description="Device clock rate error; random (seeded) within ±40 ppm when unset."
    )
    sync_cable: bool = Field(
        True, description="False: the sync cable is loose, so a slave free-runs untriggered."
    )


# (width, height, fps) of the D415's depth + infrared modes this service supports
REALSENSE_MODES: tuple[tuple[int, int, int], ...] = (
    (640, 360, 30),
    (1280, 720, 30),
    (848, 480, 30),
    (848, 480, 60),
    (848, 480, 90),
)


# (width, height, fps) of the D415 RGB camera's RGB8 modes this service supports (its sets
# pair one colour image with each depth frame, so the colour runs at the depth's rate)
COLOR_MODES: tuple[tuple[int, int, int], ...] = (
    (1920, 1080, 30),
    (1280, 720, 30),
    (960, 540, 30),
    (960, 540, 60),
    (848, 480, 30),
    (848, 480, 60),
    (640, 480, 30),
    (640, 480, 60),
    (640, 360, 30),
    (640, 360, 60),
    (424, 240, 30),
    (424, 240, 60),
)


class ColorConfig(_Model):
    """Colour of one camera (`run --color` turns it on for every camera). Off by default:
    each colour stream adds the size of its images to what the rig publishes and records
    (640x360 rgb8 is 1.5 times a 640x360 z16 depth frame, 1280x720 six times)."""

    rgb: bool = Field(
        False,
        description="Stream the RGB camera (its own lens, about 69x42 degrees, about 15 mm "
        "beside the left imager; rolling shutter, not triggered by the rig's sync) as "
        "<camera>/color, each image paired with the depth frame nearest in time.",
    )
    width: int = Field(640, gt=0, le=4096, description="The RGB camera's image width.")
    height: int = Field(360, gt=0, le=4096, description="The RGB camera's image height.")
    align: bool = Field(
        False,
        description="Publish the RGB camera's image registered to depth (pixel for pixel, "
        "at the depth's size; 0 where depth is invalid) instead of as it was taken.",
    )
    ir_rgb: bool = Field(
        False,
        description="Run the left imager in its colour (RGB8) infrared mode, as the paper's "
        "data was captured: <camera>/ir is then rgb8, pixel-aligned and hardware-synced "
        "with depth (realsense-ros calls it infra_rgb).",
    )
    max_offset_ms: float | None = Field(
        None,
        gt=0,
        description="A colour image further than this from its depth frame is not paired "
        "with it (the frame goes without colour, counted). Default: half a period.",
    )


class RealSenseOptions(_Model):
    """Device settings of one RealSense camera (backend realsense or realsense-playback)."""

    advanced_json: Path | None = Field(
        None,
        description="Advanced-mode JSON (as saved by the RealSense Viewer), applied instead of "
        "the preset.",
    )
    emitter: bool = Field(True, description="Turn the IR dot projector on.")
    depth_units: float = Field(
        0.001, gt=0, le=0.01, description="Metres per z16 depth unit (0.001 = millimetres)."
    )
    global_time: bool = Field(
        True, description="Let librealsense map hardware timestamps to the host clock."
    )
    frame_timeout_s: float = Field(
        1.0, gt=0, description="No frame for this long marks the camera disconnected."
    )
    open_attempts: int = Field(
        3,
        ge=1,
        le=10,
        description="Tries to open a present camera; a hardware reset before the last.",
    )
    file: Path | None = Field(None, description="realsense-playback: the recording (.db3) to play.")
    realtime: bool = Field(
        True, description="realsense-playback: play at the recorded pace (false: as fast as read)."
    )
    loop: bool = Field(False, description="realsense-playback: start again at the end.")


class _CameraBase(_Model):
    """What every camera has, whatever its backend."""

    name: str = Field(pattern=KEY_CHUNK, description="Name used in topics and the viewer.")
    serial: str = Field(min_length=1, description="Device serial number.")
    # each backend's class narrows it to its own name (the union below picks the class by it)
    backend: Backend = Field("mock", description="Where frames come from.")
    width: int = Field(640, gt=0, le=4096)
    height: int = Field(360, gt=0, le=4096)
    fps: int = Field(30, gt=0, le=300)
    sync_role: SyncRole = Field(
        "none", description="Hardware sync: one master, the others slaves; none free-runs."
    )
    preset: Literal["high_accuracy", "default", "high_density"] = Field(
        "high_accuracy", description="D415 visual preset."
    )
    color: ColorConfig = Field(default_factory=ColorConfig)

    @model_validator(mode="after")
    def _check_color(self) -> _CameraBase:
        if self.color.align and not self.color.rgb:
            raise ValueError(
                f"camera {self.name}: color.align registers the RGB camera to depth; turn "
                "color.rgb on too, or remove color.align"
            )
        return self


class MockCameraConfig(_CameraBase):
    """A simulated D415 of the mock rig (the default backend)."""

    backend: Literal["mock"] = Field("mock", description="Where frames come from.")
    mock: MockFaults = Field(default_factory=MockFaults)


class RealSenseCameraConfig(_CameraBase):
    """An attached D415, opened by serial."""

    backend: Literal["realsense"] = Field(description="Where frames come from.")
    realsense: RealSenseOptions = Field(default_factory=RealSenseOptions)

    @model_validator(mode="after")
    def _check_modes(self) -> RealSenseCameraConfig:
        color = self.color
        color_mode = (color.width, color.height, self.fps)
        if color.rgb and color_mode not in COLOR_MODES:
            allowed = ", ".join(f"{w}x{h}@{f}" for w, h, f in COLOR_MODES if f == self.fps)
            raise ValueError(
                f"camera {self.name}: color {color.width}x{color.height}@{self.fps} is not an "
                f"RGB mode of the D415 at the depth's {self.fps} fps; use one of "
                f"{allowed or 'none: run depth at 30 or 60 fps'}"
            )
        if (self.width, self.height, self.fps) not in REALSENSE_MODES:
            allowed = ", ".join(f"{w}x{h}@{f}" for w, h, f in REALSENSE_MODES)
            raise ValueError(
                f"camera {self.name}: {self.width}x{self.height}@{self.fps} is not a supported "
                f"D415 depth mode; use one of {allowed}"
            )
        return self


class RealSensePlaybackCameraConfig(_CameraBase):
    """A librealsense recording (.db3) played as if its camera were attached."""

    backend: Literal["realsense-playback"] = Field(description="Where frames come from.")
    realsense: RealSenseOptions = Field(default_factory=RealSenseOptions)

    @model_validator(mode="after")
    def _check_file(self) -> RealSensePlaybackCameraConfig:
        if self.realsense.file is None:
            raise ValueError(
                f"camera {self.name}: backend realsense-playback needs realsense.file "
                "(a .db3 recording)"
            )
        return self


class ReplayCameraConfig(_CameraBase):
    """A camera of a recording this service wrote (`replay.recording`)."""

    backend: Literal["replay"] = Field(description="Where frames come from.")


def _backend_of(value: Any) -> str:
    if isinstance(value, dict):
        backend = value.get("backend", "mock")
        return backend if isinstance(backend, str) else ""
    return str(getattr(value, "backend", ""))


BACKENDS: tuple[Backend, ...] = get_args(Backend)

# One settings class per backend, chosen by `backend` (mock when left out): a camera carries
# the settings its backend reads and no others.
CameraConfig = Annotated[
    Annotated[MockCameraConfig, Tag("mock")]
    | Annotated[RealSenseCameraConfig, Tag("realsense")]
    | Annotated[RealSensePlaybackCameraConfig, Tag("realsense-playback")]
    | Annotated[ReplayCameraConfig, Tag("replay")],
    Discriminator(
        _backend_of,
        custom_error_type="backend",
        custom_error_message=f"backend must be one of {', '.join(BACKENDS)}",
    ),
]
CAMERA_CLASSES: dict[str, type[_CameraBase]] = {
    "mock": MockCameraConfig,
    "realsense": RealSenseCameraConfig,
    "realsense-playback": RealSensePlaybackCameraConfig,
    "replay": ReplayCameraConfig,
}
# the cameras librealsense opens: attached, or played from its recording
RealSenseDeviceConfig = RealSenseCameraConfig | RealSensePlaybackCameraConfig


class MockRigConfig(_Model):
    seed: int = Field(0, description="Seeds the scene, noise and timing: equal seeds, equal runs.")
    truth: bool = Field(False, description="Also publish the clean depth as depth/truth.")
    board: str | None = Field(
        None,
        description="A ChArUco board SPEC (charuco:SXxSY:SQUARE_M:MARKER_M:DICT) carried "
        "through the capture volume for calibration (docs/calibration.md); the emitters are "
        "off while it is there, as for a real calibration.",
    )

    @model_validator(mode="after")
    def _check_board(self) -> MockRigConfig:
        if self.board is not None:
            # imported here: the board's module loads OpenCV, which most commands never need
            from capture_service.calibration.board import BoardSpec

            try:
                BoardSpec.parse(self.board)
            except ValueError as exc:  # the message names the expected form
                raise ValueError(f"board: {exc}") from None
        return self


class DenoiserConfig(_Model):
    enabled: bool = Field(
        True,
        description="Denoise every set it can and publish depth/denoised (run --no-denoise "
        "turns it off).",
    )
    kind: Literal["onnx", "bilateral", "realsense"] = Field(
        "onnx",
        description="The network (onnx), OpenCV's bilateral filter, or librealsense's spatial + "
        "temporal filters (realsense).",
    )
    model: Path | None = Field(
        None,
        description="The .onnx model (its .json model card beside it); none: the shipped "
        "d415_fast.onnx (models/ of the source tree, carried in the wheel), fast enough for "
        "every frame of a rig on a few CPU cores, or d415_guarded.onnx, the full model, where "
        "onnxruntime has a GPU provider the config asks for; name d415_guarded.onnx to run the "
        "full model on a CPU (better on flying pixels, about 30 times slower); d415_chain.onnx "
        "and d415_filtered.onnx are earlier models, still there to name.",
    )
    engine: Literal["openvino", "onnxruntime", "auto"] = Field(
        DEFAULT_ENGINE,
        description="What runs the network: the OpenVINO runtime (CPU; the same output as "
        "onnxruntime, faster there for the shipped models), onnxruntime (the reference; GPU "
        "providers), or auto: both CPU engines timed on three frames at start-up and the "
        "faster kept, named in the log and the status (for another model or CPU; it adds "
        "those calls to the start-up, about 6 s for the shipped model on 2 cores).",
    )
    precision: Literal["fp32", "bf16"] = Field(
        "fp32",
        description="bf16 (engine openvino, on CPUs with AMX or AVX-512 BF16). For the "
        "shipped model no faster than fp32 and less accurate (held-out MAE 9.4 -> 10.1 mm, "
        "normal error 15.2 -> 18.3 degrees). On other CPUs it runs fp32, with a warning.",
    )
    providers: list[str] = Field(
        default_factory=lambda: ["cpu"],
        description="onnxruntime execution providers in order of preference: tensorrt, cuda, "
        "openvino, cpu.",
    )
    threads: int | None = Field(
        None, ge=1, description="Inference threads per worker (1 when not given)."
    )
    workers: int = Field(
        2,
        ge=1,
        le=16,
        description="Parallel denoise workers, sharing the frames of the set they denoise "
        "(two by default: with the fast model on 2 cores, 28 denoised fps per camera of 4 at 30 "
        "fps; one worker gives about half; they run niced, so capture keeps its rate).",
    )
    isolation: Literal["thread", "process"] = Field(
        "thread",
        description="process: the network runs in a stand-alone worker the service starts and "
        "restarts (counted in the status), so a crash of the inference engine never stops "
        "capture; thread: in the service (the viewer then shows denoised depth too).",
    )

    @model_validator(mode="after")
    def _needs_model(self) -> DenoiserConfig:
        if self.isolation == "process" and self.enabled and self.kind != "onnx":
            raise ValueError(
                f"denoiser.isolation process runs the network; kind {self.kind} is a filter "
                "that runs in the service: use isolation thread"
            )
        if self.precision == "bf16" and self.engine == "onnxruntime":
            raise ValueError(
                "denoiser.precision bf16 needs denoiser.engine openvino (onnxruntime has no "
                "bf16 convolutions on CPUs)"
            )
        gpu = [p for p in self.providers if p in GPU_PROVIDERS]
        if gpu and self.engine == "openvino":
            raise ValueError(
                f"denoiser.providers {', '.join(gpu)} are onnxruntime's: set denoiser.engine "
                "onnxruntime (or auto) to use them"
            )
        return self


class RecorderConfig(_Model):
    """Recording synchronised sets (`run --record DIR`, `record DIR`; docs/recording-format.md)."""

    enabled: bool = Field(False, description="Record while running.")
    directory: Path = Field(
        Path("recordings"), description="The recording's folder (resumed, never overwritten)."
    )
    every: int = Field(1, ge=1, description="Record one set in this many (by set id).")
    allow_partial: bool = Field(False, description="Also record sets that miss a camera.")
    codec: Literal["zstd", "png"] = Field(
        "zstd",
        description="How images are stored in a new recording: zstd (format version 2, about "
        "a fifth of PNG's CPU at the same size) or png (version 1, for readers that only know "
        "PNG). A folder that already holds a recording goes on in its own version.",
    )
    queue_s: float = Field(
        1.0,
        gt=0,
        le=60,
        description="Seconds of sets that may wait for the encoders and the disk: the queue "
        "holds the rig's set rate over `every` times this (at least 4 sets, at most 1 GiB of "
        "images); beyond, the oldest is dropped, counted.",
    )
    queue_sets: int | None = Field(
        None, ge=1, description="A fixed number of sets waiting for the disk instead of queue_s."
    )
    min_free_gb: float = Field(
        1.0, ge=0, description="Stop recording (cleanly) when the disk has less free space."
    )
    max_gb: float | None = Field(None, gt=0, description="Stop recording after this much data.")
    allowed_roots: list[Path] = Field(
        default_factory=list,
        description="Folders `@control/record/start` may record into (a relative path goes "
        "into the first); the recorder's directory when empty.",
    )
    max_write_mb_s: float | None = Field(
        None,
        gt=0,
        description="Write at most this many MB/s (a shared disk); sets beyond are dropped, "
        "counted.",
    )


class ReplayConfig(_Model):
    """Playing a recording (`backend: replay`, `capture-service replay DIR`)."""

    recording: Path | None = Field(
        None, description="The recording's folder (docs/recording-format.md)."
    )
    speed: float = Field(
        1.0,
        ge=0,
        le=100,
        description="1 = the recorded pace, 2 = twice as fast, 0 = as fast as read.",
    )
    loop: bool = Field(False, description="Start again at the end (ids and times go on rising).")


Ros2Topic = Literal[
    "depth/image_rect_raw", "depth/denoised", "depth/camera_info", "infra1/image_rect_raw",
    "tf_static", "color/image_raw", "color/camera_info",
]  # fmt: skip


class Ros2Config(_Model):
    """ROS 2 topics over rmw_zenoh beside the native ones (`run --ros2`; docs/ros2.md)."""

    enabled: bool = Field(False, description="Publish the ROS 2 topics.")
    domain_id: int = Field(0, ge=0, le=232, description="ROS_DOMAIN_ID of the topics.")
    topics: list[Ros2Topic] = Field(
        default_factory=lambda: list(get_args(Ros2Topic)),
        description="Which topics: each camera's raw and denoised depth, camera info and IR, "
        "its RGB camera's image and camera info (where colour is on), and the rig's /tf_static.",
    )  # fmt: skip


class MetricsConfig(_Model):
    """Prometheus metrics (`run --metrics-port N`): the status figures over HTTP."""

    port: int | None = Field(None, ge=0, le=65535, description="HTTP port; off when unset (0: any free one).")  # fmt: skip
    bind: str = Field(
        "127.0.0.1",
        description="Address the metrics server binds to. Loopback by default: the figures "
        "say what the lab records and when.",
    )


class ViewerConfig(_Model):
    """Live inspection in Rerun (`run --rerun MODE` overrides mode and target)."""

    mode: Literal["none", "spawn", "connect", "serve", "save"] = Field(
        "none",
        description="none; spawn a local viewer; connect to a running one; serve a gRPC "
        "stream for viewers to connect to; save to an .rrd file.",
    )
    target: str | None = Field(
        None,
        description="URL for connect (rerun+http://HOST:PORT/proxy), port for spawn and "
        "serve (9876), file path for save.",
    )
    every_nth: int = Field(3, ge=1, description="Log one set in this many (by set id).")
    bind: str = Field(
        "127.0.0.1",
        description="Address the viewer's gRPC server binds to (spawn, serve). Loopback only "
        "by default: the stream is unauthenticated.",
    )
    memory_limit: str = Field(
        "2GiB",
        description="Spawned viewer: it drops its oldest data beyond this (e.g. 2GiB, 25%).",
    )
    server_memory_limit: str = Field(
        "512MiB",
        description="gRPC server buffer for late viewers (spawn, serve); oldest dropped beyond.",
    )
    queue_sets: int = Field(
        4, ge=1, description="Items waiting for the logging thread; the oldest is dropped beyond."
    )
    cloud_step: int = Field(
        4, ge=1, le=16, description="Point clouds use every Nth pixel in both directions."
    )


class ServiceConfig(_Model):
    rig: str = Field("mock", pattern=KEY_CHUNK, description="Rig name, second chunk of every key.")
    zenoh: ZenohConfig = Field(default_factory=ZenohConfig)
    sync: SyncConfig = Field(default_factory=SyncConfig)
    cameras: list[CameraConfig] = Field(min_length=1)
    calibration: Path | None = Field(
        None,
        description="Rig calibration YAML: camera-to-rig poses by camera name (the mock rig also "
        "takes its intrinsics from it). The built-in H-frame rig when unset.",
    )
    mock: MockRigConfig = Field(default_factory=MockRigConfig)
    denoiser: DenoiserConfig = Field(default_factory=DenoiserConfig)
    recorder: RecorderConfig = Field(default_factory=RecorderConfig)
    replay: ReplayConfig = Field(default_factory=ReplayConfig)
    metrics: MetricsConfig = Field(default_factory=MetricsConfig)
    ros2: Ros2Config = Field(default_factory=Ros2Config)
    viewer: ViewerConfig = Field(default_factory=ViewerConfig)
    stats_interval_s: float = Field(5.0, gt=0, description="Period of the stats log line.")
    status_interval_s: float = Field(1.0, gt=0, description="Period of the status topic.")

    @model_validator(mode="after")
    def _check_cameras(self) -> ServiceConfig:
        for attr in ("name", "serial"):
            seen: set[str] = set()
            for cam in self.cameras:
                value = getattr(cam, attr)
                if value in seen:
                    raise ValueError(f"two cameras share the {attr} {value!r}; each needs its own")
                seen.add(value)
        if len({c.backend == "mock" for c in self.cameras}) > 1:
            raise ValueError("mock cameras cannot be mixed with other backends in one rig")
        masters = [c.name for c in self.cameras if c.sync_role == "master"]
        if len(masters) > 1:
            raise ValueError(f"more than one sync master ({', '.join(masters)}); keep one")
        if not masters and any(c.sync_role == "slave" for c in self.cameras):
            raise ValueError("cameras set to sync_role slave but none is master; name one master")
        replayed = {c.backend == "replay" for c in self.cameras}
        if len(replayed) > 1:
            raise ValueError("replayed cameras cannot be mixed with live ones in one rig")
        if replayed == {True} and self.replay.recording is None:
            raise ValueError(
                "backend replay needs replay.recording: the folder of the recording to play"
            )
        fps = {c.fps for c in self.cameras}
        if len(fps) > 1:
            raise ValueError(f"cameras run at different fps {sorted(fps)}; sets need one rate")
        return self

    @property
    def fps(self) -> int:
        return self.cameras[0].fps

    def tolerance_ns(self) -> int:
        ms = self.sync.tolerance_ms
        return int(ms * 1e6) if ms is not None else int(0.5e9 / self.fps)

    def deadline_ns(self) -> int:
        ms = self.sync.deadline_ms
        return int(ms * 1e6) if ms is not None else int(1.5e9 / self.fps)


def enable_color(config: ServiceConfig, mode: str) -> None:
    """`run --color MODE`: rgb turns the RGB camera on for every camera, ir the left imager's
    colour mode, both both; each camera keeps its own colour size and alignment. Raises
    ValueError naming a camera whose device has no such mode."""
    if mode not in ("rgb", "ir", "both"):
        raise ValueError(f"colour mode {mode!r} is not rgb, ir or both")
    cameras = []
    for cam in config.cameras:
        color = cam.color.model_copy(
            update={
                "rgb": cam.color.rgb or mode in ("rgb", "both"),
                "ir_rgb": cam.color.ir_rgb or mode in ("ir", "both"),
            }
        )
        try:
            cameras.append(type(cam).model_validate(cam.model_dump() | {"color": color.model_dump()}))  # fmt: skip
        except ValidationError as exc:
            raise ValueError(exc.errors()[0]["msg"].removeprefix("Value error, ")) from None
    config.cameras = cameras


def _mock_cameras(num_cameras: int = 4) -> list[dict[str, str]]:
    return [
        {
            "name": f"cam{i}",
            "serial": f"MOCK{i:08d}",
            "backend": "mock",
            "sync_role": "master" if i == 0 else "slave",
        }
        for i in range(num_cameras)
    ]


def default_mock_config(num_cameras: int = 4) -> ServiceConfig:
    """The built-in rig: four simulated D415s on the H-frame, cam0 the sync master."""
    return ServiceConfig(cameras=[MockCameraConfig(**c) for c in _mock_cameras(num_cameras)])


# --- loading -----------------------------------------------------------------------------------


def load_config(path: str | Path) -> ServiceConfig:
    """Load and validate a YAML config; relative paths inside it are taken from its folder."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found; check the path") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read config file ({exc})") from None
    return parse_config(text, source=str(path), base_dir=path.parent)


def parse_config(
    text: str, source: str = "<config>", base_dir: Path | None = None
) -> ServiceConfig:
    data, root = load_with_lines(text, source)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(
            f"{source}:1: the config must be a mapping of keys, not {type(data).__name__}"
        )
    if "cameras" not in data:
        # a partial config layers on the built-in defaults: without cameras, the mock rig's
        data = {**data, "cameras": _mock_cameras()}
    try:
        config = ServiceConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_describe(exc, root, source)) from None
    if base_dir is not None:
        _resolve_paths(config, base_dir)
        _check_files(config, root, source)
    return config


def _check_files(config: ServiceConfig, root: yaml.Node | None, source: str) -> None:
    """Every input file the config names exists: else one message naming the config file,
    the line and the key (rather than a failure later, far from the config)."""
    named: list[tuple[tuple[int | str, ...], Path | None]] = [
        (("zenoh", "config_file"), config.zenoh.config_file),
        (("calibration",), config.calibration),
        (
            ("denoiser", "model"),
            config.denoiser.model
            if config.denoiser.enabled and config.denoiser.kind == "onnx"
            else None,
        ),
    ]
    for i, cam in enumerate(config.cameras):
        if isinstance(cam, RealSenseDeviceConfig):
            named.append((("cameras", i, "realsense", "advanced_json"), cam.realsense.advanced_json))  # fmt: skip
            named.append((("cameras", i, "realsense", "file"), cam.realsense.file))
    folder = config.replay.recording
    replayed = config.cameras[0].backend == "replay"
    if replayed and folder is not None and not (folder / "session.json").is_file():
        at = where(source, root, ("replay", "recording"))
        raise ConfigError(
            f"{at}: replay.recording: {folder} holds no recording (no session.json); "
            "name a folder that `capture-service record` wrote"
        )
    for loc, path in named:
        if path is not None and not path.is_file():
            at = where(source, root, loc)
            key = ".".join(str(p) for p in loc)
            raise ConfigError(
                f"{at}: {key}: no such file {path}; fix the path (relative paths are taken "
                "from the config file's folder)"
            )


def _resolve_paths(config: ServiceConfig, base_dir: Path) -> None:
    def fix(p: Path | None) -> Path | None:
        return p if p is None or p.is_absolute() else base_dir / p

    config.zenoh.config_file = fix(config.zenoh.config_file)
    config.calibration = fix(config.calibration)
    config.replay.recording = fix(config.replay.recording)
    config.recorder.allowed_roots = [fix(p) or p for p in config.recorder.allowed_roots]
    if "directory" in config.recorder.model_fields_set:  # written in the file, not the default
        config.recorder.directory = fix(config.recorder.directory) or config.recorder.directory
    if config.viewer.mode == "save" and config.viewer.target:
        config.viewer.target = str(fix(Path(config.viewer.target)))
    for cam in config.cameras:
        if isinstance(cam, RealSenseDeviceConfig):
            cam.realsense.advanced_json = fix(cam.realsense.advanced_json)
            cam.realsense.file = fix(cam.realsense.file)
    config.denoiser.model = fix(config.denoiser.model)


def _describe(exc: ValidationError, root: yaml.Node | None, source: str) -> str:
    lines = []
    for err in exc.errors():
        loc, backend = _untagged(err["loc"])
        if err["type"] == "backend":  # the union's tag names no camera class
            loc = [*loc, "backend"]
            given = err.get("input")
            err = {**err, "input": given.get("backend") if isinstance(given, dict) else given}
        key = ".".join(str(p) for p in loc) or "(top level)"
        at = where(source, root, loc)
        if err["type"] == "extra_forbidden":
            field = loc[-1] if loc else "?"
            sections = {"mock": "mock", "realsense": "realsense or realsense-playback"}
            if len(loc) == 3 and loc[0] == "cameras" and field in sections and backend:
                msg = (
                    f"{key}: {field} settings are for backend {sections[str(field)]}, and this "
                    f"camera's backend is {backend}; remove them, or set its backend"
                )
            else:
                msg = f"unknown key {field!r}; remove it or check its spelling"
                parent = ".".join(str(p) for p in loc[:-1])
                allowed = _allowed_keys(loc[:-1], backend)
                msg += f" (allowed in {parent}: {allowed})" if parent else f" (allowed: {allowed})"
        else:
            msg = f"{key}: {err['msg']}"
            if (
                "input" in err
                and err["type"] not in ("missing",)
                and not isinstance(err["input"], dict | list)
            ):
                msg += f" (got {err['input']!r})"
        lines.append(f"{at}: {msg}")
    return "\n".join(lines) if len(lines) > 1 else lines[0]


def _untagged(loc: Sequence[int | str]) -> tuple[list[int | str], str | None]:
    """An error's location without the backend pydantic puts after a camera's index (the
    union's tag), and that backend: file:line lookups and messages use the file's keys."""
    parts = list(loc)
    if (
        len(parts) >= 3
        and parts[0] == "cameras"
        and isinstance(parts[1], int)
        and parts[2] in CAMERA_CLASSES
    ):
        return parts[:2] + parts[3:], str(parts[2])
    return parts, None


def _allowed_keys(loc: Sequence[int | str], backend: str | None = None) -> str:
    model: Any = ServiceConfig
    for part in loc:
        if isinstance(part, int):
            continue
        if model is ServiceConfig and part == "cameras":
            model = CAMERA_CLASSES.get(backend or "mock", MockCameraConfig)
            continue
        field = model.model_fields.get(part)
        if field is None:
            return "?"
        ann = field.annotation
        inner = getattr(ann, "__args__", None)
        model = inner[0] if inner and isinstance(inner[0], type) else ann
        if not (isinstance(model, type) and issubclass(model, BaseModel)):
            return "?"
    return ", ".join(model.model_fields)


def dump_config(config: ServiceConfig) -> dict[str, Any]:
    """The effective config as plain data (for the `config` queryable and the logs)."""
    return config.model_dump(mode="json")
