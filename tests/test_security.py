"""The lab's secured Zenoh set-up (deploy/zenoh/), against a real router on loopback.

A router runs `capture_service.router.run_router` on the shipped `deploy/zenoh/router.json5`
(in a thread, on a free port) and clients open real sessions from the shipped role configs;
only the endpoints, and in the refusal cases one credential, are changed. The certificates
come from the shipped `deploy/zenoh/make-certs.sh`. Every refusal is checked next to the same
action succeeding for the identity that is allowed it, so that a set-up that blocks
everything cannot pass.

"Nothing arrived" is asserted only after a positive control crossed the same links after the
forbidden messages (`_arrives`): Zenoh delivers a link's messages of one priority in order,
and the router routes each link's messages in the order they came, so a forbidden message
that the router let through would have arrived before the control did. No fixed sleeps.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from conftest import free_port, wait_until

from capture_service.config import ZenohConfig
from capture_service.errors import ConfigError
from capture_service.router import check_router_config, run_router
from capture_service.transport.keys import Keys
from capture_service.transport.session import build_config, open_session

pytestmark = pytest.mark.skipif(
    shutil.which("openssl") is None,
    reason="openssl is not installed: deploy/zenoh/make-certs.sh needs it to make the certificates",
)

DEPLOY = Path(__file__).resolve().parents[1] / "deploy" / "zenoh"
MOCK = Keys("capture", "mock")  # the rig of capture-host-mock.json5
HFRAME = Keys("capture", "hframe")  # the rig of capture-host.json5

Connect = Callable[..., zenoh.Session]


def _make_certs(out: Path, *args: str) -> None:
    subprocess.run(
        ["sh", str(DEPLOY / "make-certs.sh"), "-o", str(out), *args],
        check=True,
        capture_output=True,
        timeout=60,
    )


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder laid out like a checkout: deploy/zenoh/certs from make-certs.sh and the
    shipped credentials file, where the shipped configs' relative paths resolve; and rogue/:
    certificates of another CA for the same identity names."""
    root = tmp_path_factory.mktemp("lab")
    _make_certs(root / "deploy" / "zenoh" / "certs")
    shutil.copy(DEPLOY / "credentials.txt", root / "deploy" / "zenoh" / "credentials.txt")
    _make_certs(root / "rogue", "-c", "viewer")
    return root


@pytest.fixture
def router(lab: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[int]:
    """The shipped router config serving on a free loopback port; yields the port."""
    monkeypatch.chdir(lab)  # Zenoh opens the configs' relative paths from here
    port = free_port()
    stop, ready = threading.Event(), threading.Event()
    failed: list[BaseException] = []

    def serve() -> None:
        try:
            run_router(DEPLOY / "router.json5", [f"tls/127.0.0.1:{port}"], stop, ready.set)
        except BaseException as exc:
            failed.append(exc)
            ready.set()

    thread = threading.Thread(target=serve, name="test-router", daemon=True)
    thread.start()
    try:
        assert ready.wait(20), "the router did not start"
        assert not failed, f"the router failed: {failed[0]}"
        yield port
    finally:
        stop.set()
        thread.join(20)
    assert not thread.is_alive(), "the router did not stop"


@pytest.fixture
def connect(router: int) -> Iterator[Connect]:
    """connect(role, overrides={key: value}, host="localhost"): a client session opened from
    deploy/zenoh/<role>.json5, connected to the test router; all closed at the end."""
    sessions: list[zenoh.Session] = []

    def open_as(
        role: str, overrides: dict[str, Any] | None = None, host: str = "localhost"
    ) -> zenoh.Session:
        conf = build_config(
            ZenohConfig(), connect=[f"tls/{host}:{router}"], config_file=DEPLOY / f"{role}.json5"
        )
        for key, value in (overrides or {}).items():
            conf.insert_json5(key, json.dumps(value))
        session = open_session(conf)
        sessions.append(session)
        return session

    yield open_as
    for session in sessions:
        session.close()


class Received:
    """Payloads a subscriber got, by key."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._got: list[tuple[str, bytes]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._got.append((str(sample.key_expr), sample.payload.to_bytes()))

    def payloads(self, key: str | None = None) -> set[bytes]:
        with self._lock:
            return {p for k, p in self._got if key is None or k == key}


def _arrives(put: Callable[[bytes], Any], seen: Received, label: bytes, timeout: float = 10) -> bool:  # fmt: skip
    """The positive control: `put(label + b" #n")`, numbered afresh every 0.1 s, until `seen`
    has one of them (each put goes after everything sent before it on the same links)."""
    n = 0

    def sent_and_seen() -> bool:
        nonlocal n
        n += 1
        put(label + b" #%d" % n)
        return any(p.startswith(label) for p in seen.payloads())

    return wait_until(sent_and_seen, timeout, interval=0.1)


def _replies(session: zenoh.Session, key: str, timeout: float = 2.0) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in session.get(key, timeout=timeout) if r.ok is not None]


def _answer(key: str, body: bytes, calls: list[str]) -> Callable[[zenoh.Query], None]:
    # replies under the queryable's own key: a capture host may reply on its rig's keys only
    def reply(query: zenoh.Query) -> None:
        calls.append(str(query.key_expr))
        query.reply(key, body)

    return reply


# --- authentication --------------------------------------------------------------------------


def test_a_wrong_password_is_refused_when_the_session_opens(connect: Connect) -> None:
    viewer = connect("viewer")  # the shipped credentials: accepted
    assert viewer.info.routers_zid(), "the viewer is not connected to the router"

    # the router closes the transport during the handshake, so zenoh.open fails at once
    # (open_session's sentence: "Unable to connect to tls/...")
    refused = {
        "a wrong password": {"transport/auth/usrpwd/password": "not-the-password"},
        "another identity's password": {"transport/auth/usrpwd/password": "change-me-operator"},
        "an unknown user": {"transport/auth/usrpwd/user": "intruder"},
        "no user and password": {
            "transport/auth/usrpwd/user": None,
            "transport/auth/usrpwd/password": None,
        },
    }
    for case, overrides in refused.items():
        with pytest.raises(ConfigError, match=r"Unable to connect to tls/localhost.*: nothing answers there, or it refused this identity; check .* certificate, user and password"):  # fmt: skip
            connect("viewer", overrides)
            pytest.fail(f"{case}: the session opened")


def test_a_certificate_of_another_ca_is_refused(connect: Connect, lab: Path) -> None:
    # the router's certificate names 127.0.0.1 too: a lab may connect by address
    viewer = connect("viewer", host="127.0.0.1")
    assert viewer.info.routers_zid()

    rogue = lab / "rogue"
    refused = {
        # the router checks the client certificate against the lab CA (mutual TLS)
        "a client certificate of another CA": {
            "transport/link/tls/connect_certificate": str(rogue / "viewer.pem"),
            "transport/link/tls/connect_private_key": str(rogue / "viewer.key"),
        },
        # the router requires a client certificate
        "no client certificate": {
            "transport/link/tls/connect_certificate": None,
            "transport/link/tls/connect_private_key": None,
        },
        # the client checks the router's certificate: trusting another CA, it refuses the router
        "a client that trusts another CA": {
            "transport/link/tls/root_ca_certificate": str(rogue / "ca.pem"),
        },
    }
    for case, overrides in refused.items():
        with pytest.raises(ConfigError, match="Unable to connect to tls/localhost"):
            connect("viewer", overrides)
            pytest.fail(f"{case}: the session opened")


@pytest.mark.slow
def test_a_denoise_worker_the_router_refuses_stops_with_one_line(router: int, lab: Path, service_process) -> None:  # fmt: skip
    """`capture-service denoise` with a password, or a certificate, that the router refuses
    gives up after its bound (--wait S) with one line naming the endpoint, exit 2, next to the
    shipped config that the same router lets in (so each refusal is the credential's)."""
    ep = f"tls/localhost:{router}"
    shipped = (DEPLOY / "denoise-host.json5").read_text()
    changed = {
        "wrong-password": ('"change-me-denoise"', '"not-the-password"'),
        "rogue-certificate": ('"deploy/zenoh/certs/denoise.', f'"{lab}/rogue/viewer.'),
    }
    # relative certificate paths resolve from the lab, the router fixture's working directory
    allowed = service_process("denoise", "--zenoh-config", str(DEPLOY / "denoise-host.json5"), "--connect", ep, "--wait", "3")  # fmt: skip
    refused = {}
    for name, (old, new) in changed.items():
        assert shipped.count(old) in (1, 2), name
        config = lab / f"denoise-{name}.json5"
        config.write_text(shipped.replace(old, new))
        refused[name] = service_process("denoise", "--zenoh-config", str(config), "--connect", ep, "--wait", "3")  # fmt: skip
    assert wait_until(lambda: "denoising capture/" in allowed.output, 60), allowed.output
    for name, worker in refused.items():
        assert wait_until(lambda w=worker: "waiting for a capture service" in w.output, 60), worker.output  # fmt: skip
        began = time.monotonic()
        assert worker.wait(30) == 2, (name, worker.output)
        assert time.monotonic() - began <= 3 + 15, name  # the bound, with room for a loaded machine
        # one line in all, also from Zenoh's log, which would repeat its own at every retry
        errors = [line for line in worker.output.splitlines() if "error" in line.lower()]
        assert errors == [
            f"capture-service: error: Unable to connect to {ep} (tried for 3 s): nothing answers "
            "there, or it refused this identity; check that the router runs, and the certificate, "
            "user and password in the Zenoh config (docs/security.md); `--wait` keeps trying"
        ], (name, worker.output)
        assert "Traceback" not in worker.output
    assert allowed.proc.poll() is None, allowed.output  # still connected, denoising
    allowed.stop()
    assert allowed.proc.returncode == 0, allowed.output


# --- access control --------------------------------------------------------------------------


def test_one_identitys_certificate_with_anothers_password_gets_nothing(connect: Connect) -> None:
    operator = connect("operator")
    # the operator's certificate, the viewer's user and password: both are valid, so the
    # session opens, but together they match no identity of the router's rules
    mixed = connect(
        "viewer",
        {
            "transport/link/tls/connect_certificate": "deploy/zenoh/certs/operator.pem",
            "transport/link/tls/connect_private_key": "deploy/zenoh/certs/operator.key",
        },
    )
    assert mixed.info.routers_zid()
    seen_by_operator, seen_by_mixed = Received(), Received()
    _subs = [  # held until the test ends
        operator.declare_subscriber("capture/mock/**", seen_by_operator),
        mixed.declare_subscriber("capture/mock/**", seen_by_mixed),
    ]
    capture = connect("capture-host-mock")

    def delivered() -> bool:
        capture.put(MOCK.status, b"status")
        return b"status" in seen_by_operator.payloads()

    assert wait_until(delivered, 10, interval=0.1)
    for k in range(5):
        capture.put(MOCK.status, b"status %d" % k)
    # the operator has the control sent after them: the router has routed every status put
    # above, and would have sent each to the mixed session's subscription at that time (the
    # mixed session itself may receive nothing at all, so no control can end at it)
    assert _arrives(lambda m: capture.put(MOCK.status, m), seen_by_operator, b"control")
    assert {b"status %d" % k for k in range(5)} <= seen_by_operator.payloads()
    assert not seen_by_mixed.payloads(), "a mixed identity received frames"


def test_a_viewer_cannot_publish_frames_on_a_rig_key(connect: Connect) -> None:
    operator = connect("operator")
    got = Received()
    sub = operator.declare_subscriber(MOCK.depth("cam0", "raw"), got)
    capture = connect("capture-host-mock")
    viewer = connect("viewer")
    key = MOCK.depth("cam0", "raw")

    def capture_delivered() -> bool:
        # session.put goes to the router whether or not it knows of a subscriber, so the
        # viewer's puts below do reach the router: what stops them is the router's ACL
        capture.put(key, b"from capture-mock")
        viewer.put(key, b"from viewer")
        return b"from capture-mock" in got.payloads()

    assert wait_until(capture_delivered, 10, interval=0.1), "the capture host's frames never came"
    info = MOCK.info("cam0")
    calls: list[str] = []
    answers = capture.declare_queryable(info, _answer(info, b'{"name": "cam0"}', calls))
    for _ in range(5):
        viewer.put(key, b"from viewer")
    # the viewer's link: a query it may make, answered, went to the router after its puts ...
    assert wait_until(lambda: _replies(viewer, info, 1.0) == [b'{"name": "cam0"}'], 10)
    # ... and the operator's: the capture host's control on the same key came after them
    assert _arrives(lambda m: capture.put(key, m), got, b"control from capture-mock")
    assert b"from viewer" not in got.payloads(), "a viewer's put was delivered"
    assert b"from capture-mock" in got.payloads()
    answers.undeclare()
    sub.undeclare()


def test_a_viewer_cannot_start_a_recording_the_operator_can(connect: Connect) -> None:
    capture = connect("capture-host-mock")
    calls: list[str] = []
    record_start = MOCK.control("record/start")
    info = MOCK.info("cam0")
    queryables = [
        capture.declare_queryable(record_start, _answer(record_start, b'{"ok": true}', calls)),
        capture.declare_queryable(info, _answer(info, b'{"name": "cam0"}', calls)),
    ]
    operator = connect("operator")
    viewer = connect("viewer")

    # the operator's request reaches the capture host and is answered
    assert wait_until(lambda: _replies(operator, record_start, 1.0) == [b'{"ok": true}'], 10)
    answered = len(calls)
    # a viewer may ask for camera info (so its queries do go through) ...
    assert _replies(viewer, info) == [b'{"name": "cam0"}']
    assert len(calls) == answered + 1
    # ... but its recording request, by name or by wildcard, never reaches the capture host:
    # the router drops it, and the get ends with no reply
    for key in (record_start, "capture/mock/@control/**", "capture/*/@control/record/*"):
        started = time.monotonic()
        assert _replies(viewer, key, timeout=2.0) == [], f"the viewer got a reply on {key}"
        assert time.monotonic() - started < 1.0  # at once, not at the timeout
    assert len(calls) == answered + 1, "a viewer's query reached the recording control"
    # and the operator still can
    assert _replies(operator, record_start) == [b'{"ok": true}']
    for q in queryables:
        q.undeclare()


def test_a_capture_host_cannot_publish_or_answer_for_another_rig(connect: Connect) -> None:
    operator = connect("operator")
    got = Received()
    sub = operator.declare_subscriber("capture/**", got)
    mock = connect("capture-host-mock")
    hframe = connect("capture-host")
    # declared publishers, as the service uses: they send once the router tells them of the
    # operator's subscriber
    mock_raw = mock.declare_publisher(MOCK.depth("cam0", "raw"))
    hframe_raw = hframe.declare_publisher(HFRAME.depth("cam0", "raw"))

    def own_rigs_delivered() -> bool:
        mock_raw.put(b"mock on mock")
        hframe_raw.put(b"hframe on hframe")
        mock.put(HFRAME.depth("cam0", "raw"), b"mock on hframe")
        return got.payloads() >= {b"mock on mock", b"hframe on hframe"}

    assert wait_until(own_rigs_delivered, 10, interval=0.1), (
        "a capture host's own frames never came"
    )
    for _ in range(5):
        mock.put(HFRAME.depth("cam0", "raw"), b"mock on hframe")
        mock.put(HFRAME.status, b"mock on hframe")
    # mock's own rig, on the same link after those, reached the operator
    assert _arrives(mock_raw.put, got, b"control mock on mock")
    assert b"mock on hframe" not in got.payloads(), "rig mock's host published on rig hframe"
    assert got.payloads(HFRAME.depth("cam0", "raw")) == {b"hframe on hframe"}

    # queryables: hframe's own status is answered; mock's host declaring one on hframe's key
    # is refused by the router, so it is never asked
    status = HFRAME.control("status")
    calls_hframe: list[str] = []
    calls_mock: list[str] = []
    queryables = [
        hframe.declare_queryable(status, _answer(status, b"hframe", calls_hframe)),
        mock.declare_queryable(status, _answer(status, b"impostor", calls_mock)),
    ]
    assert wait_until(lambda: b"hframe" in _replies(operator, status, 1.0), 10)
    # the router has taken mock's declaration (had it accepted it) before this control, sent
    # on the same link after it; a query then goes to every queryable the router knows
    assert _arrives(mock_raw.put, got, b"control after the queryable")
    assert _replies(operator, status) == [b"hframe"]
    assert calls_hframe and not calls_mock
    for q in queryables:
        q.undeclare()
    sub.undeclare()


def test_a_denoise_host_reads_raw_and_publishes_denoised_only(connect: Connect) -> None:
    operator = connect("operator")
    viewer = connect("viewer")
    seen_by_operator, seen_by_viewer, seen_by_denoise = Received(), Received(), Received()
    subs = [
        operator.declare_subscriber("capture/**", seen_by_operator),
        viewer.declare_subscriber("capture/mock/**", seen_by_viewer),
    ]
    capture = connect("capture-host-mock")
    denoise = connect("denoise-host")
    denoise_status = Received()
    subs.append(denoise.declare_subscriber("capture/*/*/depth/raw", seen_by_denoise))
    # not allowed: the router refuses the subscription, so nothing is ever sent to it
    subs.append(denoise.declare_subscriber(MOCK.status, denoise_status))
    raw = capture.declare_publisher(MOCK.depth("cam0", "raw"))
    # a declared publisher, as the worker uses: it needs the router to tell it of subscribers
    denoised = denoise.declare_publisher(MOCK.depth("cam0", "denoised"))

    def flowing() -> bool:
        raw.put(b"raw")
        denoised.put(b"denoised")
        capture.put(MOCK.status, b"status")
        return (
            b"raw" in seen_by_denoise.payloads()
            and b"denoised" in seen_by_operator.payloads()
            and {b"raw", b"denoised", b"status"} <= seen_by_viewer.payloads()
        )

    assert wait_until(flowing, 10, interval=0.1), "raw/denoised frames did not flow"
    for _ in range(5):
        denoise.put(MOCK.depth("cam0", "raw"), b"raw from denoise")
        denoise.put(MOCK.status, b"status from denoise")
    # what the denoise host may publish, sent after those, reached both readers
    for seen in (seen_by_operator, seen_by_viewer):
        assert _arrives(denoised.put, seen, b"control denoised")
        assert b"raw from denoise" not in seen.payloads()
        assert b"status from denoise" not in seen.payloads()
    # the capture host's status reached the viewer, not the denoise host (which only sees
    # its own puts, delivered inside its session): the raw frame the capture host sent after
    # it reached the denoise host
    capture.put(MOCK.status, b"status again")
    assert _arrives(raw.put, seen_by_denoise, b"control raw")
    assert wait_until(lambda: b"status again" in seen_by_viewer.payloads(), 10)
    assert not {b"status", b"status again"} & denoise_status.payloads()
    assert b"raw" in seen_by_denoise.payloads()
    # (the sessions close at the end; undeclaring a subscription the router refused makes
    # the router log "Unknown subscriber")


# --- the config check and the router's own errors --------------------------------------------


def test_check_router_config(lab: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(lab)
    credentials = lab / "deploy" / "zenoh" / "credentials.txt"
    credentials.chmod(0o600)
    shipped = check_router_config(DEPLOY / "router.json5")
    # closed as shipped: only the example passwords are left to change
    assert len(shipped) == 1 and "example passwords" in shipped[0], shipped

    open_router = tmp_path / "open.json5"
    open_router.write_text('{ mode: "router", listen: { endpoints: ["tcp/0.0.0.0:7447"] } }')
    warnings = " | ".join(check_router_config(open_router))
    for expected in ("without TLS", "no authentication", "no access control", "multicast"):
        assert expected in warnings, warnings
    loopback = tmp_path / "loopback.json5"
    loopback.write_text('{ mode: "router", listen: { endpoints: ["tcp/127.0.0.1:7447"] } }')
    # on loopback alone it is as closed as the service's default: only multicast is left
    assert [w for w in check_router_config(loopback) if "multicast" not in w] == []


def test_run_router_refuses_a_client_config_and_missing_certificates(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # no deploy/zenoh/certs here
    stop = threading.Event()
    stop.set()  # should it open after all, it returns at once
    with pytest.raises(ConfigError, match='mode is "client", not "router"'):
        run_router(DEPLOY / "viewer.json5", None, stop)
    with pytest.raises(
        ConfigError, match=r"root_ca_certificate: deploy/zenoh/certs/ca\.pem not found"
    ):
        run_router(DEPLOY / "router.json5", [f"tls/127.0.0.1:{free_port()}"], stop)


# --- the service itself ----------------------------------------------------------------------


def test_the_service_behind_the_router_serves_each_identity_what_it_may(router: int, tmp_path: Path) -> None:  # fmt: skip
    from capture_service.client import CaptureClient, ImageMessage
    from capture_service.config import default_mock_config
    from capture_service.service import CaptureService

    hub = [f"tls/localhost:{router}"]
    config = default_mock_config()
    config.denoiser.enabled = False
    config.recorder.directory = tmp_path / "recordings"
    service = CaptureService(config, listen=[], connect=hub, zenoh_config=DEPLOY / "capture-host-mock.json5")  # fmt: skip
    service.start()
    try:
        with CaptureClient(connect=hub, zenoh_config=DEPLOY / "viewer.json5") as viewer:
            raw = viewer.subscribe("capture/mock/cam0/depth/raw", buffer=64)
            assert wait_until(lambda: isinstance(raw.get(timeout=0.2), ImageMessage), 30)
            # a wildcard status request is answered (under the rig's own key)
            assert [s["rig"] for s in viewer.status("*", timeout=5)] == ["mock"]
            refused = viewer.start_recording("mock", "by-viewer", timeout=2)
            assert not refused["ok"] and "no service answered" in refused["error"]
        assert service.status().to_wire()["recorder"]["state"] == "off"
        with CaptureClient(connect=hub, zenoh_config=DEPLOY / "operator.json5") as operator:
            assert [s["rig"] for s in operator.status(timeout=5)] == ["mock"]
            started = operator.start_recording("mock", "by-operator", timeout=10)
            assert started["ok"], started
            assert wait_until(
                lambda: service.status().to_wire()["recorder"]["sets_written"] > 0, 30
            )
            assert operator.stop_recording("mock")["ok"]
    finally:
        service.close()
    assert (tmp_path / "recordings" / "by-operator" / "sets.jsonl").exists()
    assert not (tmp_path / "recordings" / "by-viewer").exists()
