"""ROS bags -> our sensor streams: rosbag2 (.db3, .mcap, or a bag folder with metadata.yaml)
and ROS 1 (.bag), both through rosbags' ``AnyReader`` (the bag's own message definitions).

Topics come from ``ros.bag_topics``: ``wheels`` (``nav_msgs/Odometry`` wheel odometry or
``sensor_msgs/JointState``, told apart by the type recorded in the bag) is required; ``imu``
(``sensor_msgs/Imu``), ``icp`` and ``vo`` (``nav_msgs/Odometry``) may be absent or disabled
with ``""`` (:func:`mfrpinp.io.logs.absent_streams` says what each absence turns off). The IMU
is moved to ``base_link`` with ``ros.imu_mount`` or the bag's ``/tf_static``
(:mod:`mfrpinp.core.imu_mount`), and its orientation, when it publishes one, becomes
``ImuStream.yaw``. A wheel odometry's twist and covariance are kept (``WheelStream.twist``).

Stamps are the messages' ``header.stamp`` (the measurement time), not the bag's record time;
a message whose header stamp is zero (never set by its driver) falls back to the record time.
Per stream, samples are sorted by stamp and a repeated stamp is dropped (counted). A bag in
simulation time (stamps near 1970) is replayed as recorded, with one warning.

Bad input never stops the replay: a message that does not decode (malformed, NaN, a bad
covariance) is counted in ``meta["bag_rejected"]`` and logged rate-limited. A missing wheels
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
from mfrpinp.core.imu_mount import ImuToBase, mount_from_config, quat_matrix
from mfrpinp.core.streams import ImuStream, OdomStream, SensorLog, WheelStream
from mfrpinp.core.units import NS
from mfrpinp.io.warthog import LogFormatError

log = logging.getLogger(__name__)

BAG_SUFFIXES = (".db3", ".mcap", ".bag")
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
SIM_TIME_BEFORE_NS = 946_684_800 * NS  # 2000-01-01: earlier stamps are sim time


def is_bag(path: str | Path) -> bool:
    """A rosbag2 storage file or ROS 1 bag (by suffix), or a bag folder (holds metadata.yaml)."""
    p = Path(path)
    return (p.is_dir() and (p / "metadata.yaml").is_file()) or (
        p.is_file() and p.suffix.lower() in BAG_SUFFIXES
    )


def _size(p: Path) -> int:
    return sum(f.stat().st_size for f in p.iterdir()) if p.is_dir() else p.stat().st_size


def _transform(t: Any) -> tuple[np.ndarray, np.ndarray]:
    """A ``geometry_msgs/Transform`` as (R [3, 3], translation [3]) parent <- child."""
    q, v = t.rotation, t.translation
    return quat_matrix((q.x, q.y, q.z, q.w)), np.array([v.x, v.y, v.z], dtype=float)


def tf_chain(
    edges: dict[str, tuple[str, np.ndarray, np.ndarray]], base: str, frame: str
) -> tuple[np.ndarray, np.ndarray] | None:
    """``base <- frame`` (R [3, 3], origin of ``frame`` in ``base`` [3]) from static edges
    ``child -> (parent, R, t)``, or None when ``frame`` does not lead up to ``base``."""
    R, t = np.eye(3), np.zeros(3)
    f, seen = frame.lstrip("/"), set()
    base = base.lstrip("/")
    while f != base:
        if f in seen or f not in edges:
            return None
        seen.add(f)
        parent, Rp, tp = edges[f]
        R, t = Rp @ R, Rp @ t + tp
        f = parent
    return R, t


def read_bag(path: str | Path, cfg: Config) -> SensorLog:
    """Read the configured topics of a rosbag2 or ROS 1 bag into a :class:`SensorLog`.

    Raises:
        LogFormatError: not a readable bag, too large, the wheels topic missing, a topic of the
            wrong type, or no valid wheel sample at all.
    """
    from rosbags.highlevel import AnyReader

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
        reader = AnyReader([p], default_typestore=cdr.typestore())
        reader.open()
    except Exception as exc:  # noqa: BLE001 - rosbags raises several types for bad files
        hint = (
            " (an mfrpinp recording? play it with `mfrpinp replay`)" if p.suffix == ".mcap" else ""
        )
        raise LogFormatError(f"{p}: not a readable bag ({exc}){hint}") from None
    mb = ros.max_payload_bytes

    def decode(raw: bytes, msgtype: str) -> Any:
        if len(raw) > mb:
            raise cdr.CdrError("oversize", f"{msgtype}: payload of {len(raw)} bytes > {mb}")
        try:
            return reader.deserialize(raw, msgtype)
        except Exception as exc:  # noqa: BLE001 - rosbags raises several types for bad data
            raise cdr.CdrError("malformed", f"{msgtype}: {type(exc).__name__}: {exc}") from None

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
        if want["wheels"] not in present:
            raise LogFormatError(
                f"{p}: the wheels topic {want['wheels']!r} is not in the bag (it holds {held}; "
                "set ros.bag_topics.wheels)"
            )
        used: dict[str, str] = {}
        for stream, topic in want.items():
            if not topic or topic not in present:
                if topic:
                    log.info("bag %s: %s topic %s absent (it holds %s)", p, stream, topic, held)
                continue
            if present[topic] not in expected[stream]:
                raise LogFormatError(
                    f"{p}: topic {topic!r} has type {present[topic]}, the {stream} stream needs "
                    f"{' or '.join(expected[stream])}"
                )
            used[topic] = stream

        mount: ImuToBase | None = None
        mount_source = "none"
        if "imu" in used.values():
            tf = _imu_tf(reader, decode, topics.imu, topics.tf_static, present, ros.child_frame_id)
            if tf is not None and not ros.imu_mount.from_tf:
                tf = None
            mount = mount_from_config(ros.imu_mount, tf)
            mount_source = "tf_static" if tf is not None else "ros.imu_mount"
            if mount.identity:
                mount, mount_source = None, "none (level at the base)"
        orientation_yaw = ros.imu_mount.orientation_yaw

        convert: dict[str, Callable[[Any, int], Any]] = {
            "imu": lambda m, s: cdr.imu_from_ros_mounted(m, s, mount, orientation_yaw),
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
            convert["wheels"] = lambda m, s: cdr.wheels_from_odometry_ros(
                m, s, cfg.robot, ros.unknown_variance
            )

        out: dict[str, list[Any]] = {s: [] for s in used.values()}
        rejected: Counter[str] = Counter()
        conns = [c for c in reader.connections if c.topic in used]
        # The IMU's lever arm differences its gyro over time: feed it in stamp order.
        for conn, t_rec, raw in reader.messages(connections=conns):
            stream = used[conn.topic]
            try:
                msg = decode(raw, conn.msgtype)
                if msg.header.stamp.sec == 0 and msg.header.stamp.nanosec == 0:
                    # A driver that never sets its stamps: the record time is the best we have.
                    sec, nsec = divmod(int(t_rec), NS)
                    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
                out[stream].append(convert[stream](msg, len(out[stream])))
            except (cdr.CdrError, ValueError) as exc:
                rejected[stream] += 1
                if rejected[stream] <= 3 or rejected[stream] % 1000 == 0:
                    log.warning(
                        "bag %s: rejected %s message #%d: %s", p, stream, rejected[stream], exc
                    )
        is_ros1 = not reader.is2
    finally:
        reader.close()

    duplicates: Counter[str] = Counter()

    def ordered(stream: str) -> list[Any]:
        msgs = sorted(out.get(stream, []), key=lambda m: m.stamp_ns)
        keep = [m for i, m in enumerate(msgs) if i == 0 or m.stamp_ns > msgs[i - 1].stamp_ns]
        duplicates[stream] = len(msgs) - len(keep)
        return keep

    wheels, imu = ordered("wheels"), ordered("imu")
    if not wheels:
        raise LogFormatError(f"{p}: no valid wheel sample (rejected: {dict(rejected) or 'none'})")
    if "imu" in used.values() and not imu:
        log.warning("bag %s: no valid IMU sample (rejected %d): running without IMU", p,
                    rejected["imu"])  # fmt: skip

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

    # A wheel odometry's twist is used only when every message has one (a stream is one thing).
    w_twist = bool(wheels) and all(getattr(m, "twist", None) is not None for m in wheels)
    if wheels and not w_twist and present[topics.wheels] == cdr.ODOMETRY:
        log.info("bag %s: wheel odometry without a usable twist covariance: wheel speeds only", p)
    imu_stream = (
        ImuStream(
            stamps(imu),
            np.array([m.gyro for m in imu], dtype=float),
            np.array([m.accel for m in imu], dtype=float),
            yaw=np.array([m.yaw for m in imu], dtype=float)
            if all(m.yaw is not None for m in imu)
            else None,
        )
        if imu
        else ImuStream.empty()
    )
    first = min(int(wheels[0].stamp_ns), int(imu[0].stamp_ns) if imu else int(1 << 62))
    sim_time = first < SIM_TIME_BEFORE_NS
    if sim_time:
        log.warning(
            "bag %s: stamps start %.1f s after 1970: a simulation clock (use_sim_time); "
            "replayed as recorded",
            p,
            first * 1e-9,
        )
    return SensorLog(
        wheels=WheelStream(
            stamps(wheels),
            np.array([m.omega for m in wheels], dtype=float),
            twist=np.array([m.twist for m in wheels], dtype=float) if w_twist else None,
            twist_cov=np.array([m.twist_cov for m in wheels], dtype=float) if w_twist else None,
        ),
        imu=imu_stream,
        icp=odom("icp"),
        vo=odom("vo"),
        meta={
            "source": "rosbag1" if is_ros1 else "rosbag2",
            "path": str(p),
            "topics": {s: t for t, s in used.items()},
            "imu_mount": mount_source,
            "sim_time": sim_time,
            "bag_rejected": dict(rejected),
            "bag_duplicates": {k: v for k, v in duplicates.items() if v},
        },
    )


def _imu_tf(
    reader: Any,
    decode: Callable[[bytes, str], Any],
    imu_topic: str,
    tf_topic: str,
    present: dict[str, str],
    base_frame: str,
) -> tuple[np.ndarray, np.ndarray] | None:
    """``base_link <- imu`` from the bag's static transforms, or None (no /tf_static, no IMU
    message, or no chain from the IMU's ``frame_id`` to ``base_frame``)."""
    if not tf_topic or present.get(tf_topic) != TF_MESSAGE:
        return None
    imu_conns = [c for c in reader.connections if c.topic == imu_topic]
    frame = None
    for conn, _t, raw in reader.messages(connections=imu_conns):
        try:
            frame = str(decode(raw, conn.msgtype).header.frame_id)
            break
        except ValueError:
            continue
    if not frame:
        return None
    edges: dict[str, tuple[str, np.ndarray, np.ndarray]] = {}
    for conn, _t, raw in reader.messages(
        connections=[c for c in reader.connections if c.topic == tf_topic]
    ):
        try:
            for tr in decode(raw, conn.msgtype).transforms:
                R, t = _transform(tr.transform)
                if np.all(np.isfinite(R)) and np.all(np.isfinite(t)):
                    edges[str(tr.child_frame_id).lstrip("/")] = (
                        str(tr.header.frame_id).lstrip("/"),
                        R,
                        t,
                    )
        except ValueError as exc:
            log.warning("bag: a %s message does not decode: %s", tf_topic, exc)
    chain = tf_chain(edges, base_frame, frame)
    if chain is None:
        log.warning(
            "bag: /tf_static has no chain %s <- %s: using ros.imu_mount", base_frame, frame
        )
    return chain


__all__ = ["BAG_SUFFIXES", "is_bag", "read_bag", "tf_chain"]
