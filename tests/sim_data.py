"""Simulated data for the model and estimator tests: one place builds the recipes several test
files share (training samples from a short sim log, a log whose gyro reads a constant bias), so
a change to how samples are cut or a bias is injected is made once."""

from __future__ import annotations

from mfrpinp.config import Config, load_config
from mfrpinp.core import features as F  # noqa: N812
from mfrpinp.core.feature_stats import FeatureStats
from mfrpinp.core.sim import simulate
from mfrpinp.core.streams import SensorLog


def hf_samples(seconds: float, seed: int, ctx: int, imu_age: float | None = None) -> F.Samples:
    """Samples (context ``ctx``) labelled by the simulator's HF (truth) states of a
    ``seconds``-long log of the default config, simulated with ``seed``. ``imu_age`` [s]: add
    the IMU features (:func:`~mfrpinp.core.features.log_imu_features`) with that maximum age;
    None: no IMU features."""
    cfg = Config()
    log = simulate(cfg, seconds, seed=seed)
    w, tr = log.wheels, log.truth
    imu = None if imu_age is None else F.log_imu_features(w.stamp_ns, log.imu, imu_age)
    return F.samples_from_hf(
        w.stamp_ns, w.omega, tr.stamp_ns, tr.state, cfg.robot, ctx, 0.05, imu=imu
    )


def heldout_split(
    seconds: float, seed: int, ctx: int, imu_age: float | None = None
) -> tuple[F.Samples, F.Samples, FeatureStats]:
    """:func:`hf_samples` split into ``(train, held-out quarter, feature stats of train)``."""
    train, held = F.split_heldout(hf_samples(seconds, seed, ctx, imu_age), 0.25)
    return train, held, FeatureStats.fit(train)


def biased_gyro_log(bias: float, seconds: float, seed: int = 3) -> tuple[Config, SensorLog]:
    """A config (context 4) whose simulator adds no gyro bias of its own, and a log of it whose
    z gyro then reads a constant ``bias`` [rad/s] more: the bias the estimator must learn is
    known exactly."""
    cfg = load_config(
        overrides=[
            "model.context_len=4",
            "sim.noise.gyro_bias_init_rad_s=0",
            "sim.noise.gyro_bias_rw_rad_s2=0",
        ],
        env={},
    )
    sl = simulate(cfg, seconds, seed=seed)
    sl.imu.gyro[:, 2] += bias
    return cfg, sl
