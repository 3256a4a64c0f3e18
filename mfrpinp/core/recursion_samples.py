"""Training samples anchored on the estimator's own recursion: the model trained as it is served.

Inside an HF denial the estimator's anchor ``x̂_k`` is its own previous estimate (drifted
velocity, heading off by the gyro's residual bias), and the newest context residual is its own
correction, not an observed one. A model trained only on HF anchors has never seen such inputs
(measured: its one-step error beats g2's by 23 %, yet inside a recursion its velocity is worse
than g2's). These samples show it exactly those inputs:

* anchors and context: the states of the shipped estimator
  (:func:`~mfrpinp.core.estimator_replay.replay_estimator`, the same filter the robot runs, with
  the current model or g2) over denial windows of a *training* log, built by the one feature
  builder (:func:`~mfrpinp.core.features.build_samples`), ``residual_observed`` False;
* label: the HF one-step motion ``to_increment(x^HF_{k+1}, x^HF_k)`` — what the robot really
  did over the step, in the body frame. From a drifted anchor the model is taught the true
  motion (displacement, heading change, body velocity, yaw rate), never to jump back towards
  the HF state, which it cannot know inside a denial.

Pure: no I/O.
"""

from __future__ import annotations

import numpy as np

from mfrpinp.config import Config
from mfrpinp.core.estimator import Predict
from mfrpinp.core.estimator_replay import replay_estimator
from mfrpinp.core.features import (
    Samples,
    align_states,
    build_samples,
    log_imu_features,
    to_increment,
)
from mfrpinp.core.streams import ImuStream

NS = 1_000_000_000


def denial_windows(t_from: int, t_to: int, deny_s: float, warm_s: float) -> list[tuple[int, int]]:
    """Back-to-back ``(deny_from, deny_to)`` windows [ns] in ``[t_from, t_to]``, each preceded
    by ``warm_s`` of HF-fed warm-up (so a window starts ``warm_s`` after the previous one's end).
    """
    out, t = [], t_from + int(warm_s * NS)
    while t + int(deny_s * NS) <= t_to:
        out.append((t, t + int(deny_s * NS)))
        t += int((deny_s + warm_s) * NS)
    return out


def recursion_samples(
    cfg: Config,
    wheel_ns: np.ndarray,
    omega: np.ndarray,
    imu: ImuStream | None,
    hf_ns: np.ndarray,
    hf_state: np.ndarray,
    hf_cov: np.ndarray | None,
    windows: list[tuple[int, int]],
    warm_s: float,
    model=None,
    predict: Predict | None = None,
) -> Samples:
    """Labelled samples anchored on the estimator's recursion over each denial window.

    Args:
        wheel_ns / omega / imu: the (training) log's wheel stream ``[K]``, ``[K, 2]`` and IMU.
        hf_ns / hf_state / hf_cov: its fused HF states ``[M]``, ``[M, 6]``, ``[M, 6, 6]``.
        windows: ``(deny_from, deny_to)`` [ns]; each run starts ``warm_s`` before with HF.
        model / predict: the model whose recursion anchors the samples (None: g2's filter).

    Returns:
        Samples with ``residual_observed`` False and HF one-step labels (see module docstring);
        empty when no window yields a full context.
    """
    mc = cfg.model
    hf, hf_ok = align_states(wheel_ns, hf_ns, hf_state, mc.hf_max_age_s)
    feats = log_imu_features(wheel_ns, imu, mc.imu_age)
    parts: list[Samples] = []
    for t0, t1 in windows:
        r = replay_estimator(
            cfg, wheel_ns, omega, imu, hf_ns, hf_state, hf_cov,
            t0 - int(warm_s * NS), t1, deny_from=t0, model=model, predict=predict,
        )  # fmt: skip
        inside = r.index[np.isfinite(r.denied_s)]
        if inside.size < mc.context_len + 2:
            continue
        anchors = np.full((wheel_ns.shape[0], 6), np.nan)
        anchors[r.index] = r.mean
        valid = np.zeros(wheel_ns.shape[0], dtype=bool)
        valid[r.index] = True
        s = build_samples(
            wheel_ns, omega, np.nan_to_num(anchors), valid, cfg.robot, mc.context_len,
            labels=hf, label_valid=hf_ok, max_step_s=mc.max_step_s, imu=feats,
        )  # fmt: skip
        # Only targets inside the denial (their whole window is the recursion's), labelled
        # with the HF motion of the step.
        k = s.index
        keep = (k >= inside[0] + mc.context_len) & (k + 1 <= inside[-1])
        keep &= hf_ok[k] & hf_ok[np.minimum(k + 1, len(hf) - 1)]
        s = s.select(keep)
        if len(s) == 0:
            continue
        a = s.arrays()
        a["label"] = to_increment(hf[s.index + 1], hf[s.index])
        a["has_label"] = np.ones(len(s), dtype=bool)
        a["residual_observed"] = np.zeros(len(s), dtype=bool)
        parts.append(Samples(**a))
    if not parts:
        return build_samples(
            wheel_ns[:0], omega[:0], np.zeros((0, 6)), np.zeros(0, bool), cfg.robot,
            mc.context_len,
        )  # fmt: skip
    return Samples.concat(parts)
