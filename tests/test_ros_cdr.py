"""CDR conversion: every message type round-trips, checked against rosbags' own deserialiser."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from mfrpinp.config import RobotParams
from mfrpinp.ros import cdr
from mfrpinp.ros.cdr import CdrError
from mfrpinp.schemas import Estimate, FusedState, Imu, Odometry, Wheels

TS = cdr.typestore()
STAMP = 1_700_000_123_456_789_012  # ns: sec and nanosec both non-trivial


def _ros(data: bytes, msgtype: str):
    """rosbags' own deserialiser (the oracle for everything we write)."""
    return TS.deserialize_cdr(data, msgtype)


def _stamp_ns(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def test_imu_round_trip():
    m = Imu(stamp_ns=STAMP, seq=3, gyro=(0.1, -0.2, 0.3), accel=(1.0, -2.0, 9.81))
    data = cdr.imu_to_cdr(m, frame_id="imu")
    assert data[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation header
    r = _ros(data, cdr.IMU)
    assert _stamp_ns(r) == STAMP and r.header.frame_id == "imu"
    assert (r.angular_velocity.x, r.angular_velocity.y, r.angular_velocity.z) == m.gyro
    assert (r.linear_acceleration.x, r.linear_acceleration.y, r.linear_acceleration.z) == m.accel
    assert r.orientation_covariance[0] == -1.0  # "no orientation" by the ROS convention
    back = cdr.imu_from_cdr(data, seq=3)
    assert back == m


def test_an_imu_heading_is_written_as_its_orientation():
    """The IMU's own heading (``Imu.yaw``, read from a bag's orientation) goes out as a level
    orientation that rosbags reads back and our bag reader turns into the same yaw."""
    m = Imu(stamp_ns=STAMP, seq=3, gyro=(0.1, -0.2, 0.3), accel=(1.0, -2.0, 9.81), yaw=2.9)
    r = _ros(cdr.imu_to_cdr(m), cdr.IMU)
    q = r.orientation
    assert q.x == q.y == 0.0 and math.isclose(2 * math.atan2(q.z, q.w), 2.9, abs_tol=1e-12)
    assert r.orientation_covariance[0] == r.orientation_covariance[4] == cdr.UNKNOWN_VARIANCE
    back = cdr.imu_from_ros_mounted(r, seq=3, mount=None)
    assert math.isclose(back.yaw, 2.9, abs_tol=1e-12) and back.gyro == m.gyro
    none = cdr.imu_from_ros_mounted(_ros(cdr.imu_to_cdr(m.model_copy(update={"yaw": None})),
                                         cdr.IMU), seq=3, mount=None)  # fmt: skip
    assert none.yaw is None


def test_odometry_round_trip_with_and_without_twist():
    pose_cov = np.array([[0.04, 0.01, 0.002], [0.01, 0.09, -0.003], [0.002, -0.003, 0.0025]])
    icp = Odometry(stamp_ns=STAMP, seq=1, source="icp", pose=(1.5, -2.0, 2.5), pose_cov=pose_cov)
    data = cdr.odometry_to_cdr(icp, "map", "base_link")
    r = _ros(data, cdr.ODOMETRY)
    assert _stamp_ns(r) == STAMP and r.header.frame_id == "map" and r.child_frame_id == "base_link"
    assert (r.pose.pose.position.x, r.pose.pose.position.y) == (1.5, -2.0)
    q = r.pose.pose.orientation
    assert math.isclose(2 * math.atan2(q.z, q.w), 2.5, abs_tol=1e-12) and q.x == q.y == 0.0
    c = np.asarray(r.pose.covariance).reshape(6, 6)
    # Row-major over (x, y, z, rot x, rot y, rot z): our (x, y, θ) sit at 0, 1, 5.
    assert c[0, 0] == 0.04 and c[1, 1] == 0.09 and c[5, 5] == 0.0025
    assert c[0, 1] == c[1, 0] == 0.01 and c[0, 5] == c[5, 0] == 0.002 and c[1, 5] == -0.003
    assert c[2, 2] == c[3, 3] == c[4, 4] == cdr.UNKNOWN_VARIANCE
    assert np.all(np.asarray(r.twist.covariance)[::7] == cdr.UNKNOWN_VARIANCE)  # no twist
    back = cdr.odometry_from_cdr(data, "icp", seq=1)
    assert back.twist is None and back.pose[:2] == icp.pose[:2]
    assert math.isclose(back.pose[2], 2.5, abs_tol=1e-12)
    np.testing.assert_allclose(back.pose_cov, pose_cov, atol=1e-15)

    vo = Odometry(
        stamp_ns=STAMP,
        seq=2,
        source="vo",
        pose=(0.0, 1.0, -3.0),
        pose_cov=np.eye(3) * 0.01,
        twist=(0.7, -0.05, 0.4),
        twist_cov=np.diag([0.0004, 0.0009, 0.0001]),
    )
    data = cdr.odometry_to_cdr(vo)
    r = _ros(data, cdr.ODOMETRY)
    t = r.twist.twist
    assert (t.linear.x, t.linear.y, t.angular.z) == (0.7, -0.05, 0.4)
    tc = np.asarray(r.twist.covariance).reshape(6, 6)
    assert (tc[0, 0], tc[1, 1], tc[5, 5]) == (0.0004, 0.0009, 0.0001)
    back = cdr.odometry_from_cdr(data, "vo", seq=2)
    assert back.twist == vo.twist and np.allclose(back.twist_cov, vo.twist_cov)
    assert math.isclose(back.pose[2], -3.0, abs_tol=1e-12)


def test_odometry_written_by_rosbags_is_read():
    """The other direction: a message built and serialised by rosbags alone."""
    t = TS.types
    qz, qw = math.sin(0.3), math.cos(0.3)  # yaw 0.6 rad, deliberately not normalised below
    cov = np.zeros(36)
    msg = t[cdr.ODOMETRY](
        header=t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=12, nanosec=34), frame_id="odom"
        ),
        child_frame_id="base",
        pose=t["geometry_msgs/msg/PoseWithCovariance"](
            pose=t["geometry_msgs/msg/Pose"](
                position=t["geometry_msgs/msg/Point"](x=3.0, y=4.0, z=0.5),
                orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=2 * qz, w=2 * qw),
            ),
            covariance=cov,
        ),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](
            twist=t["geometry_msgs/msg/Twist"](
                linear=t["geometry_msgs/msg/Vector3"](x=1.0, y=0.0, z=0.0),
                angular=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.5),
            ),
            covariance=cov,
        ),
    )
    data = bytes(TS.serialize_cdr(msg, cdr.ODOMETRY))
    # An all-zero pose covariance means "not given": the caller's default is used.
    with pytest.raises(CdrError, match="all zero"):
        cdr.odometry_from_cdr(data, "icp", 0)
    odo = cdr.odometry_from_cdr(data, "icp", 0, default_pose_cov=np.eye(3) * 0.01)
    assert odo.stamp_ns == 12_000_000_034 and odo.pose[:2] == (3.0, 4.0)
    assert math.isclose(odo.pose[2], 0.6, abs_tol=1e-12) and odo.twist is None
    # As wheel odometry: wheel speeds that reproduce u = 1 m/s, θ̇ = 0.5 rad/s.
    robot = RobotParams()
    w = cdr.wheels_from_odometry_ros(_ros(data, cdr.ODOMETRY), 5, robot)
    w_l, w_r = w.omega
    assert math.isclose(robot.r_w * (w_l + w_r) / 2, 1.0)
    assert math.isclose(robot.r_w * (w_r - w_l) / robot.L, 0.5)


def test_wheels_round_trips():
    robot = RobotParams()
    m = Wheels(stamp_ns=STAMP, seq=9, omega=(12.5, 14.0))
    js = cdr.wheels_to_joint_state_cdr(m, "l", "r")
    r = _ros(js, cdr.JOINT_STATE)
    assert list(r.name) == ["l", "r"] and list(r.velocity) == [12.5, 14.0]
    assert _stamp_ns(r) == STAMP
    assert cdr.wheels_from_joint_state_cdr(js, 9, ("l",), ("r",)) == m
    with pytest.raises(CdrError, match="none of the joints"):
        cdr.wheels_from_joint_state_cdr(js, 9, ("front_left",), ("r",))
    # Skid-steer: several joints per side are averaged.
    t = TS.types
    four = t[cdr.JOINT_STATE](
        header=t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id=""
        ),
        name=["fl", "fr", "rl", "rr"],
        position=np.zeros(0),
        velocity=np.array([1.0, 3.0, 2.0, 5.0]),
        effort=np.zeros(0),
    )
    w4 = cdr.wheels_from_joint_state_cdr(
        bytes(TS.serialize_cdr(four, cdr.JOINT_STATE)), 0, ("fl", "rl"), ("fr", "rr")
    )
    assert w4.omega == (1.5, 4.0) and w4.stamp_ns == 1_000_000_000

    wo = cdr.wheels_to_odometry_cdr(m, robot)
    back = cdr.wheels_from_odometry_ros(_ros(wo, cdr.ODOMETRY), 9, robot)
    np.testing.assert_allclose(back.omega, m.omega, rtol=1e-12)
    assert back.stamp_ns == STAMP


def test_estimate_as_odometry_uses_calibrated_std_in_the_right_slots():
    theta = 0.8
    std_raw = np.array([0.1, 0.2, 0.03, 0.4, 0.1, 0.05])
    e = Estimate(
        stamp_ns=STAMP - 20_000_000,
        seq=0,
        target_stamp_ns=STAMP,
        mean=(1.0, 2.0, theta, 0.6, 0.3, -0.2),
        std_raw=std_raw,
        std=1.7 * std_raw,
        q_hat=1.7,
        mode="physics",
    )
    data = cdr.estimate_to_cdr(e, "odom", "base_link")
    r = _ros(data, cdr.ODOMETRY)
    assert _stamp_ns(r) == STAMP  # the stamp the estimate is for
    s = 1.7 * std_raw
    pc = np.asarray(r.pose.covariance).reshape(6, 6)
    np.testing.assert_allclose([pc[0, 0], pc[1, 1], pc[5, 5]], s[:3] ** 2)
    assert pc[2, 2] == pc[3, 3] == pc[4, 4] == cdr.UNKNOWN_VARIANCE
    assert pc[0, 1] == pc[0, 5] == pc[1, 5] == 0.0
    # Body-frame twist: rotate the inertial velocity by -θ.
    c, sn = math.cos(theta), math.sin(theta)
    t = r.twist.twist
    np.testing.assert_allclose(
        [t.linear.x, t.linear.y, t.angular.z], [c * 0.6 + sn * 0.3, -sn * 0.6 + c * 0.3, -0.2]
    )
    tc = np.asarray(r.twist.covariance).reshape(6, 6)
    R = np.array([[c, -sn], [sn, c]])
    np.testing.assert_allclose(tc[:2, :2], R.T @ np.diag(s[3:5] ** 2) @ R, rtol=1e-12)
    assert math.isclose(tc[5, 5], s[5] ** 2)
    # Trace is rotation-invariant: the body covariance holds the same total variance.
    assert math.isclose(tc[0, 0] + tc[1, 1], s[3] ** 2 + s[4] ** 2)
    assert np.allclose(tc, tc.T)
    q = r.pose.pose.orientation
    assert math.isclose(math.atan2(2 * q.w * q.z, 1 - 2 * q.z**2), theta)


def test_a_fused_state_and_an_estimate_share_one_odometry_mapping():
    """A fused state is written exactly as an estimate of the same mean and (calibrated)
    covariance: byte-identical nav_msgs/Odometry; the yaw is wrapped (a quaternion with
    w >= 0), and an overflowing covariance is refused as non-finite for both."""
    rng = np.random.default_rng(7)
    a = rng.normal(size=(6, 6))
    cov_raw = a @ a.T * 1e-3
    mean = (4.0, -2.0, -3.9, 0.7, 0.2, -0.1)  # θ < −π: written as −3.9 + 2π
    e = Estimate(stamp_ns=STAMP - 1, seq=0, target_stamp_ns=STAMP, mean=mean,
                 std_raw=np.sqrt(np.diag(cov_raw)), std=2.0 * np.sqrt(np.diag(cov_raw)),
                 q_hat=2.0, mode="physics", cov_raw=cov_raw)  # fmt: skip
    f = FusedState(stamp_ns=STAMP, seq=0, mean=mean, cov=cov_raw * 4.0)
    data = cdr.fused_state_to_cdr(f, "odom", "base_link")
    assert data == cdr.estimate_to_cdr(e, "odom", "base_link")
    assert data == cdr.state_to_cdr(STAMP, mean, cov_raw * 4.0, "odom", "base_link")
    r = _ros(data, cdr.ODOMETRY)
    q = r.pose.pose.orientation
    yaw = -3.9 + 2 * math.pi
    assert q.w >= 0 and math.isclose(cdr.quaternion_yaw(q.x, q.y, q.z, q.w), yaw)
    pose_cov, twist_cov = cdr.estimate_covariances(e)
    np.testing.assert_array_equal(r.pose.covariance, pose_cov)
    np.testing.assert_array_equal(r.twist.covariance, twist_cov)
    big = np.eye(6)
    big[3:5, 3:5] = 1.7e308  # finite, but R(θ)ᵀ C R(θ) overflows at θ = π/4
    with pytest.raises(CdrError) as exc:
        cdr.fused_state_to_cdr(FusedState(stamp_ns=1, seq=0, mean=(0, 0, math.pi / 4, 0, 0, 0),
                                          cov=big))  # fmt: skip
    assert exc.value.kind == "non_finite"
    huge = np.eye(6) * 1e300
    s = np.sqrt(np.diag(huge))
    overflowing = Estimate(stamp_ns=1, seq=0, target_stamp_ns=1, mean=(0,) * 6, std_raw=s,
                           std=s * 1e10, q_hat=1e10, mode="physics", cov_raw=huge)  # fmt: skip
    with pytest.raises(CdrError) as exc:  # cov_raw · q̂² = 1e320: inf
        cdr.estimate_to_cdr(overflowing)
    assert exc.value.kind == "non_finite"


@pytest.mark.parametrize("msgtype", [cdr.IMU, cdr.ODOMETRY, cdr.JOINT_STATE])
def test_malformed_payloads_are_refused_with_one_error_type(msgtype):
    good = {
        cdr.IMU: cdr.imu_to_cdr(Imu(stamp_ns=1, seq=0, gyro=(0, 0, 0), accel=(0, 0, 9.8))),
        cdr.ODOMETRY: cdr.odometry_to_cdr(
            Odometry(stamp_ns=1, seq=0, source="icp", pose=(0, 0, 0), pose_cov=np.eye(3))
        ),
        cdr.JOINT_STATE: cdr.wheels_to_joint_state_cdr(Wheels(stamp_ns=1, seq=0, omega=(1, 2))),
    }[msgtype]
    rng = np.random.default_rng(0)
    for bad in (b"", good[:3], good[: len(good) // 2], rng.bytes(7)):
        with pytest.raises(CdrError) as exc:
            cdr.deserialize(bad, msgtype, 1 << 20)
        assert exc.value.kind == "malformed"
    with pytest.raises(CdrError) as exc:
        cdr.deserialize(good, msgtype, 16)
    assert exc.value.kind == "oversize"
    with pytest.raises(CdrError, match="unsupported ROS type"):
        cdr.deserialize(good, "std_msgs/msg/String", 1 << 20)


def test_non_finite_and_bad_stamps_are_refused():
    imu = _ros(cdr.imu_to_cdr(Imu(stamp_ns=5, seq=0, gyro=(0, 0, 0), accel=(0, 0, 9.8))), cdr.IMU)
    imu.angular_velocity.z = float("nan")
    with pytest.raises(CdrError) as exc:
        cdr.imu_from_cdr(bytes(TS.serialize_cdr(imu, cdr.IMU)), 0)
    assert exc.value.kind == "non_finite"
    imu.angular_velocity.z = 0.0
    imu.header.stamp.sec = -1
    with pytest.raises(CdrError) as exc:
        cdr.imu_from_cdr(bytes(TS.serialize_cdr(imu, cdr.IMU)), 0)
    assert exc.value.kind == "bad_stamp"

    odo = _ros(
        cdr.odometry_to_cdr(
            Odometry(stamp_ns=1, seq=0, source="icp", pose=(0, 0, 0), pose_cov=np.eye(3))
        ),
        cdr.ODOMETRY,
    )
    odo.pose.covariance = odo.pose.covariance.copy()  # rosbags hands out read-only views
    odo.pose.covariance[7] = float("inf")
    with pytest.raises(CdrError) as exc:
        cdr.odometry_from_cdr(bytes(TS.serialize_cdr(odo, cdr.ODOMETRY)), "icp", 0)
    assert exc.value.kind == "non_finite"
    odo.pose.covariance[7] = -1.0  # negative variance: the schema refuses it
    with pytest.raises(CdrError) as exc:
        cdr.odometry_from_cdr(bytes(TS.serialize_cdr(odo, cdr.ODOMETRY)), "icp", 0)
    assert exc.value.kind == "bad_field"
    odo.pose.covariance[7] = 1.0
    odo.pose.pose.orientation.w = 0.0  # zero quaternion
    with pytest.raises(CdrError, match="zero norm"):
        cdr.odometry_from_cdr(bytes(TS.serialize_cdr(odo, cdr.ODOMETRY)), "icp", 0)


def test_core_system_needs_neither_rosbags_nor_mcap():
    """The bridge is optional: with both libraries unimportable, the services and the CLI load
    and the simulator runs (ROS code is imported only when ros.enabled or a bag is replayed)."""
    code = (
        "import sys; sys.modules['rosbags'] = None; sys.modules['mcap'] = None\n"
        "from mfrpinp.config import load_config\n"
        "from mfrpinp.services.sensors.service import load_source\n"
        "import mfrpinp.services.inference.service, mfrpinp.cli, mfrpinp.apps.launcher\n"
        "print(load_source(load_config(env={}), 'sim', 1.0, 0).counts()['wheels'])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "50"
