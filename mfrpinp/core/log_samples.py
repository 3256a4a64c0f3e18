"""Every labelled sample of one recorded log: its high-fidelity states (the ground-truth UKF
over the log, or a simulator's truth), read through the label operator, turned into samples.

Offline training (``mfrpinp train``), ``mfrpinp identify`` and the trainer service's seed logs
share it.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from mfrpinp.config import Config
from mfrpinp.core.features import Samples, log_imu_features, samples_from_hf
from mfrpinp.core.groundtruth import fuse_log
from mfrpinp.core.label_smoother import hf_label_states
from mfrpinp.core.streams import SensorLog
from mfrpinp.errors import MfrpinpError

HfMode = Literal["auto", "truth", "ukf"]


class TrainingInputError(MfrpinpError):
    """The logs cannot be turned into training data (no HF source, too short …)."""


def hf_states(
    sensor_log: SensorLog, cfg: Config, mode: HfMode = "auto", name: str = "log"
) -> tuple[np.ndarray, np.ndarray, str]:
    """High-fidelity ``(stamp_ns [M], state [M, 6], source)`` for one log.

    ``auto`` and ``ukf``: the offline ground-truth filter over the log's own sensors (``ukf``
    is kept as a name for scripts); ``truth``: the log's truth stream (a simulator's).
    """
    if mode in ("auto", "ukf"):
        try:
            fused = fuse_log(sensor_log, cfg)
        except ValueError as exc:
            raise TrainingInputError(f"{name}: the ground-truth filter failed: {exc}") from None
        return fused.stamp_ns, fused.state, "ukf"
    if sensor_log.truth is not None:
        return sensor_log.truth.stamp_ns, sensor_log.truth.state, "truth"
    raise TrainingInputError(f"{name}: no high-fidelity states: the log has no truth stream")


def log_samples(
    sensor_log: SensorLog, cfg: Config, hf: HfMode = "auto", name: str = "log"
) -> tuple[Samples, str]:
    """Every labelled sample of one log and the HF source used (offline training, seed logs).
    Fused states are read through the label operator (``train.labels``: smoothed by default);
    a simulator's truth as it is."""
    stamp, state, source = hf_states(sensor_log, cfg, hf, name)
    if source == "ukf":
        state = hf_label_states(cfg, stamp, state)
    s = samples_from_hf(
        sensor_log.wheels.stamp_ns,
        sensor_log.wheels.omega,
        stamp,
        state,
        cfg.robot,
        cfg.model.context_len,
        cfg.model.hf_max_age_s,
        cfg.model.max_step_s,
        imu=log_imu_features(sensor_log.wheels.stamp_ns, sensor_log.imu, cfg.model.imu_age),
    )
    return s.select(s.has_label), source
