"""The command line: clear messages and exit codes for bad input, no tracebacks."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest
from conftest import endpoint, free_port


def run_cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "capture_service", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_unknown_config_key_exits_non_zero_with_one_message(tmp_path):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("rig: lab\ncameras:\n  - {name: cam0, serial: '1', colour: red}\n")
    result = run_cli("run", "--config", str(cfg), "--duration", "1")
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert lines == [
        f"capture-service: error: {cfg}:3: unknown key 'colour'; remove it or check its spelling (allowed in cameras.0: name, serial, backend, width, height, fps, sync_role, preset, color, mock)"
    ]


def test_missing_config_file(tmp_path):
    result = run_cli("run", "--config", str(tmp_path / "absent.yaml"))
    assert result.returncode == 2
    assert "absent.yaml: config file not found" in result.stderr
    assert "Traceback" not in result.stderr


def test_malformed_yaml(tmp_path):
    cfg = tmp_path / "broken.yaml"
    cfg.write_text("rig: [unclosed\n")
    result = run_cli("run", "--config", str(cfg))
    assert result.returncode == 2
    assert f"{cfg}:2: invalid YAML" in result.stderr
    assert "Traceback" not in result.stderr


def beyond_starting(stderr: str) -> list[str]:
    """stderr's lines after `run`'s starting line (logged once the config holds)."""
    lines = stderr.strip().splitlines()
    if lines and " starting: " in lines[0]:
        lines = lines[1:]
    return lines


@pytest.mark.parametrize("where", ["before", "after"])
def test_debug_anywhere_shows_the_traceback_and_keeps_the_exit_status(tmp_path, where):
    args = ["run", "--config", str(tmp_path / "absent.yaml")]
    result = run_cli(*(["--debug", *args] if where == "before" else [*args, "--debug"]))
    assert result.returncode == 2
    assert "Traceback" in result.stderr and "absent.yaml" in result.stderr.splitlines()[-1]


def attached_serials() -> list[str]:
    """The RealSense cameras on this host: the tests below hold with or without them."""
    from capture_service.sources.realsense.sdk import load_sdk

    rs = load_sdk()
    return [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]


def test_devices_says_plainly_what_is_attached():
    serials = attached_serials()
    result = run_cli("devices")
    assert result.returncode == 0
    if serials:
        assert re.match(rf"{len(serials)} RealSense cameras? attached \(librealsense 2\.", result.stdout)  # fmt: skip
        assert all(s in result.stdout for s in serials)
    else:
        assert result.stdout.startswith("No RealSense camera attached (librealsense 2.")
        assert "udev rules" in result.stdout and "mock rig" in result.stdout
    as_json = run_cli("devices", "--json")
    assert as_json.returncode == 0
    assert sorted(d["serial"] for d in json.loads(as_json.stdout)) == sorted(serials)


def test_record_explains_what_it_can_record(tmp_path):
    result = run_cli("record", str(tmp_path / "a.db3"), "--serial", "123")
    assert result.returncode == 2 and "--raw-sdk" in result.stderr
    result = run_cli("record", str(tmp_path / "a.bag"), "--serial", "123", "--raw-sdk")
    assert result.returncode == 2 and "only .db3" in result.stderr
    result = run_cli("record", str(tmp_path / "a.db3"), "--serial", "123", "--raw-sdk")
    assert result.returncode == 2
    assert re.search(r"no RealSense with serial 123 is attached \(attached: [^)]*\)", result.stderr)  # fmt: skip
    assert "Traceback" not in result.stderr


def test_status_without_a_service_says_so():
    port = free_port()
    result = run_cli("status", "--connect", endpoint(port), "--timeout", "0.5")
    assert result.returncode == 1
    assert f"no capture service answered on {endpoint(port)}" in result.stderr


def test_an_absent_camera_names_the_camera_and_the_fix(tmp_path):
    cfg = tmp_path / "rs.yaml"
    cfg.write_text(
        f"zenoh: {{listen: ['{endpoint(free_port())}']}}\ncameras:\n  - {{name: front, serial: '123', backend: realsense}}\n"
    )
    result = run_cli("run", "--config", str(cfg), "--duration", "1")
    assert result.returncode == 2
    (error,) = beyond_starting(result.stderr)
    # whatever is attached to this host (no camera has serial 123)
    assert re.fullmatch(
        r"capture-service: error: camera front: no RealSense with serial 123 is attached "
        r"\(attached: [^)]*\); fix the serial in the config, or run `capture-service devices`",
        error,
    ), error


def test_port_in_use_is_one_clear_message(service_process):
    from conftest import wait_until

    from capture_service.client import CaptureClient

    port = free_port()
    first = service_process("run", "--duration", "30", "--listen", endpoint(port))
    with CaptureClient(connect=[endpoint(port)]) as client:
        assert wait_until(lambda: bool(client.status("mock", timeout=0.5)), 30)
    result = run_cli("run", "--duration", "1", "--listen", endpoint(port))
    first.stop()
    assert result.returncode == 2
    (error,) = [line for line in result.stderr.splitlines() if "error" in line]
    assert f"cannot listen on {endpoint(port)}: the port is in use" in error
    assert "--listen" in error and ".rs" not in error and len(error) < 220
    assert "Traceback" not in result.stderr


def test_invalid_zenoh_config_file_is_one_line(tmp_path):
    bad = tmp_path / "zenoh.json5"
    bad.write_text('{ mode: "peer", listen: ')
    result = run_cli("run", "--duration", "1", "--zenoh-config", str(bad))
    assert result.returncode == 2
    (error,) = beyond_starting(result.stderr)
    assert error.startswith(f"capture-service: error: {bad}: invalid Zenoh config")


def test_run_attached_without_cameras_says_so():
    if attached_serials():
        pytest.skip("cameras are attached here (test_realsense runs them)")
    result = run_cli("run", "--attached", "--duration", "1")
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        "capture-service: error: --attached: no RealSense camera attached (`capture-service "
        "devices` says more); run without --attached for the mock rig"
    ]


def test_no_colour_codes_in_piped_output(tmp_path):
    # Rerun's Rust logger warns about the footer-less .rrd; in a pipe it must not colour it
    result = run_cli(
        "run", "--duration", "2", "--no-denoise", "--listen", endpoint(free_port()),
        "--rerun", f"save={tmp_path / 'run.rrd'}",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "write_footer" in result.stderr  # the line is there
    assert "\x1b" not in result.stderr + result.stdout


def test_record_refuses_what_it_cannot_do_in_one_line(tmp_path):
    cases = [
        (["record", "info"], "record info needs the recording's folder"),
        (["record", "info", str(tmp_path)], "is not a recording: it has no session.json"),
        (["record", "/proc/no-such-dir/rec", "--duration", "1"], "cannot record to /proc/no-such-dir/rec"),
        (["record", str(tmp_path / "r"), "--every", "0"], "record --every"),
        (["record", str(tmp_path / "r"), "--serial", "123"], "--raw-sdk"),
    ]  # fmt: skip
    for args, message in cases:
        result = run_cli(*args)
        assert result.returncode == 2, (args, result.stderr)
        (error,) = beyond_starting(result.stderr)
        assert error.startswith("capture-service: error: ") and message in error, (args, error)
