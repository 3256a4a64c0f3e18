"""Scores of the published band over denials the calibrator runs itself.

What a robot publishes inside an HF denial is the filter's propagated σ times q̂. Pairs of
live estimates and HF states exist only while HF is present (a hf_age of a tenth of a
second), so a q̂ fitted on them says nothing about the tenth second of a denial (measured
under ``up --deny-hf 60:15``: coverage of the truth 0.62 over the denials with a q̂ fitted
with HF present). So, on recent data that has HF states, the shipped estimator
(:func:`~mfrpinp.core.estimator_replay.replay_estimator`) runs again with the HF states
withheld after ``deny_from``; each of its steps inside the window is scored against the HF
state (by the training label operator, :func:`~mfrpinp.core.features.align_states`) with
the joint-box score on its raw propagated σ, at its horizon ``hf_age_s``. The eval's band
and the calibrator service both use this, so they calibrate one thing.

The HF states a denial is scored against are not the truth: early in a denial they share the
error of the HF state the estimator last fused (the anchor) — the fused odometry's error
decorrelates only over its own correction time. Against them the first second of a denial
looks almost exact, and a q̂ fitted there shrinks the band below the anchor's own
uncertainty (measured, sim-hf-denied seed 1: q̂ 1.2 in the ≤ 1 s bin against the Gaussian
z 2.38, coverage of the truth 0.69 there, 0.98 with z alone). So, with
``calibrator.anchor_floor``, a step's score is at least ``z · max_j (anchor_std_j / σ_j)``:
the multiplier that makes its box cover the anchor's own propagated σ
(``StepEstimate.anchor_std``, the last fused state's R through F) at the Gaussian z. Where
the score already exceeds that it is unchanged. It binds wherever the anchor's share of σ
stays large, not only in the first second (same run: the 5 s and 30 s bins' q̂ 2.2 / 2.1 →
2.4, coverage 0.96–1.00 in every bin): whether the fused state's R is itself too wide, no
score against the HF states can tell.

Pure: no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mfrpinp.config import Config
from mfrpinp.core.conformal import residuals, sidak_z
from mfrpinp.core.estimator_replay import EstimatorRun, ReplayStreams, replay_estimator
from mfrpinp.core.features import align_states
from mfrpinp.core.label_smoother import hf_label_states
from mfrpinp.core.predictors import Predict
from mfrpinp.core.recursion_samples import RecentStreams
from mfrpinp.core.units import NS


@dataclass(frozen=True)
class DenialScores:
    """One counterfactual denial, scored step by step (``K`` steps inside it).

    ``horizon_s [K]``: the estimate's ``hf_age_s`` (time since the last HF state it fused);
    ``scores [K]``: ``max_j |y_j − μ_j| / σ_j`` on the raw propagated σ, at least the anchor
    floor (module doc) when ``calibrator.anchor_floor`` — what the band is calibrated on;
    ``raw [K]``: the same without the floor (how well σ follows the error the reference sees);
    ``ratio [K, 6]``: ``|y − μ| / σ`` per state; ``index [K]`` wheel rows; ``run``: the whole
    replay."""

    horizon_s: np.ndarray
    scores: np.ndarray
    raw: np.ndarray
    ratio: np.ndarray
    index: np.ndarray
    run: EstimatorRun


def denial_scores(
    cfg: Config,
    streams: ReplayStreams,
    deny_from: int,
    deny_to: int,
    warm_s: float,
    model=None,
    predict: Predict | None = None,
    ref_state: np.ndarray | None = None,
) -> DenialScores:
    """Run the estimator over ``[deny_from − warm_s, deny_to]`` [ns] with the HF states after
    ``deny_from`` withheld, and score its steps inside the denial against those HF states
    (read through :func:`~mfrpinp.core.label_smoother.hf_label_states`).

    With a model, only its learned steps are scored (a physics step's σ is not the model's and
    is published without q̂). ``ref_state`` ``[M, 6]``: the reference at ``streams.hf_ns``
    when already computed (default: ``hf_label_states``)."""
    r = replay_estimator(
        cfg, streams, deny_from - int(warm_s * NS), deny_to, deny_from=deny_from, model=model,
        predict=predict,
    )  # fmt: skip
    # The reference through the training label operator (the estimator was fed the fused
    # states): the band is calibrated on what the model is taught to predict.
    hf_ns = streams.hf_ns
    if ref_state is None:
        ref_state = hf_label_states(cfg, hf_ns, streams.hf_state)
    ref, ok = align_states(streams.wheel_ns, hf_ns, ref_state, cfg.model.hf_max_age_s)
    m = np.isfinite(r.denied_s) & ok[r.index] & np.isfinite(r.hf_age_s)
    if model is not None:
        m &= r.learned
    idx = r.index[m]
    std = r.std[m]
    good = np.all(std > 0, axis=1) & np.all(np.isfinite(r.mean[m]), axis=1)
    ratio = np.abs(residuals(ref[idx[good]], r.mean[m][good])) / std[good]
    raw = np.max(ratio, axis=1) if len(ratio) else np.zeros(0)
    scores = raw
    if cfg.calibrator.anchor_floor and r.anchor_std is not None and len(ratio):
        share = np.minimum(r.anchor_std[m][good] / std[good], 1.0)
        scores = np.maximum(raw, sidak_z(cfg.calibrator.alpha) * np.max(share, axis=1))
    return DenialScores(r.hf_age_s[m][good], scores, raw, ratio, idx[good], r)


def online_denial_scores(
    cfg: Config,
    recent: RecentStreams,
    model=None,
    predict: Predict | None = None,
    after_ns: int | None = None,
) -> tuple[DenialScores, int] | None:
    """:func:`denial_scores` over the newest ``calibrator.denial_s`` of ``recent`` after
    ``calibrator.denial_warm_s`` of HF run-in, and the window's end [ns]; None when no such
    window fits, or when it ends at or before ``after_ns`` (no HF state since the last one
    scored — a real denial: scoring the same window again would count its steps twice)."""
    cc = cfg.calibrator
    win = recent.window(cc.denial_s, cc.denial_warm_s)
    if win is None or (after_ns is not None and win[1] <= after_ns):
        return None
    ds = denial_scores(cfg, recent.streams(), win[0], win[1], cc.denial_warm_s, model, predict)
    return ds, win[1]
