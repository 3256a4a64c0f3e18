"""ROS users' bags in every command: rosbag2 (.db3 folder, .mcap) and ROS 1 (.bag) written by
rosbags' own writers (tests/rosbag_writer.py), read by the one log reader (``open_log``).

* the three kinds read back the streams written (IMU exactly, wheel odometry -> wheel speeds
  and its twist, ICP poses);
* a bag without an IMU (wheel odometry + LiDAR odometry, a Gazebo run) works in ``groundtruth``,
  ``identify`` and ``train``, says what the missing IMU disables, and a trained model runs over
  it with its IMU features masked; ``ros.bag_topics.imu=""`` turns an IMU off;
* a rotated, offset IMU (mounting from /tf_static, or from the config) with its orientation
  fused as yaw and a 10 Hz wheel odometry fused as a body twist with its covariance: the fused
  path matches the bag's dead-reckoned truth; without the mounting it does not.
"""

from __future__ import annotations

import math
import subprocess

import numpy as np
import pytest
from rosbag_writer import T0_NS, BagData, from_sim, write

from conftest import _child_env, mfrpinp_cmd
from mfrpinp.config import Config, load_config
from mfrpinp.core.geometry import wrap_angle
from mfrpinp.core.groundtruth import fuse_log
from mfrpinp.core.imu_mount import ImuToBase, quat_matrix, rpy_matrix
from mfrpinp.core.sim import simulate
from mfrpinp.core.streams import SensorLog
from mfrpinp.io.logs import ABSENT, open_log
from mfrpinp.io.warthog import LogFormatError

CFG = load_config(env={})


@pytest.fixture(scope="module")
def sim_log() -> SensorLog:
    return simulate(CFG, 20.0, 7)


def _from_sim(log: SensorLog, imu: bool = True) -> BagData:
    return from_sim(log, CFG.robot.r_w, CFG.robot.L, imu)


@pytest.mark.parametrize("kind", ["sqlite3", "mcap", "ros1"])
def test_every_bag_kind_reads_back_through_open_log(tmp_path, sim_log, kind):
    path = write(tmp_path / "run", _from_sim(sim_log), kind)
    got = open_log(path, CFG)
    assert got.meta["source"] == ("rosbag1" if kind == "ros1" else "rosbag2")
    np.testing.assert_array_equal(got.imu.stamp_ns, sim_log.imu.stamp_ns + T0_NS)
    np.testing.assert_array_equal(got.imu.gyro, sim_log.imu.gyro)
    np.testing.assert_array_equal(got.imu.accel, sim_log.imu.accel)
    assert got.imu.yaw is None  # orientation_covariance[0] = -1: the IMU has none
    np.testing.assert_array_equal(got.wheels.stamp_ns, sim_log.wheels.stamp_ns + T0_NS)
    np.testing.assert_allclose(got.wheels.omega, sim_log.wheels.omega, atol=1e-9)
    # The odometry's own twist and covariance come along for the twist fusion.
    assert got.wheels.twist is not None
    np.testing.assert_allclose(got.wheels.twist_cov[0], np.diag([0.02, 0.03, 0.01]))
    np.testing.assert_allclose(got.icp.pose[:, :2], sim_log.icp.pose[:, :2], atol=1e-12)
    np.testing.assert_allclose(wrap_angle(got.icp.pose[:, 2] - sim_log.icp.pose[:, 2]), 0,
                               atol=1e-9)  # fmt: skip
    assert "absent" not in got.meta


def test_sim_time_bag_warns_once(tmp_path, sim_log, caplog):
    d = _from_sim(sim_log)
    for k in ("imu_ns", "odom_ns", "icp_ns"):
        setattr(d, k, getattr(d, k) - T0_NS + 5 * 10**9)  # Gazebo's clock: 5 s after 1970
    got = open_log(write(tmp_path / "sim", d), CFG)
    assert got.meta["sim_time"] is True
    assert len([r for r in caplog.records if "simulation clock" in r.getMessage()]) == 1


def test_a_bag_without_imu_and_imu_disabled(tmp_path, sim_log, caplog):
    path = write(tmp_path / "noimu", _from_sim(sim_log, imu=False))
    got = open_log(path, CFG)
    assert not got.has_imu and got.meta["absent"] == {"imu": ABSENT["imu"]}
    assert any("no IMU" in r.getMessage() for r in caplog.records)
    fused = fuse_log(got, CFG)  # the filter runs on the wheels and ICP
    assert len(fused.stamp_ns) > 500 and np.all(np.isfinite(fused.state))
    # An IMU in the bag, switched off by the config ("" disables a topic).
    with_imu = write(tmp_path / "imu", _from_sim(sim_log))
    off = load_config(env={}, overrides=['ros.bag_topics.imu=""'])
    assert off.ros.bag_topics.imu == ""
    assert not open_log(with_imu, off).has_imu
    # Wheels stay required, on both sides.
    with pytest.raises(Exception, match="wheels topic is required"):
        load_config(env={}, overrides=['ros.bag_topics.wheels=""'])
    only_imu = _from_sim(sim_log)
    only_imu.odom_ns = None
    with pytest.raises(LogFormatError, match="wheels topic '/wheel/odom' is not in the bag"):
        open_log(write(tmp_path / "nowheels", only_imu, "ros1"), CFG)


def test_the_model_runs_with_its_imu_features_masked_on_a_log_without_imu(tmp_path, sim_log):
    """Trained with IMU features (and IMU dropout), served over a bag with no IMU: every step
    sees imu_valid = 0, exactly as with no IMU stream at all, and the recursion stays sane."""
    from mfrpinp.config import ModelConfig, TrainConfig
    from mfrpinp.core import features as F  # noqa: N812
    from mfrpinp.core.estimator_replay import ReplayStreams, replay_estimator
    from mfrpinp.core.feature_stats import FeatureStats
    from mfrpinp.core.model import Trainer

    mc = ModelConfig(context_len=4, hidden=16, heads=2, latent_dim=4, embed_layers=1,
                     decoder_layers=2)  # fmt: skip
    assert mc.imu_features
    w, tr = sim_log.wheels, sim_log.truth
    imu = F.log_imu_features(w.stamp_ns, sim_log.imu, mc.imu_age)
    s = F.samples_from_hf(w.stamp_ns, w.omega, tr.stamp_ns, tr.state, CFG.robot,
                          mc.context_len, 0.05, imu=imu)  # fmt: skip
    t = Trainer(mc, TrainConfig(batch_size=256, freeze_every=5, seed=1), FeatureStats.fit(s))
    t.add(s)
    for _ in range(40):
        t.step()
    model = t.model.eval()

    bag = open_log(write(tmp_path / "noimu", _from_sim(sim_log, imu=False), "ros1"), CFG)
    assert not bag.has_imu
    feats = F.log_imu_features(bag.wheels.stamp_ns, bag.imu, mc.imu_age)
    assert feats.shape == (len(bag.wheels.stamp_ns), F.IMU_DIM) and not feats.any()
    cfg = Config(model=mc)
    bw = bag.wheels
    truth_ns = tr.stamp_ns + T0_NS
    t0, t1, deny = int(bw.stamp_ns[50]), int(bw.stamp_ns[700]), int(bw.stamp_ns[400])
    with_imu = ReplayStreams(bw.stamp_ns, bw.omega, bag.imu, truth_ns, tr.state, None)
    no_imu = ReplayStreams(bw.stamp_ns, bw.omega, None, truth_ns, tr.state, None)
    got = replay_estimator(cfg, with_imu, t0, t1, deny, model=model)
    none = replay_estimator(cfg, no_imu, t0, t1, deny, model=model)
    assert got.learned.sum() > 100 and np.all(np.isfinite(got.mean))
    np.testing.assert_array_equal(got.mean, none.mean)
    # 6 s of pure recursion without IMU: no worse than the physics filter on the same wheels
    # (measured: learned 2.28 m, physics 2.35 m at the end; 0.16 m with the IMU). Without a
    # gyro the heading drifts on skid-steer wheels alone, so neither is good; the point is that
    # masking does not make the model worse than its physics prior.
    phys = replay_estimator(cfg, with_imu, t0, t1, deny)
    j = np.searchsorted(truth_ns, bw.stamp_ns[got.index]).clip(0, len(truth_ns) - 1)
    denied = bw.stamp_ns[got.index] > deny
    assert np.array_equal(got.index, phys.index) and denied.sum() > 200

    def final_error(run) -> float:
        return float(np.hypot(*(run.mean[denied, :2] - tr.state[j[denied], :2]).T)[-1])

    assert final_error(got) < 1.25 * final_error(phys), (final_error(got), final_error(phys))


@pytest.mark.slow
def test_commands_take_a_ros1_bag_without_imu(tmp_path, sim_log):
    """groundtruth, identify and train (the CLI, as a user runs it) on a ROS 1 bag with wheel
    odometry and LiDAR odometry but no IMU."""
    bag = write(tmp_path / "gazebo", _from_sim(sim_log, imu=False), "ros1")

    def run(*args: str) -> subprocess.CompletedProcess:
        p = subprocess.run(mfrpinp_cmd(*args), capture_output=True, text=True, timeout=300,
                           env=_child_env())  # fmt: skip
        assert p.returncode == 0, p.stderr[-2000:]
        return p

    gt = run("groundtruth", "--log", str(bag), "--out", str(tmp_path / "f.npz"))
    assert "no IMU" in gt.stderr and "wrote" in gt.stdout
    ident = run("identify", "--log", str(bag), "--hf", "ukf")
    assert "identified from" in ident.stdout
    out = tmp_path / "train"
    run("train", "--log", str(bag), "--out", str(out), "--iterations", "3", "--no-progress",
        "--set", "train.batch_size=256")  # fmt: skip
    assert any(out.iterdir())


# -- item 2: a rotated, offset IMU and a 10 Hz wheel odometry --------------------------------

MOUNT_RPY = (math.pi, 0.0, math.pi / 2)  # upside down, turned 90°: base_link <- imu_link
LEVER = np.array([0.30, -0.10, 0.20])
G = 9.80665


def _rpy_quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy)  # fmt: skip


def _mounted_run(seconds: float = 60.0, seed: int = 3, tf: bool = True) -> tuple[BagData, dict]:
    """A planar drive integrated at 1 kHz (the dead-reckoned truth), seen by an IMU at 100 Hz
    through MOUNT_RPY and LEVER (with gravity, lever-arm accelerations, orientation and
    noise), and a wheel odometry at 10 Hz (noisy twist with its covariance)."""
    rng = np.random.default_rng(seed)
    dt = 1e-3
    t = np.arange(0.0, seconds, dt)
    u = 0.6 + 0.3 * np.sin(0.2 * t)
    du = 0.06 * np.cos(0.2 * t)
    r = 0.1 + 0.4 * np.sin(0.15 * t)
    dr = 0.06 * np.cos(0.15 * t)
    th = np.concatenate([[0.0], np.cumsum((r[1:] + r[:-1]) / 2 * dt)])
    vx, vy = u * np.cos(th), u * np.sin(th)
    x = np.concatenate([[0.0], np.cumsum((vx[1:] + vx[:-1]) / 2 * dt)])
    y = np.concatenate([[0.0], np.cumsum((vy[1:] + vy[:-1]) / 2 * dt)])
    ns = T0_NS + np.round(t * 1e9).astype(np.int64)
    R_bi = rpy_matrix(*MOUNT_RPY)
    qi = _rpy_quat(*MOUNT_RPY)
    Rb_i = quat_matrix(qi)
    assert np.allclose(Rb_i, R_bi)  # the helper and the quaternion agree

    imu_idx = np.arange(0, len(t), 10)  # 100 Hz
    gyro, accel, quat = [], [], []
    for k in imu_idx:
        w = np.array([0.0, 0.0, r[k]])
        a = np.array([0.0, 0.0, dr[k]])
        f_b = np.array([du[k], u[k] * r[k], G])  # level specific force at the base (v = 0)
        f_p = f_b + np.cross(a, LEVER) + np.cross(w, np.cross(w, LEVER))
        gyro.append(R_bi.T @ w + rng.normal(0, 0.003, 3))
        accel.append(R_bi.T @ f_p + rng.normal(0, 0.03, 3))
        R_wi = rpy_matrix(0.0, 0.0, th[k]) @ R_bi
        # The IMU's orientation filter: its heading a little noisy.
        R_wi = rpy_matrix(0.0, 0.0, rng.normal(0, 0.01)) @ R_wi
        quat.append(_rot_quat(R_wi))
    odo_idx = np.arange(0, len(t), 100)  # 10 Hz
    tw_std = np.array([0.02, 0.02, 0.01])
    twist = np.stack([u[odo_idx], np.zeros(len(odo_idx)), r[odo_idx]], 1)
    twist = twist + rng.normal(0, 1, twist.shape) * tw_std
    d = BagData(
        imu_ns=ns[imu_idx], gyro=np.array(gyro), accel=np.array(accel), quat=np.array(quat),
        odom_ns=ns[odo_idx], odom_pose=np.stack([x, y, th], 1)[odo_idx], odom_twist=twist,
        odom_twist_cov=np.broadcast_to(np.diag(tw_std**2), (len(odo_idx), 3, 3)),
    )  # fmt: skip
    if tf:  # base_link -> imu_link, through an intermediate frame (a chain, as URDFs have)
        d.tf_static = [
            ("base_link", "sensor_mast", (0.10, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
            ("sensor_mast", "imu_link", tuple(LEVER - [0.10, 0.0, 0.0]), qi),
        ]
    truth = {"ns": ns, "pose": np.stack([x, y, th], 1)}
    return d, truth


def _rot_quat(R: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix (Shepperd's method)."""
    tr = np.trace(R)
    i = int(np.argmax([tr, R[0, 0], R[1, 1], R[2, 2]]))
    if i == 0:
        s = math.sqrt(1 + tr) * 2
        return ((R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, s / 4)
    if i == 1:
        s = math.sqrt(1 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        return (s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s)
    if i == 2:
        s = math.sqrt(1 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        return ((R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s)
    s = math.sqrt(1 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
    return ((R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4, (R[1, 0] - R[0, 1]) / s)


FUSE_TWIST_AND_YAW = [
    "groundtruth.wheel_odometry=twist",
    "groundtruth.sources=[wheels, imu]",
    "ukf.sensors.imu.fuse=[yaw, vyaw, ax, ay]",
    "ukf.sensors.imu.noise_std=[0,0,0,0,0,0.02,0,0,0,0,0,0.005,0.1,0.1,0]",
    "ukf.sensors.wheels.timeout_s=0.3",
]


def _path_error(fused, truth) -> tuple[float, float]:
    j = np.searchsorted(truth["ns"], fused.stamp_ns).clip(0, len(truth["ns"]) - 1)
    ref = truth["pose"][j]
    pos = np.hypot(*(fused.state[:, :2] - ref[:, :2]).T)
    yaw = np.abs(wrap_angle(fused.state[:, 2] - ref[:, 2]))
    return float(pos.max()), float(yaw.max())


@pytest.mark.parametrize("mount_from", ["tf_static", "config"])
def test_rotated_imu_and_10hz_odometry_fuse_to_the_dead_reckoned_truth(tmp_path, mount_from):
    data, truth = _mounted_run(tf=mount_from == "tf_static")
    path = write(tmp_path / "mounted", data)
    over = list(FUSE_TWIST_AND_YAW)
    if mount_from == "config":
        over += [f"ros.imu_mount.rotation_rpy=[{', '.join(map(str, MOUNT_RPY))}]",
                 f"ros.imu_mount.lever_arm_m=[{', '.join(map(str, LEVER))}]"]  # fmt: skip
    cfg = load_config(env={}, overrides=over)
    log = open_log(path, cfg)
    assert log.meta["imu_mount"] == ("tf_static" if mount_from == "tf_static" else "ros.imu_mount")
    # In the base frame: gyro on +z, gravity on +z, the heading from the orientation.
    j = np.searchsorted(truth["ns"], log.imu.stamp_ns)
    r_true = np.interp(log.imu.stamp_ns, truth["ns"][1:], np.diff(truth["pose"][:, 2]) / 1e-3)
    assert np.sqrt(np.mean((log.imu.gyro[:, 2] - r_true) ** 2)) < 0.01
    assert abs(np.mean(log.imu.accel[:, 2]) - G) < 0.05
    assert np.sqrt(np.mean(wrap_angle(log.imu.yaw - truth["pose"][j, 2]) ** 2)) < 0.02
    # Lever arm removed: the lateral reading is the centripetal u r of the base, not of the mast.
    assert log.wheels.twist is not None and len(log.wheels.stamp_ns) == 600  # 10 Hz, 60 s
    fused = fuse_log(log, cfg)
    pos, yaw = _path_error(fused, truth)
    # The bound: 60 s and ~40 m of driving on 10 Hz odometry (twist noise 2 cm/s, 0.01 rad/s)
    # and a 100 Hz IMU with its heading: within 0.5 m and 0.05 rad of the dead-reckoned truth.
    assert pos < 0.5 and yaw < 0.05, (pos, yaw)
    assert _held(cfg, log) == 0  # hold_wheels is off by default: no re-fused odometry
    assert _held(load_config(env={}, overrides=[*over, "groundtruth.hold_wheels=true"]), log) > 1000


def _held(cfg: Config, log: SensorLog) -> int:
    """How many times the fuser re-fused a held wheel reading over ``log``."""
    from mfrpinp.core.groundtruth import GroundTruthFuser
    from mfrpinp.core.streams import merged_events

    f = GroundTruthFuser(cfg)
    for ev in merged_events(log, ("wheels", "imu")):
        if ev.stream == "wheels":
            f.feed_wheels(ev.stamp_ns, log.wheels.omega[ev.index])
        else:
            f.feed_imu(ev.stamp_ns, log.imu.gyro[ev.index], log.imu.accel[ev.index])
    return f.held


def test_without_the_mounting_the_path_is_wrong(tmp_path):
    """The same bag read as if the IMU were level at the base (no /tf_static, no config): the
    upside-down gyro turns the other way and the heading is off by 90°."""
    data, truth = _mounted_run(tf=False)
    cfg = load_config(env={}, overrides=FUSE_TWIST_AND_YAW)
    log = open_log(write(tmp_path / "unmounted", data), cfg)
    assert log.meta["imu_mount"].startswith("none")
    pos, yaw = _path_error(fuse_log(log, cfg), truth)
    assert pos > 2.0 and yaw > 0.5, (pos, yaw)


def test_imu_to_base_lever_arm_and_gravity():
    """Unit check of the transform: a level IMU 0.3 m ahead of the base on a robot spinning at
    1 rad/s reads the centripetal −ω²·0.3 on x, removed; tilted 10° with gravity removal on,
    the base's planar reading is its own (zero) acceleration."""
    m = ImuToBase(np.eye(3), (0.3, 0.0, 0.0))
    for k in range(20):
        g, f, yaw = m.apply(k * 10**7, (0, 0, 1.0), (-0.3, 0.0, G))
    np.testing.assert_allclose(f, (0, 0, G), atol=1e-9)
    assert yaw is None
    tilt = rpy_matrix(0.0, math.radians(10), 0.3)
    m2 = ImuToBase(np.eye(3), remove_gravity=True)
    _, f2, yaw2 = m2.apply(0, (0, 0, 0), tilt.T @ (0, 0, G), _rot_quat(tilt))
    np.testing.assert_allclose(f2, (0, 0, G), atol=1e-9)
    assert yaw2 == pytest.approx(0.3)
    _, f3, _ = ImuToBase(np.eye(3)).apply(0, (0, 0, 0), tilt.T @ (0, 0, G), _rot_quat(tilt))
    assert abs(f3[0]) > 1.0  # without removal, g·sin(10°) leaks into x
