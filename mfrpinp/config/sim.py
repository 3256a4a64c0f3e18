"""Simulator (plant, terrain, teleop, sensor noise), log replay and ground-truth fuser sections."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from mfrpinp.config.base import _Section


class TerrainSegment(_Section):
    """One stretch of simulated ground: friction scales the true plant's tyre forces."""

    duration_s: float = Field(gt=0)
    friction: float = Field(gt=0, le=5, description="multiplier on traction/lateral grip")


class PlantConfig(_Section):
    """The simulator's *true* robot: deliberately richer than, and different from, g2."""

    param_scale: float = Field(
        1.0, gt=0, description="true mass/inertia = nominal x this (model mismatch)"
    )
    # Table I's I_z = 4.35 kg m^2 is ~20x what a 10.7 kg robot of 0.288 m track has (a uniform
    # 0.4 x 0.35 m box: 0.25); with it the true robot needs ~10 s to follow a turn command.
    yaw_inertia_scale: float = Field(
        0.05, gt=0, description="true I_z = nominal I_z x param_scale x this"
    )
    traction_scale: float = Field(1.4, gt=0, description="true C_t = nominal C_t x this")
    lateral_scale: float = Field(3.0, gt=0, description="true C_alpha = nominal x this")
    slip_saturation_m_s: float = Field(
        0.3, gt=0, description="slip speed at which tyre force saturates (tanh law)"
    )
    motor_time_constant_s: float = Field(0.08, ge=0, description="first-order wheel lag")
    max_wheel_speed_rad_s: float = Field(30.0, gt=0)
    push_rate_hz: float = Field(0.05, ge=0, description="mean rate of external pushes")
    push_force_n: float = Field(15.0, ge=0, description="peak external push force")
    push_duration_s: float = Field(0.3, gt=0)
    terrain: tuple[TerrainSegment, ...] = (
        TerrainSegment(duration_s=60.0, friction=1.0),
        TerrainSegment(duration_s=60.0, friction=0.6),
    )
    integration_hz: float = Field(500.0, ge=50, le=10000, description="true-plant step rate")


class TeleopConfig(_Section):
    """Teleop-like command generator (piecewise manoeuvres with smooth transitions)."""

    max_linear_m_s: float = Field(0.8, gt=0)
    max_angular_rad_s: float = Field(1.5, gt=0)
    mean_segment_s: float = Field(4.0, gt=0, description="mean duration of one manoeuvre")
    stop_probability: float = Field(0.1, ge=0, le=1)
    reverse_probability: float = Field(
        0.1, ge=0, le=1, description="chance that a straight or arc is driven backwards"
    )
    transition_s: float = Field(0.8, gt=0, description="smooth blend time between manoeuvres")


class SensorNoiseConfig(_Section):
    """Noise and fault models of the simulated sensors (all stds are 1-sigma)."""

    encoder_noise_rad_s: float = Field(0.05, ge=0)
    encoder_ticks_per_rev: int = Field(1024, ge=8)
    gyro_noise_rad_s: float = Field(0.01, ge=0)
    gyro_bias_rw_rad_s2: float = Field(5e-4, ge=0, description="bias random walk [rad/s/sqrt(s)]")
    gyro_bias_init_rad_s: float = Field(0.002, ge=0, description="std of the turn-on gyro bias")
    accel_noise_m_s2: float = Field(0.05, ge=0)
    mag_noise: float = Field(0.02, ge=0, description="unit-field noise")
    mag_hard_iron: tuple[float, float] = (0.08, -0.05)
    timing_jitter_s: float = Field(0.001, ge=0, description="std of stamp jitter on 50 Hz streams")
    icp_pos_noise_m: float = Field(0.02, ge=0)
    icp_yaw_noise_rad: float = Field(0.005, ge=0)
    icp_drift_m_per_m: float = Field(0.002, ge=0)
    icp_yaw_drift_rad_per_m: float = Field(0.0005, ge=0)
    icp_dropout_prob: float = Field(0.02, ge=0, le=1)
    icp_outlier_prob: float = Field(0.005, ge=0, le=1)
    vo_pos_noise_m: float = Field(0.04, ge=0)
    vo_yaw_noise_rad: float = Field(0.01, ge=0)
    vo_drift_m_per_m: float = Field(0.01, ge=0)
    vo_yaw_drift_rad_per_m: float = Field(0.002, ge=0)
    vo_vel_noise_m_s: float = Field(0.02, ge=0, description="std of VO body-velocity noise")
    vo_yaw_rate_noise_rad_s: float = Field(0.01, ge=0, description="std of VO yaw-rate noise")
    vo_dropout_prob: float = Field(0.05, ge=0, le=1)
    vo_outlier_prob: float = Field(0.01, ge=0, le=1)
    outlier_scale_m: float = Field(1.0, ge=0, description="std of an outlier's position jump")
    outlier_yaw_rad: float = Field(0.3, ge=0, description="std of an outlier's yaw jump")


class SimConfig(_Section):
    seed: int = 0
    plant: PlantConfig = PlantConfig()
    teleop: TeleopConfig = TeleopConfig()
    noise: SensorNoiseConfig = SensorNoiseConfig()
    deny_hf_period_s: float = Field(
        0.0,
        ge=0,
        description="HF denial schedule of the sensors service: in every period of this many "
        "seconds of log time, the last deny_hf_s seconds publish no LiDAR ICP / VO (0: never)",
    )
    deny_hf_s: float = Field(0.0, ge=0, description="... length of each denial [s]")

    @model_validator(mode="after")
    def _denial_fits(self) -> SimConfig:
        if self.deny_hf_s > 0 and not 0 < self.deny_hf_s < self.deny_hf_period_s:
            raise ValueError("sim.deny_hf_s must be shorter than sim.deny_hf_period_s (> 0)")
        return self

    def hf_denied(self, t_from_start_s: float) -> bool:
        """Whether ICP/VO stamped ``t_from_start_s`` after the log's start are withheld."""
        if self.deny_hf_s <= 0:
            return False
        p = self.deny_hf_period_s
        return t_from_start_s % p >= p - self.deny_hf_s


class ReplayConfig(_Section):
    """How recorded logs are turned back into sensor streams."""

    icp_pos_std_m: float = Field(
        0.05, gt=0, description="ICP position std to report when the log has no covariance"
    )
    icp_yaw_std_rad: float = Field(0.02, gt=0, description="ICP yaw std when the log has none")
    max_file_bytes: int = Field(2 * 1024**3, ge=1024, description="refuse larger log files")


class GroundTruthConfig(_Section):
    """The ground-truth service around the UKF (the filter itself is the ``ukf`` section)."""

    output_hz: float = Field(50.0, gt=0, le=1000, description="fixed output rate [Hz]")
    sources: tuple[Literal["wheels", "imu", "icp", "vo"], ...] = Field(
        ("wheels", "imu", "icp", "vo"),
        min_length=1,
        description="streams fused; [wheels, imu] is the LF-only (GPS-denied) comparator",
    )
    max_output_gap_s: float = Field(
        1.0, gt=0, description="no output is extrapolated further than this past the last data"
    )
    reorder_s: float = Field(
        0.03,
        ge=0,
        le=1,
        description="samples are held this long (stamp time) and fused in stamp order",
    )
    hf_drift_m_per_m: float = Field(
        0.002,
        ge=0,
        le=1,
        description="the HF odometry's (ICP/VO, no loop closure) position drift against the "
        "world per metre travelled [m/m]: published apart as the estimate's drift_std, which "
        "no onboard calibration can see; 0 for a globally referenced source (RTK, a map)",
    )
    hf_yaw_drift_rad_per_m: float = Field(
        0.0005, ge=0, le=1, description="the HF odometry's heading drift per metre [rad/m]"
    )
    hf_fresh_s: float = Field(
        1.0,
        gt=0,
        description="a fused state is published as high-fidelity (source 'ukf') only while an "
        "ICP/VO measurement was fused at most this long before it; otherwise as 'ukf-lf' (the "
        "LiDAR/cameras are gone: it is an encoders+IMU filter, which the estimator, trainer "
        "and calibrator do not take as ground truth)",
    )
    hold_wheels: bool = Field(
        False,
        description="encoders are sample-and-hold: when no wheel sample arrives for 1.5 periods "
        "(rates.wheels_hz), the last reading is fused again (a driver that publishes only on "
        "change, or a de-duplicated log like the Warthog CSV, is silent while the robot stands "
        "still). Off by default: a wheel odometry at its own rate (10 Hz nav_msgs/Odometry) "
        "would otherwise be fused again at every IMU sample between two readings",
    )
    wheel_odometry: Literal["wheel_speeds", "twist"] = Field(
        "wheel_speeds",
        description="what the filter fuses from a wheel odometry that carries its own body "
        "twist and covariance (nav_msgs/Odometry): wheel_speeds = (u, θ̇) through g1 with "
        "ukf.sensors.wheels.noise_std (vy = 0 pseudo-measurement); twist = its (vx, vy, vyaw) "
        "with the message's covariance, as robot_localization does",
    )
