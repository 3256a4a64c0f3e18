"""The CDR layer every mapping of :mod:`mfrpinp.ros.cdr` stands on: the ROS type names, the
refusal type (:class:`CdrError`), rosbags' typestore, (de)serialisation with our size bound,
stamps, headers, the planar <-> ROS 6×6 covariance slots and the ``nav_msgs/Odometry`` and
``geometry_msgs/PoseWithCovariance`` builders that the sensor and state mappings share."""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache
from typing import Any

import numpy as np

from mfrpinp.core.geometry import quaternion_to_yaw, yaw_to_quaternion
from mfrpinp.core.units import NS
from mfrpinp.errors import MfrpinpError

IMU = "sensor_msgs/msg/Imu"
ODOMETRY = "nav_msgs/msg/Odometry"
JOINT_STATE = "sensor_msgs/msg/JointState"
POSE_WITH_COVARIANCE_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
ROS_TYPES = (IMU, ODOMETRY, JOINT_STATE)

UNKNOWN_VARIANCE = 1e6
"""Default variance for the 3-D states a planar estimator does not estimate [m², rad²]."""

PLANAR = (0, 1, 5)
"""Rows/columns of ``(x, y, θ)`` (pose) or ``(u, v, θ̇)`` (twist) in a ROS 6×6 covariance."""

DEFAULT_MAX_BYTES = 1024 * 1024


class CdrError(MfrpinpError):
    """A CDR payload that is refused; ``kind`` names the class of fault."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(f"[{kind}] {message}")
        self.kind = kind


@lru_cache(maxsize=1)
def typestore() -> Any:
    """rosbags' typestore of ROS 2 Jazzy message definitions (their RIHS01 hashes are those of
    Humble..Rolling for the types used here)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


# -- small helpers -------------------------------------------------------------------------


def stamp_to_ns(sec: int, nanosec: int) -> int:
    """``builtin_interfaces/Time`` -> ns; refuses negative or out-of-range stamps."""
    if sec < 0 or not 0 <= nanosec < NS:
        raise CdrError("bad_stamp", f"stamp sec={sec} nanosec={nanosec} is not a valid time >= 0")
    return int(sec) * NS + int(nanosec)


def _time(stamp_ns: int) -> Any:
    T = typestore().types["builtin_interfaces/msg/Time"]
    sec, nsec = divmod(int(stamp_ns), NS)
    if sec > 2**31 - 1:
        raise ValueError(f"stamp {stamp_ns} ns does not fit builtin_interfaces/Time (int32 s)")
    return T(sec=sec, nanosec=nsec)


def header(stamp_ns: int, frame_id: str) -> Any:
    return typestore().types["std_msgs/msg/Header"](stamp=_time(stamp_ns), frame_id=frame_id)


def vec3(x: float, y: float, z: float) -> Any:
    return typestore().types["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=float(z))


def quaternion_yaw(x: float, y: float, z: float, w: float) -> float:
    """Yaw [rad] in (−π, π] of a message's orientation quaternion; refuses a zero quaternion
    (:func:`mfrpinp.core.geometry.quaternion_to_yaw`, which is norm-invariant, does the rest)."""
    if not x * x + y * y + z * z + w * w > 1e-12:
        raise CdrError("bad_field", "orientation quaternion has zero norm")
    return quaternion_to_yaw(x, y, z, w)


def embed_cov(cov3: np.ndarray | None, unknown_variance: float = UNKNOWN_VARIANCE) -> np.ndarray:
    """A 3×3 planar covariance placed at rows/columns (0, 1, 5) of a flat ROS 6×6 (36,)."""
    full = np.zeros((6, 6))
    full[np.diag_indices(6)] = unknown_variance
    if cov3 is not None:
        full[np.ix_(PLANAR, PLANAR)] = np.asarray(cov3, dtype=float)
    return full.reshape(36)


def planar_cov(flat36: np.ndarray) -> np.ndarray:
    """The (0, 1, 5) block of a flat 6×6 ROS covariance, symmetrised (ROS writers round)."""
    full = np.asarray(flat36, dtype=float).reshape(6, 6)
    c = full[np.ix_(PLANAR, PLANAR)]
    return (c + c.T) / 2.0


def serialize(msg: Any, msgtype: str) -> bytes:
    return bytes(typestore().serialize_cdr(msg, msgtype))


def deserialize(data: bytes | bytearray | memoryview, msgtype: str, max_bytes: int) -> Any:
    """rosbags' deserialisation of ``msgtype``, with our size bound and one error type."""
    if msgtype not in ROS_TYPES:
        raise CdrError("bad_field", f"unsupported ROS type {msgtype!r} (known: {ROS_TYPES})")
    n = len(data)
    if n > max_bytes:
        raise CdrError("oversize", f"{msgtype}: payload of {n} bytes > {max_bytes}")
    try:
        return typestore().deserialize_cdr(bytes(data), msgtype)
    except Exception as exc:  # noqa: BLE001 - rosbags raises SerdeError, struct.error, ...
        raise CdrError("malformed", f"{msgtype}: {type(exc).__name__}: {str(exc)[:200]}") from None


def check_finite(what: str, *values: Any) -> None:
    for v in values:
        if not np.all(np.isfinite(np.asarray(v, dtype=float))):
            raise CdrError("non_finite", f"{what} holds NaN or Inf")


def header_ns(msg: Any) -> int:
    return stamp_to_ns(int(msg.header.stamp.sec), int(msg.header.stamp.nanosec))


def pose_with_covariance(pose: Sequence[float], pose_cov36: np.ndarray) -> Any:
    """``geometry_msgs/PoseWithCovariance`` of a planar pose ``[x, y, θ]`` (z = 0)."""
    ts = typestore().types
    qx, qy, qz, qw = (float(v) for v in yaw_to_quaternion(pose[2]))
    return ts["geometry_msgs/msg/PoseWithCovariance"](
        pose=ts["geometry_msgs/msg/Pose"](
            position=ts["geometry_msgs/msg/Point"](x=float(pose[0]), y=float(pose[1]), z=0.0),
            orientation=ts["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
        ),
        covariance=np.asarray(pose_cov36, dtype=np.float64),
    )


def pose_with_covariance_to_cdr(
    stamp_ns: int, pose: Sequence[float], pose_cov36: np.ndarray, frame_id: str = "odom"
) -> bytes:
    """A planar pose ``[x, y, θ]`` [m, m, rad] with a flat (36,) ROS covariance as
    ``geometry_msgs/PoseWithCovarianceStamped`` CDR (what Foxglove draws with its ellipse)."""
    check_finite("pose", *pose, *np.asarray(pose_cov36, dtype=float).ravel())
    msg = typestore().types[POSE_WITH_COVARIANCE_STAMPED](
        header=header(stamp_ns, frame_id), pose=pose_with_covariance(pose, pose_cov36)
    )
    return serialize(msg, POSE_WITH_COVARIANCE_STAMPED)


def ros2msg_definition(msgtype: str) -> str:
    """The concatenated ``.msg`` text of a type and its dependencies (``ros2msg`` schemas, as
    MCAP and the Foxglove WebSocket protocol carry them)."""
    return typestore().generate_msgdef(msgtype, ros_version=2)[0]


def odometry_msg(
    stamp_ns: int,
    pose: Sequence[float],
    pose_cov36: np.ndarray,
    twist: Sequence[float],
    twist_cov36: np.ndarray,
    frame_id: str,
    child_frame_id: str,
) -> Any:
    ts = typestore().types
    return ts[ODOMETRY](
        header=header(stamp_ns, frame_id),
        child_frame_id=child_frame_id,
        pose=pose_with_covariance(pose, pose_cov36),
        twist=ts["geometry_msgs/msg/TwistWithCovariance"](
            twist=ts["geometry_msgs/msg/Twist"](
                linear=vec3(twist[0], twist[1], 0.0), angular=vec3(0.0, 0.0, twist[2])
            ),
            covariance=np.asarray(twist_cov36, dtype=np.float64),
        ),
    )
