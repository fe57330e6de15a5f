"""Config loading: valid files, and errors that name file, line and key."""

from __future__ import annotations

from pathlib import Path

import pytest

from capture_service.calibration import load_rig_calibration
from capture_service.config import (
    MockCameraConfig,
    RealSenseCameraConfig,
    default_mock_config,
    load_config,
    parse_config,
)
from capture_service.errors import ConfigError

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"


def test_deploy_mock_rig_is_the_built_in_default():
    assert load_config(DEPLOY / "mock-rig.yaml") == default_mock_config()


@pytest.mark.parametrize("name", sorted(p.name for p in DEPLOY.glob("*.yaml")))
def test_every_example_config_loads(name):
    config = load_config(DEPLOY / name)
    assert config.cameras
    calib = load_rig_calibration(config.calibration)
    for cam in config.cameras:
        calib.camera(cam.name)


def test_defaults_are_secure_and_follow_the_contract():
    c = default_mock_config()
    assert c.rig == "mock" and [cam.name for cam in c.cameras] == ["cam0", "cam1", "cam2", "cam3"]
    assert c.zenoh.listen == ["tcp/127.0.0.1:7447"]
    assert c.zenoh.mode == "peer" and c.zenoh.multicast_scouting is False
    assert c.zenoh.prefix == "capture"
    assert c.tolerance_ns() == 16_666_666  # half a period at 30 fps


def test_unknown_key_names_file_line_and_key(tmp_path):
    path = tmp_path / "rig.yaml"
    path.write_text("rig: lab\ncameras:\n  - name: a\n    serial: '1'\n    fsp: 30\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}:5:")
    assert "'fsp'" in msg and "fps" in msg  # names the key and lists the allowed ones


def test_wrong_type_names_line_and_value():
    with pytest.raises(ConfigError) as err:
        parse_config("cameras:\n  - name: a\n    serial: x\n    fps: fast\n", "r.yaml")
    assert str(err.value).startswith("r.yaml:4: cameras.0.fps")
    assert "'fast'" in str(err.value)


def test_missing_required_key_is_reported():
    with pytest.raises(ConfigError, match=r"r.yaml:3: cameras.0.name: Field required"):
        parse_config("rig: x\ncameras:\n  - {serial: '1'}\n", "r.yaml")


def test_a_partial_config_layers_on_the_built_in_mock_rig(tmp_path):
    path = tmp_path / "denoise.yaml"
    path.write_text("denoiser:\n  kind: bilateral\nstats_interval_s: 2\n")
    config = load_config(path)
    assert config.denoiser.kind == "bilateral" and config.stats_interval_s == 2
    default = default_mock_config()
    assert config.cameras == default.cameras and config.rig == default.rig
    assert config.zenoh == default.zenoh  # what the file does not set keeps its default


def test_a_missing_file_named_in_a_config_names_the_config_line_and_key(tmp_path):
    path = tmp_path / "rig.yaml"
    path.write_text("rig: lab\ndenoiser:\n  enabled: true\n  model: models/absent.onnx\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    message = str(err.value)
    assert message.startswith(f"{path}:4: denoiser.model: no such file {tmp_path / 'models/absent.onnx'}")  # fmt: skip
    path.write_text("cameras:\n  - name: a\n    serial: '1'\n    backend: realsense\n    realsense:\n      advanced_json: hq.json\n")  # fmt: skip
    with pytest.raises(ConfigError, match=rf"{path}:6: cameras.0.realsense.advanced_json: no such file"):  # fmt: skip
        load_config(path)
    # denoising off, or a classical filter: the model is not needed
    path.write_text("denoiser:\n  enabled: false\n  model: absent.onnx\n")
    assert load_config(path).denoiser.enabled is False


def test_invalid_yaml_reports_the_line():
    with pytest.raises(ConfigError, match=r"r.yaml:4: invalid YAML: .*flow sequence at line 3"):
        parse_config("rig: a\ncameras:\n  - [name: x\n", "r.yaml")


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "nope.yaml")


def test_rig_level_rules_are_checked():
    two_masters = (
        "cameras:\n  - {name: a, serial: '1', sync_role: master}\n"
        "  - {name: b, serial: '2', sync_role: master}\n"
    )
    with pytest.raises(ConfigError, match="more than one sync master"):
        parse_config(two_masters)
    with pytest.raises(ConfigError, match="share the serial"):
        parse_config("cameras:\n  - {name: a, serial: '1'}\n  - {name: b, serial: '1'}\n")
    with pytest.raises(ConfigError, match="none is master"):
        parse_config("cameras:\n  - {name: a, serial: '1', sync_role: slave}\n")
    with pytest.raises(ConfigError, match=r"cameras\.0\.name"):
        parse_config("cameras:\n  - {name: 'a/b', serial: '1'}\n")  # not a key chunk


def test_relative_paths_resolve_against_the_config_folder(tmp_path):
    path = tmp_path / "rig.yaml"
    path.write_text("cameras: [{name: cam0, serial: '1'}]\ncalibration: calib/rig.yaml\n")
    (tmp_path / "calib").mkdir()
    (tmp_path / "calib" / "rig.yaml").write_text("cameras: {}\n")
    assert load_config(path).calibration == tmp_path / "calib" / "rig.yaml"


def test_missing_calibration_camera_names_the_fix():
    calib = load_rig_calibration()
    with pytest.raises(
        ConfigError, match=r"no calibration for camera 'cam9'.*cam0, cam1, cam2, cam3"
    ):
        calib.camera("cam9")


def test_save_path_and_recordings_folder_resolve_against_the_config_folder(tmp_path):
    path = tmp_path / "rig.yaml"
    path.write_text(
        "cameras: [{name: cam0, serial: '1'}]\n"
        "viewer: {mode: save, target: runs/a.rrd}\nrecorder: {directory: recs}\n"
    )
    config = load_config(path)
    assert config.viewer.target == str(tmp_path / "runs" / "a.rrd")
    assert config.recorder.directory == tmp_path / "recs"
    path.write_text(
        "cameras: [{name: cam0, serial: '1'}]\nviewer: {mode: connect, target: '9877'}\n"
    )
    assert load_config(path).viewer.target == "9877"  # a port, not a path


def test_a_replayed_rig_without_its_recording_fails_at_load(tmp_path):
    with pytest.raises(ConfigError, match=r"r.yaml:1: .*backend replay needs replay.recording"):
        parse_config("cameras:\n  - {name: c, serial: '1', backend: replay}\n", source="r.yaml")


def test_each_backend_gets_its_own_settings_class_and_only_its_own_sections():
    config = parse_config(
        "cameras:\n"
        "  - {name: a, serial: '1', mock: {drop_probability: 0.1}}\n"
        "  - {name: b, serial: '2', backend: mock}\n",
        source="r.yaml",
    )
    assert [type(c) for c in config.cameras] == [MockCameraConfig, MockCameraConfig]
    assert config.cameras[0].mock.drop_probability == 0.1
    rs = parse_config(
        "cameras:\n  - {name: a, serial: '1', backend: realsense, realsense: {emitter: false}}\n"
    ).cameras[0]
    assert isinstance(rs, RealSenseCameraConfig) and not rs.realsense.emitter
    assert not hasattr(rs, "mock")
    text = "cameras:\n  - name: a\n    serial: '1'\n    backend: realsense\n    mock:\n      sync_cable: false\n"  # fmt: skip
    with pytest.raises(ConfigError, match=r"^r\.yaml:5: cameras\.0\.mock: mock settings are for backend mock, and this camera's backend is realsense; remove them, or set its backend$"):  # fmt: skip
        parse_config(text, source="r.yaml")
    with pytest.raises(ConfigError, match=r"^r\.yaml:4: cameras\.0\.realsense: realsense settings are for backend realsense or realsense-playback, and this camera's backend is mock"):  # fmt: skip
        parse_config("cameras:\n  - name: a\n    serial: '1'\n    realsense: {emitter: false}\n", source="r.yaml")  # fmt: skip
    with pytest.raises(ConfigError, match=r"^r\.yaml:4: cameras\.0\.backend: backend must be one of mock, realsense, realsense-playback, replay \(got 'kinect'\)$"):  # fmt: skip
        parse_config("cameras:\n  - name: a\n    serial: '1'\n    backend: kinect\n", source="r.yaml")  # fmt: skip
    # errors inside a camera still name the key's own line
    with pytest.raises(ConfigError, match=r"^r\.yaml:5: cameras\.0\.realsense\.open_attempts: "):
        parse_config("cameras:\n  - name: a\n    serial: '1'\n    backend: realsense\n    realsense: {open_attempts: 99}\n", source="r.yaml")  # fmt: skip
