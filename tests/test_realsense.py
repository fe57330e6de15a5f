"""The RealSense backend driven through librealsense software devices and recordings."""

from __future__ import annotations

import ast
import logging
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import wait_until
from realsense_fakes import (
    USB2_MODES,
    FakeD415,
    FakeDirectory,
    FakeRig,
    depth_pattern,
    ir_pattern,
)

from capture_service.config import RealSenseCameraConfig, ServiceConfig, parse_config
from capture_service.errors import DeviceError, UserError
from capture_service.frames import Frame, FrameSet
from capture_service.sources import CameraReader, create_sources
from capture_service.sources.base import DeviceLost
from capture_service.sources.realsense.camera import RealSenseCamera
from capture_service.sources.realsense.devices import describe
from capture_service.sources.realsense.sdk import load_sdk
from capture_service.sync import SyncAssembler

SERIALS = ["817612070001", "817612070002", "817612070003", "817612070004"]


def rig_config(
    n: int = 4, timeout_s: float = 0.3, attempts: int = 3, **camera: object
) -> ServiceConfig:
    cams = [
        RealSenseCameraConfig(
            name=f"cam{i}",
            serial=SERIALS[i],
            backend="realsense",
            sync_role="master" if i == 0 else "slave",
            realsense={"frame_timeout_s": timeout_s, "open_attempts": attempts},
            **camera,
        )
        for i in range(n)
    ]
    return ServiceConfig(cameras=cams)


@pytest.fixture
def fakes():
    made = [FakeD415(s, clock_offset_ms=1e5 * (i + 1)) for i, s in enumerate(SERIALS)]
    yield made
    for fake in made:
        fake.close()


def stop_all(readers: list[CameraReader]) -> None:
    for r in readers:  # all at once, as the service does
        r.request_stop()
    for r in readers:
        r.stop()


class Collect:
    def __init__(self) -> None:
        self.sets: list[FrameSet] = []
        self.lock = threading.Lock()

    def __call__(self, s: FrameSet) -> None:
        with self.lock:
            self.sets.append(s)

    def complete(self) -> list[FrameSet]:
        with self.lock:
            return [s for s in self.sets if s.complete]


def test_sdk_loads_with_the_bundled_libusb_in_a_fresh_script():
    # the README's snippet for a lab's own scripts, in a new interpreter: libusb from the
    # wheel, the SDK's context answers (with whatever is attached: a list of serials)
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    snippet = readme.split("from capture_service.sources.realsense.sdk import load_sdk", 1)[1]
    snippet = (
        "from capture_service.sources.realsense.sdk import load_sdk" + snippet.split("```", 1)[0]
    )
    result = subprocess.run([sys.executable, "-c", snippet], capture_output=True, text=True, timeout=60)  # fmt: skip
    assert result.returncode == 0, result.stderr
    serials = ast.literal_eval(result.stdout.strip())
    assert isinstance(serials, list) and all(isinstance(s, str) and s for s in serials)
    assert load_sdk().__version__.startswith("2.")


def run_readers(config, fakes, sets: int = 40, timeout_s: float = 20) -> tuple[list, list[FrameSet]]:  # fmt: skip
    """The fake devices' sources read and assembled until `sets` complete sets came: the
    sources and the complete sets."""
    sources = create_sources(config, FakeDirectory(fakes))
    collect = Collect()
    assembler = SyncAssembler(
        [c.name for c in config.cameras], config.tolerance_ns(), config.deadline_ns(), collect
    )
    readers = [CameraReader(s, assembler.push) for s in sources]
    rig = FakeRig(fakes)
    for r in readers:
        r.start()
    rig.start()
    try:
        assert wait_until(lambda: len(collect.complete()) >= sets, timeout_s), collect.sets[-3:]
    finally:
        rig.close()
        stop_all(readers)
    return sources, collect.complete()


def test_injected_frames_arrive_intact_in_framesets(fakes):
    _, complete = run_readers(rig_config(), fakes, sets=60, timeout_s=15)
    # the sync option was set before streaming began: master 1, slaves 2; high accuracy preset
    assert [f.sync_mode_at_first_frame for f in fakes] == [1, 2, 2, 2]
    assert all(f.preset_at_first_frame == 3 for f in fakes)
    # four device clocks mapped to the host, once the mapping settled: a few ms of skew. On
    # a loaded host single sets reach 11-16 ms (the arrival times the mapping learns from
    # jitter), so the median, not each set, is held to it
    settled = sorted(s.skew_ns for s in complete[30:])
    assert settled and settled[len(settled) // 2] < 5_000_000, settled
    for s in complete:
        numbers = {f.frame_number for f in s.frames.values()}
        assert len(numbers) == 1, "the captures of one trigger share a set"
        for i, fake in enumerate(fakes):
            frame = s.frames[f"cam{i}"]
            n = frame.frame_number
            np.testing.assert_array_equal(frame.depth, depth_pattern(fake.serial, n, 640, 360))
            np.testing.assert_array_equal(frame.ir, ir_pattern(fake.serial, n, 640, 360))
            # the sensor timestamp metadata, in the camera's own clock
            assert frame.t_device_ns == round(fake.t_ms(n) * 1000) * 1000
            assert frame.depth_scale == pytest.approx(0.001)


def test_camera_info_comes_from_the_device(fakes):
    camera = create_sources(rig_config(1), FakeDirectory(fakes[:1]))[0]
    info = camera.info  # type: ignore[attr-defined]
    assert (info.serial, info.width, info.height, info.fps) == (SERIALS[0], 640, 360, 30)
    assert info.intrinsics.fx == pytest.approx(0.7375 * 640)
    assert info.intrinsics.cx == pytest.approx(319.5)
    assert (info.firmware, info.usb_type, info.backend) == ("5.16.0.1", "3.2", "realsense")
    assert info.device_name == "Intel RealSense D415"
    # the reference rig's nominal pose for cam0
    assert info.T_rig_camera[2, 3] == pytest.approx(1.9)


def test_other_modes_stream_where_the_device_lists_them(fakes):
    fake = FakeD415(SERIALS[0], width=848, height=480, fps=60)
    try:
        config = rig_config(1, width=848, height=480, fps=60)
        camera = create_sources(config, FakeDirectory([fake]))[0]
        fake.start()
        camera.connect()
        frame = camera.read(1.0)
        assert frame.depth.shape == (480, 848)
        np.testing.assert_array_equal(
            frame.depth, depth_pattern(fake.serial, frame.frame_number, 848, 480)
        )
        camera.disconnect()
    finally:
        fake.close()


def test_unknown_serial_names_the_serials_found(fakes):
    config = rig_config(1)
    config.cameras[0].serial = "000000000000"
    with pytest.raises(DeviceError, match=r"serial 000000000000.*attached: 8176120700"):
        create_sources(config, FakeDirectory(fakes))
    with pytest.raises(DeviceError, match=r"attached: none"):
        create_sources(config, FakeDirectory([]))


def test_a_mode_the_device_lacks_lists_what_it_offers(caplog):

    fake = FakeD415(SERIALS[0], usb="2.1", modes=USB2_MODES)
    with caplog.at_level(logging.WARNING), pytest.raises(DeviceError) as err:
        create_sources(rig_config(1), FakeDirectory([fake]))
    assert "640x360@30" in str(err.value) and "it offers: 640x360@6, 640x360@15" in str(err.value)
    # and the USB 2 link is called out loudly, with what it allows
    assert any("USB 2.1 link" in r.message and "848x480@15" in r.message for r in caplog.records)


def test_unsupported_mode_is_a_config_error():
    with pytest.raises(UserError, match=r"1920x1080@30 is not a supported D415 depth mode"):
        parse_config(
            "cameras: [{name: c, serial: '1', backend: realsense, width: 1920, height: 1080}]"
        )


def test_advanced_json_needs_advanced_mode(fakes, tmp_path):
    good = tmp_path / "preset.json"
    good.write_text('{"parameters": {"param-depthunits": "1000"}}')
    config = rig_config(1)
    config.cameras[0].realsense.advanced_json = good
    with pytest.raises(DeviceError, match="advanced mode is off"):
        create_sources(config, FakeDirectory(fakes))
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    config.cameras[0].realsense.advanced_json = bad
    with pytest.raises(DeviceError, match="not valid JSON"):
        create_sources(config, FakeDirectory(fakes))


def test_describe_lists_modes_and_usb(fakes):
    desc = describe(fakes[0].device)
    assert (desc.serial, desc.firmware, desc.usb_type, desc.usb2) == (
        SERIALS[0],
        "5.16.0.1",
        "3.2",
        False,
    )
    assert desc.depth_ir_modes() == sorted(
        [(640, 360, 30), (1280, 720, 30), (848, 480, 30), (848, 480, 60), (848, 480, 90)]
    )


def _frames_of(camera: str, readers_out: list[Frame]) -> list[Frame]:
    return [f for f in readers_out if f.camera == camera]


def test_a_stalled_camera_disconnects_and_reconnects_while_the_others_stream(fakes):
    config = rig_config(timeout_s=0.3, attempts=2)
    directory = FakeDirectory(fakes)
    sources = create_sources(config, directory)
    frames: list[Frame] = []
    states: list[tuple[str, str]] = []
    lock = threading.Lock()

    def on_frame(f: Frame) -> None:
        with lock:
            frames.append(f)

    readers = [
        CameraReader(s, on_frame, lambda cam, st, info: states.append((cam, st))) for s in sources
    ]
    before = {t.name for t in threading.enumerate()}
    rig = FakeRig(fakes)
    for r in readers:
        r.start()
    rig.start()
    try:
        assert wait_until(lambda: all(r.state == "streaming" for r in readers), 5)
        fakes[2].pause()  # cam2 stops delivering: a firmware hang or a bad cable
        assert wait_until(lambda: readers[2].state == "disconnected", 3)
        n_others = len(_frames_of("cam0", frames))
        # cam2 fails to restart, and gets a hardware reset before its last try
        assert wait_until(lambda: sources[2].hardware_resets == 1, 5)  # type: ignore[attr-defined]
        assert len(_frames_of("cam0", frames)) > n_others + 15, "the others keep streaming"
        fakes[2].start(own_thread=False)
        assert wait_until(lambda: readers[2].state == "streaming", 8)
        n2 = len(_frames_of("cam2", frames))
        assert wait_until(lambda: len(_frames_of("cam2", frames)) > n2 + 10, 3)
        assert readers[2].reconnects == 1

        directory.unplug(SERIALS[1])  # cam1's cable is pulled
        assert wait_until(lambda: readers[1].state == "disconnected", 2)
        directory.plug(SERIALS[1])
        assert wait_until(lambda: readers[1].state == "streaming", 5)
        assert readers[1].reconnects == 1
    finally:
        rig.close()
        stop_all(readers)
    assert ("cam2", "disconnected") in states and ("cam1", "disconnected") in states
    assert all(r.state == "stopped" and not r.alive for r in readers)
    leaked = {t.name for t in threading.enumerate() if t.is_alive()} - before
    assert not leaked, leaked


@pytest.mark.hardware
def test_a_real_d415_streams():
    rs = load_sdk()
    devices = rs.context().query_devices()
    if len(devices) == 0:
        pytest.skip("no RealSense camera attached")
    from capture_service.sources.realsense.devices import ContextDirectory

    serial = devices[0].get_info(rs.camera_info.serial_number)
    cam = RealSenseCameraConfig(name="cam0", serial=serial, backend="realsense")
    camera = RealSenseCamera(cam, np.eye(4), ContextDirectory())
    camera.connect()
    try:
        frames = [camera.read(2.0) for _ in range(30)]
    finally:
        camera.disconnect()
    numbers = [f.frame_number for f in frames]
    assert numbers == sorted(numbers) and len(set(numbers)) == 30
    assert all((f.depth > 0).mean() > 0.1 for f in frames[10:])


def test_import_works_when_the_sdk_cannot_load():
    code = (
        "import sys; sys.modules['pyrealsense2'] = None\n"
        "import capture_service.service\n"
        "from capture_service.config import parse_config\n"
        "from capture_service.sources import create_sources\n"
        "c = parse_config(\"cameras: [{name: c, serial: '1', backend: realsense}]\")\n"
        "try:\n"
        "    create_sources(c)\n"
        "except Exception as e:\n"
        "    print(type(e).__name__, e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("RealSenseUnavailable")
    assert "pyrealsense2" in out.stdout and "pip install" in out.stdout


def test_the_service_publishes_fake_cameras_and_reports_a_lost_one(fakes):
    from conftest import endpoint, free_port

    from capture_service.client import CaptureClient, ImageMessage, JsonMessage
    from capture_service.service import CaptureService

    config = rig_config(2, timeout_s=0.3)
    config.rig = "lab"
    directory = FakeDirectory(fakes[:2])
    port = free_port()
    service = CaptureService(config, listen=[endpoint(port)], connect=[], devices=directory)
    rig = FakeRig(fakes[:2])
    with CaptureClient(connect=[endpoint(port)]) as client:
        service.start()
        try:
            depth = client.subscribe("capture/lab/cam1/depth/raw", buffer=64)
            infos = client.subscribe("capture/lab/cam1/info", buffer=16)
            rig.start()
            received: list[ImageMessage] = []
            deadline = time.monotonic() + 10
            while len(received) < 15 and time.monotonic() < deadline:
                msg = depth.get(timeout=0.5)
                if isinstance(msg, ImageMessage):
                    received.append(msg)
            assert len(received) >= 15
            for msg in received:
                n = msg.meta["frame"]
                np.testing.assert_array_equal(msg.image, depth_pattern(SERIALS[1], n, 640, 360))
                assert msg.meta["serial"] == SERIALS[1]
                assert msg.meta["t_device_ns"] == round(fakes[1].t_ms(n) * 1000) * 1000
            directory.unplug(SERIALS[1])

            def lost() -> bool:
                msg = infos.get(timeout=0.2)
                return isinstance(msg, JsonMessage) and msg.data["connected"] is False

            assert wait_until(lost, 5)
            status = client.status("lab")[0]
            assert status["cameras"]["cam1"]["state"] == "disconnected"
            assert status["cameras"]["cam0"]["state"] == "streaming"
            info = client.camera_info("lab", "cam1")
            assert info is not None and info["connected"] is False
            assert info["backend"] == "realsense" and info["usb_type"] == "3.2"
        finally:
            rig.close()
            service.close()


def test_a_recording_plays_back_byte_identical_through_the_service(tmp_path, service_process):
    from conftest import endpoint, free_port

    from capture_service.client import CaptureClient, ImageMessage
    from capture_service.sources.realsense.record import record_raw

    fake = FakeD415(SERIALS[0])
    path = tmp_path / "cam0.db3"
    cam = RealSenseCameraConfig(name="cam0", serial=SERIALS[0], backend="realsense")
    fake.start()
    try:
        result = record_raw(cam, path, duration_s=1.5, directory=FakeDirectory([fake]))
    finally:
        fake.close()
    assert result.depth_frames >= 30 and result.ir_frames >= 30
    assert path.exists()

    client_port = free_port()
    config = tmp_path / "playback.yaml"
    config.write_text(
        "rig: replayed\n"
        f"zenoh: {{listen: ['{endpoint(free_port())}'], connect: ['{endpoint(client_port)}']}}\n"
        "cameras:\n"
        f"  - {{name: cam0, serial: '{SERIALS[0]}', backend: realsense-playback,\n"
        "     realsense: {file: cam0.db3}}\n"
    )
    with CaptureClient(listen=[endpoint(client_port)], connect=[]) as client:
        depth = client.subscribe("capture/replayed/cam0/depth/raw", buffer=256)
        ir = client.subscribe("capture/replayed/cam0/ir", buffer=256)
        infos = client.subscribe("capture/replayed/cam0/info", buffer=16)
        proc = service_process("run", "--config", str(config))
        assert proc.wait(30) == 0, proc.output
        received: list[ImageMessage] = []
        while (msg := depth.get(timeout=0.5)) is not None:
            if isinstance(msg, ImageMessage):
                received.append(msg)
        info_seen = []
        while (msg := infos.get(timeout=0.1)) is not None:
            info_seen.append(msg.data)  # type: ignore[union-attr]
        while (msg := ir.get(timeout=0.1)) is not None:
            # infrared k travels with depth k (a playback pipeline can pair it with k-1)
            assert isinstance(msg, ImageMessage)
            np.testing.assert_array_equal(
                msg.image, ir_pattern(SERIALS[0], msg.meta["frame"], 640, 360)
            )
    assert "played to its end" in proc.output
    assert info_seen and info_seen[0]["backend"] == "replay"
    assert info_seen[0]["recording"] == "cam0.db3" and info_seen[0]["serial"] == SERIALS[0]
    numbers = [m.meta["frame"] for m in received]
    assert numbers == sorted(set(numbers)), "no repeated frames"
    assert len(received) >= 0.8 * result.depth_frames
    for msg in received:
        expected = depth_pattern(SERIALS[0], msg.meta["frame"], 640, 360)
        np.testing.assert_array_equal(msg.image, expected)
        assert msg.meta["t_device_ns"] == round(fake.t_ms(msg.meta["frame"]) * 1000) * 1000


def test_devices_are_listed_with_their_modes(fakes):
    from capture_service.sources.realsense.devices import format_devices

    slow = FakeD415("817612070009", usb="2.1", modes=USB2_MODES)
    text = format_devices([describe(fakes[0].device), describe(slow.device)], "2.59.1")
    lines = text.splitlines()
    assert lines[0] == "2 RealSense cameras attached (librealsense 2.59.1):"
    assert lines[1].split() == [
        SERIALS[0],
        "Intel",
        "RealSense",
        "D415",
        "firmware",
        "5.16.0.1",
        "USB",
        "3.2",
    ]
    assert lines[2].endswith("640x360 @ 30, 848x480 @ 30/60/90, 1280x720 @ 30")
    assert "USB 2.1  (USB 2: reduced modes)" in lines[3]
    assert lines[4].endswith("640x360 @ 6/15, 848x480 @ 15")


def test_run_attached_makes_a_rig_of_the_attached_cameras():
    from capture_service.sources.realsense import rig_config_for

    assert rig_config_for([]) is None
    config = rig_config_for(["2", "1", "3"])
    assert config is not None
    assert [(c.name, c.serial, c.sync_role) for c in config.cameras] == [
        ("cam0", "1", "master"),
        ("cam1", "2", "slave"),
        ("cam2", "3", "slave"),
    ]
    single = rig_config_for(["7"])
    assert single is not None and single.cameras[0].sync_role == "none"


def _single(fake: FakeD415, timeout_s: float = 0.3) -> RealSenseCamera:
    return create_sources(rig_config(1, timeout_s=timeout_s), FakeDirectory([fake]))[0]  # type: ignore[return-value]


def _inject_half(fake: FakeD415, kind: str, number: int, pixels: np.ndarray) -> None:
    rs = load_sdk()
    fake._keep.append(pixels)
    f = rs.software_video_frame()
    f.pixels, f.stride, f.bpp = pixels, pixels.shape[1] * pixels.itemsize, pixels.itemsize
    f.timestamp, f.frame_number = float(number), number
    f.domain = rs.timestamp_domain.hardware_clock
    f.profile = fake.profiles[(kind, 640, 360, 30)].as_video_stream_profile()
    fake.sensor.on_video_frame(f)


def test_a_restarted_counter_never_pairs_halves_of_different_captures():
    fake = FakeD415(SERIALS[0])
    camera = _single(fake)
    threading.Timer(0.3, lambda: fake.inject(1)).start()  # the frame connect() waits for
    try:
        camera.connect()
        assert camera.read(1.0).frame_number == 1
        for n in range(2, 51):
            fake.inject(n)
            assert camera.read(1.0).frame_number == n
        # infrared 51 comes, its depth is lost; then the device restarts and counts from 1
        _inject_half(fake, "ir", 51, np.zeros((360, 640), np.uint8))
        frames = []
        for n in range(1, 56):
            fake.inject(n)
            frames.append(camera.read(1.0))
    finally:
        camera.disconnect()
        fake.close()
    assert [f.frame_number for f in frames] == list(range(1, 56))
    for frame in frames:  # infrared 51 is the new capture's, not the stale half
        np.testing.assert_array_equal(
            frame.ir, ir_pattern(SERIALS[0], frame.frame_number, 640, 360)
        )
        np.testing.assert_array_equal(
            frame.depth, depth_pattern(SERIALS[0], frame.frame_number, 640, 360)
        )


def test_frames_without_their_partner_still_time_out():
    fake = FakeD415(SERIALS[0])
    camera = _single(fake)
    fake.start()
    try:
        camera.connect()
        camera.read(1.0)
        fake.pause()
        time.sleep(0.1)
        rs = load_sdk()
        stop = threading.Event()

        def depth_only() -> None:  # the IR half has stopped coming, depth has not
            n = 10_000
            while not stop.is_set():
                n += 1
                f = rs.software_video_frame()
                px = depth_pattern(SERIALS[0], n, 640, 360)
                fake._keep.append(px)
                f.pixels, f.stride, f.bpp = px, 1280, 2
                f.timestamp, f.frame_number = float(n), n
                f.domain = rs.timestamp_domain.hardware_clock
                f.profile = fake.profiles[("depth", 640, 360, 30)].as_video_stream_profile()
                fake.sensor.on_video_frame(f)
                time.sleep(1 / 30)

        thread = threading.Thread(target=depth_only, daemon=True)
        thread.start()
        t0 = time.monotonic()
        with pytest.raises(DeviceLost, match="no complete depth"):
            while True:
                camera.read(0.5)
        assert time.monotonic() - t0 < 2.0
        stop.set()
        thread.join(2)
    finally:
        camera.disconnect()
        fake.close()


class _FlakyDirectory(FakeDirectory):
    def __init__(self, fakes: list[FakeD415]) -> None:
        super().__init__(fakes)
        self.failures = 0

    def find(self, serial: str):  # type: ignore[no-untyped-def]
        if self.failures > 0:
            self.failures -= 1
            raise RuntimeError("usb enumeration failed")
        return super().find(serial)


def test_an_unexpected_error_while_connecting_is_retried_not_fatal(caplog):
    fake = FakeD415(SERIALS[0])
    directory = _FlakyDirectory([fake])
    camera = create_sources(rig_config(1), directory)[0]
    directory.failures = 2
    frames: list[Frame] = []
    reader = CameraReader(camera, frames.append, retry_initial_s=0.05)
    fake.start()
    reader.start()
    try:
        assert wait_until(lambda: len(frames) >= 5, 5)
    finally:
        reader.stop()
        fake.close()
    assert reader.errors == 2 and reader.state == "stopped" and not reader.alive
    assert sum("connecting failed" in r.message for r in caplog.records) == 2
