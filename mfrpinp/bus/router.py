"""A Zenoh router in a Python process (``mfrpinp router``); zenohd does the same in docker."""

from __future__ import annotations

import logging
import signal
import threading

import zenoh

from mfrpinp.bus.session import close_within, open_session
from mfrpinp.bus.teardown import exit_process
from mfrpinp.config import Config, ConfigError

log = logging.getLogger(__name__)


def run_router(cfg: Config, listen: list[str], connect: list[str] | None = None) -> int:
    """Listen on ``listen`` until SIGINT/SIGTERM; route between clients. Returns the exit code.

    ``connect``: other routers to join (the robot's router dials the workstation's); the link
    is retried for ever and re-dialled after a partition. TLS, usrpwd and access control come
    from ``cfg.zenoh`` (see :func:`mfrpinp.bus.session.zenoh_config`).
    """
    # Zenoh's own log (link lost, dialled, established) only when RUST_LOG asks for it.
    zenoh.try_init_log_from_env()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    zc = cfg.zenoh.model_copy(
        update={"mode": "router", "listen": tuple(listen), "connect": tuple(connect or ())}
    )
    try:
        session = open_session(zc)
    except ConfigError as exc:
        log.error("cannot start router: %s", exc)
        return 2
    except Exception as exc:  # noqa: BLE001 - zenoh raises ZError; report it plainly
        log.error("cannot start router on %s: %s (is another router running there?)", listen, exc)
        return 1
    log.info(
        "router listening on %s%s%s",
        ", ".join(listen),
        f", joining {', '.join(connect)}" if connect else "",
        ", access control on" if zc.access_control_file else "",
    )
    try:
        stop.wait()
    finally:
        # A router holds no state; a close that hangs (clients vanishing mid-close) must not
        # keep the process alive until something SIGKILLs it.
        if not close_within(session.close, zc.close_timeout_s, "the router's session"):
            exit_process(0)
    return 0
