"""Record every message of a run to MCAP (Foxglove opens it), and play a recording back.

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

Only valid schema messages are recorded: the recorder subscribes through :class:`Bus`, which
rejects and counts malformed payloads. Replay validates every message again (nothing is
unpickled; JSON only) and refuses a file that is not MCAP with a :class:`RecordingError`.
"""

from __future__ import annotations

import base64
import fnmatch
import json
import logging
import threading
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import IO, Any

import pydantic_core

from mfrpinp.bus.bus import Bus
from mfrpinp.config import Config
from mfrpinp.schemas import MESSAGE_TYPES, Estimate, Keys, Message, Weights

log = logging.getLogger(__name__)

SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
DEFAULT_REPLAY = ("sensors/*", "sim/*")
"""Key suffixes replayed by default: the robot's data, so the services recompute the rest."""


class RecordingError(ValueError):
    """A recording that cannot be read (not MCAP, truncated, or a message that is invalid)."""


def to_json(msg: Message) -> bytes:
    """The message's fields as JSON (bytes as base64)."""
    return pydantic_core.to_json(msg.model_dump(mode="python"), bytes_mode="base64")


def from_json(type_name: str, data: bytes) -> Message:
    """Validate one recorded message; raises :class:`RecordingError`."""
    cls = MESSAGE_TYPES.get(type_name)
    if cls is None:
        raise RecordingError(f"unknown message type {type_name!r}")
    try:
        obj = json.loads(data)
        if cls is Weights:
            for a in obj.get("arrays", {}).values():
                a["data"] = base64.b64decode(a["data"], validate=True)
        return cls.model_validate(obj)
    except (ValueError, TypeError, KeyError, AttributeError) as exc:
        raise RecordingError(f"invalid {type_name} in recording: {str(exc)[:300]}") from None


class Recorder:
    """Writes every message on ``<prefix>/<robot_id>/**`` to an MCAP file until :meth:`close`.

    ``bus``: subscribe through this bus (a service's); default: open a session of our own.
    All writes happen on that bus's dispatcher thread (one writer, no lock needed for it).
    """

    def __init__(self, cfg: Config, path: str | Path, bus: Bus | None = None) -> None:
        from mcap.writer import Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.keys = Keys(cfg.key_prefix, cfg.robot_id)
        self._ros = cfg.ros
        self._own_bus = bus is None
        self.bus = bus if bus is not None else Bus(cfg.zenoh, name="recorder")
        self._fh: IO[bytes] = self.path.open("wb")
        self._writer = Writer(self._fh)
        self._writer.start(profile="", library="mfrpinp")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        # Writes happen on the bus's dispatcher thread; the lock keeps close() (another thread)
        # from finishing the file under a write, and guards counts read by other threads.
        self._lock = threading.Lock()
        self.counts: Counter[str] = Counter()
        self._closed = False
        self._ros_channel: int | None = None
        if self._ros.topics.estimate:
            self._ros_channel = self._register_ros_estimate()
        self.bus.subscribe(self.keys.all(), None, self._on_message, queue_depth=1_000_000)

    def _register_ros_estimate(self) -> int | None:
        try:
            from mfrpinp.ros import cdr
        except ImportError:  # rosbags missing: record our channels only
            return None
        msgdef, _ = cdr.typestore().generate_msgdef(cdr.ODOMETRY, ros_version=2)
        sid = self._writer.register_schema(cdr.ODOMETRY, "ros2msg", msgdef.encode())
        return self._writer.register_channel(
            self._ros.topics.estimate, "cdr", sid, {"derived_from": self.keys.estimate}
        )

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

    def _on_message(self, msg: Message, key: str) -> None:
        now = time.time_ns()
        data = to_json(msg)
        ros_data = None
        if self._ros_channel is not None and isinstance(msg, Estimate):
            from mfrpinp.ros import cdr

            r = self._ros
            ros_data = cdr.estimate_to_cdr(msg, r.frame_id, r.child_frame_id, r.unknown_variance)
        with self._lock:
            if self._closed:
                return
            self._writer.add_message(
                self._channel(key, msg), now, data, msg.stamp_ns, msg.seq & 0xFFFFFFFF
            )
            self.counts[key] += 1
            if ros_data is not None and self._ros_channel is not None:
                self._writer.add_message(self._ros_channel, now, ros_data, msg.target_stamp_ns, 0)
                self.counts[self._ros.topics.estimate] += 1

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.counts)

    def close(self) -> None:
        """Stop receiving (what is queued is still written), then finish the file."""
        if self._own_bus:
            self.bus.close()  # drains the dispatcher's queue before it returns
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.finish()
            self._fh.close()
        log.info("recorded %d messages to %s", sum(self.counts.values()), self.path)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_recording(path: str | Path) -> Iterator[tuple[int, str, Message]]:
    """``(log_time_ns, key, message)`` of every schema message of a recording, in file order
    (derived ROS channels are skipped). Raises :class:`RecordingError`."""
    from mcap.reader import make_reader

    p = Path(path)
    try:
        fh = p.open("rb")
    except OSError as exc:
        raise RecordingError(f"{p}: {exc.strerror}") from None
    with fh:
        try:
            reader = make_reader(fh)
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                if schema is None or schema.encoding != SCHEMA_ENCODING:
                    continue
                if channel.message_encoding != MESSAGE_ENCODING:
                    continue
                yield message.log_time, channel.topic, from_json(schema.name, message.data)
        except RecordingError:
            raise
        except Exception as exc:  # noqa: BLE001 - the mcap reader raises several types
            raise RecordingError(f"{p}: not a readable MCAP recording ({exc})") from None


def recording_counts(path: str | Path) -> dict[str, int]:
    """Messages per channel topic (from the file's summary statistics)."""
    from mcap.reader import make_reader

    with Path(path).open("rb") as fh:
        summary = make_reader(fh).get_summary()
    if summary is None or summary.statistics is None:
        raise RecordingError(f"{path}: no summary (was the recording finished?)")
    return {
        summary.channels[cid].topic: n
        for cid, n in summary.statistics.channel_message_counts.items()
    }


def replay(
    cfg: Config,
    path: str | Path,
    speed: float = 1.0,
    patterns: Sequence[str] = DEFAULT_REPLAY,
    install_signals: bool = True,
) -> int:
    """Publish a recording's messages whose key suffix matches one of ``patterns`` (fnmatch),
    paced by their recorded arrival times ``speed`` × faster, on this config's robot keys.

    Stamps and sequence numbers are kept as recorded; publishing blocks rather than drops
    (recorded data must arrive whole). Returns the exit code.
    """
    from mfrpinp.bus.qos import SENSOR_LOSSLESS
    from mfrpinp.bus.service import ServiceRuntime

    if speed <= 0:
        raise ValueError("speed must be > 0")
    items = []
    for t, key, msg in read_recording(path):
        parts = Keys(cfg.key_prefix, cfg.robot_id).split(key)
        if parts is None:
            continue
        if any(fnmatch.fnmatchcase(parts[1], pat) for pat in patterns):
            items.append((t, parts[1], msg))
    if not items:
        raise RecordingError(f"{path}: no message matches {list(patterns)}")
    with ServiceRuntime(cfg, "replay", install_signals=install_signals) as rt:
        pubs: dict[str, Any] = {}
        rt.info.update({"source": str(path), "speed": str(speed)})
        rt.status = "ok"
        t0, wall0 = items[0][0], time.monotonic()
        sent = 0
        for t, suffix, msg in items:
            delay = wall0 + (t - t0) * 1e-9 / speed - time.monotonic()
            if delay > 0 and rt.stop.wait(delay):
                break
            pub = pubs.get(suffix)
            if pub is None:
                pub = pubs[suffix] = rt.bus.publisher(f"{rt.keys.base}/{suffix}", SENSOR_LOSSLESS)
            pub.put(msg)
            sent += 1
            rt.gauges["published"] = float(sent)
        rt.status = "stopping"
        log.info("replay: published %d of %d messages from %s", sent, len(items), path)
    return 0


__all__ = [
    "DEFAULT_REPLAY",
    "Recorder",
    "RecordingError",
    "from_json",
    "read_recording",
    "recording_counts",
    "replay",
    "to_json",
]
