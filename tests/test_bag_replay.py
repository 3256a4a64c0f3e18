"""rosbag2 in, nav_msgs/Odometry out: bags written here with rosbags, real processes, real router.

In-process: the bag reader turns .db3 and .mcap bags back into exactly the streams written,
reads JointState wheels, counts malformed messages and refuses bags without the required
topics or with the wrong types. End to end: a bag (Imu + wheel odometry + LiDAR odometry)
replays through sensors -> groundtruth -> inference, and the estimate comes out on rmw_zenoh's
key as valid nav_msgs/Odometry CDR with the 33-byte attachment and liveliness tokens; and live
ROS 2 topics published on rmw_zenoh keys come into the system through `--source ros`.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from conftest import wait_for
from mfrpinp.bus.session import open_session
from mfrpinp.config import load_config
from mfrpinp.core.sim import simulate
from mfrpinp.core.streams import SensorLog, merged_events
from mfrpinp.io.bag import read_bag
from mfrpinp.io.warthog import LogFormatError
from mfrpinp.ros import cdr
from mfrpinp.ros import rmw_zenoh as rz
from mfrpinp.schemas import Estimate, Health, Imu, Keys, Odometry, Wheels
from mfrpinp.services.sensors.playback import message

KEYS = Keys("mfrpinp", "sim0")
CFG = load_config(env={})
TS = cdr.typestore()
T0_NS = 1_700_000_000 * 1_000_000_000  # a realistic ROS time for the bag's stamps
TOPICS = {"imu": "/imu/data", "wheels": "/wheel/odom", "icp": "/lidar/odom"}


def write_bag(
    path: Path,
    log: SensorLog,
    storage: str = "sqlite3",
    wheels_as: str = "odometry",
    extra: dict[str, list[bytes]] | None = None,
    topics: dict[str, str] = TOPICS,
) -> dict[str, int]:
    """Write ``log``'s imu, wheels and icp streams as a rosbag2 bag; returns counts per stream."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    wheel_type = cdr.JOINT_STATE if wheels_as == "joint_state" else cdr.ODOMETRY
    types = {"imu": cdr.IMU, "wheels": wheel_type, "icp": cdr.ODOMETRY}
    counts = dict.fromkeys(topics, 0)
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns = {s: w.add_connection(topics[s], types[s], typestore=TS) for s in topics}
        for ev in merged_events(log, tuple(topics)):
            m = message(log, ev, counts[ev.stream], T0_NS)
            if ev.stream == "imu":
                data = cdr.imu_to_cdr(m)
            elif ev.stream == "icp":
                data = cdr.odometry_to_cdr(m, "map", "base_link")
            elif wheels_as == "joint_state":
                data = cdr.wheels_to_joint_state_cdr(m)
            else:
                data = cdr.wheels_to_odometry_cdr(m, CFG.robot)
            # Record time a little after the measurement, as a real recorder would see it.
            w.write(conns[ev.stream], m.stamp_ns + 3_000_000, data)
            counts[ev.stream] += 1
        for stream, payloads in (extra or {}).items():
            for p in payloads:
                w.write(conns[stream], T0_NS, p)
    return counts


@pytest.fixture(scope="module")
def sim_log() -> SensorLog:
    return simulate(CFG, 20.0, 7)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_bag_reads_back_the_streams_written(tmp_path, sim_log, storage):
    counts = write_bag(tmp_path / "bag", sim_log, storage)
    for path in (
        tmp_path / "bag",
        *(tmp_path / "bag").glob("*.db3"),
        *(tmp_path / "bag").glob("*.mcap"),
    ):  # the bag folder, and the bare storage file alone
        got = read_bag(path, CFG)
        assert got.counts() == {
            "wheels": counts["wheels"],
            "imu": counts["imu"],
            "icp": counts["icp"],
        }
        # Header stamps (not the later record times) are the stamps.
        np.testing.assert_array_equal(got.wheels.stamp_ns, sim_log.wheels.stamp_ns + T0_NS)
        np.testing.assert_array_equal(got.icp.stamp_ns, sim_log.icp.stamp_ns + T0_NS)
        np.testing.assert_allclose(got.wheels.omega, sim_log.wheels.omega, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(got.imu.gyro, sim_log.imu.gyro)
        np.testing.assert_array_equal(got.imu.accel, sim_log.imu.accel)
        np.testing.assert_allclose(got.icp.pose, sim_log.icp.pose, atol=1e-12)
        np.testing.assert_allclose(got.icp.pose_cov, sim_log.icp.pose_cov, atol=1e-15)
        assert got.icp.twist is None and got.vo is None
        assert got.meta["bag_rejected"] == {}


def test_joint_state_wheels_bad_messages_and_bad_bags(tmp_path, sim_log):
    ok_imu = cdr.imu_to_cdr(Imu(stamp_ns=T0_NS, seq=0, gyro=(0, 0, 0), accel=(0, 0, 9.8)))
    nan_imu = TS.deserialize_cdr(ok_imu, cdr.IMU)
    nan_imu.linear_acceleration.x = float("nan")
    extra = {"imu": [b"\x00\x01\x00\x00garbage", bytes(TS.serialize_cdr(nan_imu, cdr.IMU))]}
    counts = write_bag(tmp_path / "js", sim_log, wheels_as="joint_state", extra=extra)
    got = read_bag(tmp_path / "js", CFG)
    np.testing.assert_array_equal(got.wheels.omega, sim_log.wheels.omega)
    assert got.counts()["imu"] == counts["imu"]  # the two bad ones are not in the stream
    assert got.meta["bag_rejected"] == {"imu": 2}

    # The IMU is optional: a bag without one reads as an empty IMU stream.
    write_bag(tmp_path / "noimu", sim_log, topics={"wheels": "/wheel/odom", "icp": "/lidar/odom"})
    noimu = read_bag(tmp_path / "noimu", CFG)
    assert not noimu.has_imu and noimu.counts()["wheels"] == len(sim_log.wheels.stamp_ns)
    # The wheels are required: the error names what the bag holds and the setting to change.
    write_bag(tmp_path / "nowheels", sim_log, topics={"imu": "/imu/data"})
    wanted = r"wheels topic '/wheel/odom'.*holds /imu/data.*ros.bag_topics.wheels"
    with pytest.raises(LogFormatError, match=wanted):
        read_bag(tmp_path / "nowheels", CFG)
    # The configured topics pick other names.
    other = load_config(
        env={}, overrides=["ros.bag_topics.imu=/imu/data", "ros.bag_topics.wheels=/w"]
    )
    with pytest.raises(LogFormatError, match="'/w' is not in the bag"):
        read_bag(tmp_path / "js", other)
    # A topic of the wrong type.
    swapped = load_config(env={}, overrides=["ros.bag_topics.icp=/imu/data"])
    with pytest.raises(LogFormatError, match="has type sensor_msgs/msg/Imu"):
        read_bag(tmp_path / "js", swapped)
    # Not a bag at all.
    junk = tmp_path / "junk.db3"
    junk.write_bytes(b"not sqlite")
    with pytest.raises(LogFormatError, match="not a readable bag"):
        read_bag(junk, CFG)


class RawRos:
    """A plain Zenoh session standing in for a ROS 2 node on rmw_zenoh (test side)."""

    def __init__(self, zc) -> None:
        self.session = open_session(zc)
        self.lock = threading.Lock()
        self.samples: dict[str, list[tuple[bytes, bytes | None]]] = {}
        self._subs = []

    def listen(self, key: str) -> None:
        def on_sample(s: zenoh.Sample) -> None:
            att = s.attachment
            with self.lock:
                self.samples.setdefault(key, []).append(
                    (s.payload.to_bytes(), None if att is None else att.to_bytes())
                )

        self._subs.append(self.session.declare_subscriber(key, on_sample))

    def count(self, key: str) -> int:
        with self.lock:
            return len(self.samples.get(key, []))

    def tokens(self, selector: str) -> list[str]:
        return [
            str(r.ok.key_expr)
            for r in self.session.liveliness().get(selector, timeout=2.0)
            if r.ok is not None
        ]

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


def _health(got, service: str) -> Health | None:
    msgs = got.msgs.get(KEYS.health(service))
    return msgs[-1] if msgs else None


@pytest.mark.slow
def test_bag_replays_to_nav_msgs_odometry_over_rmw_zenoh(router, spawn, collector, tmp_path):
    log = simulate(CFG, 12.0, 11)
    counts = write_bag(tmp_path / "run", log)
    ros = ["--set", "ros.enabled=true", "--set", "ros.domain_id=7"]
    ov = [*router.overrides(), "--set", "inference.reanchor_max_age_s=2.0"]
    sensor_keys = [KEYS.wheels, KEYS.imu, KEYS.odom("icp")]
    got = collector(
        [*sensor_keys, KEYS.estimate, KEYS.groundtruth, KEYS.health("groundtruth"),
         KEYS.health("inference")]
    )  # fmt: skip
    raw = RawRos(router.zenoh())
    odom_key = rz.topic_key(7, "/mfrpinp/odom", cdr.ODOMETRY)
    raw.listen(odom_key)
    try:
        gt = spawn("service", "groundtruth", *ov)
        inf = spawn("service", "inference", *ov, *ros)
        wait_for(
            lambda: _health(got, "groundtruth") and _health(got, "inference"), 60, "services up"
        )
        # ROS 2 tools would see the node and its publisher: rmw_zenoh liveliness tokens.
        wait_for(lambda: len(raw.tokens("@ros2_lv/7/**")) >= 2, 10, "liveliness tokens")
        tokens = raw.tokens("@ros2_lv/7/**")
        node = [t for t in tokens if "/NN/" in t]
        pubs = [t for t in tokens if "/MP/" in t]
        assert len(node) == 1 and node[0].endswith("/NN/%/%/mfrpinp"), tokens
        assert len(pubs) == 1, tokens
        parts = pubs[0].split("/")
        assert parts[5] == "MP" and parts[9:12] == [
            "%mfrpinp%odom",
            "nav_msgs::msg::dds_::Odometry_",
            rz.type_hash(cdr.ODOMETRY),
        ]

        sensors = spawn("service", "sensors", "--source", str(tmp_path / "run"), "--speed", "8",
                        *router.overrides())  # fmt: skip
        assert sensors.wait(60) == 0, sensors.stderr.read().decode()
        wait_for(
            lambda: all(
                got.count(k) >= counts[s] for k, s in zip(sensor_keys, TOPICS, strict=True)
            ),
            10,
            "every bag message on the bus",
        )
        assert [got.count(k) for k in sensor_keys] == [counts[s] for s in TOPICS]
        # Stamps are the bag's header stamps, kept as recorded.
        wheels: list[Wheels] = got.msgs[KEYS.wheels]
        assert [m.stamp_ns for m in wheels] == [int(t) + T0_NS for t in log.wheels.stamp_ns]
        assert isinstance(got.msgs[KEYS.odom("icp")][0], Odometry)

        # One estimate per wheel sample after the first, each also out as nav_msgs/Odometry:
        # inference's own counters say what it sent. Both go out with DROP congestion control
        # (a late estimate is worthless), so on a loaded machine this test process, a slow
        # subscriber, may miss some; what it does receive must be exact.
        n_est = counts["wheels"] - 1

        def sent(name: str) -> int:
            h = _health(got, "inference")
            return 0 if h is None else h.counters.get(name, 0)

        wait_for(
            lambda: sent(f"tx:{KEYS.estimate}") == n_est == sent("ros_tx:/mfrpinp/odom"),
            60,
            f"{n_est} estimates sent, on our key and as ROS odometry",
        )
        wait_for(lambda: raw.count(odom_key) >= 0.8 * n_est, 10, "the ROS odometry messages")
        assert got.count(KEYS.estimate) >= 0.8 * n_est
        assert got.count(KEYS.groundtruth) > 0.6 * 12 * CFG.groundtruth.output_hz
        estimates: dict[int, Estimate] = {m.target_stamp_ns: m for m in got.msgs[KEYS.estimate]}
        gids, seqs, checked = set(), [], 0
        with raw.lock:
            samples = list(raw.samples[odom_key])
        assert len(samples) <= n_est
        for payload, att_bytes in samples:
            r = TS.deserialize_cdr(payload, cdr.ODOMETRY)  # rosbags' own deserialiser
            assert r.header.frame_id == "odom" and r.child_frame_id == "base_link"
            pc = np.asarray(r.pose.covariance).reshape(6, 6)
            tc = np.asarray(r.twist.covariance).reshape(6, 6)
            assert np.all(np.isfinite(pc)) and np.all(np.isfinite(tc))
            assert pc[2, 2] == pc[3, 3] == pc[4, 4] == CFG.ros.unknown_variance
            att = rz.Attachment.decode(att_bytes)
            assert abs(att.source_timestamp_ns - time.time_ns()) < 120e9
            gids.add(att.gid)
            seqs.append(att.sequence_number)
            stamp = r.header.stamp.sec * 1_000_000_000 + r.header.stamp.nanosec
            e = estimates.get(stamp)
            if e is None:  # its Estimate was dropped on the way to this process
                continue
            checked += 1
            assert (r.pose.pose.position.x, r.pose.pose.position.y) == e.mean[:2]
            q = r.pose.pose.orientation
            d = 2 * math.atan2(q.z, q.w) - e.mean[2]
            assert abs(math.atan2(math.sin(d), math.cos(d))) < 1e-9
            # The pose covariance: the calibrated σ² plus the HF odometry's drift².
            drift = np.zeros(3) if e.drift_std is None else np.square(e.drift_std)
            want = np.square(e.std[:3]) + drift
            np.testing.assert_allclose([pc[0, 0], pc[1, 1], pc[5, 5]], want)
            assert math.isclose(tc[5, 5], e.std[5] ** 2)
            assert math.isclose(r.twist.twist.angular.z, e.mean[5])
        assert checked >= 0.6 * n_est
        # One publisher GID; sequence numbers count up from 1 (gaps only where samples dropped).
        assert len(gids) == 1 and seqs == sorted(set(seqs)) and seqs[0] >= 1 and seqs[-1] <= n_est
        # ... and it is rmw_zenoh's: the XXH3-128 of the publisher's liveliness token.
        assert gids == {rz.make_gid(pubs[0])}
        # Anchored on the UKF's fused states, the estimate follows the robot (physics mode).
        truth = {
            int(t) + T0_NS: s for t, s in zip(log.truth.stamp_ns, log.truth.state, strict=True)
        }
        err = [np.hypot(*(np.asarray(e.mean[:2]) - truth[t][:2])) for t, e in estimates.items()
               if t in truth]  # fmt: skip
        assert len(err) >= 0.8 * n_est and float(np.median(err)) < 0.5
        # With the bridge, inference still stops cleanly (its ROS publisher closes first).
        for p in (inf, gt):
            p.send_signal(signal.SIGTERM)
        for p in (inf, gt):
            assert p.wait(30) == 0, p.stderr.read().decode()[-2000:]
    finally:
        raw.close()


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["rmw_zenoh", "ros2dds"])
def test_live_ros_topics_come_in_through_the_bridge(router, spawn, collector, mode):
    ros = ["--set", "ros.enabled=true", "--set", "ros.namespace=/robot1",
           "--set", "ros.topics.imu=imu/data", "--set", f"ros.bridge_mode={mode}"]  # fmt: skip
    got = collector([KEYS.wheels, KEYS.imu, KEYS.odom("icp"), KEYS.health("sensors")])
    proc = spawn("service", "sensors", "--source", "ros", *router.overrides(), *ros)
    raw = RawRos(router.zenoh())
    try:
        wait_for(lambda: _health(got, "sensors") is not None, 60, "sensors up")
        # Relative topic names resolve under the namespace; subscriptions hold MS tokens.
        toks = raw.tokens("@ros2_lv/0/**")
        topics = (("imu", "/robot1/imu/data", cdr.IMU), ("wheels", "/wheel/odom", cdr.ODOMETRY),
                  ("icp", "/lidar/odom", cdr.ODOMETRY))  # fmt: skip
        if mode == "rmw_zenoh":
            subs = sorted(t.split("/")[9] for t in toks if "/MS/" in t)
            assert subs == ["%lidar%odom", "%robot1%imu%data", "%vo%odom", "%wheel%odom"], toks
            assert all(t.split("/")[7] == "%robot1" for t in toks), toks
            key = {s: rz.topic_key(0, t, ty) for s, t, ty in topics}
        else:  # zenoh-bridge-ros2dds does the discovery: plain keys, no tokens of ours
            assert toks == []
            key = {s: rz.ros2dds_key(t) for s, t, _ty in topics}
            assert key["imu"] == "robot1/imu/data"
        pubs = {s: raw.session.declare_publisher(k) for s, k in key.items()}
        # Publish only once the router has told this session about the bridge's subscribers.
        wait_for(lambda: all(p.matching_status.matching for p in pubs.values()), 10, "matching")
        gid = rz.make_gid("test")
        n = 20
        for i in range(n):
            t = T0_NS + i * 20_000_000
            # Both layouts come in: odd samples as an rmw_zenoh before 0.2.4 sends them.
            a = rz.Attachment(i + 1, time.time_ns(), gid)
            att = a.encode_legacy() if i % 2 else a.encode()
            imu = Imu(stamp_ns=t, seq=i, gyro=(0, 0, 0.1 * i), accel=(0, 0, 9.81))
            pubs["imu"].put(cdr.imu_to_cdr(imu), attachment=att)
            w = Wheels(stamp_ns=t, seq=i, omega=(10.0, 10.0 + i))
            pubs["wheels"].put(cdr.wheels_to_odometry_cdr(w, CFG.robot), attachment=att)
            if i % 5 == 0:
                o = Odometry(stamp_ns=t, seq=i, source="icp", pose=(i, 0, 0), pose_cov=np.eye(3))
                pubs["icp"].put(cdr.odometry_to_cdr(o), attachment=att)
            # One step at a time: the bridge feeds sensor queues that keep the newest sample
            # (as on a robot), so a burst faster than a loaded machine drains would lose some.
            wait_for(
                lambda i=i: got.count(KEYS.imu) > i and got.count(KEYS.wheels) > i
                and got.count(KEYS.odom("icp")) > i // 5, 30,
                f"step {i} through the bridge",
            )  # fmt: skip
        pubs["imu"].put(b"\x00\x01\x00\x00\x01", attachment=att)  # malformed CDR
        pubs["imu"].put(cdr.imu_to_cdr(imu), attachment=b"short")  # bad attachment
        wait_for(
            lambda: got.count(KEYS.imu) >= n and got.count(KEYS.wheels) >= n
            and got.count(KEYS.odom("icp")) >= n // 5,
            30,
            "the ROS messages on our keys",
        )  # fmt: skip
        imus = got.msgs[KEYS.imu][:n]
        assert [m.stamp_ns for m in imus] == [T0_NS + i * 20_000_000 for i in range(n)]
        assert math.isclose(imus[-1].gyro[2], 0.1 * (n - 1))
        ws = got.msgs[KEYS.wheels]
        np.testing.assert_allclose(ws[-1].omega, (10.0, 10.0 + n - 1), rtol=1e-12)
        assert got.msgs[KEYS.odom("icp")][-1].pose[0] == 15.0

        def rejected() -> int:
            h = _health(got, "sensors")
            return 0 if h is None else h.counters.get("ros_rejected:/robot1/imu/data", 0)

        # ros2dds carries no attachment, so the short one is not checked there.
        n_bad = 2 if mode == "rmw_zenoh" else 1
        wait_for(lambda: rejected() == n_bad, 10, f"{n_bad} rejected ROS messages in health")
        # The short-attachment sample is accepted in ros2dds mode (its CDR is valid).
        assert got.count(KEYS.imu) == n + (mode == "ros2dds") and proc.poll() is None
        for p in pubs.values():
            p.undeclare()
    finally:
        raw.close()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(10) == 0, proc.stderr.read().decode()
