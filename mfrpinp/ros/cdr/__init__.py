"""Our schema messages <-> ROS 2 messages as CDR bytes, through rosbags' typestore.

This package's namespace is its interface (``from mfrpinp.ros import cdr``; ``cdr.imu_to_cdr``):
:mod:`~mfrpinp.ros.cdr.base` (types, errors, (de)serialisation, covariance slots),
:mod:`~mfrpinp.ros.cdr.sensors` (IMU, odometry, wheels in and out) and
:mod:`~mfrpinp.ros.cdr.states` (the estimate and fused states out).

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

from mfrpinp.ros.cdr.base import (
    DEFAULT_MAX_BYTES,
    IMU,
    JOINT_STATE,
    ODOMETRY,
    PLANAR,
    POSE_WITH_COVARIANCE_STAMPED,
    ROS_TYPES,
    UNKNOWN_VARIANCE,
    CdrError,
    deserialize,
    embed_cov,
    planar_cov,
    pose_with_covariance_to_cdr,
    quaternion_yaw,
    ros2msg_definition,
    stamp_to_ns,
    typestore,
)
from mfrpinp.ros.cdr.sensors import (
    imu_from_cdr,
    imu_from_ros,
    imu_from_ros_mounted,
    imu_orientation,
    imu_to_cdr,
    odometry_from_cdr,
    odometry_from_ros,
    odometry_to_cdr,
    wheels_from_joint_state_cdr,
    wheels_from_joint_state_ros,
    wheels_from_odometry_ros,
    wheels_to_joint_state_cdr,
    wheels_to_odometry_cdr,
)
from mfrpinp.ros.cdr.states import (
    estimate_body_twist,
    estimate_covariances,
    estimate_to_cdr,
    fused_state_to_cdr,
    state_body_twist,
    state_covariances,
    state_to_cdr,
)

__all__ = [
    "DEFAULT_MAX_BYTES",
    "IMU",
    "JOINT_STATE",
    "ODOMETRY",
    "PLANAR",
    "POSE_WITH_COVARIANCE_STAMPED",
    "ROS_TYPES",
    "UNKNOWN_VARIANCE",
    "CdrError",
    "deserialize",
    "embed_cov",
    "estimate_body_twist",
    "estimate_covariances",
    "estimate_to_cdr",
    "fused_state_to_cdr",
    "imu_from_cdr",
    "imu_from_ros",
    "imu_from_ros_mounted",
    "imu_orientation",
    "imu_to_cdr",
    "odometry_from_cdr",
    "odometry_from_ros",
    "odometry_to_cdr",
    "planar_cov",
    "pose_with_covariance_to_cdr",
    "quaternion_yaw",
    "ros2msg_definition",
    "stamp_to_ns",
    "state_body_twist",
    "state_covariances",
    "state_to_cdr",
    "typestore",
    "wheels_from_joint_state_cdr",
    "wheels_from_joint_state_ros",
    "wheels_from_odometry_ros",
    "wheels_to_joint_state_cdr",
    "wheels_to_odometry_cdr",
]
