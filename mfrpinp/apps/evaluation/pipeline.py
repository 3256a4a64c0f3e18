"""Training, checkpoint selection and band calibration of the learned comparators.

Both learned models (MFR-PINP and the DKF) train on the same samples with the same optimiser,
batch, iterations and seed. Selection and calibration look at the calibration part only: each
model keeps the weights of the evaluation whose estimator had the lowest position RMSE over the
calibration denials, and its band is calibrated on those denials by the calibrator service's
mechanism (:mod:`mfrpinp.core.denial_calibration`). The test part is never looked at here.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mfrpinp.apps.evaluation.prepare import EvalData, EvalInputError
from mfrpinp.apps.evaluation.scenarios import Scenario
from mfrpinp.apps.evaluation.splits import CALIB_STARTS, calib_segments, even
from mfrpinp.apps.evaluation.trajectories import DenialReplay
from mfrpinp.config import Config
from mfrpinp.core.baselines import DkfTrainer, dkf_predictor
from mfrpinp.core.conformal import (
    ConformalCalibrator,
    horizon_bins,
    horizon_quantiles,
    joint_scores,
    sidak_z,
    split_conformal_quantile,
)
from mfrpinp.core.denial_calibration import denial_scores
from mfrpinp.core.feature_stats import FeatureStats
from mfrpinp.core.features import state_error
from mfrpinp.core.model import Trainer, predict_states
from mfrpinp.core.recursion_samples import denial_windows, recursion_samples
from mfrpinp.core.stats import gaussian_nll, paper_rmse
from mfrpinp.core.units import NS
from mfrpinp.io.checkpoint import save_checkpoint

# × inference.process_noise_scale, tried on the calibration denials
PROCESS_NOISE_SCALES = (1.0, 2.0, 4.0, 8.0, 16.0, 32.0)
LEARNED_ESTIMATORS = ("mfrpinp", "dkf")

Trainers = tuple[Trainer, DkfTrainer]


def make_trainers(sc: Scenario, data: EvalData, seed: int) -> tuple[Trainers, DenialReplay]:
    """MFR-PINP's and the DKF's trainers, each holding the training part's samples, and the
    replay of the shipped estimator around each (and around g2 alone, ``filter_g2``)."""
    cfg, sp = data.cfg, data.split
    stats = FeatureStats.fit(sp.train)
    mf = Trainer(cfg.model, cfg.train, stats, seed=seed)
    mf.add(sp.train)
    dk = DkfTrainer(cfg.dkf, cfg.model, cfg.train, stats, seed=seed)
    dk.add(sp.train)
    estimators = {
        "mfrpinp": (mf.model, None),
        "dkf": (dk.model, dkf_predictor(dk.model)),
        "filter_g2": (None, None),
    }
    return (mf, dk), DenialReplay(sc, data, estimators)


# -- training and selection -------------------------------------------------------------------


@dataclass
class Trained:
    """What training and selection leave (the trainers' models hold the selected weights).

    ``curves``: the calibration-split figures at each evaluation (report.json ``curves``);
    ``train_s``: training seconds per model; ``recursion_samples``: samples anchored on each
    model's own recursion that joined its buffer; ``best_rmse[name]`` [m] / ``selected[name]``:
    the selected evaluation's calibration-denial position RMSE (one-step RMSE when there are
    no denials) and iteration; ``physics_cal`` [m]: the physics filter's calibration-denial
    position RMSE; ``deployed``: "learned" or "physics", what the deployment gate would serve.
    """

    curves: dict[str, list]
    train_s: dict[str, float]
    recursion_samples: dict[str, int]
    best_rmse: dict[str, float]
    selected: dict[str, int]
    physics_cal: float
    deployed: str


class _Selection:
    """Curves and checkpoint selection on the calibration split only (never the test part):
    each learned model keeps the weights of its evaluation with the lowest position RMSE over
    the calibration denials (the served figure; one-step RMSE when there are none)."""

    def __init__(self, sc: Scenario, data: EvalData, replay: DenialReplay, tr: Trainers):
        self.data, self.replay, self.tr = data, replay, tr
        self.calib_eval = even(data.split.calib, data.cfg.train.max_eval_samples)
        # Denials in the calibration part (same estimator, same denial length where the part
        # allows, CALIB_STARTS staggered starts). Selection on one denial was a coin toss
        # between checkpoints (seen: sim-hf-denied seed 0 kept iteration 0 of 300, one-step
        # RMSE 1.00 x g2, while its test denials favoured the trained model).
        self.segs = calib_segments(sc.log.wheels.stamp_ns, sc, data.cuts, CALIB_STARTS)
        self.curves: dict[str, list] = {
            k: []
            for k in ("iteration", "mfrpinp_rmse", "mfrpinp_nll", "mfrpinp_sc_nll", "dkf_rmse")
            + ("dkf_nll", "q_hat", "mfrpinp_denial_rmse", "dkf_denial_rmse")
        }
        self.best: dict[str, tuple[float, int, dict[str, torch.Tensor] | None]] = {
            name: (math.inf, 0, None) for name in LEARNED_ESTIMATORS
        }

    def record(self, it: int) -> None:
        """Evaluate both models at iteration ``it``; keep each one's weights if best so far."""
        mf, dk = self.tr
        c, alpha = self.curves, self.data.cfg.calibrator.alpha
        y = self.calib_eval.label_state()
        pc = predict_states(mf.model, self.calib_eval)
        e = state_error(pc["mu"], y)
        q = split_conformal_quantile(joint_scores(y, pc["mu"], pc["sigma"]), alpha)
        d = predict_states(dk.model, self.calib_eval)
        ed = state_error(d["mu"], y)
        c["iteration"].append(it)
        c["mfrpinp_rmse"].append(paper_rmse(e))
        c["mfrpinp_nll"].append(gaussian_nll(e, pc["sigma"]))
        c["mfrpinp_sc_nll"].append(gaussian_nll(e, q * pc["sigma"]))
        c["q_hat"].append(q)
        c["dkf_rmse"].append(paper_rmse(ed))
        c["dkf_nll"].append(gaussian_nll(ed, d["sigma"]))
        for name, trainer in zip(LEARNED_ESTIMATORS, self.tr, strict=True):
            served = self.replay.calib_rmse(name, trainer.model, self.segs)
            c[f"{name}_denial_rmse"].append(served)
            self._keep(name, it, served if math.isfinite(served) else c[f"{name}_rmse"][-1])

    def _keep(self, name: str, it: int, rmse: float) -> None:
        model = self.tr[LEARNED_ESTIMATORS.index(name)].model
        if math.isfinite(rmse) and rmse < self.best[name][0]:
            state = {k: v.detach().clone() for k, v in model.state_dict().items()}
            self.best[name] = (rmse, it, state)

    def restore_best(self) -> None:
        """Load each model's kept weights (none kept: its last)."""
        for name, trainer in zip(LEARNED_ESTIMATORS, self.tr, strict=True):
            if self.best[name][2] is not None:
                trainer.model.load_state_dict(self.best[name][2])


class _RecursionRounds:
    """Trained as served: at ``train.recursion_rounds`` evenly spaced iterations, samples
    anchored on each model's own recursion (the shipped filter) over denials of the training
    part join its buffer (:mod:`mfrpinp.core.recursion_samples`)."""

    def __init__(self, sc: Scenario, data: EvalData, tr: Trainers, iterations: int):
        tc = data.cfg.train
        self.sc, self.data, self.tr = sc, data, tr
        self.rounds = {
            int(round(iterations * (j + 1) / (tc.recursion_rounds + 1)))
            for j in range(tc.recursion_rounds)
        } - {0}
        self.windows = denial_windows(
            int(sc.log.wheels.stamp_ns[0]), data.split.t_train_end - NS, tc.recursion_deny_s,
            tc.recursion_warm_s,
        )  # fmt: skip
        self.added = dict.fromkeys(LEARNED_ESTIMATORS, 0)

    def due(self, it: int) -> bool:
        return it in self.rounds and bool(self.windows)

    def add(self) -> None:
        d = self.data
        mf, dk = self.tr
        for name, trainer, pred in (("mfrpinp", mf, None), ("dkf", dk, dkf_predictor(dk.model))):
            trainer.model.eval()
            rs = recursion_samples(
                d.cfg, d.streams, self.windows, d.cfg.train.recursion_warm_s, trainer.model,
                pred, d.rec_labels,
            )  # fmt: skip
            trainer.model.train()
            if len(rs):
                trainer.add(rs)
                self.added[name] += len(rs)


def train_and_select(
    sc: Scenario,
    data: EvalData,
    tr: Trainers,
    replay: DenialReplay,
    iterations: int,
    progress: bool,
) -> Trained:
    """Train both models ``iterations`` steps, evaluating them on the calibration split
    (:class:`_Selection`), then load each one's selected weights and apply the deployment
    gate. Notes on selection and the gate are appended to ``data.notes``."""
    from tqdm import tqdm

    mf, dk = tr
    sel = _Selection(sc, data, replay, tr)
    rec = _RecursionRounds(sc, data, tr, iterations)
    train_s = {"mfrpinp": 0.0, "dkf": 0.0}
    sel.record(0)
    every = max(1, min(data.cfg.train.eval_every, max(1, iterations // 6)))
    bar = tqdm(range(1, iterations + 1), desc=f"{sc.name}: train", disable=not progress)
    for it in bar:
        if rec.due(it):
            t0 = time.perf_counter()
            rec.add()
            train_s["recursion_samples"] = train_s.get("recursion_samples", 0.0) + (
                time.perf_counter() - t0
            )
        t0 = time.perf_counter()
        mf.step()
        t1 = time.perf_counter()
        dk.step()
        train_s["mfrpinp"] += t1 - t0
        train_s["dkf"] += time.perf_counter() - t1
        if it % every == 0 or it == iterations:
            sel.record(it)
            c = sel.curves
            bar.set_postfix(mfrpinp=f"{c['mfrpinp_rmse'][-1]:.3g}", dkf=f"{c['dkf_rmse'][-1]:.3g}")
    bar.close()
    sel.restore_best()
    trained = Trained(
        curves=sel.curves,
        train_s=train_s,
        recursion_samples=rec.added,
        best_rmse={name: b[0] for name, b in sel.best.items()},
        selected={name: b[1] for name, b in sel.best.items()},
        # The deployment gate: a model that loses to the physics filter (the same filter
        # around g2) on the calibration denials would not be served; the report says which
        # would be.
        physics_cal=replay.calib_rmse("filter_g2", None, sel.segs),
        deployed="learned",
    )
    _gate_and_notes(trained, iterations, data.notes)
    return trained


def _gate_and_notes(t: Trained, iterations: int, notes: list[str]) -> None:
    """Set ``t.deployed``; note a refused model and a selection before the last iteration."""
    best, physics = t.best_rmse["mfrpinp"], t.physics_cal
    if math.isfinite(physics) and best >= physics:
        t.deployed = "physics"
        notes.append(
            f"deployment gate: MFR-PINP's best calibration-denial position RMSE "
            f"{best:.3g} m does not beat the physics filter's {physics:.3g} m, "
            "so the physics filter would be served (its figures: filter_g2)"
        )
    if t.selected["mfrpinp"] < iterations:
        notes.append(
            f"checkpoint selection on the calibration split kept MFR-PINP's iteration "
            f"{t.selected['mfrpinp']} and the DKF's {t.selected['dkf']} of {iterations}"
        )


# -- the trajectory band ----------------------------------------------------------------------


@dataclass
class Band:
    """The published band of each learned estimator, calibrated on the calibration denials.

    ``q_scale[name]``: the chosen multiplier of ``inference.process_noise_scale``;
    ``q_traj[name]``: the pooled split-conformal q̂ at that scale; ``q_hor[name]``: q̂ per
    horizon bin, one per ``edges`` (``calibrator.horizon_edges_s`` [s]).
    """

    q_scale: dict[str, float]
    q_traj: dict[str, float]
    q_hor: dict[str, tuple[float, ...]]
    edges: tuple[float, ...]

    def sc_mult(self, age: np.ndarray, learned: np.ndarray) -> np.ndarray:
        """``[K, 1]`` MFR-PINP+SC's σ multiplier as inference applies it: the q̂ of each
        step's horizon (``hf_age_s [K]``) on a learned step, 1 on a physics fallback step
        (its σ is its own)."""
        qb = np.asarray(self.q_hor["mfrpinp"])[horizon_bins(np.nan_to_num(age), self.edges)]
        return np.where(learned, qb, 1.0)[:, None]


def calibrate_band(sc: Scenario, data: EvalData, replay: DenialReplay) -> Band:
    """Fix σ, then calibrate the band, on the calibration denials — by the mechanism the
    calibrator service runs (the shipped estimator with HF withheld, joint-box scores on its
    propagated σ against the fused states, at each step's horizon ``hf_age_s``).

    The learned step's process noise is (scale · its one-step σ)²: a one-step σ from HF
    anchors understates a recursion's, so the scale is chosen from PROCESS_NOISE_SCALES as the
    one whose pooled split-conformal q̂ is closest to the Gaussian Šidák z — σ right, not a q̂
    that papers over it — and a q̂ per horizon bin (``calibrator.horizon_edges_s``) then
    calibrates the growth P does not get right. Sets ``replay.served_cfg`` to the chosen
    scale's config.

    Raises:
        EvalInputError: too few calibration steps for the band.
    """
    segs = calib_segments(sc.log.wheels.stamp_ns, sc, data.cuts, sc.band_starts)
    band = Band({}, {}, {}, data.cfg.calibrator.horizon_edges_s)
    for name in LEARNED_ESTIMATORS:
        best: tuple[float, float, float, tuple[float, ...], Config] | None = None
        for scale in PROCESS_NOISE_SCALES:
            cfg_s = _scaled(data.cfg, scale)
            q, qh = _band_quantiles(sc, data, replay, name, cfg_s, segs)
            gap = abs(math.log(q / sidak_z(data.cfg.calibrator.alpha)))
            if best is None or gap < best[0]:
                best = (gap, scale, q, qh, cfg_s)
        assert best is not None
        band.q_scale[name], band.q_traj[name], band.q_hor[name] = best[1], best[2], best[3]
        replay.served_cfg[name] = best[4]
    return band


def _scaled(cfg: Config, scale: float) -> Config:
    """``cfg`` with ``inference.process_noise_scale`` multiplied by ``scale``."""
    inf = cfg.inference
    return cfg.model_copy(
        update={
            "inference": inf.model_copy(
                update={"process_noise_scale": inf.process_noise_scale * scale}
            )
        }
    )


def _band_quantiles(
    sc: Scenario,
    data: EvalData,
    replay: DenialReplay,
    name: str,
    cfg_s: Config,
    segs: list[tuple[int, int]],
) -> tuple[float, tuple[float, ...]]:
    """The pooled q̂ and the q̂ per horizon bin of estimator ``name`` served with ``cfg_s``
    over the calibration denials ``segs``."""
    model, pred = replay.estimators[name]
    d = data
    w, alpha = sc.log.wheels, d.cfg.calibrator.alpha
    parts = []
    for i0, i1 in segs:
        t0, t1 = int(w.stamp_ns[i0]), int(w.stamp_ns[i1])
        part = denial_scores(
            cfg_s, d.streams, t0, t1, sc.warmup_s, model, pred, ref_state=d.rec_labels
        )
        parts.append(part)
    scores = np.concatenate([p.scores for p in parts]) if parts else np.zeros(0)
    raw = np.concatenate([p.raw for p in parts]) if parts else np.zeros(0)
    hor = np.concatenate([p.horizon_s for p in parts]) if parts else np.zeros(0)
    if scores.size < ConformalCalibrator(alpha).min_scores:
        raise EvalInputError(f"{sc.name}: too few calibration steps for the trajectory band")
    qh = horizon_quantiles(scores, hor, d.cfg.calibrator.horizon_edges_s, alpha)
    assert qh is not None  # the pooled q̂ exists, so at least one bin has enough
    # The pooled q̂ judges σ (the process-noise scale): on the raw scores, without the anchor
    # floor, which is about the reference, not about σ's growth.
    return split_conformal_quantile(raw, alpha), qh


def save_served_model(
    out: Path,
    sc: Scenario,
    seed: int,
    model: torch.nn.Module,
    replay: DenialReplay,
    band: Band,
    selected_iteration: int,
) -> None:
    """The model behind every MFR-PINP figure of the report, in the trainer's checkpoint format
    (:func:`mfrpinp.io.checkpoint.load_checkpoint`), to inspect or replay it: the selected
    weights, the identified robot, and the process-noise scale and band chosen."""
    cfg_m = replay.served_cfg.get("mfrpinp", replay.data.cfg)
    q_bins = {f"{e:g}": float(q) for e, q in zip(band.edges, band.q_hor["mfrpinp"], strict=True)}
    save_checkpoint(
        out, model, cfg_m,
        extra={
            "scenario": sc.name, "seed": int(seed), "selected_iteration": selected_iteration,
            "process_noise_scale": cfg_m.inference.process_noise_scale,
            "q_hat_by_horizon": q_bins,
        },
    )  # fmt: skip
