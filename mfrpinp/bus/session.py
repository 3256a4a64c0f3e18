"""Zenoh session factory: the only place that turns our config into a ``zenoh.Config``."""

from __future__ import annotations

import json

import zenoh

from mfrpinp.config import ZenohConfig


def zenoh_config(zc: ZenohConfig) -> zenoh.Config:
    """Translate :class:`ZenohConfig` into a Zenoh config.

    Multicast scouting is off unless asked for: bridge networks and CI runners drop multicast,
    and silent discovery of a developer's other sessions makes tests flaky. Endpoints are
    always explicit.
    """
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(zc.mode))
    conf.insert_json5("connect/endpoints", json.dumps(list(zc.connect)))
    conf.insert_json5("listen/endpoints", json.dumps(list(zc.listen)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(zc.multicast_scouting))
    if zc.mode != "router":
        # Keep retrying the router instead of failing at start: services may start first.
        conf.insert_json5("connect/timeout_ms", "-1")
        conf.insert_json5("connect/exit_on_failure", "false")
    return conf


def open_session(zc: ZenohConfig) -> zenoh.Session:
    """Open a session; the caller must ``close()`` it (a leaked session hangs interpreter exit)."""
    return zenoh.open(zenoh_config(zc))
