"""sensors service, ``--source ros``: live ROS 2 topics in, our sensor streams out.

Subscribes (through :class:`~mfrpinp.ros.bridge.RosBridge`, rmw_zenoh or zenoh-bridge-ros2dds
keys) to ``ros.topics``: ``wheels`` (``nav_msgs/Odometry`` wheel odometry or
``sensor_msgs/JointState``, ``ros.wheels_type``), and where set ``imu`` (``sensor_msgs/Imu``,
moved to the base frame with ``ros.imu_mount``), ``icp`` and ``vo`` (``nav_msgs/Odometry``),
converts each message (header stamps become ``stamp_ns``) and publishes it on our keys. A
message that does not convert is rejected and counted (``ros_rejected:<topic>``) by the bridge;
the service keeps running.
"""

from __future__ import annotations

import logging

import numpy as np

from mfrpinp.bus.qos import SENSOR
from mfrpinp.bus.service import ServiceRuntime
from mfrpinp.config import Config

log = logging.getLogger(__name__)


def run_ros(cfg: Config, install_signals: bool = True) -> int:
    """Bridge ROS 2 sensor topics onto the bus until a signal arrives. Returns the exit code."""
    from mfrpinp.ros import cdr
    from mfrpinp.ros.bridge import RosBridge

    ros, topics = cfg.ros, cfg.ros.topics
    rp = cfg.replay
    default_cov = np.diag([rp.icp_pos_std_m**2, rp.icp_pos_std_m**2, rp.icp_yaw_std_rad**2])
    mb = ros.max_payload_bytes
    with ServiceRuntime(cfg, "sensors", install_signals=install_signals) as rt:
        bridge = RosBridge(rt.bus.session, ros, rt.bus.counters)
        seqs = {"wheels": 0, "imu": 0, "icp": 0, "vo": 0}
        pubs = {
            "wheels": rt.bus.publisher(rt.keys.wheels, SENSOR),
            "imu": rt.bus.publisher(rt.keys.imu, SENSOR),
            "icp": rt.bus.publisher(rt.keys.odom("icp"), SENSOR),
            "vo": rt.bus.publisher(rt.keys.odom("vo"), SENSOR),
        }

        def emit(stream: str, msg: object) -> None:
            pubs[stream].put(msg)
            seqs[stream] += 1

        from mfrpinp.core.imu_mount import mount_from_config

        mount = mount_from_config(ros.imu_mount)  # live: the configured mounting (no tf here)
        mount_or_none = None if mount.identity else mount

        def on_imu(data: bytes, _att: object) -> None:
            msg = cdr.deserialize(data, cdr.IMU, mb)
            emit(
                "imu",
                cdr.imu_from_ros_mounted(
                    msg, seqs["imu"], mount_or_none, ros.imu_mount.orientation_yaw
                ),
            )

        def on_wheels(data: bytes, _att: object) -> None:
            if ros.wheels_type == "joint_state":
                m = cdr.wheels_from_joint_state_cdr(
                    data, seqs["wheels"], ros.left_joints, ros.right_joints, mb
                )
            else:
                msg = cdr.deserialize(data, cdr.ODOMETRY, mb)
                m = cdr.wheels_from_odometry_ros(
                    msg, seqs["wheels"], cfg.robot, ros.unknown_variance
                )
            emit("wheels", m)

        def on_odom(stream: str):
            def handle(data: bytes, _att: object) -> None:
                emit(
                    stream,
                    cdr.odometry_from_cdr(
                        data, stream, seqs[stream], default_cov, ros.unknown_variance, mb
                    ),
                )

            return handle

        wheels_type = cdr.JOINT_STATE if ros.wheels_type == "joint_state" else cdr.ODOMETRY
        keys = [bridge.subscribe(topics.wheels, wheels_type, on_wheels)]
        if topics.imu:
            keys.append(bridge.subscribe(topics.imu, cdr.IMU, on_imu))
        else:
            log.warning("sensors: ros.topics.imu is empty: no IMU (the filters run without it)")
        for stream in ("icp", "vo"):
            topic = getattr(topics, stream)
            if topic:
                keys.append(bridge.subscribe(topic, cdr.ODOMETRY, on_odom(stream)))
        rt.info.update({"source": "ros", "ros_mode": ros.bridge_mode, "ros_keys": " ".join(keys)})
        rt.extra_counters.append(bridge.dropped)
        rt.status = "ok"
        log.info("sensors: bridging ROS 2 topics %s", keys)
        rt.stop.wait()
        bridge.close()
    return 0
