"""Typed publish/subscribe over one Zenoh session, with no work inside Zenoh callbacks.

Zenoh callbacks run on Zenoh's own threads; blocking or calling Zenoh there stalls the whole
session. Our callbacks therefore only copy the payload into a bounded per-subscription inbox
(oldest dropped when full — latest wins) and wake one dispatcher thread. The dispatcher decodes,
validates and calls the user's handler. A malformed payload is rejected, counted and logged
(rate-limited); the service keeps running.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import zenoh

from mfrpinp.bus.qos import BULK, SENSOR, QoS
from mfrpinp.bus.session import open_session
from mfrpinp.config import ZenohConfig
from mfrpinp.schemas import DecodeError, decode, encode

log = logging.getLogger(__name__)

M = TypeVar("M")


class Counters:
    """Thread-safe named integer counters (exported in health messages)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._values: dict[str, int] = collections.defaultdict(int)

    def inc(self, name: str, by: int = 1) -> None:
        with self._lock:
            self._values[name] += by

    def get(self, name: str) -> int:
        with self._lock:
            return self._values.get(name, 0)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._values)


class RateLimitedLog:
    """Logs at most one message per ``period_s`` per key, reporting how many were suppressed."""

    def __init__(self, logger: logging.Logger, period_s: float = 5.0) -> None:
        self._logger, self._period = logger, period_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = collections.defaultdict(int)
        self._lock = threading.Lock()

    def warning(self, key: str, msg: str, *args: Any) -> None:
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(key, -1e18) < self._period:
                self._suppressed[key] += 1
                return
            self._last[key] = now
            n = self._suppressed.pop(key, 0)
        suffix = f" ({n} similar suppressed)" if n else ""
        self._logger.warning(msg + suffix, *args)


class TypedPublisher(Generic[M]):
    """Publishes one message type on one key with a fixed QoS."""

    def __init__(self, session: zenoh.Session, key: str, qos: QoS, counters: Counters) -> None:
        self.key = key
        self._pub = session.declare_publisher(
            key,
            congestion_control=qos.congestion_control,
            priority=qos.priority,
            express=qos.express,
        )
        self._counters = counters

    def put(self, msg: M) -> None:
        # Messages are validated pydantic models: a non-finite value cannot reach this point.
        self._pub.put(encode(msg))
        self._counters.inc(f"tx:{self.key}")

    def undeclare(self) -> None:
        self._pub.undeclare()


@dataclass
class _Subscription:
    key: str
    msg_type: type | None
    handler: Callable[[Any, str], None]
    inbox: collections.deque[tuple[int, str, bytes]]  # (arrival number, key, payload)
    zsub: Any = None
    dropped: int = 0


@dataclass
class _QueryServer:
    key: str
    provide: Callable[[], Any | None]
    queries: collections.deque[Any] = field(default_factory=lambda: collections.deque(maxlen=64))
    zq: Any = None


class Bus:
    """One service's view of the bus: a session, typed endpoints and a dispatcher thread.

    Use as a context manager, or call :meth:`close`; closing undeclares everything and closes
    the session (a leaked session hangs the interpreter at exit).
    """

    def __init__(self, zc: ZenohConfig, name: str = "bus", max_payload_bytes: int | None = None):
        self.name = name
        self.counters = Counters()
        self.max_payload_bytes = max_payload_bytes or zc.max_payload_bytes
        self._session = open_session(zc)
        self._subs: list[_Subscription] = []
        self._servers: list[_QueryServer] = []
        self._tokens: list[Any] = []
        self._publishers: list[TypedPublisher[Any]] = []
        self._cv = threading.Condition()
        self._closed = False
        self._arrivals = 0  # global arrival counter: the dispatcher keeps arrival order
        self._rlog = RateLimitedLog(log)
        self._thread = threading.Thread(target=self._dispatch, name=f"{name}-dispatch", daemon=True)
        self._thread.start()

    @property
    def session(self) -> zenoh.Session:
        return self._session

    # -- endpoints -----------------------------------------------------------------------
    def publisher(self, key: str, qos: QoS = SENSOR) -> TypedPublisher[Any]:
        pub: TypedPublisher[Any] = TypedPublisher(self._session, key, qos, self.counters)
        self._publishers.append(pub)
        return pub

    def subscribe(
        self,
        key: str,
        msg_type: type[M] | None,
        handler: Callable[[M, str], None],
        qos: QoS = SENSOR,
        queue_depth: int | None = None,
    ) -> None:
        """Call ``handler(msg, key)`` on the dispatcher thread for each valid sample on ``key``.

        ``msg_type=None`` accepts any schema message (for tools such as ``topics``).
        """
        sub = _Subscription(
            key, msg_type, handler, collections.deque(maxlen=queue_depth or qos.queue_depth)
        )

        def on_sample(sample: zenoh.Sample) -> None:  # Zenoh thread: copy, enqueue, return.
            if sample.kind != zenoh.SampleKind.PUT:
                return
            key, payload = str(sample.key_expr), sample.payload.to_bytes()
            with self._cv:
                self._arrivals += 1
                item = (self._arrivals, key, payload)
                if len(sub.inbox) == sub.inbox.maxlen:
                    sub.dropped += 1
                sub.inbox.append(item)
                self._cv.notify()

        sub.zsub = self._session.declare_subscriber(key, on_sample)
        self._subs.append(sub)

    def serve_latest(self, key: str, provide: Callable[[], Any | None]) -> None:
        """Answer queries on ``key`` with ``provide()`` (the latest message, or nothing)."""
        server = _QueryServer(key, provide)

        def on_query(query: zenoh.Query) -> None:  # Zenoh thread: hand over, answer later.
            with self._cv:
                server.queries.append(query)
                self._cv.notify()

        server.zq = self._session.declare_queryable(key, on_query)
        self._servers.append(server)

    def get_latest(self, key: str, msg_type: type[M], timeout_s: float = 2.0) -> M | None:
        """Query ``key`` and return the newest valid reply (by stamp), or None."""
        best: M | None = None
        for reply in self._session.get(key, timeout=timeout_s):
            if reply.ok is None:
                continue
            try:
                msg = decode(reply.ok.payload.to_bytes(), msg_type, self.max_payload_bytes)
            except DecodeError as exc:
                self.counters.inc(f"rejected:{key}")
                self._rlog.warning(f"q:{key}", "rejected reply on %s: %s", key, exc)
                continue
            if best is None or getattr(msg, "stamp_ns", 0) >= getattr(best, "stamp_ns", 0):
                best = msg
        return best

    def liveliness_token(self, key: str) -> None:
        self._tokens.append(self._session.liveliness().declare_token(key))

    # -- dispatcher ----------------------------------------------------------------------
    def _next_work(self) -> tuple[str, Any, Any] | None:
        for server in self._servers:
            if server.queries:
                return ("query", server, server.queries.popleft())
        # Oldest arrival first across all subscriptions, so a handler sees samples of different
        # keys in the order they arrived (the UKF rejects data older than its filter time).
        heads = [s for s in self._subs if s.inbox]
        if not heads:
            return None
        sub = min(heads, key=lambda s: s.inbox[0][0])
        _, key, payload = sub.inbox.popleft()
        return ("sample", sub, (key, payload))

    def _dispatch(self) -> None:
        while True:
            with self._cv:
                if self._closed:
                    # Shutting down: drop what is queued. Draining it could take for ever under
                    # a steady stream, and close() would then undeclare the publishers under a
                    # running handler (seen: "Undeclared publisher", then SIGABRT at exit).
                    return
                work = self._next_work()
                while work is None and not self._closed:
                    self._cv.wait(0.5)
                    work = self._next_work()
                if work is None:
                    return
            kind, target, item = work
            if kind == "query":
                self._answer(target, item)
            else:
                self._deliver(target, *item)

    def _answer(self, server: _QueryServer, query: Any) -> None:
        try:
            with query:
                msg = server.provide()
                if msg is not None:
                    query.reply(server.key, encode(msg))
        except Exception:  # noqa: BLE001 - a failing provider must not kill the dispatcher
            self.counters.inc(f"query_errors:{server.key}")
            log.exception("answering query on %s failed", server.key)

    def _deliver(self, sub: _Subscription, key: str, payload: bytes) -> None:
        try:
            msg = decode(payload, sub.msg_type, self.max_payload_bytes)
        except DecodeError as exc:
            self.counters.inc(f"rejected:{sub.key}")
            self.counters.inc(f"rejected_{exc.kind}")
            self._rlog.warning(f"rx:{sub.key}", "rejected message on %s: %s", key, exc)
            return
        self.counters.inc(f"rx:{sub.key}")
        try:
            sub.handler(msg, key)
        except Exception:  # noqa: BLE001 - one bad message must not stop the service
            self.counters.inc(f"handler_errors:{sub.key}")
            log.exception("handler for %s failed", key)

    def dropped(self) -> dict[str, int]:
        """Samples dropped per subscription because its inbox was full."""
        with self._cv:
            return {s.key: s.dropped for s in self._subs}

    # -- lifecycle -----------------------------------------------------------------------
    def close(self) -> None:
        with self._cv:
            if self._closed:
                return
            self._closed = True
            self._cv.notify_all()
        self._thread.join(timeout=2.0)
        for obj in [*self._tokens, *(s.zsub for s in self._subs), *(q.zq for q in self._servers)]:
            try:
                obj.undeclare()
            except Exception:  # noqa: BLE001 - best effort; the session close below frees all
                log.debug("undeclare failed", exc_info=True)
        for pub in self._publishers:
            try:
                pub.undeclare()
            except Exception:  # noqa: BLE001
                log.debug("undeclare failed", exc_info=True)
        self._session.close()

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["BULK", "SENSOR", "Bus", "Counters", "QoS", "RateLimitedLog", "TypedPublisher"]
