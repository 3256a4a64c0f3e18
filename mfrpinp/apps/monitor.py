"""Watch the bus: which keys are published, at what rate, and which services are alive.

The ``mfrpinp topics`` command and the ``up`` dashboard are thin views over :class:`TopicMonitor`.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass

import zenoh

from mfrpinp.bus.bus import Bus
from mfrpinp.bus.qos import SENSOR
from mfrpinp.config import ZenohConfig


@dataclass
class KeyStats:
    key: str
    count: int = 0
    invalid: int = 0
    bytes: int = 0
    last_stamp_ns: int | None = None
    first_stamp_ns: int | None = None


@dataclass(frozen=True)
class TopicRow:
    key: str
    count: int
    hz_wall: float  # arrivals per second over the recent window (like `ros2 topic hz`)
    hz_stamp: float  # messages per second of *measurement* time (differs under --speed)
    invalid: int
    mean_bytes: float


class TopicMonitor:
    """Counts every sample under ``<prefix>/**`` and tracks liveliness tokens.

    Rates are computed over the last ``window_s`` seconds of arrivals.
    """

    def __init__(self, zc: ZenohConfig, prefix: str = "mfrpinp", window_s: float = 2.0) -> None:
        self.prefix, self.window_s = prefix, window_s
        self._lock = threading.Lock()  # the stats: written by the dispatcher, read by rows()
        self._stats: dict[str, KeyStats] = {}
        self._arrivals: dict[str, collections.deque[tuple[float, int | None]]] = {}
        self._alive: set[str] = set()
        self._bus = Bus(zc, name="monitor")
        # Raw bytes on the Bus's dispatcher (its inbox drops the oldest when full and discards
        # on close): a monitor counts invalid payloads too, and what it shows is the recent
        # rate, which a backlog would only distort.
        self._bus.subscribe_raw(f"{prefix}/**", self._count, SENSOR, queue_depth=200_000)
        self._live_sub = self._bus.session.liveliness().declare_subscriber(
            f"{prefix}/**", self._on_liveliness, history=True
        )
        self._t0 = time.monotonic()

    def _count(self, payload: bytes, key: str) -> None:  # the Bus's dispatcher thread
        now = time.monotonic()
        stamp = _peek_stamp(payload)
        with self._lock:
            st = self._stats.setdefault(key, KeyStats(key))
            st.count += 1
            st.bytes += len(payload)
            if stamp is None:
                st.invalid += 1
            else:
                st.first_stamp_ns = stamp if st.first_stamp_ns is None else st.first_stamp_ns
                st.last_stamp_ns = stamp
            arr = self._arrivals.setdefault(key, collections.deque())
            arr.append((now, stamp))
            while now - arr[0][0] > self.window_s:  # bounded even when no one calls rows()
                arr.popleft()

    # Zenoh thread: a set update under a lock, nothing more.
    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(key)
            else:
                self._alive.discard(key)

    def rows(self) -> list[TopicRow]:
        with self._lock:
            return self._rows()

    def _rows(self) -> list[TopicRow]:
        now = time.monotonic()
        out = []
        for key in sorted(self._stats):
            st, arr = self._stats[key], self._arrivals[key]
            while arr and now - arr[0][0] > self.window_s:
                arr.popleft()
            span = min(self.window_s, now - self._t0)
            hz_wall = len(arr) / span if span > 0 else 0.0
            stamps = [s for _, s in arr if s is not None]
            hz_stamp = 0.0
            if len(stamps) >= 2 and stamps[-1] > stamps[0]:
                hz_stamp = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) * 1e-9)
            mean_b = st.bytes / st.count if st.count else 0.0
            out.append(TopicRow(key, st.count, hz_wall, hz_stamp, st.invalid, mean_b))
        return out

    def alive(self) -> list[str]:
        with self._lock:
            return sorted(self._alive)

    def close(self) -> None:
        self._live_sub.undeclare()
        self._bus.close()


def _peek_stamp(payload: bytes) -> int | None:
    """The message stamp, or None when the payload is not a valid schema message."""
    from mfrpinp.schemas import DecodeError, decode

    try:
        return int(decode(payload).stamp_ns)
    except DecodeError:
        return None


def render_table(rows: list[TopicRow], alive: list[str], elapsed_s: float, prefix: str = ""):
    """A rich renderable of the monitor's state (keys shown relative to ``prefix``)."""
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    table = Table(title=f"{prefix or 'mfrpinp'} bus — {elapsed_s:5.1f} s", expand=False)
    table.add_column("key", justify="left", no_wrap=True, min_width=24)
    for col, just in (
        ("msgs", "right"),
        ("Hz (wall)", "right"),
        ("Hz (stamps)", "right"),
        ("invalid", "right"),
        ("bytes/msg", "right"),
    ):
        table.add_column(col, justify=just)
    for r in rows:
        table.add_row(
            r.key.removeprefix(prefix + "/") if prefix else r.key,
            str(r.count),
            f"{r.hz_wall:7.2f}",
            f"{r.hz_stamp:7.2f}",
            str(r.invalid),
            f"{r.mean_bytes:7.0f}",
        )
    services = ", ".join(k.removeprefix(prefix + "/") if prefix else k for k in alive) or "none"
    return Group(table, Text(f"alive: {services}"))
