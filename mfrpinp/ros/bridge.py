"""The optional ROS 2 bridge: CDR in and out over the service's own Zenoh session.

``ros.bridge_mode = "rmw_zenoh"``: topics live on rmw_zenoh's keys with the 33-byte attachment,
and every publisher/subscription holds an ``@ros2_lv`` liveliness token (plus one for the node),
so ``ros2 topic list``/``echo`` on ``rmw_zenoh_cpp`` see them through the same router.
``"ros2dds"``: the plain keys of zenoh-bridge-ros2dds (which does the DDS discovery itself).

As on the rest of the bus, Zenoh callbacks only copy the sample into a bounded lane of an
:class:`~mfrpinp.bus.inbox.Inbox` (oldest dropped when full); its one worker thread converts
and hands it on. A payload that does not convert
is rejected, counted (``ros_rejected:<topic>``) and logged rate-limited; the service keeps
running.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from mfrpinp.bus.counters import Counters, RateLimitedLog
from mfrpinp.bus.inbox import Inbox, Lane
from mfrpinp.config import RosConfig
from mfrpinp.ros import rmw_zenoh as rz
from mfrpinp.ros.cdr import CdrError

log = logging.getLogger(__name__)


class RosPublisher:
    """Publishes CDR payloads of one ROS type on one topic."""

    def __init__(self, bridge: RosBridge, topic: str, ros_type: str, token: str | None) -> None:
        self.topic, self.ros_type = topic, ros_type
        self.key = bridge.key(topic, ros_type)
        self._bridge = bridge
        # rmw_zenoh's GID: the hash of the publisher's liveliness token (ros2dds: unused).
        self._gid = rz.make_gid(token) if token is not None else bytes(rz.GID_SIZE)
        self._seq = 0
        # put() runs on a service's dispatcher thread while close() may run on its main thread:
        # a put on an undeclared publisher is an error, so both take this lock.
        self._lock = threading.Lock()
        self._closed = False
        self._pub = bridge.session.declare_publisher(
            self.key,
            # Sensor-like stream: never block the estimator; newest wins (ROS best-effort-ish,
            # but over TCP like rmw_zenoh's default).
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.INTERACTIVE_HIGH,
            express=True,
        )

    def put(self, cdr_payload: bytes) -> None:
        """Publish one serialised message (with the rmw_zenoh attachment in that mode); a no-op
        once the bridge is closed."""
        with self._lock:
            if self._closed:
                return
            self._seq += 1
            if self._bridge.mode == "rmw_zenoh":
                att = rz.Attachment(self._seq, time.time_ns(), self._gid).encode()
                self._pub.put(cdr_payload, attachment=att)
            else:
                self._pub.put(cdr_payload)
        self._bridge.counters.inc(f"ros_tx:{self.topic}")

    def undeclare(self) -> None:
        with self._lock:
            self._closed = True
            self._pub.undeclare()


@dataclass
class _RosSub:
    topic: str
    handler: Callable[[bytes, rz.Attachment | None], None]
    lane: Lane[tuple[bytes, bytes | None]] | None = None  # (CDR, attachment)
    zsub: Any = None


@dataclass
class RosBridge:
    """One service's ROS 2 endpoints on an existing Zenoh session (never opens its own).

    ``counters`` is the service's bus counters, so ROS traffic shows in its health message.
    """

    session: zenoh.Session
    cfg: RosConfig
    counters: Counters
    queue_depth: int = 512
    _tokens: list[Any] = field(default_factory=list)
    _pubs: list[RosPublisher] = field(default_factory=list)
    _subs: list[_RosSub] = field(default_factory=list)
    _next_entity: int = 1

    def __post_init__(self) -> None:
        self.mode = self.cfg.bridge_mode
        # rmw_zenoh's session id: the Zenoh id as lowercase hex.
        self.session_id = str(self.session.info.zid())
        self._rlog = RateLimitedLog(log)
        # Close drains (for up to 2 s): what ROS delivered before the stop is still converted and
        # published on our bus, which stays open until after the bridge is closed (the services
        # close the bridge first); a late put on a closed RosPublisher is a no-op.
        self._inbox = Inbox("ros-bridge", on_close="drain", drain_timeout_s=2.0)
        if self.mode == "rmw_zenoh":
            self._token(
                rz.node_token(
                    self.cfg.domain_id, self.session_id, 0, self.cfg.node_name, self.cfg.namespace
                )
            )

    # -- keys ------------------------------------------------------------------------------
    def fq(self, topic: str) -> str:
        return rz.normalize_topic(topic, self.cfg.namespace)

    def key(self, topic: str, ros_type: str) -> str:
        """The Zenoh key of ``topic`` in this bridge's mode."""
        if self.mode == "rmw_zenoh":
            hash_ = rz.type_hash(ros_type, self.cfg.distro)
            return rz.topic_key(self.cfg.domain_id, self.fq(topic), ros_type, hash_)
        return rz.ros2dds_key(self.fq(topic))

    def _token(self, key: str) -> None:
        self._tokens.append(self.session.liveliness().declare_token(key))

    def _entity(self, kind: str, topic: str, ros_type: str) -> str | None:
        """Declare an entity's liveliness token (rmw_zenoh mode); returns the token's key."""
        eid = self._next_entity
        self._next_entity += 1
        if self.mode != "rmw_zenoh":
            return None
        token = rz.entity_token(
            kind,
            self.cfg.domain_id,
            self.session_id,
            0,
            eid,
            self.cfg.node_name,
            self.fq(topic),
            ros_type,
            namespace=self.cfg.namespace,
            qos=rz.qos_keyexpr(self.cfg.depth),
            hash_=rz.type_hash(ros_type, self.cfg.distro),
        )
        self._token(token)
        return token

    # -- endpoints -------------------------------------------------------------------------
    def publisher(self, topic: str, ros_type: str) -> RosPublisher:
        pub = RosPublisher(self, topic, ros_type, self._entity("MP", topic, ros_type))
        self._pubs.append(pub)
        log.info("ros bridge (%s): publishing %s on %s", self.mode, ros_type, pub.key)
        return pub

    def subscribe(
        self,
        topic: str,
        ros_type: str,
        handler: Callable[[bytes, rz.Attachment | None], None],
    ) -> str:
        """Call ``handler(cdr, attachment)`` on the bridge's worker thread per sample of
        ``topic``. ``handler`` raises :class:`CdrError`/``ValueError`` to reject a sample.
        Returns the key subscribed to."""
        self._entity("MS", topic, ros_type)
        key = self.key(topic, ros_type)
        sub = _RosSub(self.fq(topic), handler)
        sub.lane = self._inbox.lane(
            sub.topic, lambda item: self._handle(sub, *item), self.queue_depth, "drop_oldest"
        )
        lane, counters, max_bytes = sub.lane, self.counters, self.cfg.max_payload_bytes

        def on_sample(sample: zenoh.Sample) -> None:  # Zenoh thread: copy, enqueue, return.
            if sample.kind != zenoh.SampleKind.PUT:
                return
            payload = sample.payload.to_bytes()
            if len(payload) > max_bytes:  # refused before it is even queued
                counters.inc(f"ros_rejected:{sub.topic}")
                return
            att = sample.attachment
            lane.put((payload, None if att is None else att.to_bytes()))

        sub.zsub = self.session.declare_subscriber(key, on_sample)
        self._subs.append(sub)
        log.info("ros bridge (%s): subscribed to %s on %s", self.mode, ros_type, key)
        return key

    # -- worker ----------------------------------------------------------------------------
    def _handle(self, sub: _RosSub, payload: bytes, raw_att: bytes | None) -> None:
        try:
            att = None
            if raw_att is not None and self.mode == "rmw_zenoh":
                att = rz.Attachment.decode(raw_att)
            sub.handler(payload, att)
            self.counters.inc(f"ros_rx:{sub.topic}")
        except (CdrError, rz.AttachmentError, ValueError) as exc:
            self.counters.inc(f"ros_rejected:{sub.topic}")
            self._rlog.warning(f"ros:{sub.topic}", "rejected ROS message on %s: %s", sub.topic, exc)
        except Exception:  # noqa: BLE001 - one bad message must not stop the bridge
            self.counters.inc(f"ros_handler_errors:{sub.topic}")
            log.exception("ROS handler for %s failed", sub.topic)

    def dropped(self) -> dict[str, int]:
        got = self._inbox.dropped()
        return {f"ros_dropped:{s.topic}": got.get(s.topic, 0) for s in self._subs}

    def close(self) -> None:
        """Hand on what is queued (up to 2 s), undeclare everything (call before the session is
        closed). Idempotent."""
        if self._inbox.closed:
            return
        self._inbox.close()
        for obj in [*self._tokens, *(s.zsub for s in self._subs), *self._pubs]:
            try:
                obj.undeclare()
            except Exception:  # noqa: BLE001 - best effort; the session close frees all
                log.debug("undeclare failed", exc_info=True)


__all__ = ["RosBridge", "RosPublisher"]
