"""The one validated configuration of the whole system.

Every robot parameter, rate, noise level and hyperparameter lives here, with the paper's values
as defaults (Table I for the robot). Services and the core library receive the sub-models they
need; nothing reads a constant from anywhere else.

Sources, later ones win:

1. the defaults in this file,
2. a YAML file (``--config FILE`` or ``MFRPINP_CONFIG``),
3. environment variables ``MFRPINP__SECTION__FIELD=value`` (``__`` separates levels; values
   are parsed as YAML scalars, so ``1e-3``, ``true`` and ``[1, 2]`` work),
4. ``--set section.field=value`` options on the command line.

An invalid value fails at start with a :class:`ConfigError` that names the field.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from mfrpinp.core.ukf.settings import UkfConfig
from mfrpinp.errors import MfrpinpError

ENV_PREFIX = "MFRPINP__"


class ConfigError(MfrpinpError):
    """Raised for any invalid configuration; the message names the offending field."""


class _Section(BaseModel):
    # Unknown keys are almost always typos ("wheel_raduis"); refuse them.
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


class RobotParams(_Section):
    """Physical parameters used by the physics priors g1/g2 (paper Table I defaults)."""

    m: float = Field(10.7, gt=0, description="mass [kg]")
    r_w: float = Field(0.034, gt=0, description="wheel radius [m]")
    L: float = Field(0.288, gt=0, description="track width, wheel to wheel [m]")
    I_z: float = Field(4.35, gt=0, description="yaw moment of inertia [kg m^2]")
    C_t: float = Field(15.0, gt=0, description="longitudinal traction gain [N s/m]")
    C_alpha: float = Field(11.5, gt=0, description="lateral slip gain [N s/m]")
    g2_substeps: int = Field(
        4, ge=1, le=100, description="explicit sub-steps per g2 step (stability for large dt)"
    )


class RatesConfig(_Section):
    """Nominal sensor rates [Hz]."""

    wheels_hz: float = Field(50.0, gt=0, le=2000)
    imu_hz: float = Field(50.0, gt=0, le=2000)
    icp_hz: float = Field(10.0, gt=0, le=200)
    vo_hz: float = Field(5.0, gt=0, le=200)
    health_hz: float = Field(1.0, gt=0, le=50)
    clock_reset_s: float = Field(
        2.0,
        gt=0,
        le=3600,
        description="a sensor stamp this far behind the newest means its source restarted "
        "(a log replayed from the start, a driver's clock reset): the estimators start afresh "
        "instead of dropping everything as stale until the clock catches up [s]",
    )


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


class ModelConfig(_Section):
    """MFR-PINP architecture and feature settings (part of the weights' fingerprint).

    Semantics of each field: :mod:`mfrpinp.core.model.networks` and :mod:`mfrpinp.core.features`.
    Defaults were measured (sim, 300 iterations at batch 2000, held-out one-step RMSE): width 64
    matched or beat the public reference's 128 at ~2x the CPU speed; context 5/10/20 tied (10
    kept: 0.2 s at 50 Hz); sigma_floor 0.02 gave a better held-out NLL than 0.1 at equal RMSE.
    """

    context_len: int = Field(
        10, ge=1, le=200, description="context window: transitions j-1 -> j, j = k-N+1 .. k"
    )
    hidden: int = Field(64, ge=4, le=2048, description="width of every MLP and attention layer")
    heads: int = Field(4, ge=1, le=64, description="attention heads (must divide hidden)")
    latent_dim: int = Field(32, ge=1, le=1024, description="size of z_low and of z_high")
    embed_layers: int = Field(2, ge=1, le=8, description="hidden layers of the embedding MLPs")
    decoder_layers: int = Field(2, ge=1, le=8, description="hidden layers of the decoders")
    sigma_floor: float = Field(
        0.02,
        gt=0,
        lt=1,
        description="sigma = s*(floor + (1-floor)*softplus(raw)), s = FeatureStats.out_scale",
    )
    latent_sigma_floor: float = Field(
        0.1, gt=0, lt=1, description="latent std = floor + (1-floor)*sigmoid(raw)"
    )
    kl_weight: float = Field(1.0, ge=0, description="weight on each ELBO's KL term")
    lf_target: Literal["g1", "hf"] = Field(
        "g1",
        description="LF NP label: g1(x_k, u_k, dk) (paper: learn g1 from LF data) or the HF state",
    )
    residual_skip: bool = Field(
        True, description="residual mean = alpha * r_hat + learned correction (alpha learned)"
    )
    residual_attention: bool = Field(
        True, description="deterministic cross-attention path in the residual NP too"
    )
    residual_persistence: bool = Field(
        True, description="residual mean += beta * newest observed g2 residual (beta learned)"
    )
    hide_own_residuals: bool = Field(
        False,
        description="inside a recursion (the newest context residual not observed) the model "
        "sees its residual context as zeros, and trains so on the rows presented as in a "
        "recursion (train.persistence_dropout, recursion samples): there the residuals would "
        "be its own previous corrections, a feedback loop. Measured (300 iterations, seeds "
        "0/1): sim-hf-denied position RMSE 1.421/0.896 -> 1.048/0.814 m and checkpoint "
        "selection stable (iteration 300/50 kept instead of 0/150), but the Warthog log "
        "0.165/0.141 -> 0.284/0.267 m: off by default until it holds on a real log",
    )
    hf_max_age_s: float = Field(
        0.05, gt=0, le=10, description="oldest HF state (before a wheel stamp) used as its anchor"
    )
    max_step_s: float = Field(
        0.5, gt=0, le=60, description="longer gaps between wheel samples are not one step"
    )
    imu_features: bool = Field(
        True, description="IMU yaw rate and specific force (x, y) in the model's inputs"
    )
    imu_max_age_s: float = Field(
        0.1, gt=0, le=10, description="oldest IMU sample (before a wheel stamp) used for it"
    )
    imu_skip: bool = Field(
        True,
        description="residual mean += gamma * (gyro yaw step/rate - g2's), gamma learned from 0",
    )

    @property
    def imu_age(self) -> float | None:
        """The IMU alignment age, or None when IMU features are off."""
        return self.imu_max_age_s if self.imu_features else None

    @model_validator(mode="after")
    def _heads_divide_width(self) -> ModelConfig:
        if self.hidden % self.heads:
            raise ValueError(f"hidden ({self.hidden}) must be a multiple of heads ({self.heads})")
        return self


class TrainConfig(_Section):
    """Training loop settings (paper defaults: Adam 1e-3, weight decay 5e-7, batch 2000)."""

    batch_size: int = Field(2000, ge=1, le=1_000_000)
    lr: float = Field(1e-3, gt=0, le=1)
    gain_lr: float = Field(
        0.02, gt=0, le=1, description="Adam lr of the residual NP's per-state gains alpha, beta"
    )
    weight_decay: float = Field(5e-7, ge=0, le=1)
    freeze_every: int = Field(
        100, ge=1, description="iterations between refreshes of the frozen LF decoder copy"
    )
    buffer_size: int = Field(
        100_000, ge=1, description="replay buffer capacity (FIFO) per fidelity"
    )
    iterations: int = Field(2000, ge=0, le=10_000_000, description="offline training iterations")
    eval_every: int = Field(50, ge=1, description="held-out evaluation period [iterations]")
    heldout_fraction: float = Field(
        0.2, gt=0, lt=1, description="final fraction of each log held out for evaluation"
    )
    max_eval_samples: int = Field(5000, ge=1, description="held-out samples per evaluation")
    grad_clip: float = Field(0.0, ge=0, description="max global gradient norm (0: no clipping)")
    imu_dropout: float = Field(
        0.05,
        ge=0,
        lt=1,
        description="fraction of training points (targets and context points) whose IMU "
        "features are hidden (zeros, flag 0), as online when an IMU sample is late or missing; "
        "both learned models (MFR-PINP and the DKF) train with it, in the one training loop",
    )
    persistence_dropout: float = Field(
        0.0,
        ge=0,
        le=1,
        description="fraction of HF-anchored training samples whose residual persistence term "
        "(beta * the newest observed g2 residual) is left out, as inside a recursion where "
        "no residual is observed. Always on (0), beta goes to ~1 and the network leans on it: "
        "measured (300 s sim, 300 iterations, truth labels), held-out one-step RMSE 0.00142 "
        "with the residual observed but 0.00693 without, worse than g2's 0.00648; at 0.2: "
        "0.00353 / 0.00524; at 0.5: 0.00511 / 0.00559. Off by default: at 0.2 the online "
        "system's guard rails refused 323 of ~2000 learned steps (19 at 0; "
        "tests/test_system.py: learned estimates at 33 Hz instead of 50)",
    )
    recursion_rounds: int = Field(
        0,
        ge=0,
        le=20,
        description="offline: times during training (evenly spaced) that samples anchored on "
        "the estimator's own recursion over denials of the training part are added "
        "(mfrpinp.core.recursion_samples); 0 (default): HF-anchored samples only. Off since "
        "the labels are smoothed: their label asks a drifted anchor's velocity back to the "
        "HF one in one step, and with smoothed labels (a small out_scale) those samples ruled "
        "the loss (measured, sim-hf-denied 800 s, seeds 0/1: calibration one-step RMSE "
        "0.0020/0.0015 before the first round, 0.052/0.040 after; denial RMSE no better)",
    )
    labels: Literal["smoothed", "fused"] = Field(
        "smoothed",
        description="HF training labels (and anchors): the fused states' poses through a "
        "fixed-interval RTS smoother, velocities their derivatives "
        "(mfrpinp.core.label_smoother), or the fused states as they are (their one-step "
        "differences are mostly the HF corrections, their velocities carry the fuser's "
        "wheel-model bias)",
    )
    label_smoothing_s: float = Field(
        0.2,
        gt=0,
        le=10,
        description="the smoother's time scale [s]: longer than the HF sensors' period "
        "(ICP/VO at 10 Hz), shorter than the robot's dynamics",
    )
    label_max_gap_s: float = Field(
        0.5, gt=0, description="a gap in the HF states longer than this splits the smoothing [s]"
    )
    multistep_k: int = Field(
        1,
        ge=1,
        le=200,
        description="chains of this many consecutive HF-anchored steps whose position errors, "
        "summed in the world frame, are scored as one Gaussian (mfrpinp.core.model.loop."
        "multistep_nll): what a recursion integrates. A per-step bias grows K-fold in the sum, "
        "white error with sqrt(K), and the HF labels' own noise telescopes. 1: one-step only. "
        "Measured (Warthog log, 300 iterations, seeds 0/1, ICP reference): HF-denied position "
        "RMSE 0.181/0.106 m at 1, 0.090/0.102 at 16 (seed 0 no longer keeps iteration 0). "
        "Off (1) by default: at 16 the online system test (tests/test_system.py) saw learned "
        "estimates at 47.4 Hz, under its 47.5 floor, in a clean-clone CI run (an iteration "
        "costs about 2.5x, so the model online is younger when the guard rails judge it)",
    )
    multistep_windows: int = Field(
        0,
        ge=0,
        le=100_000,
        description="chains drawn per iteration for the multi-step loss; 0: batch_size // K "
        "(as many rows as the one-step batch, so a step costs about twice a one-step one)",
    )
    multistep_weight: float = Field(
        1.0, ge=0, le=1e3, description="weight of the multi-step loss against the ELBO"
    )
    multistep_as_recursion: bool = Field(
        False,
        description="the multi-step chains are presented as a recursion from their first "
        "anchor: no observed residual past the first step (the persistence term off, the "
        "residual context hidden with model.hide_own_residuals). Off by default: measured on "
        "the Warthog log (K 16, seeds 0/1) 0.102/0.157 m with it, 0.090/0.102 without",
    )
    recursion_deny_s: float = Field(20.0, gt=0, description="... denial length [s]")
    recursion_warm_s: float = Field(10.0, ge=0, description="... HF warm-up before each [s]")
    seed: int = Field(0, ge=0)


class DkfConfig(_Section):
    """The transformer deep Kalman filter baseline (paper §IV, :mod:`mfrpinp.core.baselines.dkf`).

    Two decoder-only (causally masked) transformers over the same context window as MFR-PINP:
    the process model (predicted state and its covariance Q) and the measurement model
    (H, h-offset and R). Trained with the ``train`` section's optimiser, batch and iterations.
    """

    d_model: int = Field(64, ge=8, le=1024, description="token width of both transformers")
    heads: int = Field(4, ge=1, le=32, description="attention heads (must divide d_model)")
    layers: int = Field(2, ge=1, le=12, description="decoder blocks per transformer")
    ff: int = Field(128, ge=8, le=8192, description="feed-forward width inside each block")
    cov_floor: float = Field(
        0.02, gt=0, lt=1, description="Q, R diagonal std floor in units of out_scale"
    )
    imu_dropout: float = Field(
        0.0,
        ge=0,
        le=1,
        description="the comparator's own IMU dropout in the one training loop (MFR-PINP's is "
        "train.imu_dropout). 0 by default, to compare against the strongest DKF: measured on "
        "the Warthog log (300 iterations, seeds 0/1), HF-denied position RMSE 0.221/0.305 m "
        "at 0, 0.526/0.416 m at train.imu_dropout's 0.05",
    )

    @model_validator(mode="after")
    def _heads_divide_width(self) -> DkfConfig:
        if self.d_model % self.heads:
            raise ValueError(f"d_model ({self.d_model}) must be a multiple of heads ({self.heads})")
        return self


class TrainerServiceConfig(_Section):
    """The online trainer service (Algorithm 1's training phase over the bus)."""

    warmup_samples: int = Field(
        2000, ge=1, description="samples in the replay buffer before training starts"
    )
    build_every: int = Field(
        25, ge=1, description="wheel samples between feature builds (samples are added in bulk)"
    )
    publish_every_iterations: int = Field(20, ge=1, description="publish weights every K iters")
    publish_every_s: float = Field(10.0, gt=0, description="... or at least every T seconds")
    checkpoint_every_s: float = Field(30.0, gt=0, description="atomic checkpoint period")
    history_s: float = Field(
        5.0, gt=0, description="wheel/HF history kept for building samples [s]"
    )
    hf_max_lag_s: float = Field(
        30.0,
        ge=0,
        description="how far the HF states may arrive behind the wheels [s] (the ground-truth "
        "service's reorder buffer and, on a loaded machine, its backlog): the wheels are kept "
        "back to the newest HF state's history_s, up to this lag, so its labels still find them",
    )
    threads: int = Field(1, ge=1, le=64, description="torch threads (leave cores to the robot)")
    nice: int = Field(
        10,
        ge=0,
        le=19,
        description="niceness the trainer process takes at start (the robot's services stay at "
        "0): on a shared machine the estimator's steps go first; 0: no change",
    )
    cpus: tuple[int, ...] | None = Field(
        None,
        description="CPUs the trainer pins itself to (sched_setaffinity), e.g. [1] on a 2-core "
        "machine leaves CPU 0 to inference and the sensors; null: not pinned. Ignored (with a "
        "warning) on a 1-CPU machine or where none of them is available",
    )
    recursion_every_s: float = Field(
        0.0,
        ge=0,
        description="trained as served: every this much stream time, samples anchored on the "
        "model's own recursion over the newest train.recursion_deny_s of the stream (after "
        "recursion_warm_s of HF run-in) join the HF buffer; 0 (default): never — see "
        "train.recursion_rounds for why",
    )
    batch_size: int | None = Field(
        None, ge=1, description="online batch (default: train.batch_size, capped at the buffer)"
    )

    @model_validator(mode="after")
    def _cpus_valid(self) -> TrainerServiceConfig:
        if self.cpus is not None and (
            not self.cpus or min(self.cpus) < 0 or len(set(self.cpus)) != len(self.cpus)
        ):
            raise ValueError(f"trainer.cpus must be distinct CPU numbers >= 0, got {self.cpus}")
        return self


class InferenceConfig(_Section):
    """The inference service (DESIGN §3, estimator semantics)."""

    reanchor: bool = Field(True, description="re-anchor on fresh high-fidelity states")
    reanchor_max_age_s: float = Field(
        0.5,
        gt=0,
        le=5,
        description="HF states older than this (vs the newest step) are unused; younger ones "
        "are propagated with g2 through the recorded inputs to the newest step",
    )
    physics_process_std: tuple[float, float, float, float, float, float] = Field(
        (0.02, 0.02, 0.02, 0.3, 0.3, 0.3),
        description="process noise of a g2 (physics) step in the filter, [unit/sqrt(s)]: "
        "Q = diag(std^2) * dt. The physics fallback's uncertainty is this, propagated (never "
        "the learned model's q-hat)",
    )
    process_noise_scale: float = Field(
        1.0,
        gt=0,
        le=1e3,
        description="a learned step's process noise Q is (scale * the model's sigma)^2",
    )
    initial_std: tuple[float, float, float, float, float, float] = Field(
        (10.0, 10.0, 3.2, 2.0, 2.0, 2.0),
        description="std of the state before the first high-fidelity state defines the frame",
    )
    hf_default_std: tuple[float, float, float, float, float, float] = Field(
        (0.05, 0.05, 0.02, 0.1, 0.1, 0.05),
        description="std assumed for a high-fidelity state that comes without a covariance",
    )
    hf_update_states: tuple[Literal["x", "y", "theta", "xdot", "ydot", "thetadot"], ...] = Field(
        ("x", "y", "theta", "xdot", "ydot"),
        min_length=1,
        description="components of an HF state fused by the update. Not the yaw rate by "
        "default: a fused state's yaw rate is the gyro's (every wheels+IMU+LiDAR UKF fuses it), "
        "so fusing it again would double-count the gyro and hide its bias",
    )
    hf_reset_d2: float = Field(
        1e3,
        gt=0,
        description="an HF state further than this squared Mahalanobis distance from the "
        "estimate replaces it (the recursion had diverged, or the frame moved)",
    )
    fuse_gyro: bool = Field(
        True,
        description="fuse the gyro yaw rate as a measurement of yaw rate + bias (noise: the "
        "ukf.sensors.imu vyaw noise_std)",
    )
    gyro_bias: bool = Field(
        True,
        description="estimate the gyro's yaw-rate bias as a filter state (observable while HF "
        "states arrive, held through a denial); the model is fed the de-biased gyro",
    )
    learned_heading: bool = Field(
        False,
        description="take the heading step and yaw rate from the learned model; off: from the "
        "filter's g2 step on its gyro-fused yaw rate (the gyro measures yaw rate directly; "
        "the model was trained on the raw, biased gyro and cannot know today's bias)",
    )
    gyro_bias_window_s: float = Field(
        10.0,
        ge=0,
        le=600,
        description="the bias is measured over this baseline of HF headings (raw gyro "
        "integral minus the HF heading change, :mod:`mfrpinp.core.gyro_bias`) and the HF "
        "updates leave it alone: a fused odometry turns with the raw gyro between its pose "
        "fixes, so its short-term heading hides the bias. 0: the HF updates estimate it",
    )
    hf_velocity_floor: bool = Field(
        True,
        description="the published velocity covariance is at least the last fused state's "
        "(its R): the learned velocity is taught the fused velocities, so their own error "
        "against the world stays in it through a denial, while F (the velocity comes from "
        "the wheels again each step) propagates it away. Off: P + P_hf as propagated",
    )
    gyro_bias_init_std: float = Field(0.01, ge=0, description="initial bias std [rad/s]")
    gyro_bias_rw: float = Field(5e-4, ge=0, description="bias random walk [rad/s/sqrt(s)]")
    gyro_gate_d2: float = Field(
        25.0, gt=0, description="a gyro sample further than this (squared Mahalanobis) is refused"
    )
    max_gap_s: float = Field(
        0.5, gt=0, description="a wheel gap longer than this restarts the recursion"
    )
    max_step_deviation_m: float = Field(
        0.5,
        gt=0,
        description="a learned step further than this from the g2 step is refused (physics used)",
    )
    max_velocity_deviation_m_s: float = Field(
        2.0, gt=0, description="... or whose velocity differs from g1's (wheels) by more"
    )
    max_yaw_rate_deviation_rad_s: float = Field(
        3.0, gt=0, description="... or whose yaw rate differs from g1's (wheels) by more"
    )
    max_velocity_correction_scales: float = Field(
        10.0,
        gt=0,
        description="... or whose velocity differs from the g2 step's by more than this many "
        "of the model's out_scale (RMS one-step g2 error in training; healthy: <= ~1.2)",
    )
    jacobian: Literal["analytic", "central"] = Field(
        "analytic",
        description="F of the covariance predict, g2's Jacobian w.r.t. the anchor: analytic "
        "through g2's sub-steps, or central differences (what it was; ~5x the cost, agrees to "
        "~1e-9 relative; kept to measure one against the other)",
    )


class CalibratorConfig(_Section):
    """Conformal calibration of the published σ (split conformal, or ACI for drifting terrain)."""

    alpha: float = Field(0.1, gt=0, lt=1, description="target miscoverage (1 - alpha coverage)")
    window: int = Field(500, ge=10, le=100_000, description="scores in the sliding window")
    mode: Literal["split", "aci", "dtaci"] = Field(
        "split",
        description="split conformal; ACI with one step size (aci_gamma); or DtACI, a mixture "
        "of ACI experts over a grid of step sizes (tracks a shift at the rate it needs)",
    )
    aci_gamma: float = Field(0.005, gt=0, le=0.5, description="ACI step size")
    publish_every: int = Field(25, ge=1, description="pairs between quantile publications")
    truth_buffer: int = Field(1000, ge=10, description="recent ground-truth states kept")
    max_pending: int = Field(5000, ge=10, description="estimates awaiting their truth")
    # The band inside an HF denial (mfrpinp.core.denial_calibration): denials the calibrator
    # runs itself on recent data, HF withheld, scored at each horizon into the recursion.
    denial_every_s: float = Field(
        30.0,
        ge=0,
        description="stream time between the calibrator's own denials (the estimator with the "
        "current model over the newest denial_s, HF withheld, scored by horizon); 0: never "
        "(one q̂ from live pairs, HF present)",
    )
    denial_s: float = Field(30.0, gt=0, le=600, description="length of those denials [s]")
    denial_warm_s: float = Field(
        10.0,
        ge=0,
        le=600,
        description="HF-fed run-in before each [s]. Longer than inference.gyro_bias_window_s "
        "(e.g. 30) lets the replayed estimator measure the gyro bias as the served one has; "
        "10 keeps the replay's CPU small on a shared 2-core machine",
    )
    horizon_window: int = Field(
        20_000,
        ge=10,
        le=1_000_000,
        description="scores kept per horizon bin: many denials, not the newest one (a 30 s "
        "denial puts 1000 steps into one bin; its steps are one draw of the driving)",
    )
    horizon_edges_s: tuple[float, ...] = Field(
        (0.0, 1.0, 5.0, 10.0, 30.0),
        min_length=1,
        max_length=32,
        description="horizon bins [s] (time since the last HF state), one q̂ each: bin b holds "
        "edges[b] <= h < edges[b+1], the last is open; starts at 0, increasing",
    )

    @field_validator("horizon_edges_s")
    @classmethod
    def _edges(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        steps = zip(v, v[1:], strict=False)
        if v[0] != 0.0 or any(not math.isfinite(b) or b <= a for a, b in steps):
            raise ValueError("must start at 0 and increase, finite")
        return v


class ZenohConfig(_Section):
    """How a service joins the bus. Default: everyone meets at Zenoh's standard port."""

    mode: Literal["peer", "client", "router"] = "client"
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    max_payload_bytes: int = Field(64 * 1024 * 1024, ge=1024)
    # Security for the split robot/workstation deployment (docs/deployment.md). Files are read
    # when the session opens, not here: a config may name paths that exist only in a container.
    tls_root_ca: str | None = Field(
        None, description="CA certificate (PEM) that must sign every TLS peer's certificate"
    )
    tls_cert: str | None = Field(
        None,
        description="this node's certificate (PEM); with tls_key: mutual TLS, its CN is "
        "the identity the peer's access control sees",
    )
    tls_key: str | None = Field(None, description="private key (PEM) of tls_cert")
    tls_verify_name: bool = Field(
        True, description="check the listener's certificate names the host it was dialled at"
    )
    user: str | None = Field(
        None, pattern=r"^[A-Za-z0-9_\-]{1,64}$", description="usrpwd user name (an identity)"
    )
    password_file: str | None = Field(None, description="file holding the user's password")
    users_file: str | None = Field(
        None, description="routers: 'user:password' lines of the users allowed to connect"
    )
    access_control_file: str | None = Field(
        None, description="routers: JSON5 file with Zenoh's access_control object"
    )
    lease_ms: int = Field(
        10_000, ge=500, le=600_000, description="link lease: a silent link is closed after it"
    )
    reconnect_max_ms: int = Field(
        4_000, ge=100, le=600_000, description="longest wait between two reconnection attempts"
    )
    drop_wait_ms: float = Field(
        20.0,
        ge=0.0,
        le=1000.0,
        description="how long a message that may be dropped (the sensors and estimates QoS) "
        "waits for room in a full link queue before it is dropped. Zenoh's 1 ms default lost "
        "4-6 % of the estimates on the router's link to a host-side subscriber in the compose "
        "test (2 cores, six containers: the link's writer was not scheduled within 1 ms); one "
        "50 Hz period is the age at which an estimate is stale anyway",
    )

    @model_validator(mode="after")
    def _endpoints_make_sense(self) -> ZenohConfig:
        for ep in (*self.connect, *self.listen):
            proto, _, rest = ep.partition("/")
            if not rest or proto not in {"tcp", "udp", "tls", "quic", "unixsock-stream", "ws"}:
                raise ValueError(
                    f"endpoint {ep!r} is not of the form proto/address (tcp/host:port)"
                )
            if proto in {"tls", "quic"} and self.tls_root_ca is None:
                raise ValueError(f"endpoint {ep!r} needs zenoh.tls_root_ca (the CA certificate)")
        if self.mode == "client" and not self.connect:
            raise ValueError("client mode needs at least one connect endpoint")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("zenoh.tls_cert and zenoh.tls_key go together")
        if (self.user is None) != (self.password_file is None):
            raise ValueError("zenoh.user and zenoh.password_file go together")
        return self


class SecurityConfig(_Section):
    """Signed model messages (docs/deployment.md, "Threat model").

    The trainer signs every Weights and the calibrator every Quantile with ``signing_key``
    (Ed25519, PEM, mode 0600; ``mfrpinp keys`` makes a pair); inference accepts only what one
    of ``trusted_keys`` (public keys, PEM; several for a key rotation) signed. Files are read
    when a service starts, not here (a config may name paths that exist only in a container).
    ``require_signatures``: refuse unsigned model messages (inference) and refuse to start
    without a signing key (trainer, calibrator); off only for a bus you fully trust.
    """

    require_signatures: bool = True
    signing_key: str | None = Field(
        None, min_length=1, description="private key (PEM) the trainer/calibrator sign with"
    )
    trusted_keys: tuple[Annotated[str, Field(min_length=1)], ...] = Field(
        (), description="public keys (PEM) whose signatures inference accepts"
    )

    @model_validator(mode="after")
    def _no_duplicate_keys(self) -> SecurityConfig:
        if len(set(self.trusted_keys)) != len(self.trusted_keys):
            raise ValueError("security.trusted_keys lists a file twice")
        return self


_ROS_NAME = r"^(/?[A-Za-z_][A-Za-z0-9_]*)(/[A-Za-z_][A-Za-z0-9_]*)*$"
"""A ROS 2 topic or namespace name: ``/``-separated tokens of ``[A-Za-z0-9_]`` not starting
with a digit, an optional leading ``/``, no empty token and no trailing ``/``."""

RosTopic = Annotated[str, Field(pattern=_ROS_NAME, max_length=255)]


class RosTopics(_Section):
    """ROS 2 topic names (absolute, or relative to ``ros.namespace``); ``""`` disables one.

    ``wheels`` (required) is a ``nav_msgs/Odometry`` (wheel odometry: ω_L, ω_R are recovered
    from its body twist with the robot's r_w and L; the twist and its covariance are kept, see
    ``groundtruth.wheel_odometry``) or a ``sensor_msgs/JointState`` (wheel joint velocities
    [rad/s]), see ``ros.wheels_type``. ``imu`` (``sensor_msgs/Imu``), ``icp`` and ``vo``
    (``nav_msgs/Odometry`` poses of the LiDAR ICP and visual odometry) may be absent.
    ``tf_static`` (``tf2_msgs/TFMessage``) gives the IMU's mounting when a bag has it
    (``ros.imu_mount``). ``estimate`` is where the inference service publishes its estimate as
    ``nav_msgs/Odometry``. ``groundtruth`` is where ``record --ros2`` writes the ground-truth
    UKF's fused states (``state/groundtruth``) as ``nav_msgs/Odometry``, with their covariance;
    the live bridge does not publish it, and no bag is read from it (``--source`` replays the
    sensors and the groundtruth service fuses them again), so its ``bag_topics`` entry is unused.
    """

    imu: RosTopic | Literal[""] = "/imu/data"
    wheels: RosTopic | Literal[""] = "/wheel/odom"
    icp: RosTopic | Literal[""] = "/lidar/odom"
    vo: RosTopic | Literal[""] = "/vo/odom"
    tf_static: RosTopic | Literal[""] = "/tf_static"
    estimate: RosTopic | Literal[""] = "/mfrpinp/odom"
    groundtruth: RosTopic | Literal[""] = "/mfrpinp/groundtruth"


class ImuMountConfig(_Section):
    """Where the IMU sits on the robot (:mod:`mfrpinp.core.imu_mount`), robot_localization-style.

    The filters and the model want a level IMU at ``base_link``'s origin. ``rotation_rpy`` (roll,
    pitch, yaw [rad], fixed axes, as ``static_transform_publisher``) and ``lever_arm_m`` (the
    IMU's origin in ``base_link`` [m]) are the transform ``base_link <- imu``; with ``from_tf``
    a bag's ``/tf_static`` chain from ``ros.child_frame_id`` to the Imu messages' ``frame_id``
    is used instead when it has one. ``remove_gravity`` removes gravity's tilt components with
    the IMU's own orientation (when it publishes one). ``orientation_yaw`` passes that
    orientation on as a heading measurement (fused when ``ukf.sensors.imu.fuse`` has yaw).
    """

    rotation_rpy: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="base_link <- imu rotation: roll, pitch, yaw [rad]"
    )
    lever_arm_m: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="the IMU's origin in base_link [m]"
    )
    from_tf: bool = Field(True, description="use a bag's /tf_static mounting when it has one")
    remove_gravity: bool = Field(False, description="remove gravity using the IMU orientation")
    gravity_m_s2: float = Field(9.80665, gt=0, le=20)
    orientation_yaw: bool = Field(True, description="pass the IMU's orientation on as yaw")
    alpha_window_s: float = Field(
        0.05, gt=0, le=1, description="angular acceleration (lever arm) differenced over >= this"
    )

    @field_validator("rotation_rpy", "lever_arm_m")
    @classmethod
    def _finite3(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(math.isfinite(x) for x in v):
            raise ValueError("must be finite")
        return v


class RosConfig(_Section):
    """The optional ROS 2 side (:mod:`mfrpinp.ros`): the bridge and rosbag2 replay.

    ``enabled`` turns the live bridge on in the sensors (ROS in, with ``--source ros``) and
    inference (estimate out) services; off by default, and nothing ROS is imported while it is.
    ``bridge_mode``: ``rmw_zenoh`` speaks rmw_zenoh's wire format (keys
    ``<domain>/<topic>/<type>/<RIHS01 hash>``, the 33-byte attachment, ``@ros2_lv`` liveliness
    tokens so ``ros2 topic list`` sees us); ``ros2dds`` uses zenoh-bridge-ros2dds's plain keys
    (``<topic>`` without the leading ``/``; the bridge does the discovery). ``bag_topics``:
    topics read from rosbag2 files (their own section, with the same defaults as ``topics``).
    """

    enabled: bool = False
    domain_id: int = Field(0, ge=0, le=232, description="ROS_DOMAIN_ID")
    bridge_mode: Literal["rmw_zenoh", "ros2dds"] = "rmw_zenoh"
    distro: Literal["humble", "jazzy", "kilted", "lyrical", "rolling"] = Field(
        "jazzy",
        description="ROS 2 distribution of the rmw_zenoh peers: humble writes the literal "
        "TypeHashNotSupported where the others write RIHS01 type hashes (keys and tokens); "
        "lyrical (rmw_zenoh 0.10.x) has rolling's layout",
    )
    namespace: RosTopic | Literal[""] = Field(
        "", description="ROS namespace, e.g. /robot1 (robot1 is taken as /robot1, / as none)"
    )
    node_name: str = Field("mfrpinp", pattern=r"^[A-Za-z_][A-Za-z0-9_]{0,63}$")
    topics: RosTopics = RosTopics()
    bag_topics: RosTopics = RosTopics()
    imu_mount: ImuMountConfig = ImuMountConfig()
    wheels_type: Literal["odometry", "joint_state"] = "odometry"
    left_joints: tuple[str, ...] = Field(
        ("left_wheel_joint",), min_length=1, description="JointState names averaged into ω_L"
    )
    right_joints: tuple[str, ...] = Field(
        ("right_wheel_joint",), min_length=1, description="JointState names averaged into ω_R"
    )
    frame_id: str = Field("odom", min_length=1, max_length=128, description="estimate frame")
    child_frame_id: str = Field("base_link", min_length=1, max_length=128)
    depth: int = Field(10, ge=1, le=10000, description="QoS history depth advertised")
    max_payload_bytes: int = Field(
        1024 * 1024, ge=1024, description="larger CDR payloads are refused before decoding"
    )
    unknown_variance: float = Field(
        1e6,
        gt=0,
        description="variance written for the states we do not estimate (z, roll,"
        " pitch and their rates) in nav_msgs/Odometry covariances",
    )

    @field_validator("namespace", mode="before")
    @classmethod
    def _absolute_namespace(cls, v: Any) -> Any:
        # rcl always holds an absolute namespace; a relative one in a token would be one that
        # no ROS node ever announces. (The name's syntax is checked after this.)
        if not isinstance(v, str) or v in ("", "/"):
            return "" if v == "/" else v
        return v if v.startswith("/") else "/" + v

    @model_validator(mode="after")
    def _wheels(self) -> RosConfig:
        for name, topics in (("topics", self.topics), ("bag_topics", self.bag_topics)):
            if not topics.wheels:
                raise ValueError(f"ros.{name}: the wheels topic is required")
        return self

    def topics_for_bags(self) -> RosTopics:
        """The topics read from rosbag2 files."""
        return self.bag_topics


class FoxgloveConfig(_Section):
    """The live view (``mfrpinp foxglove``, ``up --foxglove``): the robot's keys over the
    Foxglove WebSocket protocol. Frames are ``ros.frame_id`` / ``ros.child_frame_id``.

    ``url``: where the server listens, ``ws://HOST:PORT`` (loopback by default: anyone who
    reaches it sees every estimate; compose binds 0.0.0.0 inside the container and publishes
    the port on the host's loopback). ``scene_hz``: rate of the scene (trajectories, ellipse)
    and of the counters [Hz]. ``trajectory_points``: points kept per trajectory (oldest
    dropped); a point is kept only once the robot moved ``trajectory_step_m`` from the last
    one [m], so a parked robot does not push its history out. ``ellipse_points``: vertices of
    the position ellipse.
    """

    url: str = Field(
        "ws://127.0.0.1:8765",
        pattern=r"^ws://(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.\-]+):[0-9]{1,5}$",
        description="ws://HOST:PORT the Foxglove server listens on",
    )
    scene_hz: float = Field(5.0, gt=0, le=60, description="scene and counters rate [Hz]")
    trajectory_points: int = Field(2000, ge=2, le=200_000, description="points per trajectory")
    trajectory_step_m: float = Field(
        0.05, ge=0, le=10, description="keep a trajectory point once moved this far [m]"
    )
    ellipse_points: int = Field(64, ge=8, le=1024, description="vertices of the ellipse")

    @model_validator(mode="after")
    def _port_in_range(self) -> FoxgloveConfig:
        self.host_port()
        return self

    def host_port(self) -> tuple[str, int]:
        """``ws://127.0.0.1:8765`` -> ``("127.0.0.1", 8765)``; refuses port 0 and > 65535."""
        host, _, port = self.url.removeprefix("ws://").rpartition(":")
        if not 0 < int(port) < 65536:
            raise ValueError(f"foxglove.url {self.url!r}: port must be 1..65535")
        return host.strip("[]"), int(port)


class Config(_Section):
    """Root of the configuration tree."""

    robot_id: str = Field("sim0", pattern=r"^[A-Za-z0-9_\-]{1,64}$")
    key_prefix: str = Field("mfrpinp", pattern=r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$")
    robot: RobotParams = RobotParams()
    rates: RatesConfig = RatesConfig()
    sim: SimConfig = SimConfig()
    replay: ReplayConfig = ReplayConfig()
    ukf: UkfConfig = UkfConfig()
    groundtruth: GroundTruthConfig = GroundTruthConfig()
    zenoh: ZenohConfig = ZenohConfig()
    security: SecurityConfig = SecurityConfig()
    model: ModelConfig = ModelConfig()
    train: TrainConfig = TrainConfig()
    calibrator: CalibratorConfig = CalibratorConfig()
    trainer: TrainerServiceConfig = TrainerServiceConfig()
    inference: InferenceConfig = InferenceConfig()
    ros: RosConfig = RosConfig()
    dkf: DkfConfig = DkfConfig()
    foxglove: FoxgloveConfig = FoxgloveConfig()

    def fingerprint(self, *sections: str) -> str:
        """Short stable hash of the named sections (by default all but ``security``).

        Used to tie weights to the robot and model configuration that produced them.
        """
        data = self.model_dump(mode="json")
        if sections:
            data = {s: data[s] for s in sections}
        else:
            # Key file paths say where a deployment keeps its keys, not what a result was
            # computed with (`up` makes new ones every run).
            data.pop("security")
        blob = json.dumps(data, sort_keys=True, separators=(",", ":")).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


def _set_path(tree: dict[str, Any], dotted: str, value: Any) -> None:
    parts = [p for p in dotted.split(".") if p]
    if not parts:
        raise ConfigError(f"empty config key in override {dotted!r}")
    node = tree
    for p in parts[:-1]:
        child = node.setdefault(p, {})
        if not isinstance(child, dict):
            raise ConfigError(f"config key {dotted!r}: {p!r} is not a section")
        node = child
    node[parts[-1]] = value


def _deep_merge(base: dict[str, Any], extra: Mapping[str, Any]) -> None:
    """Merge ``extra`` into ``base`` in place; mappings merge, everything else replaces."""
    for key, value in extra.items():
        if isinstance(value, Mapping) and isinstance(base.get(key), dict):
            _deep_merge(base[key], value)
        else:
            base[key] = value


def _canonical_key(dotted: str) -> str:
    """Map a dotted key to the fields' real spelling, case-insensitively (env vars are upper)."""
    model: type[BaseModel] | None = Config
    out = []
    for part in dotted.split("."):
        name = part
        if model is not None:
            by_lower = {f.lower(): f for f in model.model_fields}
            name = by_lower.get(part.lower(), part)
            ann = model.model_fields[name].annotation if name in model.model_fields else None
            model = ann if isinstance(ann, type) and issubclass(ann, BaseModel) else None
        out.append(name)
    return ".".join(out)


def _parse_scalar(text: str) -> Any:
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def _format_validation_error(err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "<root>"
        lines.append(f"  {loc}: {e['msg']} (got {e.get('input')!r})")
    return "invalid configuration:\n" + "\n".join(lines)


def load_config(
    path: str | os.PathLike[str] | None = None,
    overrides: Sequence[str] = (),
    env: Mapping[str, str] | None = None,
) -> Config:
    """Build the configuration from defaults, a YAML file, the environment and overrides.

    Args:
        path: YAML file; ``None`` uses ``$MFRPINP_CONFIG`` when set, else defaults only.
        overrides: ``"section.field=value"`` strings (CLI ``--set``).
        env: environment mapping (defaults to ``os.environ``).

    Raises:
        ConfigError: unreadable file, bad YAML, unknown or invalid field (the field is named).
    """
    env = os.environ if env is None else env
    # Start from the defaults so a file or override that names one field of a mapping (say
    # ukf.sensors.imu.fuse) changes that field and keeps the rest of the defaults.
    tree: dict[str, Any] = Config().model_dump(mode="python")
    path = path if path is not None else env.get("MFRPINP_CONFIG") or None
    if path is not None:
        p = Path(path)
        try:
            loaded = yaml.safe_load(p.read_text()) or {}
        except OSError as exc:
            raise ConfigError(f"cannot read config file {p}: {exc.strerror}") from exc
        except yaml.YAMLError as exc:
            raise ConfigError(f"config file {p} is not valid YAML: {exc}") from exc
        if not isinstance(loaded, dict):
            raise ConfigError(f"config file {p} must hold a mapping at the top level")
        _deep_merge(tree, loaded)
    for key, value in env.items():
        if key.startswith(ENV_PREFIX):
            dotted = _canonical_key(key[len(ENV_PREFIX) :].replace("__", "."))
            _set_path(tree, dotted, _parse_scalar(value))
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"override {item!r} must look like section.field=value")
        _set_path(tree, _canonical_key(key.strip()), _parse_scalar(value.strip()))
    try:
        return Config.model_validate(tree)
    except ValidationError as exc:
        raise ConfigError(_format_validation_error(exc)) from None
