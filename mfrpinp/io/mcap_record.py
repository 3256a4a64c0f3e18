"""Record every message of a run to MCAP (Foxglove opens it); :mod:`.mcap_replay` reads and
plays a recording back.

Layout of a recording (MCAP, zstd chunks):

- one channel per Zenoh key (topic = the key, e.g. ``mfrpinp/sim0/sensors/imu``), message
  encoding ``json``, schema encoding ``jsonschema`` named after the message class (``Imu``,
  ``Estimate``, ...; the pydantic model's JSON schema), so Foxglove plots any field. The JSON is
  the message's fields (``bytes``, i.e. :class:`~mfrpinp.schemas.Weights` array data, as
  base64). ``log_time`` is when the recorder received it, ``publish_time`` the message's
  ``stamp_ns``, ``sequence`` its ``seq`` (mod 2³²).
- for every :class:`~mfrpinp.schemas.Estimate`, a derived ROS 2 channel (``ros.topics.estimate``,
  ``nav_msgs/msg/Odometry``, encoding ``cdr``, schema ``ros2msg``) holding exactly what the ROS
  bridge publishes, so Foxglove's 3D panel shows the estimate with its covariance. The channel's
  metadata says ``derived_from``; replay ignores it.

With ``ros2=True`` (``record --ros2``, ``--record-ros2``) the file is a **ros2-profile** MCAP
instead, for rosbag2 tools (``ros2 bag play``, rosbags) and ``sensors --source``: only ROS
channels, each a topic of ``ros.topics`` with its ROS type in CDR and a ``ros2msg`` schema —
wheels (``nav_msgs/Odometry`` wheel odometry, or ``sensor_msgs/JointState`` with
``ros.wheels_type``), ``sensor_msgs/Imu``, ICP and VO (``nav_msgs/Odometry``), the estimate
(``nav_msgs/Odometry`` with its published covariance, stamped with its target step) and the
ground-truth UKF's fused states (``state/groundtruth`` on ``ros.topics.groundtruth``,
``nav_msgs/Odometry`` by the estimate's mapping: pose, body twist, the state covariance in the
ROS 6×6 slots), and in a simulated run the simulator's true state (``sim/truth`` on
``ros.topics.sim_truth``, the same mapping, covariance zero). ``sensors --source`` reads only
the sensor topics back (the groundtruth service fuses them again). Other messages (health,
weights, quantiles) have no ROS form there and are counted (``not_ros``), not written.
``log_time`` is the message's stamp, as rosbag2 records. A ROS form whose covariance is not
finite (overflows on the way) is not written either, in both modes, and counted
(``non_finite``, ``record_non_finite``).

Only valid schema messages are recorded: every payload is decoded and validated first; malformed
ones are rejected and counted. Replay validates every message again (nothing is
unpickled; JSON only) and refuses a file that is not MCAP with a :class:`RecordingError`.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import Counter
from pathlib import Path
from typing import IO

import pydantic_core
import zenoh

from mfrpinp.bus.counters import Counters, RateLimitedLog
from mfrpinp.bus.inbox import Inbox
from mfrpinp.bus.session import open_session
from mfrpinp.config import Config
from mfrpinp.errors import MfrpinpError
from mfrpinp.schemas import (
    DecodeError,
    Estimate,
    FusedState,
    Imu,
    Keys,
    Message,
    Odometry,
    Wheels,
    decode,
)

log = logging.getLogger(__name__)

SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"


class RecordingError(MfrpinpError):
    """A recording that cannot be read (not MCAP, truncated, or a message that is invalid)."""


def to_json(msg: Message) -> bytes:
    """The message's fields as JSON (bytes as base64)."""
    return pydantic_core.to_json(msg.model_dump(mode="python"), bytes_mode="base64")


class Recorder:
    """Writes every message on ``<prefix>/<robot_id>/**`` to an MCAP file until :meth:`close`.

    ``session``: subscribe on this Zenoh session (a service's); default: open one of our own.
    ``counters``: where ``rx:<key expr>`` / ``rejected:<key expr>`` are counted (a service's
    health counters); default: our own. As on the bus, the Zenoh callback only copies the sample
    into an :class:`~mfrpinp.bus.inbox.Inbox` of ``max_queue`` messages; its one writer thread
    validates (:func:`~mfrpinp.schemas.decode`: malformed payloads are rejected and counted,
    never written) and writes. :meth:`close` stops the subscription first, then writes
    everything still queued (for at most ``drain_timeout_s``), then finishes the file.
    """

    def __init__(
        self,
        cfg: Config,
        path: str | Path,
        session: zenoh.Session | None = None,
        counters: Counters | None = None,
        max_queue: int = 1_000_000,
        ros2: bool = False,
        drain_timeout_s: float = 60.0,
    ) -> None:
        from mcap.writer import Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.keys = Keys(cfg.key_prefix, cfg.robot_id)
        self._ros = cfg.ros
        self._robot = cfg.robot
        self.ros2 = ros2
        self.not_ros = 0  # ros2 mode: messages with no ROS form, not written
        self.non_finite = 0  # ROS forms not written: a covariance that overflows to inf
        self._max_bytes = cfg.zenoh.max_payload_bytes
        self.counters = counters if counters is not None else Counters()
        self._own_session = session is None
        self.session = session if session is not None else open_session(cfg.zenoh)
        self._fh: IO[bytes] = self.path.open("wb")
        self._writer = Writer(self._fh)
        self._writer.start(profile="ros2" if ros2 else "", library="mfrpinp")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._lock = threading.Lock()  # guards counts (read by other threads)
        self.counts: Counter[str] = Counter()
        # The nav_msgs/Odometry channel of the estimate is declared with its first message: a
        # recording without inference has no empty /mfrpinp/odom channel.
        self._ros_channel: int | None = None
        self._ros_wanted = bool(self._ros.topics.estimate) and not ros2
        self._ros2_channels: dict[str, int] = {}
        self._rlog = RateLimitedLog(log)
        self._sel = self.keys.all()
        # Drop newest when full (bounded memory: a recorder that cannot keep up loses the tail,
        # and what it has queued stays a contiguous record); close drains, since every queued
        # message is part of the recording. The drain is bounded only so that a writer stuck on
        # a hung disk cannot hang the service's shutdown; what is left then is logged.
        self._inbox = Inbox(
            "recorder", on_close="drain", drain_timeout_s=drain_timeout_s, join_timeout_s=30.0
        )
        self._lane = self._inbox.lane("record", self._work, max_queue, "drop_newest")
        self._sub = self.session.declare_subscriber(self._sel, self._on_sample)
        # A query round trip through the router: it handles a link's messages in order, so once
        # the (empty) answer is back the router knows our subscription, and a service started
        # after this (`--record` on `service`/`up`) gets it with the router's declarations
        # instead of publishing its first samples before anyone records them.
        for _ in self.session.get(f"{self.keys.base}/health/_recorder_sync", timeout=2.0):
            pass

    def _register_ros_estimate(self) -> int | None:
        try:
            from mfrpinp.ros import cdr
        except ImportError:  # rosbags missing: record our channels only
            return None
        msgdef = cdr.ros2msg_definition(cdr.ODOMETRY)
        sid = self._writer.register_schema(cdr.ODOMETRY, "ros2msg", msgdef.encode())
        return self._writer.register_channel(
            self._ros.topics.estimate, "cdr", sid, {"derived_from": self.keys.estimate}
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:  # Zenoh thread: copy, enqueue, return
        if sample.kind == zenoh.SampleKind.PUT:
            self._lane.put((time.time_ns(), str(sample.key_expr), sample.payload.to_bytes()))

    @property
    def dropped(self) -> int:
        """Messages not recorded because the queue was full."""
        return self._lane.dropped

    def _work(self, item: tuple[int, str, bytes]) -> None:  # the inbox's writer thread
        now, key, payload = item
        try:
            msg = decode(payload, None, self._max_bytes)
        except DecodeError as exc:
            self.counters.inc(f"rejected:{self._sel}")
            self._rlog.warning(f"rec:{key}", "not recorded, bad message on %s: %s", key, exc)
            return
        self.counters.inc(f"rx:{self._sel}")
        try:
            self._write(now, key, msg)
        except Exception:  # noqa: BLE001 - one bad write must not stop the recording
            self.counters.inc("record_errors")
            log.exception("recording a message of %s failed", key)

    def _channel(self, key: str, msg: Message) -> int:
        cid = self._channels.get(key)
        if cid is None:
            name = type(msg).__name__
            sid = self._schemas.get(name)
            if sid is None:
                schema = json.dumps(type(msg).model_json_schema()).encode()
                sid = self._writer.register_schema(name, SCHEMA_ENCODING, schema)
                self._schemas[name] = sid
            cid = self._writer.register_channel(key, MESSAGE_ENCODING, sid)
            self._channels[key] = cid
        return cid

    def _ros_form(self, key: str, msg: Message) -> tuple[str, str, bytes, int] | None:
        """``(topic, ROS type, CDR, stamp)`` of a message in the ros2 profile, or None."""
        from mfrpinp.ros import cdr

        r, t = self._ros, self._ros.topics
        if isinstance(msg, Wheels) and t.wheels:
            if r.wheels_type == "joint_state":
                data = cdr.wheels_to_joint_state_cdr(msg, r.left_joints[0], r.right_joints[0])
                return t.wheels, cdr.JOINT_STATE, data, msg.stamp_ns
            data = cdr.wheels_to_odometry_cdr(
                msg, self._robot, r.frame_id, r.child_frame_id, unknown_variance=r.unknown_variance
            )
            return t.wheels, cdr.ODOMETRY, data, msg.stamp_ns
        if isinstance(msg, Imu) and t.imu:
            return t.imu, cdr.IMU, cdr.imu_to_cdr(msg), msg.stamp_ns
        if isinstance(msg, Odometry):
            for source in ("icp", "vo"):
                topic = getattr(t, source)
                if key == self.keys.odom(source) and topic:
                    data = cdr.odometry_to_cdr(
                        msg, r.frame_id, r.child_frame_id, r.unknown_variance
                    )
                    return topic, cdr.ODOMETRY, data, msg.stamp_ns
        if isinstance(msg, Estimate) and t.estimate:
            data = cdr.estimate_to_cdr(msg, r.frame_id, r.child_frame_id, r.unknown_variance)
            return t.estimate, cdr.ODOMETRY, data, msg.target_stamp_ns
        if isinstance(msg, FusedState):
            states = {self.keys.groundtruth: t.groundtruth, self.keys.sim_truth: t.sim_truth}
            topic = states.get(key)
            if topic:
                data = cdr.fused_state_to_cdr(msg, r.frame_id, r.child_frame_id, r.unknown_variance)
                return topic, cdr.ODOMETRY, data, msg.stamp_ns
        return None

    def _non_finite(self, key: str, exc: Exception) -> None:
        """A ROS form refused as non-finite (:class:`~mfrpinp.ros.cdr.CdrError`): counted
        (``record_non_finite``), logged rate-limited, not written."""
        self.non_finite += 1
        self.counters.inc("record_non_finite")
        self._rlog.warning(f"nonfinite:{key}", "not recorded as ROS, %s: %s", key, exc)

    def _write_ros2(self, key: str, msg: Message) -> None:
        from mfrpinp.ros.cdr import CdrError

        try:
            form = self._ros_form(key, msg)
        except CdrError as exc:
            if exc.kind != "non_finite":
                raise
            self._non_finite(key, exc)
            return
        if form is None:
            self.not_ros += 1
            return
        topic, ros_type, data, stamp = form
        cid = self._ros2_channels.get(topic)
        if cid is None:
            from mfrpinp.ros import cdr

            sid = self._schemas.get(ros_type)
            if sid is None:
                msgdef, _ = cdr.typestore().generate_msgdef(ros_type, ros_version=2)
                sid = self._writer.register_schema(ros_type, "ros2msg", msgdef.encode())
                self._schemas[ros_type] = sid
            cid = self._writer.register_channel(topic, "cdr", sid, {"derived_from": key})
            self._ros2_channels[topic] = cid
        self._writer.add_message(cid, stamp, data, stamp, msg.seq & 0xFFFFFFFF)
        with self._lock:
            self.counts[topic] += 1

    def _write(self, now: int, key: str, msg: Message) -> None:
        if self.ros2:
            self._write_ros2(key, msg)
            return
        self._writer.add_message(
            self._channel(key, msg), now, to_json(msg), msg.stamp_ns, msg.seq & 0xFFFFFFFF
        )
        with self._lock:
            self.counts[key] += 1
        if self._ros_wanted and isinstance(msg, Estimate):
            if self._ros_channel is None:
                self._ros_channel = self._register_ros_estimate()
                self._ros_wanted = self._ros_channel is not None
                if self._ros_channel is None:
                    return
            from mfrpinp.ros import cdr

            r = self._ros
            try:
                data = cdr.estimate_to_cdr(msg, r.frame_id, r.child_frame_id, r.unknown_variance)
            except cdr.CdrError as exc:
                if exc.kind != "non_finite":
                    raise
                self._non_finite(key, exc)
                return
            self._writer.add_message(self._ros_channel, now, data, msg.target_stamp_ns, 0)
            with self._lock:
                self.counts[r.topics.estimate] += 1

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.counts)

    def close(self) -> None:
        """Stop receiving, write what is queued, finish the file (and close our session)."""
        if self._inbox.closed:
            return
        try:
            self._sub.undeclare()
        except Exception:  # noqa: BLE001 - a closed session has undeclared it already
            log.debug("undeclare failed", exc_info=True)
        finished = self._inbox.close()
        if finished:
            self._writer.finish()
            self._fh.close()
        else:
            # A write still runs 30 s on: finishing the file under it would corrupt what is
            # written. Leave it unfinished (its complete chunks are readable) and say so.
            log.error("recorder: the writer is stuck; %s is left unfinished", self.path)
        if self._own_session:
            self.session.close()
        if self.dropped:
            log.warning("recorder: %d messages dropped (queue full)", self.dropped)
        if self.not_ros:
            log.info("recorder: %d messages without a ROS form not written (ros2 profile)",
                     self.not_ros)  # fmt: skip
        if self.non_finite:
            log.warning("recorder: %d ROS messages not written (non-finite covariance)",
                        self.non_finite)  # fmt: skip
        log.info("recorded %d messages to %s", sum(self.counts.values()), self.path)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = [
    "MESSAGE_ENCODING",
    "Recorder",
    "RecordingError",
    "SCHEMA_ENCODING",
    "to_json",
]
