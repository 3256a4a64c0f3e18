"""Typed publish/subscribe over one Zenoh session, with no work inside Zenoh callbacks.

Zenoh callbacks run on Zenoh's own threads; blocking or calling Zenoh there stalls the whole
session. Our callbacks therefore only copy the payload into a bounded per-subscription lane of
one :class:`~mfrpinp.bus.inbox.Inbox` (oldest dropped when full — latest wins) whose one
dispatcher thread decodes, validates and calls the user's handler. A malformed payload is
rejected, counted and logged (rate-limited); the service keeps running.

Liveliness (:meth:`Bus.on_liveliness`) has an inbox of its own: what a service does when a
peer appears is typically to ask it for something (:meth:`Bus.requery`), and a query waited on
there must not hold up the samples the dispatcher hands to the service's handlers.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import zenoh

from mfrpinp.bus.counters import Counters, RateLimitedLog
from mfrpinp.bus.inbox import Inbox, Lane
from mfrpinp.bus.qos import BULK, SENSOR, QoS
from mfrpinp.bus.session import open_session
from mfrpinp.config import ZenohConfig
from mfrpinp.schemas import DecodeError, decode, encode

log = logging.getLogger(__name__)

M = TypeVar("M")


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
class _LivelinessSubscription:
    key: str
    lane: Lane[str]  # the key of each token that appeared
    zsub: Any = None


@dataclass
class _Subscription:
    key: str
    lane: Lane[tuple[str, bytes]]  # (key, payload)
    zsub: Any = None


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
        self._servers: list[Any] = []
        self._tokens: list[Any] = []
        self._publishers: list[TypedPublisher[Any]] = []
        # Close discards what is queued: draining it could take for ever under a steady stream,
        # and close() would then undeclare the publishers under a running handler (seen:
        # "Undeclared publisher", then SIGABRT at exit). A service that stops loses at most one
        # queue of samples it would have acted on after deciding to stop.
        self._inbox = Inbox(f"{name}-dispatch", on_close="discard")
        # A second worker for liveliness handlers, which may block on a query (see the module);
        # its thread starts with the first on_liveliness.
        self._live_inbox = Inbox(f"{name}-liveliness", on_close="discard")
        self._live_subs: list[_LivelinessSubscription] = []
        self._rlog = RateLimitedLog(log)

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

        def deliver(item: tuple[str, bytes]) -> None:
            self._deliver(key, msg_type, handler, *item)

        self._declare(key, deliver, queue_depth or qos.queue_depth)

    def subscribe_raw(
        self,
        key: str,
        handler: Callable[[bytes, str], None],
        qos: QoS = SENSOR,
        queue_depth: int | None = None,
    ) -> None:
        """Call ``handler(payload, key)`` on the dispatcher thread with each sample's bytes,
        not decoded: for tools that count what arrives, valid or not (``topics``)."""

        def deliver(item: tuple[str, bytes]) -> None:
            sample_key, payload = item
            try:
                handler(payload, sample_key)
            except Exception:  # noqa: BLE001 - one bad message must not stop the service
                self.counters.inc(f"handler_errors:{key}")
                log.exception("handler for %s failed", sample_key)

        self._declare(key, deliver, queue_depth or qos.queue_depth)

    def _declare(self, key: str, deliver: Callable[[tuple[str, bytes]], None], depth: int) -> None:
        # Samples lane after queries (priority 1): a query's asker waits on its answer.
        lane: Lane[tuple[str, bytes]] = self._inbox.lane(key, deliver, depth, "drop_oldest", 1)

        def on_sample(sample: zenoh.Sample) -> None:  # Zenoh thread: copy, enqueue, return.
            if sample.kind == zenoh.SampleKind.PUT:
                lane.put((str(sample.key_expr), sample.payload.to_bytes()))

        sub = _Subscription(key, lane)
        sub.zsub = self._session.declare_subscriber(key, on_sample)
        self._subs.append(sub)

    def serve_latest(self, key: str, provide: Callable[[], Any | None]) -> None:
        """Answer queries on ``key`` with ``provide()`` (the latest message, or nothing)."""

        def answer(query: zenoh.Query) -> None:
            self._answer(key, provide, query)

        lane: Lane[zenoh.Query] = self._inbox.lane(f"query:{key}", answer, 64, "drop_oldest", 0)

        def on_query(query: zenoh.Query) -> None:  # Zenoh thread: hand over, answer later.
            lane.put(query)

        self._servers.append(self._session.declare_queryable(key, on_query))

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

    def on_liveliness(
        self,
        key: str,
        on_appear: Callable[[str], None],
        history: bool = False,
        queue_depth: int = 16,
    ) -> None:
        """Call ``on_appear(token_key)`` on the bus's liveliness worker each time a liveliness
        token matching ``key`` appears — including when one that was lost comes back: a peer
        cut off past the session lease is seen to vanish, and to appear again once the link
        returns.

        The worker is not the dispatcher, so ``on_appear`` may block (a :meth:`requery`) while
        samples keep reaching the subscriptions' handlers. ``history=True`` also reports the
        tokens present at declaration. Tokens vanishing are not reported: nothing here acts on
        them.
        """

        def appear(token: str) -> None:
            try:
                on_appear(token)
            except Exception:  # noqa: BLE001 - one failing handler must not stop the worker
                self.counters.inc(f"handler_errors:{key}")
                log.exception("liveliness handler for %s failed", token)

        lane: Lane[str] = self._live_inbox.lane(key, appear, queue_depth, "drop_oldest", 0)

        def on_sample(sample: zenoh.Sample) -> None:  # Zenoh thread: copy, enqueue, return.
            if sample.kind == zenoh.SampleKind.PUT:
                lane.put(str(sample.key_expr))

        sub = _LivelinessSubscription(key, lane)
        sub.zsub = self._session.liveliness().declare_subscriber(key, on_sample, history=history)
        self._live_subs.append(sub)

    def requery(self, key: str, timeout_s: float = 2.0) -> int:
        """Query ``key`` and hand each reply to this bus's subscriptions on ``key`` exactly as a
        published sample (their lanes, so the same decoding, validation, counters and handler,
        on the dispatcher). Returns the number of replies handed on.

        Blocks up to ``timeout_s``: call it from a liveliness handler (or any thread of the
        caller's), never from a Zenoh callback or the dispatcher.
        """
        if self._inbox.on_worker():
            raise RuntimeError(f"requery({key!r}) on the dispatcher would stall every handler")
        lanes = [s.lane for s in self._subs if s.key == key]
        if not lanes:
            raise ValueError(f"requery({key!r}): this bus has no subscription on that key")
        n = 0
        for reply in self._session.get(key, timeout=timeout_s):
            if reply.ok is None:
                continue
            item = (str(reply.ok.key_expr), reply.ok.payload.to_bytes())
            for lane in lanes:
                lane.put(item)
            n += 1
        return n

    # -- dispatcher ----------------------------------------------------------------------
    def _answer(self, key: str, provide: Callable[[], Any | None], query: Any) -> None:
        try:
            with query:
                msg = provide()
                if msg is not None:
                    query.reply(key, encode(msg))
        except Exception:  # noqa: BLE001 - a failing provider must not kill the dispatcher
            self.counters.inc(f"query_errors:{key}")
            log.exception("answering query on %s failed", key)

    def _deliver(
        self,
        sub_key: str,
        msg_type: type | None,
        handler: Callable[[Any, str], None],
        key: str,
        payload: bytes,
    ) -> None:
        try:
            msg = decode(payload, msg_type, self.max_payload_bytes)
        except DecodeError as exc:
            self.counters.inc(f"rejected:{sub_key}")
            self.counters.inc(f"rejected_{exc.kind}")
            self._rlog.warning(f"rx:{sub_key}", "rejected message on %s: %s", key, exc)
            return
        self.counters.inc(f"rx:{sub_key}")
        try:
            handler(msg, key)
        except Exception:  # noqa: BLE001 - one bad message must not stop the service
            self.counters.inc(f"handler_errors:{sub_key}")
            log.exception("handler for %s failed", key)

    def dropped(self) -> dict[str, int]:
        """Samples dropped per subscription because its inbox was full."""
        got = self._inbox.dropped()
        return {s.key: got.get(s.key, 0) for s in self._subs}

    # -- lifecycle -----------------------------------------------------------------------
    def close(self) -> None:
        """Stop the dispatcher (queued samples are discarded), undeclare everything, close the
        session. Idempotent."""
        if self._inbox.closed:
            return
        # The liveliness worker first: a requery in hand ends (its get times out) while the
        # session is still open, and anything it hands on after is refused by the closed lanes.
        self._live_inbox.close()
        self._inbox.close()
        live = (s.zsub for s in self._live_subs)
        for obj in [*self._tokens, *live, *(s.zsub for s in self._subs), *self._servers]:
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
