"""The online services' sections: trainer, inference (serving the estimate) and calibrator."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, field_validator, model_validator

from mfrpinp.config.base import _Section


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
    anchor_floor: bool = Field(
        True,
        description="a denial step's score is at least the multiplier that makes its band cover "
        "the last fused HF state's own (propagated) error at the Gaussian z: the HF states the "
        "steps are scored against share that error early in a denial, so the score alone "
        "cannot see it (mfrpinp.core.denial_calibration)",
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
