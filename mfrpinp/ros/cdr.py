"""Our schema messages <-> ROS 2 messages as CDR bytes, through rosbags' typestore.

All (de)serialisation is rosbags' (``Typestore.serialize_cdr`` / ``deserialize_cdr``); this
module only maps fields. Payloads carry the 4-byte CDR encapsulation header, as on the wire of
rmw_zenoh and in rosbag2 files.

Mapping (units: m, rad, s, m/s, rad/s, m/s²; stamps ``header.stamp`` <-> ``stamp_ns``):

- ``sensor_msgs/Imu`` <-> :class:`~mfrpinp.schemas.Imu`: ``angular_velocity`` = ``gyro``,
  ``linear_acceleration`` = ``accel``. The orientation is ``yaw`` (a level quaternion; roll
  and pitch at ``UNKNOWN_VARIANCE``) when the message has one, else the identity quaternion with
  ``orientation_covariance[0] = -1`` (the ROS convention for "no orientation"); zero
  (= unknown) covariances elsewhere. On input the live bridge ignores the orientation
  (:func:`imu_from_ros`), bags read it as ``yaw`` (:func:`imu_from_ros_mounted`); ``mag`` is
  None.
- ``nav_msgs/Odometry`` <-> :class:`~mfrpinp.schemas.Odometry` (ICP, VO or wheel odometry):
  the planar pose ``[x, y, θ]`` is ``position.x``, ``position.y`` and the yaw of the quaternion
  (z-axis rotation); the body twist ``[u, v, θ̇]`` is ``twist.linear.x``, ``twist.linear.y``,
  ``twist.angular.z`` (nav_msgs' twist is in ``child_frame_id``, the body frame, like ours).
  Covariances are 6×6 row-major over ``(x, y, z, rot x, rot y, rot z)``: our 3×3 blocks sit on
  the rows/columns ``(0, 1, 5)``; the other diagonal entries get ``unknown_variance``. On input a
  twist whose covariance diagonal at ``(0, 1, 5)`` is not all in ``(0, unknown_variance)`` is
  taken as absent (publishers that do not measure velocity leave it zero); a pose covariance of
  zeros is replaced by the caller's default.
- ``nav_msgs/Odometry`` -> :class:`~mfrpinp.schemas.Wheels` (wheel odometry in): the wheel
  speeds that produce its body twist under the robot's kinematics,
  ``ω_L = (u − θ̇ L/2) / r_w``, ``ω_R = (u + θ̇ L/2) / r_w`` [rad/s], and the twist itself with
  its planar covariance when that is set.
- ``sensor_msgs/Imu`` orientation: :func:`imu_orientation` (None when the message has none).
- ``sensor_msgs/JointState`` <-> :class:`~mfrpinp.schemas.Wheels`: ``velocity`` of the named
  left/right wheel joints (averaged when a side has several, e.g. skid-steer) [rad/s].
- :class:`~mfrpinp.schemas.Estimate` -> ``nav_msgs/Odometry`` (the estimate out): stamp =
  ``target_stamp_ns``; pose from ``mean[0:3]`` (θ wrapped to (−π, π]); the inertial velocity
  ``(ẋ, ẏ)`` is rotated into the body frame, ``θ̇`` is ``twist.angular.z``. The covariances
  are *calibrated*: ``cov_raw · q̂²`` (or ``diag(std²)``, ``std = q̂ · σ_raw``, without
  ``cov_raw``); pose: its (x, y, θ) block in the ``(0, 1, 5)`` slots (``[0] = σ_x²``,
  ``[7] = σ_y²``, ``[35] = σ_θ²``) plus ``drift_std²`` on the diagonal; twist: ``R(θ)ᵀ C_vv
  R(θ)`` in the ``(0, 1)`` block and ``[35] = σ_θ̇²``; z, roll, pitch (and their rates) get
  ``unknown_variance``.
- :class:`~mfrpinp.schemas.FusedState` -> ``nav_msgs/Odometry`` (the ground-truth UKF's states
  in a ``record --ros2`` file): the same mapping (:func:`state_to_cdr`) of ``mean`` and ``cov``,
  stamped ``stamp_ns``.

Decoding errors raise :class:`CdrError` (``kind``: ``oversize``, ``malformed``, ``non_finite``,
``bad_stamp``, ``bad_field``); nothing non-finite leaves this module (a state whose covariance
overflows on the way out raises ``non_finite``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import lru_cache
from typing import Any

import numpy as np

from mfrpinp.config import RobotParams
from mfrpinp.core.geometry import quaternion_to_yaw, wrap_angle, yaw_to_quaternion
from mfrpinp.core.imu_mount import ImuToBase, matrix_yaw, quat_matrix
from mfrpinp.core.units import NS
from mfrpinp.errors import MfrpinpError
from mfrpinp.schemas import Estimate, FusedState, Imu, Odometry, Wheels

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


def _header(stamp_ns: int, frame_id: str) -> Any:
    return typestore().types["std_msgs/msg/Header"](stamp=_time(stamp_ns), frame_id=frame_id)


def _vec3(x: float, y: float, z: float) -> Any:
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


def _serialize(msg: Any, msgtype: str) -> bytes:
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


def _finite(what: str, *values: Any) -> None:
    for v in values:
        if not np.all(np.isfinite(np.asarray(v, dtype=float))):
            raise CdrError("non_finite", f"{what} holds NaN or Inf")


def _header_ns(msg: Any) -> int:
    return stamp_to_ns(int(msg.header.stamp.sec), int(msg.header.stamp.nanosec))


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
        header=_header(m.stamp_ns, frame_id),
        orientation=ts["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
        orientation_covariance=orientation_cov,
        angular_velocity=_vec3(*m.gyro),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=_vec3(*m.accel),
        linear_acceleration_covariance=np.zeros(9),
    )
    return _serialize(msg, IMU)


def imu_from_cdr(data: bytes, seq: int, max_bytes: int = DEFAULT_MAX_BYTES) -> Imu:
    """``sensor_msgs/Imu`` CDR -> :class:`Imu` (gyro [rad/s], accel [m/s²], stamp [ns])."""
    msg = deserialize(data, IMU, max_bytes)
    return imu_from_ros(msg, seq)


def imu_from_ros(msg: Any, seq: int) -> Imu:
    g, a = msg.angular_velocity, msg.linear_acceleration
    gyro, accel = (g.x, g.y, g.z), (a.x, a.y, a.z)
    _finite("sensor_msgs/Imu", gyro, accel)
    return Imu(stamp_ns=_header_ns(msg), seq=seq, gyro=gyro, accel=accel, mag=None)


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


def _pose_with_covariance(pose: Sequence[float], pose_cov36: np.ndarray) -> Any:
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
    _finite("pose", *pose, *np.asarray(pose_cov36, dtype=float).ravel())
    msg = typestore().types[POSE_WITH_COVARIANCE_STAMPED](
        header=_header(stamp_ns, frame_id), pose=_pose_with_covariance(pose, pose_cov36)
    )
    return _serialize(msg, POSE_WITH_COVARIANCE_STAMPED)


def ros2msg_definition(msgtype: str) -> str:
    """The concatenated ``.msg`` text of a type and its dependencies (``ros2msg`` schemas, as
    MCAP and the Foxglove WebSocket protocol carry them)."""
    return typestore().generate_msgdef(msgtype, ros_version=2)[0]


def _odometry_msg(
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
        header=_header(stamp_ns, frame_id),
        child_frame_id=child_frame_id,
        pose=_pose_with_covariance(pose, pose_cov36),
        twist=ts["geometry_msgs/msg/TwistWithCovariance"](
            twist=ts["geometry_msgs/msg/Twist"](
                linear=_vec3(twist[0], twist[1], 0.0), angular=_vec3(0.0, 0.0, twist[2])
            ),
            covariance=np.asarray(twist_cov36, dtype=np.float64),
        ),
    )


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
    msg = _odometry_msg(
        m.stamp_ns,
        m.pose,
        embed_cov(np.asarray(m.pose_cov), unknown_variance),
        twist,
        embed_cov(twist_cov, unknown_variance),
        frame_id,
        child_frame_id,
    )
    return _serialize(msg, ODOMETRY)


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
    _finite(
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
            stamp_ns=_header_ns(msg),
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
    _finite("nav_msgs/Odometry twist", (u, v, r), cov36)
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
            stamp_ns=_header_ns(msg), seq=seq, omega=(w_l, w_r), twist=twist, twist_cov=twist_cov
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
    msg = _odometry_msg(
        m.stamp_ns,
        (0.0, 0.0, 0.0),
        pose_cov,
        (u, 0.0, r),
        embed_cov(np.eye(3) * twist_var, unknown_variance),
        frame_id,
        child_frame_id,
    )
    return _serialize(msg, ODOMETRY)


# -- JointState ------------------------------------------------------------------------------


def wheels_to_joint_state_cdr(
    m: Wheels, left: str = "left_wheel_joint", right: str = "right_wheel_joint"
) -> bytes:
    """Wheel speeds as ``sensor_msgs/JointState`` (velocity [rad/s]; position/effort empty)."""
    ts = typestore().types
    msg = ts[JOINT_STATE](
        header=_header(m.stamp_ns, ""),
        name=[left, right],
        position=np.zeros(0),
        velocity=np.asarray(m.omega, dtype=np.float64),
        effort=np.zeros(0),
    )
    return _serialize(msg, JOINT_STATE)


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
    _finite("sensor_msgs/JointState velocity", omega)
    return Wheels(stamp_ns=_header_ns(msg), seq=seq, omega=omega)


def wheels_from_joint_state_cdr(
    data: bytes,
    seq: int,
    left: Sequence[str] = ("left_wheel_joint",),
    right: Sequence[str] = ("right_wheel_joint",),
    max_bytes: int = DEFAULT_MAX_BYTES,
) -> Wheels:
    return wheels_from_joint_state_ros(deserialize(data, JOINT_STATE, max_bytes), seq, left, right)


# -- states out (the estimate, fused states) ------------------------------------------------


def state_covariances(
    mean: Sequence[float],
    cov6: np.ndarray,
    unknown_variance: float = UNKNOWN_VARIANCE,
    pose_add_var: Sequence[float] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Flat (36,) ROS pose and twist covariances of a planar state ``mean = [x, y, θ, ẋ, ẏ,
    θ̇]`` with the (6, 6) covariance ``cov6``: the full (x, y, θ) block in the pose slots, the
    inertial velocity block rotated into the body frame, ``R(θ)ᵀ C_vv R(θ)``, and ``θ̇``'s
    variance in the twist slots; z, roll, pitch (and their rates) at ``unknown_variance``.
    ``pose_add_var``: (3,) variances added to the pose diagonal. Raises :class:`CdrError`
    (``non_finite``) when a covariance is not finite (e.g. overflows on the way)."""
    C = np.asarray(cov6, dtype=float)
    theta = float(mean[2])
    c, sn = math.cos(theta), math.sin(theta)
    R = np.array([[c, -sn], [sn, c]])  # body -> inertial
    pose3 = C[:3, :3].copy()
    if pose_add_var is not None:
        pose3 = pose3 + np.diag(np.asarray(pose_add_var, dtype=float))
    twist3 = np.zeros((3, 3))
    with np.errstate(over="ignore", invalid="ignore"):
        twist3[:2, :2] = R.T @ C[3:5, 3:5] @ R
    twist3[2, 2] = C[5, 5]
    _finite("state covariance", pose3, twist3)
    return embed_cov(pose3, unknown_variance), embed_cov(twist3, unknown_variance)


def state_body_twist(mean: Sequence[float]) -> tuple[float, float, float]:
    """``(u, v, θ̇)``: a state's inertial velocity ``(ẋ, ẏ)`` rotated into the body frame."""
    x_dot, y_dot, theta, r = float(mean[3]), float(mean[4]), float(mean[2]), float(mean[5])
    c, s = math.cos(theta), math.sin(theta)
    return (c * x_dot + s * y_dot, -s * x_dot + c * y_dot, r)


def state_to_cdr(
    stamp_ns: int,
    mean: Sequence[float],
    cov6: np.ndarray,
    frame_id: str = "odom",
    child_frame_id: str = "base_link",
    unknown_variance: float = UNKNOWN_VARIANCE,
    pose_add_var: Sequence[float] | None = None,
) -> bytes:
    """A planar state ``[x, y, θ, ẋ, ẏ, θ̇]`` with its (6, 6) covariance as ``nav_msgs/Odometry``
    CDR: the pose ``[x, y, θ]`` (θ wrapped to (−π, π] and written as a z-axis quaternion, so
    ``w >= 0``), the body twist (:func:`state_body_twist`) in ``child_frame_id``, the
    covariances of :func:`state_covariances`. The one mapping of the estimate and of fused
    states."""
    _finite("state mean", mean)
    pose_cov, twist_cov = state_covariances(mean, cov6, unknown_variance, pose_add_var)
    pose = (float(mean[0]), float(mean[1]), float(wrap_angle(float(mean[2]))))
    msg = _odometry_msg(
        stamp_ns,
        pose,
        pose_cov,
        state_body_twist(mean),
        twist_cov,
        frame_id,
        child_frame_id,
    )
    return _serialize(msg, ODOMETRY)


def _estimate_state_cov(e: Estimate) -> np.ndarray:
    """The estimate's calibrated (6, 6) covariance: ``cov_raw · q̂²`` (the estimator's
    propagated covariance), or ``diag(std²)`` from older producers without it."""
    if e.cov_raw is not None:
        with np.errstate(over="ignore", invalid="ignore"):
            return np.asarray(e.cov_raw, dtype=float) * np.square(np.float64(e.q_hat))
    return np.diag(np.asarray(e.std, dtype=float) ** 2)


def _drift_var(e: Estimate) -> np.ndarray | None:
    return None if e.drift_std is None else np.asarray(e.drift_std, dtype=float) ** 2


def estimate_covariances(
    e: Estimate, unknown_variance: float = UNKNOWN_VARIANCE
) -> tuple[np.ndarray, np.ndarray]:
    """Flat (36,) pose and twist covariances of an estimate (calibrated, body-frame twist).

    With the estimator's propagated covariance (``cov_raw``) the full (x, y, θ) pose block and
    the velocity block are used, scaled by ``q_hat²``; without it, the per-state σ. The HF
    odometry's drift (``drift_std``) is added to the pose diagonal: the pose is in the frame
    that odometry started in, and its drift is an error against it. (:func:`state_covariances`
    of the estimate's covariance.)"""
    return state_covariances(e.mean, _estimate_state_cov(e), unknown_variance, _drift_var(e))


def estimate_body_twist(e: Estimate) -> tuple[float, float, float]:
    """``(u, v, θ̇)``: the estimate's inertial velocity rotated into the body frame."""
    return state_body_twist(e.mean)


def estimate_to_cdr(
    e: Estimate,
    frame_id: str = "odom",
    child_frame_id: str = "base_link",
    unknown_variance: float = UNKNOWN_VARIANCE,
) -> bytes:
    """The estimate as ``nav_msgs/Odometry`` CDR, stamped ``target_stamp_ns`` (see module doc)."""
    return state_to_cdr(
        e.target_stamp_ns,
        e.mean,
        _estimate_state_cov(e),
        frame_id,
        child_frame_id,
        unknown_variance,
        _drift_var(e),
    )


def fused_state_to_cdr(
    f: FusedState,
    frame_id: str = "odom",
    child_frame_id: str = "base_link",
    unknown_variance: float = UNKNOWN_VARIANCE,
) -> bytes:
    """A fused (ground-truth UKF) state as ``nav_msgs/Odometry`` CDR, stamped ``stamp_ns``:
    the estimate's mapping (:func:`state_to_cdr`) of ``mean`` with its covariance ``cov``."""
    return state_to_cdr(f.stamp_ns, f.mean, f.cov, frame_id, child_frame_id, unknown_variance)


__all__ = [
    "IMU",
    "JOINT_STATE",
    "ODOMETRY",
    "POSE_WITH_COVARIANCE_STAMPED",
    "ROS_TYPES",
    "UNKNOWN_VARIANCE",
    "CdrError",
    "deserialize",
    "embed_cov",
    "estimate_covariances",
    "estimate_to_cdr",
    "fused_state_to_cdr",
    "imu_from_cdr",
    "imu_from_ros_mounted",
    "imu_orientation",
    "imu_to_cdr",
    "odometry_from_cdr",
    "odometry_to_cdr",
    "planar_cov",
    "pose_with_covariance_to_cdr",
    "ros2msg_definition",
    "quaternion_yaw",
    "state_body_twist",
    "state_covariances",
    "state_to_cdr",
    "typestore",
    "wheels_from_joint_state_cdr",
    "wheels_from_odometry_ros",
    "wheels_to_joint_state_cdr",
    "wheels_to_odometry_cdr",
]
