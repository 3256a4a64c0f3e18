"""What every service process shares: bus, liveliness token, health beacon, clean shutdown."""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Callable

from mfrpinp.bus.bus import BULK, Bus
from mfrpinp.bus.session import close_within
from mfrpinp.config import Config
from mfrpinp.schemas import Health, Keys

log = logging.getLogger(__name__)


class ServiceRuntime:
    """Owns one service's bus session, its liveliness token and its periodic health message.

    ``stop`` is set by SIGINT/SIGTERM (when ``install_signals``) or by :meth:`request_stop`;
    the service's main loop waits on it, then :meth:`close` undeclares everything and closes the
    session (bounded by ``zenoh.close_timeout_s``), so the process exits 0 well within 2 s.
    """

    def __init__(self, cfg: Config, name: str, install_signals: bool = True) -> None:
        self.cfg, self.name = cfg, name
        self.keys = Keys(cfg.key_prefix, cfg.robot_id)
        self.stop = threading.Event()
        self.status = "starting"
        self.gauges: dict[str, float] = {}
        self.info: dict[str, str] = {}
        self.extra_counters: list[Callable[[], dict[str, int]]] = []
        self._t0 = time.monotonic()
        if install_signals:
            signal.signal(signal.SIGTERM, self._on_signal)
            signal.signal(signal.SIGINT, self._on_signal)
        self.bus = Bus(cfg.zenoh, name=name)
        self.bus.liveliness_token(self.keys.liveliness(name))
        self._health_pub = self.bus.publisher(self.keys.health(name), BULK)
        self._seq = 0
        self._health_thread = threading.Thread(
            target=self._health_loop, name=f"{name}-health", daemon=True
        )
        self._health_thread.start()

    def _on_signal(self, signum: int, _frame: object) -> None:
        log.info("%s: received signal %d, stopping", self.name, signum)
        self.stop.set()
        # Ctrl-C reaches the whole process group and a launcher then sends SIGTERM as well: a
        # second signal landing during interpreter teardown would kill us mid-exit (seen: the
        # trainer exiting -15 right after its checkpoint). We are already stopping; a stuck
        # process is still ended by the launcher's SIGKILL.
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)

    def request_stop(self) -> None:
        self.stop.set()

    def health(self) -> Health:
        counters = self.bus.counters.snapshot()
        for extra in self.extra_counters:
            counters.update(extra())
        for key, n in self.bus.dropped().items():
            counters[f"dropped:{key}"] = n
        self._seq += 1
        return Health(
            stamp_ns=time.time_ns(),
            seq=self._seq,
            service=self.name,
            status=self.status,
            uptime_s=time.monotonic() - self._t0,
            counters=counters,
            gauges=dict(self.gauges),
            info=dict(self.info),
        )

    def _health_loop(self) -> None:
        period = 1.0 / self.cfg.rates.health_hz
        while not self.stop.wait(period):
            try:
                self._health_pub.put(self.health())
            except Exception:  # noqa: BLE001 - health must never take the service down
                log.exception("%s: publishing health failed", self.name)

    def close(self) -> bool:
        """Stop the health beacon and close the bus within ``zenoh.close_timeout_s``.

        Returns False when the bus's close did not end in time: its threads' stacks are then
        written to stderr and the close is left behind (it runs on a daemon thread), so that a
        transport that hangs cannot keep the process past its launcher's grace period.
        """
        self.status = "stopping"
        self.stop.set()
        self._health_thread.join(timeout=1.0)
        return close_within(self.bus.close, self.cfg.zenoh.close_timeout_s, f"{self.name}: the bus")

    def __enter__(self) -> ServiceRuntime:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
