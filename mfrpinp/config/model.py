"""The learned models' sections: MFR-PINP architecture and features, training, the DKF baseline."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from mfrpinp.config.base import _Section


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
    zero_init_corrections: bool = Field(
        True,
        description="start both decoders' mean corrections at exactly 0, so that an untrained "
        "model is the g2 prior (random initial corrections made it worse than g2, and the "
        "checkpoint selection sometimes keeps iteration 0)",
    )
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
