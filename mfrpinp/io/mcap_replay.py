"""Read an MCAP recording of :mod:`.mcap_record` back (every message validated again: JSON
only, nothing unpickled) and play it into the system, paced as recorded, stamps kept."""

from __future__ import annotations

import base64
import fnmatch
import json
import logging
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from mfrpinp.config import Config
from mfrpinp.io.mcap_record import MESSAGE_ENCODING, SCHEMA_ENCODING, RecordingError
from mfrpinp.schemas import MESSAGE_TYPES, Keys, Message, Weights

log = logging.getLogger(__name__)

DEFAULT_REPLAY = ("sensors/*", "sim/*")
"""Key suffixes replayed by default: the robot's data, so the services recompute the rest."""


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
    "from_json",
    "read_recording",
    "recording_counts",
    "replay",
]
