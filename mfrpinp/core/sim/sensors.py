"""Sensor models: encoders, 9-DOF IMU and high-fidelity odometry, all read off the true plant.

Every function takes the true :class:`PlantTrajectory`, the sample instants and one dedicated
random generator, so each noise source is an independent, reproducible stream.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mfrpinp.config import SensorNoiseConfig
from mfrpinp.core.geometry import wrap_angle
from mfrpinp.core.sim.plant import PlantTrajectory

STANDARD_GRAVITY_M_S2 = 9.81  # what an accelerometer at rest on flat ground reads on z


def jittered_instants(
    n: int, rate_hz: float, jitter_s: float, rng: np.random.Generator
) -> np.ndarray:
    """``n`` sample instants [s] around ``(k + ½)/rate_hz`` with gaussian timing jitter.

    The jitter is in *when the sensor samples*, and the stamp reports that instant: the data
    stay self-consistent and the step Δk becomes non-uniform, as on a real robot's bus. The
    jitter is clipped to ±0.4 periods, so instants are strictly increasing (gaps ≥ 0.2 periods)
    and the first one is positive.
    """
    period = 1.0 / rate_hz
    jitter = rng.normal(0.0, 1.0, n) * jitter_s
    return (np.arange(n) + 0.5) * period + np.clip(jitter, -0.4 * period, 0.4 * period)


def to_stamp_ns(t: np.ndarray) -> np.ndarray:
    """Seconds ``[N]`` → int64 nanoseconds ``[N]`` (rounded to the nearest ns)."""
    return np.round(np.asarray(t) * 1e9).astype(np.int64)


def encoders(
    traj: PlantTrajectory,
    t: np.ndarray,
    rate_hz: float,
    noise: SensorNoiseConfig,
    rng: np.random.Generator,
) -> np.ndarray:
    """Measured wheel speeds ``[N, 2] = [ω_L, ω_R]`` rad/s at instants ``t`` ``[N]``.

    Like a real encoder driver: ticks are counted from the true *wheel* angle (not ground
    motion, so slip is invisible to it), with a random initial phase; the speed is the tick
    difference over each sample period times ``2π/ticks_per_rev``, divided by the period, plus
    gaussian noise ``encoder_noise_rad_s``. With 1024 ticks at 50 Hz one tick is 0.31 rad/s,
    so quantisation dominates the noise at the defaults.
    """
    tpr = noise.encoder_ticks_per_rev
    phase = rng.random(2)
    white = rng.normal(0.0, 1.0, (t.shape[0], 2)) * noise.encoder_noise_rad_s
    # The sample before the first is one nominal period earlier (the robot is at rest there).
    t_all = np.concatenate([[t[0] - 1.0 / rate_hz], t])
    angle = traj.sample(traj.wheel_angle, t_all)
    ticks = np.floor(angle * (tpr / (2.0 * math.pi)) + phase)
    speed = np.diff(ticks, axis=0) * (2.0 * math.pi / tpr) / np.diff(t_all)[:, None]
    return speed + white


@dataclass(frozen=True)
class ImuSamples:
    gyro: np.ndarray  # [N, 3] rad/s, body frame
    accel: np.ndarray  # [N, 3] m/s^2, specific force, z ≈ +9.81
    mag: np.ndarray  # [N, 3] unit-intensity field, body frame
    gyro_z_bias: np.ndarray  # [N] rad/s, the true bias (for evaluation only)


def imu(
    traj: PlantTrajectory,
    t: np.ndarray,
    noise: SensorNoiseConfig,
    rng_gyro: np.random.Generator,
    rng_accel: np.random.Generator,
    rng_mag: np.random.Generator,
) -> ImuSamples:
    """9-DOF IMU at instants ``t`` ``[N]`` (s) on a planar robot.

    - gyro ``[0, 0, r] + [0, 0, b(t)] + white``; ``b`` starts at ``N(0, gyro_bias_init²)`` and
      random-walks with ``gyro_bias_rw`` rad/s/√s; white noise ``gyro_noise`` on every axis;
    - accel = body-frame specific force ``[F_x/m, F_y/m, +g]`` (tyres and pushes; the ground
      carries the weight) plus white noise ``accel_noise``;
    - mag = world field ``[1, 0, 0]`` (inertial +x, horizontal, unit intensity) rotated into
      the body, ``[cos θ, −sin θ, 0]``, plus a constant hard-iron offset ``mag_hard_iron`` in
      body x/y and white noise ``mag_noise``; heading is ``atan2(−m_y, m_x)`` once corrected.
    """
    n = t.shape[0]
    dt = np.diff(t, prepend=t[0] - (t[1] - t[0] if n > 1 else 0.02))
    b0 = rng_gyro.normal(0.0, noise.gyro_bias_init_rad_s)
    steps = rng_gyro.normal(0.0, 1.0, n) * noise.gyro_bias_rw_rad_s2 * np.sqrt(dt)
    bias = b0 + np.cumsum(steps)
    gyro = rng_gyro.normal(0.0, noise.gyro_noise_rad_s, (n, 3))
    gyro[:, 2] += traj.sample(traj.body_vel[:, 2], t) + bias

    accel = rng_accel.normal(0.0, noise.accel_noise_m_s2, (n, 3))
    accel[:, :2] += traj.sample(traj.specific_force, t)
    accel[:, 2] += STANDARD_GRAVITY_M_S2

    theta = traj.sample(traj.pose[:, 2], t)
    mag = rng_mag.normal(0.0, noise.mag_noise, (n, 3))
    mag[:, 0] += np.cos(theta) + noise.mag_hard_iron[0]
    mag[:, 1] += -np.sin(theta) + noise.mag_hard_iron[1]
    return ImuSamples(gyro=gyro, accel=accel, mag=mag, gyro_z_bias=bias)


@dataclass(frozen=True)
class OdomNoise:
    """Noise and fault model of one high-fidelity odometry source (1-σ values)."""

    pos_m: float
    yaw_rad: float
    drift_m_per_m: float
    yaw_drift_rad_per_m: float
    dropout_prob: float
    outlier_prob: float
    outlier_pos_m: float
    outlier_yaw_rad: float
    vel_m_s: float = 0.0  # body-velocity noise (sources that report a twist)
    yaw_rate_rad_s: float = 0.0

    @classmethod
    def icp(cls, n: SensorNoiseConfig) -> OdomNoise:
        return cls(
            pos_m=n.icp_pos_noise_m,
            yaw_rad=n.icp_yaw_noise_rad,
            drift_m_per_m=n.icp_drift_m_per_m,
            yaw_drift_rad_per_m=n.icp_yaw_drift_rad_per_m,
            dropout_prob=n.icp_dropout_prob,
            outlier_prob=n.icp_outlier_prob,
            outlier_pos_m=n.outlier_scale_m,
            outlier_yaw_rad=n.outlier_yaw_rad,
        )

    @classmethod
    def vo(cls, n: SensorNoiseConfig) -> OdomNoise:
        return cls(
            pos_m=n.vo_pos_noise_m,
            yaw_rad=n.vo_yaw_noise_rad,
            drift_m_per_m=n.vo_drift_m_per_m,
            yaw_drift_rad_per_m=n.vo_yaw_drift_rad_per_m,
            dropout_prob=n.vo_dropout_prob,
            outlier_prob=n.vo_outlier_prob,
            outlier_pos_m=n.outlier_scale_m,
            outlier_yaw_rad=n.outlier_yaw_rad,
            vel_m_s=n.vo_vel_noise_m_s,
            yaw_rate_rad_s=n.vo_yaw_rate_noise_rad_s,
        )

    def pose_cov(self) -> np.ndarray:
        """Nominal ``[3, 3]`` pose covariance (what the source reports; outliers not flagged)."""
        return np.diag([self.pos_m**2, self.pos_m**2, self.yaw_rad**2])

    def twist_cov(self) -> np.ndarray:
        return np.diag([self.vel_m_s**2, self.vel_m_s**2, self.yaw_rate_rad_s**2])


@dataclass(frozen=True)
class OdomSamples:
    t: np.ndarray  # [M] s, kept samples only
    pose: np.ndarray  # [M, 3] [x, y, θ], θ wrapped
    twist: np.ndarray  # [M, 3] body [u, v, θ̇] (noise-free when the model has no twist noise)
    outlier: np.ndarray  # [M] bool, for evaluation only (never published)
    n_dropped: int


def odometry(
    traj: PlantTrajectory, t: np.ndarray, model: OdomNoise, rng: np.random.Generator
) -> OdomSamples:
    """A drifting, noisy, faulty odometry source sampled at ``t`` ``[N]`` (s).

    pose = truth + drift + white + outlier jump, where

    - drift grows *in proportion to the distance travelled* ``d(t)``: position
      ``drift_m_per_m · d · (cos ψ, sin ψ)`` along a direction ψ drawn once, and yaw
      ``± yaw_drift_rad_per_m · d`` (the classical scale/heading bias of odometry);
    - white noise has the nominal stds ``pos_m``, ``yaw_rad``;
    - with probability ``outlier_prob`` a sample jumps by ``N(0, outlier_pos_m²)`` per axis and
      ``N(0, outlier_yaw_rad²)`` in yaw (a bad scan match) — its covariance is not inflated;
    - with probability ``dropout_prob`` a sample is missing.

    The twist is the true body velocity plus white noise (``vel_m_s``, ``yaw_rate_rad_s``).
    Every random number is drawn whatever the probabilities, so changing one fault rate does not
    reshuffle the others.
    """
    n = t.shape[0]
    psi, yaw_sign = rng.random(2).tolist()
    white = rng.normal(0.0, 1.0, (n, 3)) * [model.pos_m, model.pos_m, model.yaw_rad]
    jump = rng.normal(0.0, 1.0, (n, 3)) * [
        model.outlier_pos_m,
        model.outlier_pos_m,
        model.outlier_yaw_rad,
    ]
    is_outlier = rng.random(n) < model.outlier_prob
    keep = rng.random(n) >= model.dropout_prob
    twist_white = rng.normal(0.0, 1.0, (n, 3)) * [
        model.vel_m_s,
        model.vel_m_s,
        model.yaw_rate_rad_s,
    ]

    pose = traj.sample(traj.pose, t)
    d = traj.sample(traj.distance, t)
    ang = 2.0 * math.pi * psi
    pose[:, 0] += model.drift_m_per_m * d * math.cos(ang)
    pose[:, 1] += model.drift_m_per_m * d * math.sin(ang)
    pose[:, 2] += (1.0 if yaw_sign < 0.5 else -1.0) * model.yaw_drift_rad_per_m * d
    pose += white + np.where(is_outlier[:, None], jump, 0.0)
    pose[:, 2] = wrap_angle(pose[:, 2])
    twist = traj.sample(traj.body_vel, t) + twist_white
    return OdomSamples(
        t=t[keep],
        pose=pose[keep],
        twist=twist[keep],
        outlier=is_outlier[keep],
        n_dropped=int(n - keep.sum()),
    )
