"""Watch a running deployment's bus and print what flows, one JSON line every ``--every`` s.

Used by tests/compose_run.py (scripts/compose-test): on the host through the laptop router's
published port, or inside a robot container (``docker exec -i CID python - ARGS < this file``)
where no port is published. Standard library and mfrpinp only: it runs in the project image.

Each line: ``t`` (this probe's monotonic clock [s]), ``counts`` (key suffix -> valid messages),
``errors`` (key suffix -> {decode error kind -> n}, e.g. ``non_finite``; keys in ``CHECKED``
and health are decoded, sensor keys only counted), ``est`` (estimates
received), ``est_last`` (arrival of the latest estimate [s], probe clock), ``gaps`` (silences
between estimates over 0.5 s so far: [end of the silence, its length] in s), ``model_version`` and
``quantile_version`` (the largest in estimates), ``weights_version`` (largest Weights.version),
``trainer`` (the latest trainer Health's counters: ``resumed``, ``buffer``, ``buffer_lf``...),
``health`` (service -> its latest Health counters: ``rx:KEY``/``tx:KEY``, ``dropped:KEY``...),
``est_missing`` (estimates published but not received here: the jumps in ``seq``).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

from mfrpinp.bus.session import open_session
from mfrpinp.config import ZenohConfig
from mfrpinp.schemas import DecodeError, Estimate, Health, Keys, Weights, decode

GAP_S = 0.5  # a silence this long between 50 Hz estimates is an outage, not jitter
# What the services compute and publish: every message of these keys is decoded (a non-finite
# value fails to decode); sensor keys are counted only.
CHECKED = ("state/estimate", "state/groundtruth", "model/weights", "model/quantile")


class Watch:
    def __init__(self, keys: Keys) -> None:
        self.keys, self.lock = keys, threading.Lock()
        self.counts: dict[str, int] = {}
        self.errors: dict[str, dict[str, int]] = {}
        self.est = 0
        self.est_last: float | None = None
        self.gaps: list[tuple[float, float]] = []
        self.model_version = self.quantile_version = self.weights_version = 0
        self.trainer: dict[str, int] = {}
        self.health: dict[str, dict[str, int]] = {}  # service -> its latest Health counters
        # Estimates the inference service published but this probe never got (jumps in seq):
        # with them a low rate tells transport loss from an estimator that fell behind.
        self.est_missing = 0
        self.est_seq: int | None = None

    def on_sample(self, sample) -> None:  # a Zenoh callback: decode, count, return
        now = time.monotonic()
        key = str(sample.key_expr).removeprefix(self.keys.base + "/")
        if key not in CHECKED and not key.startswith("health/"):
            # Counted, not decoded: on a loaded 2-core host the probe's own decoding of every
            # sensor message would take CPU from the system it measures.
            with self.lock:
                self.counts[key] = self.counts.get(key, 0) + 1
            return
        try:
            msg = decode(sample.payload.to_bytes())
        except DecodeError as exc:
            with self.lock:
                kinds = self.errors.setdefault(key, {})
                kinds[exc.kind.value] = kinds.get(exc.kind.value, 0) + 1
            return
        with self.lock:
            self.counts[key] = self.counts.get(key, 0) + 1
            if isinstance(msg, Estimate):
                if self.est_last is not None and now - self.est_last > GAP_S:
                    self.gaps.append((round(now, 3), round(now - self.est_last, 3)))
                self.est, self.est_last = self.est + 1, now
                if self.est_seq is not None and msg.seq > self.est_seq:  # < : a restarted service
                    self.est_missing += msg.seq - self.est_seq - 1
                self.est_seq = msg.seq
                self.model_version = max(self.model_version, msg.model_version)
                self.quantile_version = max(self.quantile_version, msg.quantile_version)
            elif isinstance(msg, Weights):
                self.weights_version = max(self.weights_version, msg.version)
            elif isinstance(msg, Health):
                self.health[msg.service] = dict(msg.counters)
                if msg.service == "trainer":
                    self.trainer = self.health["trainer"]

    def line(self) -> str:
        with self.lock:
            return json.dumps(
                {
                    "t": round(time.monotonic(), 3),
                    "counts": self.counts,
                    "errors": self.errors,
                    "est": self.est,
                    "est_last": self.est_last,
                    "gaps": self.gaps,
                    "model_version": self.model_version,
                    "quantile_version": self.quantile_version,
                    "weights_version": self.weights_version,
                    "trainer": self.trainer,
                    "health": self.health,
                    "est_missing": self.est_missing,
                }
            )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--connect", required=True, help="router endpoint, e.g. tcp/router:7447")
    ap.add_argument("--user")
    ap.add_argument("--password-file")
    ap.add_argument("--duration", type=float, required=True, help="exit after this many s")
    ap.add_argument("--every", type=float, default=0.5, help="seconds between lines")
    a = ap.parse_args()
    zc = ZenohConfig(connect=(a.connect,), user=a.user, password_file=a.password_file)
    keys = Keys("mfrpinp", "sim0")
    watch = Watch(keys)
    session = open_session(zc)
    try:
        sub = session.declare_subscriber(keys.base + "/**", watch.on_sample)
        t_end = time.monotonic() + a.duration
        while time.monotonic() < t_end:
            time.sleep(a.every)  # the reporting cadence (a clock, not a wait on anything)
            print(watch.line(), flush=True)
        sub.undeclare()
    except BrokenPipeError:  # the reader went away: nothing left to report to
        pass
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
