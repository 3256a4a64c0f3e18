"""One call from a configuration to a complete, seeded, simulated :class:`SensorLog`."""

from __future__ import annotations

import math

import numpy as np

from mfrpinp.config import Config
from mfrpinp.core.sim.plant import (
    TrueParams,
    draw_pushes,
    push_wrench,
    run_plant,
    terrain_friction,
)
from mfrpinp.core.sim.sensors import (
    OdomNoise,
    encoders,
    imu,
    jittered_instants,
    odometry,
    to_stamp_ns,
)
from mfrpinp.core.sim.teleop import plan_manoeuvres, twist_commands, wheel_commands
from mfrpinp.core.streams import ImuStream, OdomStream, SensorLog, TruthStream, WheelStream

# One independent child stream per noise source, spawned from the seed in this order. Append new
# sources at the end only: a name's position fixes its stream, so existing logs stay reproducible.
RNG_STREAMS = (
    "teleop",
    "pushes",
    "encoders",
    "gyro",
    "accel",
    "mag",
    "wheel_clock",
    "imu_clock",
    "icp",
    "vo",
)

NOISE_MODEL = {
    "plant": "skid-steer rigid body, per-side traction mu*C_t/2*s_sat*tanh(slip/s_sat), lateral "
    "-mu*C_alpha*s_sat*tanh(v/s_sat), first-order motor lag, wheel-speed limit, Poisson "
    "half-sine pushes with a lever arm; semi-implicit Euler at plant.integration_hz",
    "clock": "wheels/imu sample at (k+1/2)/rate + N(0, timing_jitter_s^2) (clipped to 0.4 "
    "period); stamps are those instants; icp/vo at k/rate, no jitter",
    "encoders": "ticks of the true wheel angle (random phase) over each sample period, "
    "x 2pi/ticks_per_rev / period, + N(0, encoder_noise^2); wheel speed, not ground speed",
    "gyro": "[0,0,r] + [0,0,bias] + N(0, gyro_noise^2) per axis; bias ~ N(0, gyro_bias_init^2) "
    "then random walk gyro_bias_rw rad/s/sqrt(s)",
    "accel": "body specific force [F_x/m, F_y/m, +9.81] + N(0, accel_noise^2) per axis",
    "mag": "world field [1,0,0] in body axes [cos th, -sin th, 0] + hard-iron offset + "
    "N(0, mag_noise^2) per axis",
    "odometry": "truth + drift (drift_m_per_m * distance along a fixed random direction, "
    "yaw +-yaw_drift_rad_per_m * distance) + N(0, nominal^2); outliers add N(0, outlier_scale_m^2) "
    "position and N(0, outlier_yaw_rad^2) yaw and are not flagged; dropouts i.i.d.; reported "
    "covariance = nominal noise; vo twist = true body twist + N(0, vel/yaw-rate noise^2)",
    "truth": "true state and friction at the wheel-encoder sample instants",
}


def _rngs(seed: int) -> dict[str, np.random.Generator]:
    children = np.random.SeedSequence(seed).spawn(len(RNG_STREAMS))
    return {
        name: np.random.Generator(np.random.PCG64(child))
        for name, child in zip(RNG_STREAMS, children, strict=True)
    }


def simulate(cfg: Config, duration_s: float, seed: int | None = None) -> SensorLog:
    """Simulate the robot described by ``cfg`` for ``duration_s`` seconds.

    Args:
        cfg: the whole configuration; uses ``robot`` (nominal parameters, teleop kinematics),
            ``rates`` (sensor rates) and ``sim`` (true plant, teleop, noise).
        duration_s: length of the log [s]; every stamp lies in ``[0, duration_s)``.
        seed: non-negative integer; ``None`` uses ``cfg.sim.seed``. Same seed and configuration
            give a bit-identical log.

    Returns:
        A :class:`SensorLog` with ``wheels`` and ``imu`` (``rates.wheels_hz``/``imu_hz``, jittered
        stamps), ``icp`` (pose) and ``vo`` (pose and body twist) at ``rates.icp_hz``/``vo_hz``
        minus dropouts, ``truth`` (state ``[N, 6]`` and friction ``[N]`` at the wheel stamps) and
        ``meta`` (seed, duration, config fingerprints, true parameters, the noise model, the
        manoeuvres and the injected faults — for evaluation; estimators must not read it).

    Raises:
        ValueError: non-positive or non-finite duration, one too short for a wheel sample, or a
            negative seed.
    """
    seed = cfg.sim.seed if seed is None else int(seed)
    if seed < 0:
        raise ValueError(f"seed must be non-negative, got {seed}")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s must be a positive finite number, got {duration_s}")
    rates, sim, noise = cfg.rates, cfg.sim, cfg.sim.noise
    n_wheels = math.floor(duration_s * rates.wheels_hz)
    n_imu = math.floor(duration_s * rates.imu_hz)
    if n_wheels < 2 or n_imu < 2:
        raise ValueError(f"duration_s={duration_s} is too short for two wheel and IMU samples")
    rng = _rngs(seed)

    # True plant on a uniform grid that reaches past the last sample, so no sample extrapolates.
    h = 1.0 / sim.plant.integration_hz
    t_grid = np.arange(math.ceil(duration_s / h) + 2, dtype=np.float64) * h
    params = TrueParams.from_config(cfg.robot, sim.plant)
    manoeuvres = plan_manoeuvres(duration_s, sim.teleop, rng["teleop"])
    cmd = wheel_commands(
        twist_commands(t_grid, manoeuvres, sim.teleop.transition_s),
        cfg.robot,
        sim.plant.max_wheel_speed_rad_s,
    )
    pushes = draw_pushes(duration_s, sim.plant, params.L, rng["pushes"])
    traj = run_plant(
        h, cmd, terrain_friction(t_grid, sim.plant.terrain), push_wrench(t_grid, pushes), params
    )

    t_wheels = jittered_instants(
        n_wheels, rates.wheels_hz, noise.timing_jitter_s, rng["wheel_clock"]
    )
    t_imu = jittered_instants(n_imu, rates.imu_hz, noise.timing_jitter_s, rng["imu_clock"])
    wheel_stamps = to_stamp_ns(t_wheels)
    omega = encoders(traj, t_wheels, rates.wheels_hz, noise, rng["encoders"])
    imu_s = imu(traj, t_imu, noise, rng["gyro"], rng["accel"], rng["mag"])

    icp_model, vo_model = OdomNoise.icp(noise), OdomNoise.vo(noise)
    icp = odometry(traj, _regular(duration_s, rates.icp_hz), icp_model, rng["icp"])
    vo = odometry(traj, _regular(duration_s, rates.vo_hz), vo_model, rng["vo"])

    meta = {
        "source": "simulator",
        "seed": seed,
        "duration_s": float(duration_s),
        "robot_id": cfg.robot_id,
        "config_fingerprint": cfg.fingerprint(),
        # What actually determines the log (robot, rates, sim), independent of bus settings.
        "sim_fingerprint": cfg.fingerprint("robot", "rates", "sim"),
        "true_params": {k: float(v) for k, v in vars(params).items()},
        "noise_model": {
            "description": dict(NOISE_MODEL),
            "parameters": noise.model_dump(mode="json"),
        },
        "manoeuvres": [m.as_dict() for m in manoeuvres],
        "faults": {
            "pushes": [p.as_dict() for p in pushes],
            "icp_outlier_stamps_ns": to_stamp_ns(icp.t[icp.outlier]).tolist(),
            "vo_outlier_stamps_ns": to_stamp_ns(vo.t[vo.outlier]).tolist(),
            "icp_dropped": icp.n_dropped,
            "vo_dropped": vo.n_dropped,
        },
    }
    return SensorLog(
        wheels=WheelStream(stamp_ns=wheel_stamps, omega=omega),
        imu=ImuStream(
            stamp_ns=to_stamp_ns(t_imu), gyro=imu_s.gyro, accel=imu_s.accel, mag=imu_s.mag
        ),
        icp=OdomStream(
            source="icp",
            stamp_ns=to_stamp_ns(icp.t),
            pose=icp.pose,
            pose_cov=_repeat(icp_model.pose_cov(), icp.t.shape[0]),
        ),
        vo=OdomStream(
            source="vo",
            stamp_ns=to_stamp_ns(vo.t),
            pose=vo.pose,
            pose_cov=_repeat(vo_model.pose_cov(), vo.t.shape[0]),
            twist=vo.twist,
            twist_cov=_repeat(vo_model.twist_cov(), vo.t.shape[0]),
        ),
        truth=TruthStream(
            stamp_ns=wheel_stamps,
            state=traj.inertial_state(t_wheels),
            # Evaluated, not interpolated: a sample straddling a boundary gets one surface.
            friction=terrain_friction(t_wheels, sim.plant.terrain),
        ),
        meta=meta,
    )


def _regular(duration_s: float, rate_hz: float) -> np.ndarray:
    """Instants ``k / rate_hz`` [s] in ``[0, duration_s)``."""
    t = np.arange(math.ceil(duration_s * rate_hz) + 1, dtype=np.float64) / rate_hz
    return t[t < duration_s]


def _repeat(cov: np.ndarray, n: int) -> np.ndarray:
    """``[n, 3, 3]`` writable copies of one ``[3, 3]`` covariance."""
    return np.repeat(cov[None], n, axis=0)
