"""The simulated robot: determinism, rates, noise levels, physics conventions, faults."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest

from mfrpinp.config import Config, TerrainSegment
from mfrpinp.core.physics import body_velocity, wheel_twist
from mfrpinp.core.sim import simulate
from mfrpinp.core.sim.plant import (
    PlantTrajectory,
    Push,
    TrueParams,
    push_wrench,
    run_plant,
    terrain_friction,
)
from mfrpinp.core.sim.sensors import encoders, imu, jittered_instants
from mfrpinp.core.sim.teleop import plan_manoeuvres, twist_commands, wheel_commands
from mfrpinp.core.streams import SensorLog


def _cfg(**sim: dict) -> Config:
    """Default config with some ``sim`` sub-sections overridden (``plant={...}`` etc.)."""
    return Config.model_validate({"sim": sim})


def _arrays(log: SensorLog) -> dict[str, np.ndarray]:
    out = {}
    for name in ("wheels", "imu", "icp", "vo", "truth"):
        stream = getattr(log, name)
        for key, value in vars(stream).items():
            if isinstance(value, np.ndarray):
                out[f"{name}.{key}"] = value
    return out


def _t(stamp_ns: np.ndarray) -> np.ndarray:
    return stamp_ns.astype(np.float64) * 1e-9


def _truth_at(log: SensorLog, stamp_ns: np.ndarray) -> np.ndarray:
    """Truth state [M, 6] linearly interpolated at other stamps (yaw unwrapped, then wrapped)."""
    tt, tq = _t(log.truth.stamp_ns), _t(stamp_ns)
    st = log.truth.state.copy()
    st[:, 2] = np.unwrap(st[:, 2])
    out = np.stack([np.interp(tq, tt, st[:, j]) for j in range(6)], axis=-1)
    out[:, 2] = np.angle(np.exp(1j * out[:, 2]))
    return out


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.angle(np.exp(1j * a))


@pytest.fixture(scope="module")
def log120() -> SensorLog:
    return simulate(Config(), 120.0, seed=3)


def _plant(cmd_lr: tuple[float, float], seconds: float, friction: float = 1.0) -> PlantTrajectory:
    cfg = Config()
    h = 1.0 / cfg.sim.plant.integration_hz
    n = int(seconds / h)
    params = TrueParams.from_config(cfg.robot, cfg.sim.plant)
    cmd = np.tile(np.asarray(cmd_lr, dtype=float), (n, 1))
    return run_plant(h, cmd, np.full(n, friction), np.zeros((n, 3)), params)


# --- determinism --------------------------------------------------------------------------------


def test_same_seed_gives_bit_identical_log_and_other_seeds_differ():
    a, b = simulate(Config(), 20.0, seed=7), simulate(Config(), 20.0, seed=7)
    arrays_a, arrays_b = _arrays(a), _arrays(b)
    assert arrays_a.keys() == arrays_b.keys()
    for key in arrays_a:
        assert np.array_equal(arrays_a[key], arrays_b[key]), key
    assert a.meta == b.meta

    c = _arrays(simulate(Config(), 20.0, seed=8))
    for key in ("wheels.omega", "imu.gyro", "icp.pose", "vo.twist", "truth.state"):
        assert c[key].shape != arrays_a[key].shape or not np.array_equal(c[key], arrays_a[key])


def test_seed_none_uses_config_seed():
    cfg = Config.model_validate({"sim": {"seed": 11}})
    a, b = simulate(cfg, 5.0), simulate(cfg, 5.0, seed=11)
    assert a.meta["seed"] == 11
    assert np.array_equal(a.imu.gyro, b.imu.gyro)
    assert not np.array_equal(a.imu.gyro, simulate(cfg, 5.0, seed=12).imu.gyro)


def test_noise_sources_are_independent_streams():
    # Changing one sensor's noise must not reshuffle any other stream (one child stream each).
    base = simulate(Config(), 20.0, seed=1)
    louder = simulate(_cfg(noise={"gyro_noise_rad_s": 0.5, "icp_dropout_prob": 0.5}), 20.0, seed=1)
    assert not np.array_equal(base.imu.gyro, louder.imu.gyro)
    assert len(louder.icp.stamp_ns) < len(base.icp.stamp_ns)
    for key in ("wheels.omega", "imu.accel", "imu.mag", "vo.pose", "truth.state", "imu.stamp_ns"):
        assert np.array_equal(_arrays(base)[key], _arrays(louder)[key]), key


# --- stamps and rates ---------------------------------------------------------------------------


def test_stream_rates_and_stamps_match_config(log120):
    cfg, dur = Config(), 120.0
    for name, hz in (("wheels", cfg.rates.wheels_hz), ("imu", cfg.rates.imu_hz)):
        stamps = getattr(log120, name).stamp_ns
        assert stamps.dtype == np.int64
        assert abs(len(stamps) / dur - hz) <= 0.02 * hz
        gaps = np.diff(stamps) * 1e-9
        assert gaps.min() > 0.2 / hz  # jitter is clipped, stamps strictly increase
        # Two independent 1 ms jitters per gap.
        assert gaps.std() == pytest.approx(math.sqrt(2) * cfg.sim.noise.timing_jitter_s, rel=0.15)
    assert 0 <= log120.wheels.stamp_ns[0] < 20_000_000
    assert log120.wheels.stamp_ns[-1] < int(dur * 1e9)

    n = cfg.sim.noise
    for stream, hz, p in (
        (log120.icp, 10.0, n.icp_dropout_prob),
        (log120.vo, 5.0, n.vo_dropout_prob),
    ):
        full = dur * hz
        expected, sd = full * (1 - p), math.sqrt(full * p * (1 - p))
        assert expected - 4 * sd <= len(stream.stamp_ns) <= full
        assert np.all(np.diff(stream.stamp_ns) > 0)
        # Surviving stamps sit on the nominal grid; the gaps are whole periods (dropouts).
        periods = np.diff(stream.stamp_ns) * 1e-9 * hz
        assert np.allclose(periods, np.round(periods), atol=1e-6)
        assert periods.max() >= 2  # at least one dropout in 120 s at these rates


def test_large_jitter_still_gives_strictly_increasing_stamps():
    t = jittered_instants(5000, 50.0, 0.2, np.random.default_rng(0))  # 10 periods of jitter
    assert np.all(np.diff(t) > 0) and t[0] > 0
    log = simulate(_cfg(noise={"timing_jitter_s": 0.2}), 10.0)
    assert np.all(np.diff(log.imu.stamp_ns) > 0) and len(log.imu.stamp_ns) == 500


# --- IMU ----------------------------------------------------------------------------------------


def test_gyro_white_noise_and_bias_random_walk():
    cfg = Config()
    noise = cfg.sim.noise
    log = simulate(cfg, 120.0, seed=5)
    # gyro x, y are pure white noise on a planar robot.
    assert log.imu.gyro[:, 0].std() == pytest.approx(noise.gyro_noise_rad_s, rel=0.1)
    assert abs(log.imu.gyro[:, 1].mean()) < 5 * noise.gyro_noise_rad_s / math.sqrt(6000)

    # gyro z against the exact true yaw rate: differencing removes the slow bias.
    traj = _plant((-8.0, 8.0), 30.0)
    t = jittered_instants(1500, 50.0, noise.timing_jitter_s, np.random.default_rng(1))
    rngs = [np.random.default_rng(s) for s in (2, 3, 4)]
    s = imu(traj, t, noise, *rngs)
    err = s.gyro[:, 2] - traj.sample(traj.body_vel[:, 2], t)
    assert np.diff(err).std() / math.sqrt(2) == pytest.approx(noise.gyro_noise_rad_s, rel=0.1)
    # Minus the true bias, what is left is white with the configured std.
    assert (err - s.gyro_z_bias).std() == pytest.approx(noise.gyro_noise_rad_s, rel=0.1)

    # The bias is a random walk of the configured intensity (white noise switched off).
    rw = noise.model_copy(update={"gyro_noise_rad_s": 0.0, "gyro_bias_rw_rad_s2": 0.01})
    s = imu(traj, t, rw, *[np.random.default_rng(k) for k in (5, 6, 7)])
    steps = np.diff(s.gyro[:, 2] - traj.sample(traj.body_vel[:, 2], t)) / np.sqrt(np.diff(t))
    assert steps.std() == pytest.approx(0.01, rel=0.1)


def test_accelerometer_reads_specific_force_and_gravity(log120):
    noise = Config().sim.noise
    acc = log120.imu.accel
    assert acc[:, 2].mean() == pytest.approx(9.81, abs=0.01)
    assert acc[:, 2].std() == pytest.approx(noise.accel_noise_m_s2, rel=0.1)
    # Body-frame acceleration from the truth, a_x = u' - v r, a_y = v' + u r, vs the accel.
    tt = _t(log120.truth.stamp_ns)
    u, v = body_velocity(log120.truth.state)
    r = log120.truth.state[:, 5]
    a_x = np.gradient(u, tt) - v * r
    a_y = np.gradient(v, tt) + u * r
    ti = _t(log120.imu.stamp_ns)
    res_x = acc[:, 0] - np.interp(ti, tt, a_x)
    res_y = acc[:, 1] - np.interp(ti, tt, a_y)
    assert np.median(np.abs(res_x)) / 0.6745 == pytest.approx(noise.accel_noise_m_s2, rel=0.2)
    assert np.median(np.abs(res_y)) / 0.6745 == pytest.approx(noise.accel_noise_m_s2, rel=0.2)
    assert np.abs(np.interp(ti, tt, a_x)).max() > 5 * noise.accel_noise_m_s2  # real signal


def test_magnetometer_heading_has_hard_iron_distortion(log120):
    noise = Config().sim.noise
    th = _truth_at(log120, log120.imu.stamp_ns)[:, 2]
    m = log120.imu.mag
    hx, hy = noise.mag_hard_iron
    corrected = np.arctan2(-(m[:, 1] - hy), m[:, 0] - hx)
    err = _wrap(corrected - th)
    assert err.std() == pytest.approx(noise.mag_noise, rel=0.15)
    raw_err = _wrap(np.arctan2(-m[:, 1], m[:, 0]) - th)
    # Hard iron biases the raw heading by up to ~|offset| rad, depending on the heading.
    assert np.abs(raw_err).max() > 0.5 * math.hypot(hx, hy)
    assert np.abs(raw_err).mean() > 3 * np.abs(err).mean()


# --- encoders -----------------------------------------------------------------------------------


def test_encoder_noise_and_quantisation_are_as_configured():
    noise = Config().sim.noise
    traj = _plant((6.0, 9.0), 60.0)
    t = jittered_instants(3000, 50.0, noise.timing_jitter_s, np.random.default_rng(0))
    t_prev = np.concatenate([[t[0] - 0.02], t])
    true_mean = np.diff(traj.sample(traj.wheel_angle, t_prev), axis=0) / np.diff(t_prev)[:, None]

    meas = encoders(traj, t, 50.0, noise, np.random.default_rng(1))
    err = meas - true_mean
    # Tick difference of two floors: triangular error of variance 1/6 tick^2 per sample.
    tick = 2 * math.pi / noise.encoder_ticks_per_rev / np.diff(t_prev).mean()
    expected = math.sqrt(noise.encoder_noise_rad_s**2 + tick**2 / 6)
    assert err.std() == pytest.approx(expected, rel=0.15)
    assert abs(err.mean()) < 0.01

    fine = noise.model_copy(update={"encoder_ticks_per_rev": 10**9})
    err = encoders(traj, t, 50.0, fine, np.random.default_rng(1)) - true_mean
    assert err.std() == pytest.approx(noise.encoder_noise_rad_s, rel=0.1)


def test_encoders_measure_wheel_speed_not_ground_speed():
    # Step into a fast turn on slippery ground: the wheels spin up (motor lag only) long before
    # the body yaws, and the encoders follow the wheels.
    cfg = Config()
    traj = _plant((-10.0, 10.0), 1.0, friction=0.3)
    t = (np.arange(50) + 0.5) * 0.02
    omega = encoders(traj, t, 50.0, cfg.sim.noise, np.random.default_rng(0))
    _, w_enc = wheel_twist(omega, cfg.robot)
    k = 20  # 0.41 s after the step, ~5 motor time constants
    commanded = cfg.robot.r_w * 20.0 / cfg.robot.L
    assert w_enc[k] == pytest.approx(commanded, rel=0.1)
    assert traj.sample(traj.body_vel[:, 2], t[k : k + 1])[0] < 0.5 * commanded


# --- true plant ---------------------------------------------------------------------------------


def test_turn_in_place_sign_convention():
    cfg = Config()
    left = _plant((8.0, -8.0), 5.0)
    right = _plant((-8.0, 8.0), 5.0)
    assert right.body_vel[-1, 2] > 0.9 * cfg.robot.r_w * 16.0 / cfg.robot.L
    assert left.body_vel[-1, 2] == pytest.approx(-right.body_vel[-1, 2])
    assert np.abs(right.pose[:, :2]).max() < 1e-9  # in place: no translation
    assert right.pose[-1, 2] > 0  # counter-clockwise heading

    straight = _plant((10.0, 10.0), 5.0)
    assert np.abs(straight.body_vel[:, 2]).max() == 0.0
    assert straight.body_vel[-1, 0] == pytest.approx(cfg.robot.r_w * 10.0, rel=0.01)
    assert straight.pose[-1, 0] > 1.0 and abs(straight.pose[-1, 1]) < 1e-12


def test_tyre_forces_saturate_and_motors_lag():
    cfg = Config()
    p = TrueParams.from_config(cfg.robot, cfg.sim.plant)
    traj = _plant((25.0, 25.0), 2.0)
    cap = p.C_t * p.slip_saturation_m_s / p.m  # both sides at full saturation, μ = 1
    f = traj.specific_force[:, 0]
    assert f.max() <= cap * (1 + 1e-9)
    assert f.max() > 0.95 * cap  # a 0.85 m/s slip step drives the tyres into saturation
    # A linear slip law (g2's) would exceed the cap by the slip ratio at the peak slip.
    slip = p.r_w * traj.wheel_speed.mean(axis=1) - traj.body_vel[:, 0]
    assert p.C_t * slip.max() / p.m > 2 * cap
    # Lateral grip saturates too: in a fast arc the robot side-slips beyond the linear range,
    # where the tanh law gives clearly less force than g2's linear -C_alpha v.
    v, w = 0.8, 1.5
    half = 0.5 * cfg.robot.L * w
    arc = _plant(((v - half) / p.r_w, (v + half) / p.r_w), 6.0)
    lat_cap = p.C_alpha * p.slip_saturation_m_s / p.m
    assert np.abs(arc.specific_force[:, 1]).max() <= lat_cap * (1 + 1e-9)
    k = np.argmax(np.abs(arc.body_vel[:, 1]))
    linear = p.C_alpha * abs(arc.body_vel[k, 1]) / p.m
    assert abs(arc.specific_force[k, 1]) < 0.85 * linear
    # First-order motor lag: 63 % of the command after one time constant.
    k = round(p.motor_time_constant_s / traj.h)
    assert traj.wheel_speed[k, 0] == pytest.approx(25.0 * (1 - math.exp(-1)), rel=0.02)


def test_truth_is_kinematically_consistent_and_yaw_wrapped(log120):
    st, t = log120.truth.state, _t(log120.truth.stamp_ns)
    assert np.all(st[:, 2] > -math.pi) and np.all(st[:, 2] <= math.pi)
    # The heading is the integral of the yaw rate, and position that of the inertial velocity.
    dth = np.diff(np.unwrap(st[:, 2]))
    mid = 0.5 * (st[1:, 5] + st[:-1, 5]) * np.diff(t)
    assert np.abs(dth - mid).max() < 1e-3
    for j in (0, 1):
        vel = 0.5 * (st[1:, 3 + j] + st[:-1, 3 + j]) * np.diff(t)
        assert np.abs(np.diff(st[:, j]) - vel).max() < 1e-3
    speed = np.hypot(st[:, 3], st[:, 4])
    distance = np.sum(0.5 * (speed[1:] + speed[:-1]) * np.diff(t))
    assert distance > 10.0  # the robot really drives
    assert np.ptp(st[:, 0]) > 1.0 and np.ptp(st[:, 1]) > 1.0
    assert np.ptp(np.unwrap(st[:, 2])) > math.pi  # it turns a lot, so wrapping matters


def test_terrain_friction_cycles_by_segment():
    terrain = [
        TerrainSegment(duration_s=2.0, friction=1.0),
        TerrainSegment(duration_s=3.0, friction=0.5),
        TerrainSegment(duration_s=1.0, friction=2.0),
    ]
    t = np.array([0.0, 1.99, 2.0, 4.99, 5.0, 5.99, 6.0, 8.5, 11.5])
    assert np.array_equal(terrain_friction(t, terrain), [1, 1, 0.5, 0.5, 2, 2, 1, 0.5, 2])

    cfg = _cfg(plant={"terrain": [s.model_dump() for s in terrain]})
    log = simulate(cfg, 13.0)
    tw, mu = _t(log.truth.stamp_ns), log.truth.friction
    assert np.array_equal(mu, terrain_friction(tw, terrain))
    changes = tw[1:][np.diff(mu) != 0]
    assert np.allclose(changes, [2, 5, 6, 8, 11, 12], atol=0.03)


def test_lower_friction_means_more_slip():
    def mean_slip(mu: float) -> float:
        log = simulate(_cfg(plant={"terrain": [{"duration_s": 100.0, "friction": mu}]}), 60.0)
        v_enc, _ = wheel_twist(log.wheels.omega, Config().robot)
        u, _ = body_velocity(log.truth.state)
        return float(np.abs(v_enc - u).mean())

    assert mean_slip(0.3) > 1.5 * mean_slip(1.0)


def test_pushes_shove_the_robot():
    quiet = simulate(_cfg(plant={"push_rate_hz": 0.0}), 30.0, seed=2)
    pushed = simulate(_cfg(plant={"push_rate_hz": 1.0, "push_force_n": 40.0}), 30.0, seed=2)
    assert quiet.meta["faults"]["pushes"] == []
    assert len(pushed.meta["faults"]["pushes"]) >= 15
    # Same teleop commands (independent streams), different trajectories.
    assert quiet.meta["manoeuvres"] == pushed.meta["manoeuvres"]
    lat_q = np.abs(body_velocity(quiet.truth.state)[1]).max()
    lat_p = np.abs(body_velocity(pushed.truth.state)[1]).max()
    assert lat_p > lat_q + 0.1


def test_an_off_centre_push_shoves_and_twists():
    cfg = Config()
    params = TrueParams.from_config(cfg.robot, cfg.sim.plant)
    h, n = 0.002, 1500
    t = np.arange(n) * h
    for lever in (0.1, -0.1):
        push = Push(
            start_s=0.5,
            duration_s=0.3,
            peak_force_n=20.0,
            direction_rad=0.5 * math.pi,
            lever_m=lever,
        )
        wrench = push_wrench(t, [push])
        impulse = wrench[:, 1].sum() * h
        assert impulse == pytest.approx(20.0 * 0.3 * 2 / math.pi, rel=0.01)  # half-sine
        assert np.allclose(wrench[:, 0], 0.0, atol=1e-12)
        assert np.allclose(wrench[:, 2], lever * wrench[:, 1])
        traj = run_plant(h, np.zeros((n, 2)), np.ones(n), wrench, params)
        assert traj.pose[-1, 1] > 0.01  # shoved to +y (inertial)
        assert np.sign(traj.pose[-1, 2]) == np.sign(lever)  # twisted by the lever arm
        assert np.abs(traj.body_vel[-1]).max() < 0.05  # then brought to rest by the tyres


def test_extreme_but_valid_config_stays_finite():
    cfg = _cfg(
        plant={
            "integration_hz": 50.0,
            "push_rate_hz": 2.0,
            "push_force_n": 300.0,
            "terrain": [
                {"duration_s": 3.0, "friction": 5.0},
                {"duration_s": 3.0, "friction": 0.05},
            ],
        },
        teleop={"max_linear_m_s": 5.0, "max_angular_rad_s": 10.0, "mean_segment_s": 0.5},
    )
    log = simulate(cfg, 30.0)
    for key, a in _arrays(log).items():
        assert np.all(np.isfinite(a)), key


def test_default_log_is_finite_and_well_shaped(log120):
    for key, a in _arrays(log120).items():
        assert np.all(np.isfinite(a)), key
    n = log120.counts()
    assert log120.wheels.omega.shape == (n["wheels"], 2)
    assert log120.imu.gyro.shape == log120.imu.accel.shape == log120.imu.mag.shape
    assert log120.truth.state.shape == (n["truth"], 6) and log120.truth.friction.shape == (
        n["truth"],
    )
    assert log120.vo.twist.shape == (n["vo"], 3) and log120.vo.twist_cov.shape == (n["vo"], 3, 3)
    assert log120.icp.source == "icp" and log120.vo.source == "vo" and log120.icp.twist is None


# --- teleop -------------------------------------------------------------------------------------


def test_teleop_commands_are_bounded_smooth_and_varied():
    cfg = Config()
    tc = cfg.sim.teleop
    plan = plan_manoeuvres(600.0, tc, np.random.default_rng(0))
    assert {m.kind for m in plan} == {"straight", "arc", "turn", "stop"}
    assert plan[-1].start_s + plan[-1].duration_s >= 600.0
    h = 0.002
    t = np.arange(0, 600.0, h)
    twist = twist_commands(t, plan, tc.transition_s)
    assert np.abs(twist[:, 0]).max() <= tc.max_linear_m_s
    assert np.abs(twist[:, 1]).max() <= tc.max_angular_rad_s
    assert np.all(twist[0] == 0.0)  # starts from rest
    # Smoothstep: slope ≤ 1.5 Δ / T; a step between manoeuvres would be Δ / h.
    max_rate = 1.5 * 2 * np.array([tc.max_linear_m_s, tc.max_angular_rad_s]) / tc.transition_s
    assert np.all(np.abs(np.diff(twist, axis=0)).max(axis=0) / h <= max_rate * 1.01)
    assert (twist[:, 0] < -0.1).any()  # some reversing

    wheels = wheel_commands(twist, cfg.robot, cfg.sim.plant.max_wheel_speed_rad_s)
    assert np.abs(wheels).max() <= cfg.sim.plant.max_wheel_speed_rad_s + 1e-9
    v, w = wheel_twist(wheels, cfg.robot)  # inverse g1 round trip (no wheel hits the limit)
    assert np.allclose(v, twist[:, 0]) and np.allclose(w, twist[:, 1])


# --- high-fidelity odometry ---------------------------------------------------------------------


def _consecutive_error_std(log: SensorLog, stream) -> np.ndarray:
    """Per-axis white-noise std from differences of consecutive errors (drift cancels)."""
    err = stream.pose - _truth_at(log, stream.stamp_ns)[:, :3]
    err[:, 2] = _wrap(err[:, 2])
    outliers = set(log.meta["faults"][f"{stream.source}_outlier_stamps_ns"])
    ok = np.array([s not in outliers for s in stream.stamp_ns.tolist()])
    d = np.diff(err, axis=0)[ok[1:] & ok[:-1]]
    return d.std(axis=0) / math.sqrt(2)


def test_icp_and_vo_noise_match_config_and_covariances_are_nominal(log120):
    n = Config().sim.noise
    sd = _consecutive_error_std(log120, log120.icp)
    assert sd == pytest.approx([n.icp_pos_noise_m, n.icp_pos_noise_m, n.icp_yaw_noise_rad], rel=0.1)
    sd = _consecutive_error_std(log120, log120.vo)
    assert sd == pytest.approx([n.vo_pos_noise_m, n.vo_pos_noise_m, n.vo_yaw_noise_rad], rel=0.15)
    assert np.all(log120.icp.pose[:, 2] > -math.pi) and np.all(log120.icp.pose[:, 2] <= math.pi)

    icp_cov = np.diag([n.icp_pos_noise_m**2, n.icp_pos_noise_m**2, n.icp_yaw_noise_rad**2])
    assert np.array_equal(log120.icp.pose_cov, np.broadcast_to(icp_cov, log120.icp.pose_cov.shape))
    tw_cov = np.diag([n.vo_vel_noise_m_s**2, n.vo_vel_noise_m_s**2, n.vo_yaw_rate_noise_rad_s**2])
    assert np.array_equal(log120.vo.twist_cov, np.broadcast_to(tw_cov, log120.vo.twist_cov.shape))

    truth = _truth_at(log120, log120.vo.stamp_ns)
    u, v = body_velocity(truth)
    tw_err = log120.vo.twist - np.stack([u, v, truth[:, 5]], axis=-1)
    expected = [n.vo_vel_noise_m_s, n.vo_vel_noise_m_s, n.vo_yaw_rate_noise_rad_s]
    assert tw_err.std(axis=0) == pytest.approx(expected, rel=0.15)


def test_outliers_are_large_unflagged_and_dropouts_thin_the_stream():
    cfg = _cfg(noise={"icp_outlier_prob": 0.2, "icp_dropout_prob": 0.5})
    log = simulate(cfg, 60.0)
    err = np.hypot(*(log.icp.pose[:, :2] - _truth_at(log, log.icp.stamp_ns)[:, :2]).T)
    flagged = np.isin(log.icp.stamp_ns, log.meta["faults"]["icp_outlier_stamps_ns"])
    assert 0.1 < flagged.mean() < 0.3
    assert np.median(err[flagged]) > 0.5 and np.percentile(err[~flagged], 99) < 0.15
    assert np.all(log.icp.pose_cov == log.icp.pose_cov[0])  # outliers look like any sample
    assert 600 * 0.5 - 4 * math.sqrt(150) < len(log.icp.stamp_ns) < 600 * 0.5 + 4 * math.sqrt(150)
    assert log.meta["faults"]["icp_dropped"] == 600 - len(log.icp.stamp_ns)


def test_odometry_drift_is_proportional_to_distance():
    zero = {"icp_pos_noise_m": 0.0, "icp_yaw_noise_rad": 0.0, "icp_outlier_prob": 0.0}
    drift = {"icp_drift_m_per_m": 0.01, "icp_yaw_drift_rad_per_m": 0.005}
    log = simulate(_cfg(noise={**zero, **drift}), 60.0)
    truth = _truth_at(log, log.icp.stamp_ns)
    err = log.icp.pose - truth[:, :3]
    tt = _t(log.truth.stamp_ns)
    speed = np.hypot(log.truth.state[:, 3], log.truth.state[:, 4])
    dist = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(tt))])
    d = np.interp(_t(log.icp.stamp_ns), tt, dist)
    assert d[-1] > 5.0
    assert np.hypot(err[:, 0], err[:, 1]) == pytest.approx(0.01 * d, abs=2e-3)
    assert np.abs(_wrap(err[:, 2])) == pytest.approx(0.005 * d, abs=1e-3)


# --- metadata, errors, speed --------------------------------------------------------------------


def test_meta_describes_the_run_and_is_json(log120):
    meta = log120.meta
    cfg = Config()
    assert meta["seed"] == 3 and meta["duration_s"] == 120.0
    assert meta["config_fingerprint"] == cfg.fingerprint()
    assert meta["sim_fingerprint"] == cfg.fingerprint("robot", "rates", "sim")
    assert meta["noise_model"]["parameters"] == cfg.sim.noise.model_dump(mode="json")
    assert {"encoders", "gyro", "accel", "mag", "odometry"} <= meta["noise_model"][
        "description"
    ].keys()
    assert meta["true_params"]["C_t"] == pytest.approx(cfg.robot.C_t * cfg.sim.plant.traction_scale)
    assert json.loads(json.dumps(meta)) == meta  # plain JSON types only: logs store it as JSON


def test_invalid_arguments_are_refused():
    with pytest.raises(ValueError, match="seed"):
        simulate(Config(), 1.0, seed=-1)
    for bad in (0.0, -1.0, float("nan"), float("inf"), 0.02):
        with pytest.raises(ValueError, match="duration"):
            simulate(Config(), bad)


def test_simulation_runs_much_faster_than_real_time():
    t0 = time.perf_counter()
    simulate(Config(), 120.0, seed=9)
    assert time.perf_counter() - t0 < 3.0
