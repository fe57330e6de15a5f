"""Opening Zenoh sessions with the service's secure defaults."""

from __future__ import annotations

import errno
import json
import logging
import os
import re
import socket
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh

from capture_service.config import ZenohConfig
from capture_service.errors import ConfigError

__all__ = [
    "ABSENT_OR_REFUSED",
    "DEFAULT_ENDPOINT",
    "UnreachableError",
    "build_config",
    "check_listen_ports",
    "client_settings",
    "config_value",
    "endpoints",
    "exposure_warnings",
    "init_zenoh_logging",
    "open_session",
    "port_listened_on",
    "shm_pool_bytes",
]

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
_logging_ready = False


def init_zenoh_logging(default: str = "error") -> None:
    """Zenoh's own log (to stderr) with the `default` filter unless RUST_LOG is set; only the
    first call in a process counts (open_session makes it with "error")."""
    global _logging_ready
    if not _logging_ready:
        zenoh.init_log_from_env_or(default)
        _logging_ready = True


def build_config(
    settings: ZenohConfig,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    config_file: Path | None = None,
) -> zenoh.Config:
    """A Zenoh config from the service settings; `listen`/`connect` override the endpoints.

    With a Zenoh config file (here or in the settings) that file is used as is: it is the
    operator's full control over Zenoh, only the endpoints given on the command line still apply.
    """
    path = config_file or settings.config_file
    if path is not None:
        try:
            conf = zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises its own ZError for parse errors
            if not Path(path).exists():
                raise ConfigError(f"{path}: Zenoh config file not found") from None
            # zenoh's parser reports on several lines and names its own source file: keep the gist
            detail = re.sub(r"\s+at /\S+", "", " ".join(str(exc).split()))
            raise ConfigError(f"{path}: invalid Zenoh config: {detail}") from None
    else:
        conf = zenoh.Config()
        _insert(conf, "mode", settings.mode)
        _insert(conf, "scouting/multicast/enabled", settings.multicast_scouting)
        _insert(conf, "scouting/gossip/enabled", settings.multicast_scouting)
        _insert(conf, "transport/shared_memory/enabled", settings.shared_memory)
        # the publishers put frames in shared memory themselves (transport/shm.py): Zenoh's
        # own copying into its pool waits when a reader holds the pool, which stalls capture
        _insert(conf, "transport/shared_memory/transport_optimization/enabled", False)
        _insert(conf, "listen/endpoints", list(settings.listen))
        _insert(conf, "connect/endpoints", list(settings.connect))
    if listen is not None:
        _insert(conf, "listen/endpoints", list(listen))
    if connect is not None:
        _insert(conf, "connect/endpoints", list(connect))
    return conf


_LOOPBACK_HOSTS = ("127.", "[::1]", "localhost")


def shm_pool_bytes(conf: zenoh.Config, settings: ZenohConfig) -> int | None:
    """The shared-memory pool a session's publishers allocate their frames in
    (`zenoh.shm_pool_mb`): none when the effective config `conf` turns shared memory off (a
    Zenoh config file may)."""
    enabled = config_value(conf, "transport/shared_memory/enabled")
    return settings.shm_pool_mb << 20 if enabled else None


def config_value(conf: zenoh.Config, key: str) -> Any:
    """A value of an effective Zenoh config as plain data; None when unset, or a key this
    Zenoh version does not know."""
    try:
        return json.loads(conf.get_json(key) or "null")
    except Exception:
        return None


def endpoints(conf: zenoh.Config, kind: str) -> list[str]:
    """The `listen` or `connect` endpoints the config's session uses: Zenoh's defaults give
    one list per mode, of which the session's own mode counts."""
    value = config_value(conf, f"{kind}/endpoints")
    if isinstance(value, dict):
        value = value.get(config_value(conf, "mode") or "peer") or []
    return [str(ep) for ep in value or []]


def _port_in_use(endpoint: str) -> ConfigError:
    return ConfigError(
        f"cannot listen on {endpoint}: the port is in use (is a capture service "
        "already running?); stop that process or pick another --listen endpoint"
    )


def exposure_warnings(conf: zenoh.Config) -> list[str]:
    """What in an effective Zenoh config reaches beyond this host: listeners on other
    interfaces, and multicast scouting. A hand-written Zenoh config file can bring either."""
    warnings = []
    # an empty list listens nowhere (measured with Zenoh 1.x: no socket); nothing to warn of
    for ep in endpoints(conf, "listen"):
        host = ep.split("/", 1)[-1].rsplit(":", 1)[0]
        if not host.startswith(_LOOPBACK_HOSTS):
            warnings.append(f"listening on {ep}: reachable from other hosts")
    multicast = config_value(conf, "scouting/multicast/enabled")
    if multicast is not False:
        warnings.append("multicast scouting is on: the service announces itself on the network")
    return warnings


def client_settings(
    connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None,
    mode: str = "peer",
) -> ZenohConfig:
    """Settings for a client tool: connect to the local service unless told otherwise."""
    return ZenohConfig(
        mode=mode,
        listen=list(listen or []),
        connect=list(connect) if connect is not None else [DEFAULT_ENDPOINT],
    )


def _insert(conf: zenoh.Config, key: str, value: object) -> None:
    try:
        conf.insert_json5(key, json.dumps(value))
    except Exception as exc:
        raise ConfigError(f"zenoh setting {key} = {value!r} was refused: {exc}") from None


def check_listen_ports(conf: zenoh.Config) -> None:
    """Fail at once on a TCP listen port another program listens on, before the seconds of
    loading a model and preparing cameras (Zenoh would refuse it only when the session opens).
    """
    for ep in endpoints(conf, "listen"):
        proto, _, rest = ep.partition("/")
        host, _, port = rest.split("#", 1)[0].rpartition(":")
        if proto != "tcp" or not port.isdigit() or int(port) == 0:
            continue
        if port_listened_on(host.strip("[]"), int(port)):
            raise _port_in_use(ep)


def port_listened_on(host: str, port: int) -> bool:
    """Whether a socket listens on TCP `host:port`, so that a listener of ours would be refused.

    The probe binds with SO_REUSEADDR, as Zenoh's own listener does: the connections a previous
    run closed stay in TIME_WAIT on the port for up to a minute, and a plain bind is refused
    through them although nothing listens, where Zenoh's bind is not (a restart right after a
    stop). On Linux such a bind is still refused while a listener holds the port, also one on
    the wildcard address. Not on Windows, where SO_REUSEADDR would take over a listener's port.
    Any other failure (an address not on this host, ...) is left to Zenoh's own message.
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        if os.name == "posix":
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, port))
        except OSError as exc:
            return exc.errno == errno.EADDRINUSE
    return False


# what a client is told when it cannot open its session: Zenoh reports a router that refuses
# this session's certificate or password exactly like one that is not up
ABSENT_OR_REFUSED = (
    "nothing answers there, or it refused this identity; check that the router runs, and the "
    "certificate, user and password in the Zenoh config (docs/security.md)"
)


class UnreachableError(ConfigError):
    """No endpoint of the session answered, or one refused it (Zenoh cannot tell which);
    `where` names the endpoints it tried."""

    def __init__(self, where: str, message: str) -> None:
        super().__init__(message)
        self.where = where


def _has_identity(conf: zenoh.Config, endpoints: list[str]) -> bool:
    """Whether the session presents credentials: a user name, or TLS to the endpoints."""
    user = config_value(conf, "transport/auth/usrpwd/user")
    return bool(user) or any(ep.startswith(("tls/", "quic/")) for ep in endpoints)


def open_session(conf: zenoh.Config) -> zenoh.Session:
    """`zenoh.open`, its errors turned into one plain sentence (no Rust source paths)."""
    init_zenoh_logging()
    try:
        return zenoh.open(conf)
    except Exception as exc:
        msg = re.sub(r"\s+at /\S+\.rs:\d+\.?", "", " ".join(str(exc).split()))
        busy = re.search(r"bound to (\S+?):? \[", msg)
        if busy and ("Address already in use" in msg or "AddrInUse" in msg):
            raise _port_in_use(busy.group(1)) from None
        unreachable = re.search(r"Unable to connect to any of \[(.*)\]", msg)
        if unreachable:
            found = re.findall(r"(?:tcp|udp|tls|quic|ws|unixsock-stream)/[^\s\])]+", unreachable.group(1))  # fmt: skip
            where = ", ".join(found) if found else unreachable.group(1)
            if _has_identity(conf, found):
                # a router that refuses a certificate or a password closes the connection
                # during the handshake, which Zenoh reports exactly like nobody listening
                raise UnreachableError(
                    where, f"Unable to connect to {where}: {ABSENT_OR_REFUSED}"
                ) from None
            raise UnreachableError(
                where,
                f"Unable to connect to {where}: no capture service answers there; start "
                "`capture-service run` first, or point --connect at it",
            ) from None
        raise ConfigError(f"cannot open the Zenoh session: {msg}") from None
