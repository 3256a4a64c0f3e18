"""A Zenoh router in a Python process (``mfrpinp router``); zenohd does the same in docker."""

from __future__ import annotations

import logging
import signal
import threading

from mfrpinp.bus.session import open_session
from mfrpinp.config import Config

log = logging.getLogger(__name__)


def run_router(cfg: Config, listen: list[str]) -> int:
    """Listen on ``listen`` until SIGINT/SIGTERM; route between clients. Returns the exit code."""
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    zc = cfg.zenoh.model_copy(update={"mode": "router", "listen": tuple(listen), "connect": ()})
    try:
        session = open_session(zc)
    except Exception as exc:  # noqa: BLE001 - zenoh raises ZError; report it plainly
        log.error("cannot start router on %s: %s (is another router running there?)", listen, exc)
        return 1
    log.info("router listening on %s", ", ".join(listen))
    try:
        stop.wait()
    finally:
        session.close()
    return 0
