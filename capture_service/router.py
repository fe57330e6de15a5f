"""A Zenoh router for a multi-host lab, and a check of its config for what leaves it open.

One router joins the lab's hosts: every capture host, denoise worker, operator and viewer
connects to it in client mode, so its TLS, authentication and access-control settings see
every message (`deploy/zenoh/router.json5`, `docs/security.md`).

    stop = threading.Event()
    run_router(Path("deploy/zenoh/router.json5"), None, stop)   # until stop.set()

    for warning in check_router_config(Path("deploy/zenoh/router.json5")):
        print(warning)

Relative paths inside a Zenoh config (certificates, the credentials file) are opened by Zenoh
from the current working directory, not from the config file's folder; the checks here look
them up the same way.
"""

from __future__ import annotations

import logging
import os
import stat
import threading
from collections.abc import Callable
from pathlib import Path

import zenoh

from capture_service.config import ZenohConfig
from capture_service.errors import ConfigError
from capture_service.transport.session import build_config, config_value, endpoints, open_session
from capture_service.waiting import wait_handling_signals

__all__ = ["check_router_config", "run_router"]

log = logging.getLogger(__name__)

# the files a router config may name, by config key: checked before Zenoh opens them, so that a
# missing one is a sentence naming the key and the folder it was looked for in
_FILE_KEYS = (
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/listen_private_key",
    "transport/auth/usrpwd/dictionary_file",
)
_ENCRYPTED = ("tls", "quic")
# transports that never leave the host, whatever address they name
_LOCAL_ONLY = ("unixsock-stream", "unixpipe")
_LOOPBACK_HOSTS = ("127.", "[::1]", "localhost")
# the passwords deploy/zenoh/credentials.txt ships with
_EXAMPLE_PASSWORD_PREFIX = "change-me"


def run_router(
    config_file: Path | None,
    listen: list[str] | None,
    stop: threading.Event,
    ready: Callable[[], None] | None = None,
) -> None:
    """Serve as the lab's Zenoh router until `stop` is set.

    `config_file`: a Zenoh JSON5 config with `mode: "router"`, used as is (TLS, usrpwd,
    access_control: see `deploy/zenoh/router.json5`); without one, a router with the service's
    defaults (loopback only, no multicast scouting). `listen` replaces the config's listen
    endpoints. What `check_router_config` finds is logged as warnings; the endpoints and every
    client that connects or leaves (with its certificate's common name) are logged at info.
    `ready` is called once the router accepts connections.

    Raises ConfigError (one sentence naming the file and the fix) for a config that cannot be
    read, is not a router's, names a file that does not exist, or that Zenoh refuses.
    """
    conf = build_config(ZenohConfig(mode="router"), listen=listen, config_file=config_file)
    where = str(config_file) if config_file is not None else "the router"
    mode = config_value(conf, "mode") or "peer"
    if mode != "router":
        raise ConfigError(
            f'{where}: mode is "{mode}", not "router"; this is a client\'s or peer\'s config '
            '(set mode: "router", or give the router\'s config, deploy/zenoh/router.json5)'
        )
    missing = _missing_files(conf)
    if missing:
        raise ConfigError(f"{where}: {missing[0]}")
    for warning in _warnings(conf):
        log.warning("%s: %s", where, warning)
    session = open_session(conf)
    try:
        # every connection, with the identity its TLS certificate gives it: the router's
        # log is the one place that sees who is on the lab's network
        links = session.info.declare_link_events_listener(_log_link)
        try:
            listening = endpoints(conf, "listen")
            log.info(
                "Zenoh router %s listening on %s",
                session.zid(),
                ", ".join(listening) if listening else "no endpoint (it only connects out)",
            )
            if ready is not None:
                ready()
            wait_handling_signals(stop)
        finally:
            links.undeclare()
    finally:
        session.close()
        log.info("Zenoh router stopped")


def check_router_config(path: Path | str) -> list[str]:
    """What in a router's Zenoh config leaves the lab open, one sentence each; [] if nothing.

    Warns of: listeners beyond loopback without TLS; where it listens beyond loopback, TLS
    without client certificates, no user/password authentication, no access control (or one
    that allows by default), a credentials file others on the host can read or that still
    holds the example passwords; and always of multicast scouting, the admin space, files it
    names that do not exist, and a config that is not a router's. Raises ConfigError when the
    file cannot be read.
    """
    conf = build_config(ZenohConfig(mode="router"), config_file=Path(path))
    warnings = []
    mode = config_value(conf, "mode") or "peer"
    if mode != "router":
        warnings.append(f'mode is "{mode}", not "router": this is not a router\'s config')
    return warnings + _missing_files(conf) + _warnings(conf)


# --- the checks ----------------------------------------------------------------------------


def _warnings(conf: zenoh.Config) -> list[str]:
    warnings = []
    listening = endpoints(conf, "listen")
    mtls = config_value(conf, "transport/link/tls/enable_mtls") is True
    dictionary = config_value(conf, "transport/auth/usrpwd/dictionary_file")
    exposed = [ep for ep in listening if not _is_local(ep)]
    for ep in exposed:
        if _protocol(ep) not in _ENCRYPTED:
            warnings.append(
                f"listening on {ep} without TLS: other hosts can connect, and everything "
                "(frames, passwords) crosses the network unencrypted; listen on tls/... instead"
            )
    tls_exposed = [ep for ep in exposed if _protocol(ep) in _ENCRYPTED]
    if tls_exposed and not mtls:
        warnings.append(
            f"{', '.join(tls_exposed)}: TLS without client certificates "
            "(transport/link/tls/enable_mtls is not true): the router does not check who connects"
        )
    # a router on loopback alone is as closed as the service's own default: only the
    # checks of who may connect, and what they may do, need other hosts to matter
    if not exposed:
        return warnings + _announce_warnings(conf)
    if dictionary is None:
        if mtls:
            warnings.append(
                "no user/password authentication (transport/auth/usrpwd/dictionary_file): a "
                "client certificate alone is enough to connect"
            )
        else:
            warnings.append(
                "no authentication: neither client certificates (transport/link/tls/enable_mtls) "
                "nor passwords (transport/auth/usrpwd/dictionary_file); any host that reaches "
                "the router may connect"
            )
    else:
        warnings.extend(_credentials_warnings(Path(str(dictionary))))
    if config_value(conf, "access_control/enabled") is not True:
        warnings.append(
            "no access control (access_control/enabled is not true): every client that "
            "connects may publish on any key, including a rig's frames, and start recordings"
        )
    elif config_value(conf, "access_control/default_permission") == "allow":
        warnings.append(
            'access_control/default_permission is "allow": a client may do everything that '
            'no rule denies; use "deny" and allow what each identity needs'
        )
    return warnings + _announce_warnings(conf)


def _announce_warnings(conf: zenoh.Config) -> list[str]:
    warnings = []
    # Zenoh's own default (null) is on
    if config_value(conf, "scouting/multicast/enabled") is not False:
        warnings.append(
            "multicast scouting is on (scouting/multicast/enabled): the router announces "
            "itself on the local network"
        )
    if config_value(conf, "adminspace/enabled") is True:
        warnings.append(
            "the admin space is on (adminspace/enabled): clients may query the router's "
            "state and, with write permission, change its config"
        )
    return warnings


def _credentials_warnings(path: Path) -> list[str]:
    try:
        text = path.read_text()
        mode = path.stat().st_mode
    except OSError:
        return []  # reported by _missing_files, or by Zenoh when it opens the file
    warnings = []
    if mode & (stat.S_IRGRP | stat.S_IROTH):
        warnings.append(f"{path}: readable by other users of this host; chmod 600 {path}")
    # Zenoh's format: one `user:password` a line, no comments
    examples = [
        user.strip()
        for user, _, password in (line.partition(":") for line in text.splitlines())
        if password.strip().startswith(_EXAMPLE_PASSWORD_PREFIX)
    ]
    if examples:
        warnings.append(
            f"{path}: the example passwords are still set for {', '.join(examples)}; set new "
            "ones here and in each host's config (docs/security.md, rotating credentials)"
        )
    return warnings


def _missing_files(conf: zenoh.Config) -> list[str]:
    missing = []
    for key in _FILE_KEYS:
        value = config_value(conf, key)
        if value is None:
            continue
        path = Path(str(value))
        if not path.is_file():
            where = "" if path.is_absolute() else f" (relative paths are taken from {os.getcwd()})"
            fix = (
                "make the certificates with deploy/zenoh/make-certs.sh"
                if "tls" in key
                else "write one `user:password` line per identity"
            )
            missing.append(f"{key}: {path} not found{where}; {fix}")
    return missing


def _protocol(endpoint: str) -> str:
    return endpoint.split("/", 1)[0]


def _is_local(endpoint: str) -> bool:
    if _protocol(endpoint) in _LOCAL_ONLY:
        return True
    address = endpoint.split("/", 1)[-1].split("?", 1)[0].split("#", 1)[0]
    host = address.rsplit(":", 1)[0]
    return host.startswith(_LOOPBACK_HOSTS)


def _log_link(event: zenoh.LinkEvent) -> None:
    # runs on a Zenoh thread: log and return
    link = event.link
    who = link.auth_identifier or "no certificate"
    if event.kind == zenoh.SampleKind.PUT:
        log.info("connected: %s (%s) from %s", who, link.zid, link.dst)
    else:
        log.info("disconnected: %s (%s) from %s", who, link.zid, link.dst)
