"""rosbag2 files (.db3, .mcap, or a bag folder with metadata.yaml) -> our sensor streams.

Topics come from ``ros.bag_topics`` (default ``ros.topics``): ``imu`` (``sensor_msgs/Imu``) and
``wheels`` (``nav_msgs/Odometry`` wheel odometry or ``sensor_msgs/JointState``, told apart by the
type recorded in the bag) are required; ``icp`` and ``vo`` (``nav_msgs/Odometry``) are optional.
Stamps are the messages' ``header.stamp`` (the measurement time), not the bag's record time;
a message whose header stamp is zero (never set by its driver) falls back to the record time.
Per stream, samples are sorted by stamp and a repeated stamp is dropped (counted).

Bad input never stops the replay: a message that does not decode (malformed CDR, NaN, a bad
covariance) is counted in ``meta["bag_rejected"]`` and logged rate-limited. A missing required
topic, a topic of an unexpected type, or a file that is not a bag raises
:class:`~mfrpinp.io.warthog.LogFormatError` naming what the bag holds.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mfrpinp.config import Config
from mfrpinp.core.streams import ImuStream, OdomStream, SensorLog, WheelStream
from mfrpinp.io.warthog import LogFormatError

log = logging.getLogger(__name__)

BAG_SUFFIXES = (".db3", ".mcap")


def is_bag(path: str | Path) -> bool:
    """A rosbag2 storage file (by suffix) or a bag folder (holds metadata.yaml)."""
    p = Path(path)
    return (p.is_dir() and (p / "metadata.yaml").is_file()) or (
        p.is_file() and p.suffix.lower() in BAG_SUFFIXES
    )


def _size(p: Path) -> int:
    return sum(f.stat().st_size for f in p.iterdir()) if p.is_dir() else p.stat().st_size


def read_bag(path: str | Path, cfg: Config) -> SensorLog:
    """Read the configured topics of a rosbag2 file into a :class:`SensorLog`.

    Raises:
        LogFormatError: not a readable bag, too large, a required topic missing or of the wrong
            type, or no valid IMU/wheel sample at all.
    """
    from rosbags.rosbag2 import Reader

    from mfrpinp.ros import cdr

    p = Path(path)
    if not p.exists():
        raise LogFormatError(f"{p}: no such file")
    if _size(p) > cfg.replay.max_file_bytes:
        raise LogFormatError(f"{p}: larger than replay.max_file_bytes")
    topics = cfg.ros.topics_for_bags()
    ros = cfg.ros
    rp = cfg.replay
    default_cov = np.diag([rp.icp_pos_std_m**2, rp.icp_pos_std_m**2, rp.icp_yaw_std_rad**2])
    try:
        reader = Reader(p)
        reader.open()
    except Exception as exc:  # noqa: BLE001 - rosbags raises several types for bad files
        hint = (
            " (an mfrpinp recording? play it with `mfrpinp replay`)" if p.suffix == ".mcap" else ""
        )
        raise LogFormatError(f"{p}: not a readable rosbag2 file ({exc}){hint}") from None
    try:
        present = {c.topic: c.msgtype for c in reader.connections}
        want = {"imu": topics.imu, "wheels": topics.wheels, "icp": topics.icp, "vo": topics.vo}
        expected = {
            "imu": (cdr.IMU,),
            "wheels": (cdr.ODOMETRY, cdr.JOINT_STATE),
            "icp": (cdr.ODOMETRY,),
            "vo": (cdr.ODOMETRY,),
        }
        held = ", ".join(f"{t} ({m})" for t, m in sorted(present.items())) or "nothing"
        for stream in ("imu", "wheels"):
            if want[stream] not in present:
                raise LogFormatError(
                    f"{p}: required {stream} topic {want[stream]!r} is not in the bag "
                    f"(it holds {held}; set ros.bag_topics.{stream})"
                )
        used: dict[str, str] = {}
        for stream, topic in want.items():
            if not topic or topic not in present:
                if topic:
                    log.info("bag %s: optional %s topic %s absent", p, stream, topic)
                continue
            if present[topic] not in expected[stream]:
                raise LogFormatError(
                    f"{p}: topic {topic!r} has type {present[topic]}, the {stream} stream needs "
                    f"{' or '.join(expected[stream])}"
                )
            used[topic] = stream

        convert: dict[str, Callable[[Any, int], Any]] = {
            "imu": lambda m, s: cdr.imu_from_ros(m, s),
            "icp": lambda m, s: cdr.odometry_from_ros(
                m, "icp", s, default_cov, ros.unknown_variance
            ),
            "vo": lambda m, s: cdr.odometry_from_ros(m, "vo", s, default_cov, ros.unknown_variance),
        }
        if present[topics.wheels] == cdr.JOINT_STATE:
            convert["wheels"] = lambda m, s: cdr.wheels_from_joint_state_ros(
                m, s, ros.left_joints, ros.right_joints
            )
        else:
            convert["wheels"] = lambda m, s: cdr.wheels_from_odometry_ros(m, s, cfg.robot)

        out: dict[str, list[Any]] = {s: [] for s in used.values()}
        rejected: Counter[str] = Counter()
        conns = [c for c in reader.connections if c.topic in used]
        for conn, t_rec, raw in reader.messages(connections=conns):
            stream = used[conn.topic]
            try:
                msg = cdr.deserialize(raw, conn.msgtype, ros.max_payload_bytes)
                if msg.header.stamp.sec == 0 and msg.header.stamp.nanosec == 0:
                    # A driver that never sets its stamps: the record time is the best we have.
                    sec, nsec = divmod(int(t_rec), 1_000_000_000)
                    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
                out[stream].append(convert[stream](msg, len(out[stream])))
            except (cdr.CdrError, ValueError) as exc:
                rejected[stream] += 1
                if rejected[stream] <= 3 or rejected[stream] % 1000 == 0:
                    log.warning(
                        "bag %s: rejected %s message #%d: %s", p, stream, rejected[stream], exc
                    )
    finally:
        reader.close()

    duplicates: Counter[str] = Counter()

    def ordered(stream: str) -> list[Any]:
        msgs = sorted(out.get(stream, []), key=lambda m: m.stamp_ns)
        keep = [m for i, m in enumerate(msgs) if i == 0 or m.stamp_ns > msgs[i - 1].stamp_ns]
        duplicates[stream] = len(msgs) - len(keep)
        return keep

    wheels, imu = ordered("wheels"), ordered("imu")
    if not wheels or not imu:
        raise LogFormatError(
            f"{p}: no valid {'wheel' if not wheels else 'IMU'} sample "
            f"(rejected: {dict(rejected) or 'none'})"
        )

    def stamps(msgs: list[Any]) -> np.ndarray:
        return np.array([m.stamp_ns for m in msgs], dtype=np.int64)

    def odom(stream: str) -> OdomStream | None:
        msgs = ordered(stream)
        if not msgs:
            return None
        with_twist = all(m.twist is not None for m in msgs)
        return OdomStream(
            source=stream,
            stamp_ns=stamps(msgs),
            pose=np.array([m.pose for m in msgs], dtype=float),
            pose_cov=np.array([m.pose_cov for m in msgs], dtype=float),
            twist=np.array([m.twist for m in msgs], dtype=float) if with_twist else None,
            twist_cov=np.array([m.twist_cov for m in msgs], dtype=float) if with_twist else None,
        )

    return SensorLog(
        wheels=WheelStream(stamps(wheels), np.array([m.omega for m in wheels], dtype=float)),
        imu=ImuStream(
            stamps(imu),
            np.array([m.gyro for m in imu], dtype=float),
            np.array([m.accel for m in imu], dtype=float),
        ),
        icp=odom("icp"),
        vo=odom("vo"),
        meta={
            "source": "rosbag2",
            "path": str(p),
            "topics": {s: t for t, s in used.items()},
            "bag_rejected": dict(rejected),
            "bag_duplicates": {k: v for k, v in duplicates.items() if v},
        },
    )


__all__ = ["BAG_SUFFIXES", "is_bag", "read_bag"]
