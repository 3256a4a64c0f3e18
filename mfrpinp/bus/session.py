"""Zenoh session factory: the only place that turns our config into a ``zenoh.Config``; and the
bounded close every process uses to end its session."""

from __future__ import annotations

import faulthandler
import json
import logging
import sys
import threading
from collections.abc import Callable
from pathlib import Path

import zenoh

from mfrpinp.config import ConfigError, ZenohConfig

log = logging.getLogger(__name__)


def _read(field: str, path: str) -> str:
    """Read a file named by ``zenoh.<field>``; a missing file is a config error naming it."""
    try:
        return Path(path).read_text()
    except OSError as exc:
        raise ConfigError(f"zenoh.{field}: cannot read {path}: {exc.strerror}") from None


def _need(field: str, path: str) -> str:
    """Zenoh reads these files itself; check them first so the error names our field."""
    if not Path(path).is_file():
        raise ConfigError(f"zenoh.{field}: no such file {path}")
    return path


def zenoh_config(zc: ZenohConfig) -> zenoh.Config:
    """Translate :class:`ZenohConfig` into a Zenoh config.

    Multicast scouting is off unless asked for: bridge networks and CI runners drop multicast,
    and silent discovery of a developer's other sessions makes tests flaky. Endpoints are
    always explicit.

    Security (the split deployment): ``tls_root_ca`` is the CA every TLS peer must be signed
    by; ``tls_cert``/``tls_key`` make the link mutual TLS, on both the listening and the
    connecting side (a router does both), and their common name is this node's identity in the
    peer's access control. ``user``/``password_file`` authenticate this node with usrpwd;
    ``users_file`` makes a listener demand it. ``access_control_file`` is a JSON5 file holding
    Zenoh's ``access_control`` object (rules, subjects, policies).

    Raises:
        ConfigError: a named file is missing or unreadable, or the access control is invalid.
    """
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(zc.mode))
    conf.insert_json5("connect/endpoints", json.dumps(list(zc.connect)))
    conf.insert_json5("listen/endpoints", json.dumps(list(zc.listen)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(zc.multicast_scouting))
    if zc.mode != "router" or zc.connect:
        # Keep retrying instead of failing at start: services may start before their router, a
        # robot router before the workstation is reachable; a lost link is dialled again too.
        conf.insert_json5("connect/timeout_ms", "-1")
        conf.insert_json5("connect/exit_on_failure", "false")
        retry = {
            "period_init_ms": min(250, zc.reconnect_max_ms),
            "period_max_ms": zc.reconnect_max_ms,
            "period_increase_factor": 2,
        }
        conf.insert_json5("connect/retry", json.dumps(retry))
    conf.insert_json5("transport/link/tx/lease", json.dumps(zc.lease_ms))
    conf.insert_json5(  # [µs]; see ZenohConfig.drop_wait_ms
        "transport/link/tx/queue/congestion_control/drop/wait_before_drop",
        json.dumps(round(zc.drop_wait_ms * 1000)),
    )
    tls = "transport/link/tls/"
    if zc.tls_root_ca is not None:
        conf.insert_json5(
            tls + "root_ca_certificate", json.dumps(_need("tls_root_ca", zc.tls_root_ca))
        )
        conf.insert_json5(tls + "verify_name_on_connect", json.dumps(zc.tls_verify_name))
    if zc.tls_cert is not None and zc.tls_key is not None:
        cert, key = _need("tls_cert", zc.tls_cert), _need("tls_key", zc.tls_key)
        for side in ("listen", "connect"):
            conf.insert_json5(f"{tls}{side}_certificate", json.dumps(cert))
            conf.insert_json5(f"{tls}{side}_private_key", json.dumps(key))
        conf.insert_json5(tls + "enable_mtls", "true")
    usrpwd = "transport/auth/usrpwd/"
    if zc.user is not None and zc.password_file is not None:
        password = _read("password_file", zc.password_file).strip()
        if not password:
            raise ConfigError(f"zenoh.password_file: {zc.password_file} is empty")
        conf.insert_json5(usrpwd + "user", json.dumps(zc.user))
        conf.insert_json5(usrpwd + "password", json.dumps(password))
    if zc.users_file is not None:
        conf.insert_json5(
            usrpwd + "dictionary_file", json.dumps(_need("users_file", zc.users_file))
        )
    if zc.access_control_file is not None:
        text = _read("access_control_file", zc.access_control_file)
        try:
            conf.insert_json5("access_control", text)
        except zenoh.ZError as exc:
            raise ConfigError(
                f"zenoh.access_control_file: {zc.access_control_file} is not a valid "
                f"access_control object: {exc}"
            ) from None
    return conf


def open_session(zc: ZenohConfig) -> zenoh.Session:
    """Open a session; the caller must ``close()`` it (a leaked session hangs interpreter exit)."""
    return zenoh.open(zenoh_config(zc))


def close_within(close: Callable[[], None], timeout_s: float, what: str) -> bool:
    """Run ``close`` on a daemon thread and wait for it at most ``timeout_s`` seconds.

    Returns False when it did not end in time: every thread's stack is then written to stderr
    (where it hangs) and the close is left running, so that a transport that hangs cannot keep
    a process past its launcher's grace period. ``what`` names it in the log.
    """
    closer = threading.Thread(target=close, name=f"{what}-close", daemon=True)
    closer.start()
    closer.join(timeout_s)
    if not closer.is_alive():
        return True
    log.error(
        "%s did not close within %.1f s (zenoh.close_timeout_s); every thread's stack follows "
        "on stderr; going on without it",
        what,
        timeout_s,
    )
    faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
    return False
