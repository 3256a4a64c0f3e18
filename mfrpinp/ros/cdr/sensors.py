"""Sensor messages <-> ROS 2 CDR: ``sensor_msgs/Imu``, ``nav_msgs/Odometry`` (ICP, VO and
wheel odometry) and ``sensor_msgs/JointState`` (the mapping is in :mod:`mfrpinp.ros.cdr`'s
docstring)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from mfrpinp.config import RobotParams
from mfrpinp.core.geometry import yaw_to_quaternion
from mfrpinp.core.imu_mount import ImuToBase, matrix_yaw, quat_matrix
from mfrpinp.ros.cdr.base import (
    DEFAULT_MAX_BYTES,
    IMU,
    JOINT_STATE,
    ODOMETRY,
    UNKNOWN_VARIANCE,
    CdrError,
    check_finite,
    deserialize,
    embed_cov,
    header,
    header_ns,
    odometry_msg,
    planar_cov,
    quaternion_yaw,
    serialize,
    typestore,
    vec3,
)
from mfrpinp.schemas import Imu, Odometry, Wheels

# -- Imu -------------------------------------------------------------------------------------


def imu_to_cdr(m: Imu, frame_id: str = "imu_link") -> bytes:
    """A :class:`Imu` as ``sensor_msgs/Imu`` CDR. With a ``yaw`` the orientation is that
    heading, level (roll and pitch at :data:`UNKNOWN_VARIANCE`, the yaw's variance 0 =
    unknown, as REP 145 reads a zero); without one there is no orientation
    (``orientation_covariance[0] = −1``, the ROS convention)."""
    ts = typestore().types
    orientation_cov = np.zeros(9)
    if m.yaw is None:
        quat = (0.0, 0.0, 0.0, 1.0)
        orientation_cov[0] = -1.0
    else:
        quat = tuple(float(v) for v in yaw_to_quaternion(m.yaw))
        orientation_cov[0] = orientation_cov[4] = UNKNOWN_VARIANCE
    qx, qy, qz, qw = quat
    msg = ts[IMU](
        header=header(m.stamp_ns, frame_id),
        orientation=ts["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
        orientation_covariance=orientation_cov,
        angular_velocity=vec3(*m.gyro),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=vec3(*m.accel),
        linear_acceleration_covariance=np.zeros(9),
    )
    return serialize(msg, IMU)


def imu_from_cdr(data: bytes, seq: int, max_bytes: int = DEFAULT_MAX_BYTES) -> Imu:
    """``sensor_msgs/Imu`` CDR -> :class:`Imu` (gyro [rad/s], accel [m/s²], stamp [ns])."""
    msg = deserialize(data, IMU, max_bytes)
    return imu_from_ros(msg, seq)


def imu_from_ros(msg: Any, seq: int) -> Imu:
    g, a = msg.angular_velocity, msg.linear_acceleration
    gyro, accel = (g.x, g.y, g.z), (a.x, a.y, a.z)
    check_finite("sensor_msgs/Imu", gyro, accel)
    return Imu(stamp_ns=header_ns(msg), seq=seq, gyro=gyro, accel=accel, mag=None)


def imu_from_ros_mounted(
    msg: Any, seq: int, mount: ImuToBase | None, orientation_yaw: bool = True
) -> Imu:
    """:func:`imu_from_ros` moved to the base frame by ``mount`` (None: the IMU is level at the
    base), with the IMU's orientation as ``yaw`` when it has one and ``orientation_yaw``."""
    m = imu_from_ros(msg, seq)
    q = imu_orientation(msg)
    if mount is None:
        yaw = None if q is None else matrix_yaw(quat_matrix(q))
        gyro, accel = m.gyro, m.accel
    else:
        gyro, accel, yaw = mount.apply(m.stamp_ns, m.gyro, m.accel, q)
    return Imu(
        stamp_ns=m.stamp_ns,
        seq=seq,
        gyro=tuple(gyro),
        accel=tuple(accel),
        yaw=yaw if orientation_yaw else None,
    )


def imu_orientation(msg: Any) -> tuple[float, float, float, float] | None:
    """A ``sensor_msgs/Imu``'s orientation ``(x, y, z, w)`` (world <- IMU), or None when it has
    none: ``orientation_covariance[0] == -1`` (the message's convention), a zero or non-finite
    quaternion."""
    cov = np.asarray(msg.orientation_covariance, dtype=float)
    q = msg.orientation
    quat = (float(q.x), float(q.y), float(q.z), float(q.w))
    if (cov.size and cov[0] == -1.0) or not np.all(np.isfinite(quat)):
        return None
    if not sum(v * v for v in quat) > 1e-9:
        return None
    return quat


# -- Odometry --------------------------------------------------------------------------------


def odometry_to_cdr(
    m: Odometry,
    frame_id: str = "odom",
    child_frame_id: str = "base_link",
    unknown_variance: float = UNKNOWN_VARIANCE,
) -> bytes:
    """An :class:`Odometry` as ``nav_msgs/Odometry`` CDR (absent twist: zeros, unknown cov)."""
    twist = (0.0, 0.0, 0.0) if m.twist is None else m.twist
    twist_cov = (
        None if m.twist is None else (np.zeros((3, 3)) if m.twist_cov is None else m.twist_cov)
    )
    msg = odometry_msg(
        m.stamp_ns,
        m.pose,
        embed_cov(np.asarray(m.pose_cov), unknown_variance),
        twist,
        embed_cov(twist_cov, unknown_variance),
        frame_id,
        child_frame_id,
    )
    return serialize(msg, ODOMETRY)


def odometry_from_cdr(
    data: bytes,
    source: str,
    seq: int,
    default_pose_cov: np.ndarray | None = None,
    unknown_variance: float = UNKNOWN_VARIANCE,
    max_bytes: int = DEFAULT_MAX_BYTES,
) -> Odometry:
    """``nav_msgs/Odometry`` CDR -> :class:`Odometry` of ``source`` (``icp``, ``vo``, ``wheel``)."""
    return odometry_from_ros(
        deserialize(data, ODOMETRY, max_bytes), source, seq, default_pose_cov, unknown_variance
    )


def odometry_from_ros(
    msg: Any,
    source: str,
    seq: int,
    default_pose_cov: np.ndarray | None = None,
    unknown_variance: float = UNKNOWN_VARIANCE,
) -> Odometry:
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    tw = msg.twist.twist
    pose_cov36 = np.asarray(msg.pose.covariance, dtype=float)
    twist_cov36 = np.asarray(msg.twist.covariance, dtype=float)
    check_finite(
        "nav_msgs/Odometry",
        (p.x, p.y, q.x, q.y, q.z, q.w, tw.linear.x, tw.linear.y, tw.angular.z),
        pose_cov36,
        twist_cov36,
    )
    if pose_cov36.shape != (36,) or twist_cov36.shape != (36,):
        raise CdrError("bad_field", "nav_msgs/Odometry covariances must have 36 entries")
    pose = (float(p.x), float(p.y), quaternion_yaw(q.x, q.y, q.z, q.w))
    pose_cov = planar_cov(pose_cov36)
    if not np.any(np.diag(pose_cov) > 0):
        if default_pose_cov is None:
            raise CdrError("bad_field", "nav_msgs/Odometry pose covariance is all zero")
        pose_cov = np.asarray(default_pose_cov, dtype=float)
    twist_cov = planar_cov(twist_cov36)
    d = np.diag(twist_cov)
    has_twist = bool(np.all(d > 0) and np.all(d < unknown_variance))
    try:
        return Odometry(
            stamp_ns=header_ns(msg),
            seq=seq,
            source=source,
            pose=pose,
            pose_cov=pose_cov,
            twist=(float(tw.linear.x), float(tw.linear.y), float(tw.angular.z))
            if has_twist
            else None,
            twist_cov=twist_cov if has_twist else None,
        )
    except ValueError as exc:  # pydantic: asymmetric covariance, negative variance, ...
        raise CdrError("bad_field", f"nav_msgs/Odometry: {str(exc)[:300]}") from None


def wheels_from_odometry_ros(
    msg: Any, seq: int, robot: RobotParams, unknown_variance: float = UNKNOWN_VARIANCE
) -> Wheels:
    """Wheel speeds [rad/s] that give a wheel-odometry message's body twist (u, θ̇); the twist
    ``[u, v, θ̇]`` and its planar covariance ride along when that covariance is usable (its
    (0, 1, 5) diagonal in ``(0, unknown_variance)``; drivers often leave it zero)."""
    tw = msg.twist.twist
    u, v, r = float(tw.linear.x), float(tw.linear.y), float(tw.angular.z)
    cov36 = np.asarray(msg.twist.covariance, dtype=float)
    check_finite("nav_msgs/Odometry twist", (u, v, r), cov36)
    w_l = (u - r * robot.L / 2.0) / robot.r_w
    w_r = (u + r * robot.L / 2.0) / robot.r_w
    twist, twist_cov = None, None
    if cov36.shape == (36,):
        c = planar_cov(cov36)
        d = np.diag(c)
        if np.all(d > 0) and np.all(d < unknown_variance):
            twist, twist_cov = (u, v, r), c
    try:
        return Wheels(
            stamp_ns=header_ns(msg), seq=seq, omega=(w_l, w_r), twist=twist, twist_cov=twist_cov
        )
    except ValueError as exc:  # pydantic: an asymmetric or indefinite covariance
        raise CdrError("bad_field", f"nav_msgs/Odometry twist: {str(exc)[:300]}") from None


def wheels_to_odometry_cdr(
    m: Wheels,
    robot: RobotParams,
    frame_id: str = "odom",
    child_frame_id: str = "base_link",
    twist_var: float = 1e-3,
    unknown_variance: float = UNKNOWN_VARIANCE,
) -> bytes:
    """Wheel speeds as a wheel-odometry ``nav_msgs/Odometry`` (body twist only; the pose is not
    integrated here: zero with an unknown covariance)."""
    w_l, w_r = m.omega
    u = robot.r_w * (w_r + w_l) / 2.0
    r = robot.r_w * (w_r - w_l) / robot.L
    pose_cov = np.full(36, 0.0)
    pose_cov[::7] = unknown_variance
    msg = odometry_msg(
        m.stamp_ns,
        (0.0, 0.0, 0.0),
        pose_cov,
        (u, 0.0, r),
        embed_cov(np.eye(3) * twist_var, unknown_variance),
        frame_id,
        child_frame_id,
    )
    return serialize(msg, ODOMETRY)


# -- JointState ------------------------------------------------------------------------------


def wheels_to_joint_state_cdr(
    m: Wheels, left: str = "left_wheel_joint", right: str = "right_wheel_joint"
) -> bytes:
    """Wheel speeds as ``sensor_msgs/JointState`` (velocity [rad/s]; position/effort empty)."""
    ts = typestore().types
    msg = ts[JOINT_STATE](
        header=header(m.stamp_ns, ""),
        name=[left, right],
        position=np.zeros(0),
        velocity=np.asarray(m.omega, dtype=np.float64),
        effort=np.zeros(0),
    )
    return serialize(msg, JOINT_STATE)


def wheels_from_joint_state_ros(
    msg: Any, seq: int, left: Sequence[str], right: Sequence[str]
) -> Wheels:
    """Average velocity of the ``left`` and ``right`` joints -> :class:`Wheels` [rad/s]."""
    names = list(msg.name)
    vel = np.asarray(msg.velocity, dtype=float)
    if len(vel) != len(names):
        raise CdrError("bad_field", f"JointState has {len(names)} names, {len(vel)} velocities")

    def side(which: Sequence[str]) -> float:
        idx = [names.index(n) for n in which if n in names]
        if not idx:
            raise CdrError("bad_field", f"JointState has none of the joints {list(which)}")
        return float(np.mean(vel[idx]))

    omega = (side(left), side(right))
    check_finite("sensor_msgs/JointState velocity", omega)
    return Wheels(stamp_ns=header_ns(msg), seq=seq, omega=omega)


def wheels_from_joint_state_cdr(
    data: bytes,
    seq: int,
    left: Sequence[str] = ("left_wheel_joint",),
    right: Sequence[str] = ("right_wheel_joint",),
    max_bytes: int = DEFAULT_MAX_BYTES,
) -> Wheels:
    return wheels_from_joint_state_ros(deserialize(data, JOINT_STATE, max_bytes), seq, left, right)
