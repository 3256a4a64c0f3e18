"""Test helper: ROS bags written by rosbags alone (its writers, typestores and serialisers).

Messages are built from rosbags' own type classes and serialised with ``serialize_cdr``
(rosbag2) or ``serialize_ros1`` (ROS 1), never through :mod:`mfrpinp.ros.cdr`, so a reader
bug cannot hide behind a matching writer bug.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

T0_NS = 1_700_000_000 * 1_000_000_000
IMU, ODOM, TF = "sensor_msgs/msg/Imu", "nav_msgs/msg/Odometry", "tf2_msgs/msg/TFMessage"
JOINTS = "sensor_msgs/msg/JointState"


@dataclass
class BagData:
    """Plain arrays for a bag. Stamps int64 ns; twist/pose covariances [N, 3, 3] on (x, y, yaw)."""

    imu_ns: np.ndarray | None = None
    gyro: np.ndarray | None = None  # [N, 3] IMU frame
    accel: np.ndarray | None = None  # [N, 3] IMU frame
    quat: np.ndarray | None = None  # [N, 4] (x, y, z, w) world <- imu, or None
    imu_frame: str = "imu_link"
    odom_ns: np.ndarray | None = None
    odom_pose: np.ndarray | None = None  # [N, 3]
    odom_twist: np.ndarray | None = None  # [N, 3] body (u, v, r)
    odom_twist_cov: np.ndarray | None = None  # [N, 3, 3]
    icp_ns: np.ndarray | None = None
    icp_pose: np.ndarray | None = None
    tf_static: list[tuple[str, str, tuple[float, ...], tuple[float, ...]]] = field(
        default_factory=list
    )  # (parent, child, translation xyz, quaternion xyzw)
    topics: dict[str, str] = field(
        default_factory=lambda: {
            "imu": "/imu/data", "wheels": "/wheel/odom", "icp": "/lidar/odom", "tf": "/tf_static"
        }
    )  # fmt: skip


def from_sim(log, r_w: float, L: float, imu: bool = True) -> BagData:
    """A bag of a simulated run (a ``SensorLog``): level IMU at the base (``imu``), wheel
    odometry (body twist from the wheel speeds with radius ``r_w`` and track ``L`` [m]), ICP;
    stamps moved to a realistic ROS time (``T0_NS`` on)."""
    w = log.wheels
    u = r_w * (w.omega[:, 0] + w.omega[:, 1]) / 2
    yr = r_w * (w.omega[:, 1] - w.omega[:, 0]) / L
    n = len(w.stamp_ns)
    cov = np.broadcast_to(np.diag([0.02, 0.03, 0.01]), (n, 3, 3))
    d = BagData(
        odom_ns=w.stamp_ns + T0_NS,
        odom_pose=np.zeros((n, 3)),
        odom_twist=np.stack([u, np.zeros(n), yr], 1),
        odom_twist_cov=cov,
        icp_ns=log.icp.stamp_ns + T0_NS,
        icp_pose=log.icp.pose,
    )
    if imu:
        d.imu_ns, d.gyro, d.accel = log.imu.stamp_ns + T0_NS, log.imu.gyro, log.imu.accel
    return d


def _store(ros1: bool):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_JAZZY)
    if TF not in ts.types:  # noetic's store lacks tf2_msgs: its definition, as in ROS 1
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", TF))
    return ts


def _planar36(c3: np.ndarray | None, unknown: float = 1e6) -> np.ndarray:
    full = np.diag([unknown] * 6).astype(float)
    if c3 is not None:
        idx = (0, 1, 5)
        full[np.ix_(idx, idx)] = c3
    return full.reshape(36)


def _write_messages(w: Any, msgs: list[tuple[str, str, int, bytes]], ts: Any) -> None:
    """Write ``msgs`` (``(topic, type, stamp_ns, payload)``, in stamp order) through a rosbags
    ROS 1 or rosbag2 writer ``w``: both take one connection per topic, added the first time the
    topic is written."""
    conns: dict[str, Any] = {}
    for topic, typ, t, payload in msgs:
        if topic not in conns:
            conns[topic] = w.add_connection(topic, typ, typestore=ts)
        w.write(conns[topic], t, payload)


def write(path: Path, data: BagData, kind: str = "sqlite3") -> Path:
    """Write ``data`` as a ``kind`` bag (``sqlite3``, ``mcap``: rosbag2; ``ros1``: .bag)."""
    ros1 = kind == "ros1"
    ts = _store(ros1)
    T = ts.types

    def stamp(ns: int):
        s, n = divmod(int(ns), 1_000_000_000)
        return T["builtin_interfaces/msg/Time"](sec=s, nanosec=n)

    def header(ns: int, frame: str):
        if ros1:
            return T["std_msgs/msg/Header"](seq=0, stamp=stamp(ns), frame_id=frame)
        return T["std_msgs/msg/Header"](stamp=stamp(ns), frame_id=frame)

    def vec(v) -> object:
        return T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def quat(q) -> object:
        return T["geometry_msgs/msg/Quaternion"](
            x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])
        )

    def ser(msg, typ: str) -> bytes:
        return bytes(ts.serialize_ros1(msg, typ) if ros1 else ts.serialize_cdr(msg, typ))

    msgs: list[tuple[str, str, int, bytes]] = []  # (topic, type, record ns, payload)
    tp = data.topics
    if data.imu_ns is not None:
        for i, t in enumerate(data.imu_ns):
            q = data.quat[i] if data.quat is not None else (0.0, 0.0, 0.0, 1.0)
            ocov = np.zeros(9) if data.quat is not None else np.r_[-1.0, np.zeros(8)]
            m = T[IMU](
                header=header(t, data.imu_frame),
                orientation=quat(q),
                orientation_covariance=ocov,
                angular_velocity=vec(data.gyro[i]),
                angular_velocity_covariance=np.zeros(9),
                linear_acceleration=vec(data.accel[i]),
                linear_acceleration_covariance=np.zeros(9),
            )
            msgs.append((tp["imu"], IMU, int(t) + 2_000_000, ser(m, IMU)))

    def odom(t: int, pose, twist, twist_cov, frame: str) -> bytes:
        half = float(pose[2]) / 2
        m = T[ODOM](
            header=header(t, frame),
            child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](
                pose=T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](
                        x=float(pose[0]), y=float(pose[1]), z=0.0
                    ),
                    orientation=quat((0.0, 0.0, math.sin(half), math.cos(half))),
                ),
                covariance=_planar36(np.diag([0.05**2, 0.05**2, 0.02**2])),
            ),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](
                    linear=vec((twist[0], twist[1], 0.0)), angular=vec((0.0, 0.0, twist[2]))
                ),
                covariance=_planar36(twist_cov) if twist_cov is not None else np.zeros(36),
            ),
        )
        return ser(m, ODOM)

    if data.odom_ns is not None:
        for i, t in enumerate(data.odom_ns):
            c = None if data.odom_twist_cov is None else data.odom_twist_cov[i]
            payload = odom(t, data.odom_pose[i], data.odom_twist[i], c, "odom")
            msgs.append((tp["wheels"], ODOM, int(t) + 3_000_000, payload))
    if data.icp_ns is not None:
        for i, t in enumerate(data.icp_ns):
            payload = odom(t, data.icp_pose[i], (0, 0, 0), None, "map")
            msgs.append((tp["icp"], ODOM, int(t) + 30_000_000, payload))
    if data.tf_static:
        first = min(int(m[2]) for m in msgs) - 1_000_000 if msgs else T0_NS
        tfs = [
            T["geometry_msgs/msg/TransformStamped"](
                header=header(first, parent),
                child_frame_id=child,
                transform=T["geometry_msgs/msg/Transform"](translation=vec(xyz), rotation=quat(q)),
            )
            for parent, child, xyz, q in data.tf_static
        ]
        msgs.append((tp["tf"], TF, first, ser(T[TF](transforms=tfs), TF)))
    msgs.sort(key=lambda m: m[2])

    if ros1:
        from rosbags.rosbag1 import Writer as Writer1

        path = path.with_suffix(".bag")
        with Writer1(path) as w:
            _write_messages(w, msgs, ts)
        return path
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        _write_messages(w, msgs, ts)
    return path
