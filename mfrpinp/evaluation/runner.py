"""``mfrpinp eval``: train every learned comparator on one scenario, run all of them on its
held-out part, write report.json / report.md / plots / TUM files.

Comparators (``models.<name>`` in report.json):

* ``mfrpinp`` — MFR-PINP, σ uncalibrated (intervals: Gaussian joint box, Šidák per-state z);
* ``mfrpinp_sc`` — the same predictions, σ scaled by the split-conformal ``q̂`` of the
  calibration part (:func:`mfrpinp.core.conformal.split_conformal_quantile`, joint-box scores);
* ``mfrpinp_aci`` — the same predictions, ``q̂_t`` from adaptive conformal inference run over
  the test stream in time order (:class:`~mfrpinp.core.conformal.ConformalCalibrator`,
  ``dtaci``: ACI experts over a grid of step sizes, since no one step both tracks a shift and
  holds the 200-step rolling target; seeded with the calibration scores; each step uses the
  ``q̂`` in force before its truth);
* ``dkf`` — the transformer deep Kalman filter (:mod:`mfrpinp.core.baselines.dkf`), trained on
  the same samples with the same optimiser, batch, iterations and seed;
* ``ukf_lf`` — the project's UKF fusing encoders + IMU only during the test segments (the full
  filter with the HF streams withheld there; it starts from its own fused state);
* ``g1`` / ``g2`` — dead reckoning with the physics priors.

Metrics. *One-step* (``rmse_one_step``, ``nll_one_step``, coverage, widths): on the held-out
test samples of the shared feature builder, anchors and labels being the full-sensor fused
states (the learned models' training-label source), so every model predicts the same steps.
*Trajectory*: each HF-withheld test segment is a denial: the shipped estimator
(:class:`~mfrpinp.core.estimator.OnlineEstimator`, through
:func:`~mfrpinp.core.estimator_replay.replay_estimator`) runs from ``Scenario.warmup_s`` before
it with the full-sensor fused states, which are withheld inside the segment. ``mfrpinp`` and
``dkf`` are that filter around each learned step; ``filter_g2`` is the same filter around g2
alone (what the filter adds without learning). ``g1``/``g2`` are dead reckoning from the fused
state at the segment start; ``ukf_lf`` the UKF with the HF streams withheld there. Figures:
``trajectory_rmse_position``/``_state``/``_per_state`` against the reference (simulator truth,
or the full-sensor UKF on real logs), and for the filters the coverage of the band each would
publish (``trajectory_coverage_joint``, ``_position``, ``coverage_by_horizon_s`` by time into
the denial): MFR-PINP+SC's band is ``q̂(h) · σ`` of the propagated P, q̂(h) being the
split-conformal quantile, per horizon bin ``h`` (``hf_age_s``, ``calibrator.horizon_edges_s``),
of joint-box scores of the same estimator over denials in the calibration part against the
full-sensor fused states (what a robot has; never the truth) — the calibrator service's
mechanism (:mod:`mfrpinp.core.denial_calibration`); the others are Gaussian boxes (Šidák z).
Before q̂, the learned step's process-noise scale (``process_noise_scale``) is chosen on the
same calibration denials so that the pooled q̂ is closest to the Šidák z (σ fixed first).

Training and selection. Both learned models train on the HF-anchored samples and, at
``train.recursion_rounds`` points, on samples anchored on their own recursion over denials of
the training part (:mod:`mfrpinp.core.recursion_samples`; counted in ``recursion_samples``).
``lowest_train_*``: the lowest one-step RMSE / NLL reached at the evaluations during training,
on the *calibration* split (the paper's Tables I–II). Each learned model keeps the weights of
the evaluation with the lowest position RMSE of its estimator over the calibration denials
(``selected_iteration``): selection never looks at the test part. ``step_latency_ms``: per-step
compute of each estimator in the trajectory recursion (one thread).
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mfrpinp.config import Config
from mfrpinp.core.baselines import DkfTrainer, dkf_predictor
from mfrpinp.core.conformal import (
    ConformalCalibrator,
    horizon_bins,
    horizon_quantiles,
    joint_scores,
    residuals,
    sidak_z,
    split_conformal_quantile,
)
from mfrpinp.core.denial_calibration import denial_scores
from mfrpinp.core.estimator_replay import replay_estimator
from mfrpinp.core.features import (
    FeatureStats,
    Samples,
    align_states,
    gaussian_nll,
    log_imu_features,
    paper_rmse,
    rmse_by_state,
    samples_from_hf,
    state_error,
)
from mfrpinp.core.groundtruth import fuse_log
from mfrpinp.core.hf_drift import travelled_m, world_std
from mfrpinp.core.label_smoother import hf_label_states
from mfrpinp.core.model import Trainer, physics_baselines, predict_states
from mfrpinp.core.physics import g1, g2
from mfrpinp.core.recursion_samples import denial_windows, recursion_samples
from mfrpinp.core.units import NS
from mfrpinp.errors import MfrpinpError
from mfrpinp.evaluation.scenarios import Scenario
from mfrpinp.io.checkpoint import save_checkpoint
from mfrpinp.io.tum import position_ape, write_tum

log = logging.getLogger(__name__)

LEARNED = ("mfrpinp", "mfrpinp_sc", "mfrpinp_aci", "dkf")
ALL_MODELS = ("mfrpinp", "mfrpinp_sc", "mfrpinp_aci", "dkf", "ukf_lf", "g1", "g2")
ESTIMATORS = ("mfrpinp", "dkf", "filter_g2")  # run through the shipped OnlineEstimator
CALIB_STARTS = 4  # staggered calibration denials for the trajectory band (_calib_segments)
# × inference.process_noise_scale, tried on the calibration denials
PROCESS_NOISE_SCALES = (1.0, 2.0, 4.0, 8.0, 16.0, 32.0)
STATE_NAMES = ("x", "y", "theta", "xdot", "ydot", "thetadot")
ROLLING_WINDOW = 200


class EvalInputError(MfrpinpError):
    """The scenario's data cannot be evaluated (too few samples, no HF states …)."""


@dataclass
class Split:
    train: Samples
    calib: Samples
    test: Samples
    t_train_end: int
    t_calib_end: int
    t_end: int


def split_times(s: Samples, wheel_ns: np.ndarray, sc: Scenario) -> tuple[int, int]:
    """Stamps [ns] where training ends and calibration ends: after the first ``sc.train_end``
    and ``sc.calib_end`` shares of the *usable* samples (labelled, in time order), not of the
    log's time — a real log whose robot stands still (or has no HF states) over a stretch
    would otherwise leave a part empty. A log with too few samples falls back to time."""
    t0, t1 = int(wheel_ns[0]), int(wheel_ns[-1])
    ns = np.sort(np.asarray(wheel_ns)[np.asarray(s.index)]) if len(s) else np.zeros(0, np.int64)
    if ns.size < 10:
        return t0 + int((t1 - t0) * sc.train_end), t0 + int((t1 - t0) * sc.calib_end)
    a, b = (int(ns[min(int(ns.size * f), ns.size - 1)]) for f in (sc.train_end, sc.calib_end))
    return a, b


def _split(s: Samples, wheel_ns: np.ndarray, cuts: tuple[int, int]) -> Split:
    """Split at the stamps ``cuts`` (:func:`split_times`) by the anchor's wheel index; parts are
    separated by ``N + 1`` steps so no window or label of one part is a label of another."""
    t1 = int(wheel_ns[-1])
    a, b = cuts
    ia, ib = (int(np.searchsorted(wheel_ns, t)) for t in (a, b))
    gap = s.context_len + 1
    return Split(
        train=s.select(s.index < ia - gap),
        calib=s.select((s.index >= ia) & (s.index < ib - gap)),
        test=s.select(s.index >= ib),
        t_train_end=a,
        t_calib_end=b,
        t_end=t1,
    )


def _even(s: Samples, n: int) -> Samples:
    if len(s) <= n:
        return s
    return s.select(np.linspace(0, len(s) - 1, n).round().astype(np.int64))


def _percentiles(ms: list[float]) -> dict[str, float | None]:
    if not ms:
        return {"p50": None, "p99": None}
    a = np.asarray(ms)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99))}


def _interval_metrics(y: np.ndarray, mu: np.ndarray, half: np.ndarray) -> dict[str, Any]:
    """Coverage of the boxes ``μ ± half`` (``[B, 6]``) and their mean width per state."""
    inside = np.abs(residuals(y, mu)) <= half
    return {
        "coverage_joint": float(np.mean(np.all(inside, axis=1))),
        "coverage_per_state": [float(v) for v in np.mean(inside, axis=0)],
        "mean_interval_width": [float(v) for v in np.mean(2 * half, axis=0)],
        "covered": np.all(inside, axis=1),
    }


def _rolling(flags: np.ndarray, w: int) -> np.ndarray:
    if flags.size == 0:
        return flags.astype(float)
    w = max(1, min(w, flags.size))
    c = np.cumsum(np.concatenate([[0.0], flags.astype(float)]))
    return (c[w:] - c[:-w]) / w


# -- recursion over a segment -----------------------------------------------------------------


def _physics(g: Callable, x: np.ndarray, u: np.ndarray, dt: float, cfg: Config) -> np.ndarray:
    """``g`` (g1 or g2) over ``dt`` in pieces of at most 0.05 s: a held wheel reading over a long
    gap (a logger that records only changes) would make one explicit g2 step unstable."""
    n = max(1, math.ceil(dt / 0.05))
    for _ in range(n):
        x = np.asarray(g(x, u, dt / n, cfg.robot), dtype=float)
    return x


def _dead_reckoning(
    g: Callable, wheel_ns: np.ndarray, omega: np.ndarray, x0: np.ndarray, i0: int, i1: int,
    cfg: Config,
) -> tuple[np.ndarray, list[float]]:  # fmt: skip
    """g1 or g2 dead reckoning from ``x0`` at wheel row ``i0`` to ``i1``: states ``[i1−i0+1, 6]``
    and per-step ms. (A baseline, not an estimator: no filter, no IMU.)"""
    x = np.asarray(x0, dtype=float).copy()
    out, ms = [x.copy()], []
    for k in range(i0, i1):
        t0 = time.perf_counter()
        x = _physics(g, x, omega[k], (int(wheel_ns[k + 1]) - int(wheel_ns[k])) / NS, cfg)
        ms.append((time.perf_counter() - t0) * 1e3)
        out.append(x.copy())
    return np.asarray(out), ms


HORIZONS_S = (1, 5, 10, 30, 60)


def trajectory_coverage(err: np.ndarray, half: np.ndarray, into_s: np.ndarray) -> dict[str, Any]:
    """Coverage of published boxes ``μ ± half`` over trajectory steps.

    ``err`` / ``half``: ``[K, 6]`` (θ wrapped); ``into_s`` ``[K]``: time since the denial began.
    ``coverage_by_horizon_s["h"]`` covers the steps with ``into_s`` in ``(previous h, h]``
    (a bin left out when no step falls in it).
    """
    inside = np.abs(err) <= half
    joint = np.all(inside, axis=1)
    by: dict[str, float] = {}
    lo = -np.inf
    for h in HORIZONS_S:
        m = (into_s > lo) & (into_s <= h)
        if m.any():
            by[str(h)] = float(np.mean(joint[m]))
        lo = h
    return {
        "trajectory_coverage_joint": float(np.mean(joint)) if joint.size else None,
        "trajectory_coverage_position": float(np.mean(inside[:, 0] & inside[:, 1]))
        if joint.size
        else None,
        "trajectory_coverage_per_state": [float(v) for v in np.mean(inside, axis=0)],
        "trajectory_mean_band_width": [float(v) for v in np.mean(2 * half, axis=0)],
        "coverage_by_horizon_s": by,
    }


# -- the run ----------------------------------------------------------------------------------


def run_eval(
    sc: Scenario,
    out: str | Path,
    seed: int = 0,
    iterations: int | None = None,
    progress: bool = True,
    labels: str = "ukf",
) -> dict[str, Any]:
    """Evaluate scenario ``sc``; write everything into ``out``; return the report dict."""
    from tqdm import tqdm

    from mfrpinp.evaluation.report import write_markdown, write_plots

    torch.set_num_threads(1)  # comparable per-step latencies, and a fair share of the CPU
    torch.manual_seed(seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    cfg = sc.cfg
    iterations = cfg.train.iterations if iterations is None else int(iterations)
    sl = sc.log
    w = sl.wheels
    notes = list(sc.notes)

    def usable_samples(cfg: Config, fused: Any) -> Samples:
        if labels == "truth" and sl.truth is not None:
            hf_ns, hf_x = sl.truth.stamp_ns, sl.truth.state
        else:  # the one label operator of training (train.labels: smoothed by default)
            hf_ns, hf_x = fused.stamp_ns, hf_label_states(cfg, fused.stamp_ns, fused.state)
        mc = cfg.model
        s = samples_from_hf(
            w.stamp_ns, w.omega, hf_ns, hf_x, cfg.robot, mc.context_len, mc.hf_max_age_s,
            mc.max_step_s, imu=log_imu_features(w.stamp_ns, sl.imu, mc.imu_age),
        )  # fmt: skip
        return s.select(s.has_label)

    # 1. Full-sensor fused states: the training labels (and the reference on real logs).
    with tqdm(total=3, desc=f"{sc.name}: fuse", disable=not progress, leave=False) as bar:
        fused = fuse_log(sl, cfg)
        # The split is cut by usable samples (a real robot stands still or loses its LiDAR
        # for stretches of a log), once, before identification uses the training part.
        cuts = split_times(usable_samples(cfg, fused), w.stamp_ns, sc)
        bar.update()
        identified = None
        if sc.identify:
            from mfrpinp.core.identify import IdentifyError, identify

            cut = cuts[0]
            m = fused.stamp_ns < cut
            try:
                res = identify(
                    w.stamp_ns[w.stamp_ns < cut],
                    w.omega[w.stamp_ns < cut],
                    fused.stamp_ns[m],
                    fused.state[m],
                    cfg.robot,
                    max_step_s=cfg.model.max_step_s,
                )
            except IdentifyError as exc:
                # A log whose training part cannot identify the robot still gets evaluated,
                # with the configuration's parameters, and says so.
                notes.append(f"identify failed on the training part ({exc}); config parameters")
            else:
                identified = res.as_dict()
                cfg = cfg.model_copy(update={"robot": res.robot(cfg.robot)})
                notes.append(
                    "robot parameters identified on the training part: "
                    + ", ".join(f"{k} {v:.4g}" for k, v in res.params.items())
                )
                fused = fuse_log(sl, cfg)  # re-fuse with the identified r_w, L (wheel twist)
        bar.update()
        # HF withheld on one test segment at a time: what the LF-only UKF comparator sees in
        # that denial. Each segment is a denial of its own, entered with the HF-fed state, as
        # for the estimators (with all withheld in one run, a segment right after another
        # would start the UKF from the previous denial's drift).
        segs = _segments(w.stamp_ns, sc, cuts[1])
        if not segs:
            raise EvalInputError(f"{sc.name}: the test part is shorter than one segment")
        lf_fused = []
        for i0, i1 in segs:
            denied = sl
            for stream in sc.withheld:
                denied = denied.withheld(stream, int(w.stamp_ns[i0]) + 1, int(w.stamp_ns[i1]) + 1)
            lf_fused.append(fuse_log(denied, cfg))
        bar.update()

    mc = cfg.model
    s = usable_samples(cfg, fused)
    sp = _split(s, w.stamp_ns, cuts)
    for part in ("train", "calib", "test"):
        n_min = 2 if part != "calib" else ConformalCalibrator(cfg.calibrator.alpha).min_scores
        if len(getattr(sp, part)) < n_min:
            raise EvalInputError(
                f"{sc.name}: only {len(getattr(sp, part))} {part} samples; the log is too short"
            )
    stats = FeatureStats.fit(sp.train)
    alpha = cfg.calibrator.alpha
    calib_eval = _even(sp.calib, cfg.train.max_eval_samples)

    # 2. Train MFR-PINP and the DKF: same samples, optimiser, batch, iterations and seed.
    mf = Trainer(cfg.model, cfg.train, stats, seed=seed)
    mf.add(sp.train)
    dk = DkfTrainer(cfg.dkf, cfg.model, cfg.train, stats, seed=seed)
    dk.add(sp.train)
    curves: dict[str, list] = {"iteration": [], "mfrpinp_rmse": [], "mfrpinp_nll": []}
    curves.update({"mfrpinp_sc_nll": [], "dkf_rmse": [], "dkf_nll": [], "q_hat": []})
    curves.update({"mfrpinp_denial_rmse": [], "dkf_denial_rmse": []})
    train_s = {"mfrpinp": 0.0, "dkf": 0.0}

    # The calibration reference is what a robot has: the full-sensor fused states, read with
    # the training label operator (hf_label_states, align_states), never the simulator's truth.
    rec_labels = hf_label_states(cfg, fused.stamp_ns, fused.state)
    cref, cref_ok = align_states(w.stamp_ns, fused.stamp_ns, rec_labels, mc.hf_max_age_s)
    estimators: dict[str, tuple[Any, Any]] = {
        "mfrpinp": (mf.model, None),
        "dkf": (dk.model, dkf_predictor(dk.model)),
        "filter_g2": (None, None),
    }

    served_cfg: dict[str, Config] = {}  # per model: the config its estimator is served with
    # The HF odometry's distance travelled at each fused state: its drift, which no onboard
    # reference can see, grows with it (published apart as drift_std, mfrpinp.core.hf_drift).
    fused_dist = travelled_m(fused.stamp_ns, fused.state)

    def run_denial(name: str, i0: int, i1: int, cfg_: Config | None = None) -> Any:
        model, pred = estimators[name]
        t0, t1 = int(w.stamp_ns[i0]), int(w.stamp_ns[i1])
        return replay_estimator(
            cfg_ or served_cfg.get(name, cfg), w.stamp_ns, w.omega, sl.imu, fused.stamp_ns,
            fused.state, fused.cov,
            t0 - int(sc.warmup_s * NS), t1, deny_from=t0, model=model, predict=pred,
            hf_distance=fused_dist,
        )  # fmt: skip

    # Denials in the calibration part (same estimator, same denial length where the part
    # allows, CALIB_STARTS staggered starts): checkpoint selection and the published band's
    # calibration use them. Selection on one denial was a coin toss between checkpoints
    # (seen: sim-hf-denied seed 0 kept iteration 0 of 300, one-step RMSE 1.00 x g2, while
    # its test denials favoured the trained model).
    cal_segs = band_segs = _calib_segments(w.stamp_ns, sc, cuts, CALIB_STARTS)

    def denial_rmse(name: str, trainer: Any) -> float:
        """Position RMSE of the estimator around this model (``trainer`` None: the physics
        filter) over the calibration denials, against the fused states: the served figure,
        on data it never trained on."""
        if not cal_segs:
            return math.nan
        if trainer is not None:
            trainer.model.eval()
        errs = []
        for i0, i1 in cal_segs:
            r = run_denial(name, i0, i1)
            m = (r.index >= i0) & cref_ok[r.index]
            errs.append(r.mean[m, :2] - cref[r.index[m], :2])
        if trainer is not None:
            trainer.model.train()
        e = np.concatenate(errs)
        return float(np.sqrt(np.mean(np.sum(e**2, axis=1)))) if e.size else math.nan

    # Curves and checkpoint selection on the calibration split only (never the test part):
    # each learned model keeps the weights of its evaluation with the lowest position RMSE
    # over the calibration denials (the served figure; one-step RMSE when there are none).
    best: dict[str, tuple[float, int, dict[str, torch.Tensor] | None]] = {
        "mfrpinp": (math.inf, 0, None),
        "dkf": (math.inf, 0, None),
    }

    def keep(name: str, it: int, rmse: float, model: torch.nn.Module) -> None:
        if math.isfinite(rmse) and rmse < best[name][0]:
            best[name] = (rmse, it, {k: v.detach().clone() for k, v in model.state_dict().items()})

    def record(it: int) -> None:
        y = calib_eval.label_state()
        pc = predict_states(mf.model, calib_eval)
        e = state_error(pc["mu"], y)
        q = split_conformal_quantile(joint_scores(y, pc["mu"], pc["sigma"]), alpha)
        d = predict_states(dk.model, calib_eval)
        ed = state_error(d["mu"], y)
        curves["iteration"].append(it)
        curves["mfrpinp_rmse"].append(paper_rmse(e))
        curves["mfrpinp_nll"].append(gaussian_nll(e, pc["sigma"]))
        curves["mfrpinp_sc_nll"].append(gaussian_nll(e, q * pc["sigma"]))
        curves["q_hat"].append(q)
        curves["dkf_rmse"].append(paper_rmse(ed))
        curves["dkf_nll"].append(gaussian_nll(ed, d["sigma"]))
        for name, trainer, one_step in (
            ("mfrpinp", mf, curves["mfrpinp_rmse"][-1]),
            ("dkf", dk, curves["dkf_rmse"][-1]),
        ):
            served = denial_rmse(name, trainer)
            curves[f"{name}_denial_rmse"].append(served)
            keep(name, it, served if math.isfinite(served) else one_step, trainer.model)

    # Trained as served: at evenly spaced iterations, samples anchored on each model's own
    # recursion (the shipped filter) over denials of the training part join its buffer.
    tc = cfg.train
    rounds = {
        int(round(iterations * (j + 1) / (tc.recursion_rounds + 1)))
        for j in range(tc.recursion_rounds)
    } - {0}
    rec_windows = denial_windows(
        int(w.stamp_ns[0]), sp.t_train_end - NS, tc.recursion_deny_s, tc.recursion_warm_s
    )
    rec_added = {"mfrpinp": 0, "dkf": 0}

    def add_recursion_samples() -> None:
        for name, trainer, pred in (
            ("mfrpinp", mf, None),
            ("dkf", dk, dkf_predictor(dk.model)),
        ):
            trainer.model.eval()
            rs = recursion_samples(
                cfg, w.stamp_ns, w.omega, sl.imu, fused.stamp_ns, fused.state, fused.cov,
                rec_windows, tc.recursion_warm_s, trainer.model, pred, rec_labels,
            )  # fmt: skip
            trainer.model.train()
            if len(rs):
                trainer.add(rs)
                rec_added[name] += len(rs)

    record(0)
    every = max(1, min(cfg.train.eval_every, max(1, iterations // 6)))
    bar = tqdm(range(1, iterations + 1), desc=f"{sc.name}: train", disable=not progress)
    for it in bar:
        if it in rounds and rec_windows:
            t0 = time.perf_counter()
            add_recursion_samples()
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
            record(it)
            bar.set_postfix(
                mfrpinp=f"{curves['mfrpinp_rmse'][-1]:.3g}", dkf=f"{curves['dkf_rmse'][-1]:.3g}"
            )
    bar.close()
    for name, model in (("mfrpinp", mf.model), ("dkf", dk.model)):
        if best[name][2] is not None:
            model.load_state_dict(best[name][2])
    selected_iteration, dkf_selected_iteration = best["mfrpinp"][1], best["dkf"][1]
    # The deployment gate: a model that loses to the physics filter (the same filter around
    # g2) on the calibration denials would not be served; the report says which would be.
    physics_cal = denial_rmse("filter_g2", None)
    deployed = (
        "learned"
        if not (math.isfinite(physics_cal) and best["mfrpinp"][0] >= physics_cal)
        else "physics"
    )
    if deployed == "physics":
        notes.append(
            f"deployment gate: MFR-PINP's best calibration-denial position RMSE "
            f"{best['mfrpinp'][0]:.3g} m does not beat the physics filter's {physics_cal:.3g} m, "
            "so the physics filter would be served (its figures: filter_g2)"
        )
    if selected_iteration < iterations:
        notes.append(
            f"checkpoint selection on the calibration split kept MFR-PINP's iteration "
            f"{selected_iteration} and the DKF's {dkf_selected_iteration} of {iterations}"
        )

    # 3. One-step metrics on the test samples.
    models: dict[str, dict[str, Any]] = {}
    y = sp.test.label_state()
    pm = predict_states(mf.model, sp.test)
    pc = predict_states(mf.model, sp.calib)
    calib_scores = joint_scores(sp.calib.label_state(), pc["mu"], pc["sigma"])
    q_sc = split_conformal_quantile(calib_scores, alpha)
    z = sidak_z(alpha)
    e_m = state_error(pm["mu"], y)
    # DtACI over the test stream in time order, warmed with the calibration scores: a fixed
    # ACI step cannot hold the 200-step rolling target (see mfrpinp.core.conformal).
    aci = ConformalCalibrator(alpha, cfg.calibrator.window, "dtaci", coverage_window=ROLLING_WINDOW)
    aci.seed(calib_scores[-cfg.calibrator.window :])
    q_aci = np.empty(len(sp.test))
    for i in range(len(sp.test)):
        q_aci[i] = aci.q_hat()
        aci.add(y[i], pm["mu"][i], pm["sigma"][i])
    sc_half = q_sc * pm["sigma"]
    aci_half = q_aci[:, None] * pm["sigma"]
    d = predict_states(dk.model, sp.test)
    e_d = state_error(d["mu"], y)
    rolling: dict[str, np.ndarray] = {}
    stamps_test = sp.test.stamp_ns
    for name, err, sigma, half in (
        ("mfrpinp", e_m, pm["sigma"], z * pm["sigma"]),
        ("mfrpinp_sc", e_m, q_sc * pm["sigma"], sc_half),
        ("mfrpinp_aci", e_m, q_aci[:, None] * pm["sigma"], aci_half),
        ("dkf", e_d, d["sigma"], z * d["sigma"]),
    ):
        mu = pm["mu"] if name != "dkf" else d["mu"]
        iv = _interval_metrics(y, mu, half)
        rolling[name] = _rolling(iv.pop("covered"), ROLLING_WINDOW)
        models[name] = {
            "rmse_one_step": paper_rmse(err),
            "nll_one_step": gaussian_nll(err, sigma),
            "rmse_one_step_per_state": [float(v) for v in rmse_by_state(err)],
            **iv,
            "rolling_coverage_min": float(rolling[name].min()) if rolling[name].size else None,
        }
    # The same test steps with the persistence term left out, as the step is served inside a
    # recursion (no observed residual): the one-step figure that a denial's accuracy follows.
    pu = predict_states(mf.model, sp.test, residual_observed=np.zeros(len(sp.test), dtype=bool))
    models["mfrpinp"]["rmse_one_step_unobserved"] = paper_rmse(state_error(pu["mu"], y))
    models["mfrpinp_sc"]["q_hat"] = q_sc
    models["mfrpinp_aci"]["q_hat_final"] = float(q_aci[-1])
    base = physics_baselines(cfg.robot, sp.test, sp.train)
    for name in ("g1", "g2"):
        models[name] = {
            "rmse_one_step": base[name]["rmse"],
            "nll_one_step": base[name].get("nll"),
            "rmse_one_step_per_state": base[name]["rmse_per_state"],
        }
    models["ukf_lf"] = {"rmse_one_step": None, "nll_one_step": None}
    notes.append(
        "ukf_lf has no one-step figures: a filter's estimate at k+1 already fuses the k+1 "
        "encoder/IMU samples, so it is compared on the trajectories only"
    )
    for name, nll_curve in (("mfrpinp", "mfrpinp_nll"), ("mfrpinp_sc", "mfrpinp_sc_nll")):
        # SC rescales σ only: its mean, hence its RMSE curve, is MFR-PINP's.
        models[name]["lowest_train_rmse"] = float(np.min(curves["mfrpinp_rmse"]))
        models[name]["lowest_train_nll"] = float(np.min(curves[nll_curve]))
    models["mfrpinp_aci"]["lowest_train_rmse"] = models["mfrpinp"]["lowest_train_rmse"]
    models["mfrpinp_aci"]["lowest_train_nll"] = None
    models["dkf"]["lowest_train_rmse"] = float(np.min(curves["dkf_rmse"]))
    models["dkf"]["lowest_train_nll"] = float(np.min(curves["dkf_nll"]))

    # 4. Trajectories on the HF-withheld test segments, by the shipped estimator.
    if sl.truth is not None and sc.reference == "truth":
        ref, ref_ok = align_states(w.stamp_ns, sl.truth.stamp_ns, sl.truth.state, 1e-3)
    elif sc.reference in ("icp", "vo") and getattr(sl, sc.reference) is not None:
        ref, ref_ok = icp_reference(w.stamp_ns, getattr(sl, sc.reference), fused)
    else:
        ref, ref_ok = align_states(w.stamp_ns, fused.stamp_ns, fused.state, 0.1)
    mf.model.eval()
    dk.model.eval()

    # 4a. Fix σ, then calibrate the band, on the calibration denials — by the mechanism the
    # calibrator service runs (mfrpinp.core.denial_calibration: the shipped estimator with HF
    # withheld, joint-box scores on its propagated σ against the fused states, at each step's
    # horizon hf_age_s). The learned step's process noise is (scale · its one-step σ)²: a
    # one-step σ from HF anchors understates a recursion's, so the scale is chosen from
    # PROCESS_NOISE_SCALES as the one whose pooled split-conformal q̂ is closest to the
    # Gaussian Šidák z — σ right, not a q̂ that papers over it — and a q̂ per horizon bin
    # (calibrator.horizon_edges_s) then calibrates the growth P does not get right.
    z = sidak_z(alpha)
    edges = cfg.calibrator.horizon_edges_s
    q_traj: dict[str, float] = {}
    q_hor: dict[str, tuple[float, ...]] = {}
    q_scale: dict[str, float] = {}
    for name in ("mfrpinp", "dkf"):
        best_q: tuple[float, float, float, tuple[float, ...]] | None = None
        model, pred = estimators[name]
        for scale in PROCESS_NOISE_SCALES:
            cfg_s = cfg.model_copy(
                update={
                    "inference": cfg.inference.model_copy(
                        update={"process_noise_scale": cfg.inference.process_noise_scale * scale}
                    )
                }
            )
            parts = [
                denial_scores(
                    cfg_s, w.stamp_ns, w.omega, sl.imu, fused.stamp_ns, fused.state,
                    fused.cov, int(w.stamp_ns[i0]), int(w.stamp_ns[i1]), sc.warmup_s, model,
                    pred, fused_dist, rec_labels,
                )  # fmt: skip
                for i0, i1 in band_segs
            ]
            allsc = np.concatenate([p.scores for p in parts]) if parts else np.zeros(0)
            hor = np.concatenate([p.horizon_s for p in parts]) if parts else np.zeros(0)
            if allsc.size < ConformalCalibrator(alpha).min_scores:
                raise EvalInputError(
                    f"{sc.name}: too few calibration steps for the trajectory band"
                )
            q = split_conformal_quantile(allsc, alpha)
            qh = horizon_quantiles(allsc, hor, edges, alpha)
            assert qh is not None  # the pooled q̂ exists, so at least one bin has enough
            gap = abs(math.log(q / z))
            if best_q is None or gap < best_q[0]:
                best_q = (gap, scale, q, qh)
                served_cfg[name] = cfg_s
        assert best_q is not None
        q_scale[name], q_traj[name], q_hor[name] = best_q[1], best_q[2], best_q[3]
    # The model behind every MFR-PINP figure of this report, in the trainer's checkpoint format
    # (mfrpinp.io.checkpoint.load_checkpoint), to inspect or replay it: the selected weights,
    # the identified robot, and the process-noise scale and band chosen above.
    cfg_m = served_cfg.get("mfrpinp", cfg)
    q_bins = {f"{e:g}": float(q) for e, q in zip(edges, q_hor["mfrpinp"], strict=True)}
    save_checkpoint(
        out / "model", mf.model, cfg_m,
        extra={
            "scenario": sc.name, "seed": int(seed), "selected_iteration": selected_iteration,
            "process_noise_scale": cfg_m.inference.process_noise_scale,
            "q_hat_by_horizon": q_bins,
        },
    )  # fmt: skip

    def sc_mult(age: np.ndarray, learned: np.ndarray) -> np.ndarray:
        """``[K, 1]`` MFR-PINP+SC's σ multiplier as inference applies it: the q̂ of each
        step's horizon (``hf_age_s [K]``) on a learned step, 1 on a physics fallback step
        (its σ is its own)."""
        qb = np.asarray(q_hor["mfrpinp"])[horizon_bins(np.nan_to_num(age), edges)]
        return np.where(learned, qb, 1.0)[:, None]

    traj: dict[str, list[np.ndarray]] = {k: [] for k in (*ESTIMATORS, "g1", "g2", "ukf_lf")}
    std_traj: dict[str, list[np.ndarray]] = {k: [] for k in ESTIMATORS}
    drift_traj: dict[str, list[np.ndarray]] = {k: [] for k in ESTIMATORS}
    age_traj: dict[str, list[np.ndarray]] = {k: [] for k in ESTIMATORS}
    learned_traj: dict[str, list[np.ndarray]] = {k: [] for k in ESTIMATORS}
    den_traj: list[np.ndarray] = []
    ref_traj: list[np.ndarray] = []
    hf_traj: list[np.ndarray] = []  # the un-denied fused states at the same steps
    lat: dict[str, list[float]] = {k: [] for k in ("mfrpinp", "dkf", "filter_g2", "g1", "g2")}
    fallbacks = {"mfrpinp": 0, "dkf": 0}
    seg_info = []
    tum_dir = out / "tum"
    anchors, _ = align_states(w.stamp_ns, fused.stamp_ns, fused.state, 0.1)
    for si, (i0, i1) in enumerate(tqdm(segs, desc=f"{sc.name}: segments", disable=not progress)):
        if not np.all(np.isfinite(anchors[i0])):
            notes.append(f"segment {si} skipped: no fused state at its start")
            continue
        idx = np.arange(i0, i1 + 1)
        seg_states: dict[str, np.ndarray] = {}
        seg_std: dict[str, np.ndarray] = {}
        seg_drift: dict[str, np.ndarray] = {}
        seg_age: dict[str, np.ndarray] = {}
        seg_learned: dict[str, np.ndarray] = {}
        for name in ESTIMATORS:
            r = run_denial(name, i0, i1)
            st = np.full((idx.size, 6), np.nan)
            sd = np.full((idx.size, 6), np.nan)
            dr = np.full((idx.size, 3), np.nan)
            m = r.index >= i0
            st[r.index[m] - i0], sd[r.index[m] - i0] = r.mean[m], r.std[m]
            dr[r.index[m] - i0] = r.drift_std[m]
            ag = np.full(idx.size, np.nan)
            ag[r.index[m] - i0] = r.hf_age_s[m]
            ln = np.zeros(idx.size, dtype=bool)
            ln[r.index[m] - i0] = r.learned[m]
            seg_states[name], seg_std[name], seg_drift[name] = st, sd, dr
            seg_age[name], seg_learned[name] = ag, ln
            lat[name].extend(r.ms[m].tolist())
            if name in fallbacks:
                fallbacks[name] += int(np.sum(~r.learned[m]))
        for name, g in (("g1", g1), ("g2", g2)):
            st, ms = _dead_reckoning(g, w.stamp_ns, w.omega, anchors[i0], i0, i1, cfg)
            seg_states[name] = st
            lat[name].extend(ms)
        lfd = lf_fused[si]
        lfu, lfu_ok = align_states(w.stamp_ns[idx], lfd.stamp_ns, lfd.state, 0.1)
        seg_states["ukf_lf"] = np.where(lfu_ok[:, None], lfu, np.nan)
        ok = ref_ok[idx] & np.all(np.isfinite(seg_states["mfrpinp"]), axis=1)
        for name, st in seg_states.items():
            traj[name].append(st[ok])
            write_tum(tum_dir / f"seg{si:02d}_{name}.tum", w.stamp_ns[idx][ok], st[ok])
        for name in ESTIMATORS:
            std_traj[name].append(seg_std[name][ok])
            drift_traj[name].append(seg_drift[name][ok])
            age_traj[name].append(seg_age[name][ok])
            learned_traj[name].append(seg_learned[name][ok])
        den_traj.append((w.stamp_ns[idx][ok] - int(w.stamp_ns[i0])) / NS)
        ref_traj.append(ref[idx][ok])
        hf_traj.append(anchors[idx][ok])
        write_tum(tum_dir / f"seg{si:02d}_reference.tum", w.stamp_ns[idx][ok], ref[idx][ok])
        hf_ok = ok & np.all(np.isfinite(anchors[idx]), axis=1)
        write_tum(tum_dir / f"seg{si:02d}_hf_odometry.tum", w.stamp_ns[idx][hf_ok],
                  anchors[idx][hf_ok])  # fmt: skip
        seg_info.append(
            {
                "index": si,
                "start_s": (int(w.stamp_ns[i0]) - int(w.stamp_ns[0])) / NS,
                "duration_s": (int(w.stamp_ns[i1]) - int(w.stamp_ns[i0])) / NS,
                "steps": int(ok.sum()),
                "withheld": list(sc.withheld),
            }
        )
    ukf_ms = _ukf_step_latency(sl, cfg, segs[0], w.stamp_ns)
    lat["ukf_lf"] = ukf_ms
    R = np.concatenate(ref_traj) if ref_traj else np.zeros((0, 6))
    HF = np.concatenate(hf_traj) if hf_traj else np.zeros((0, 6))
    D = np.concatenate(den_traj) if den_traj else np.zeros(0)
    models["filter_g2"] = {"rmse_one_step": None, "nll_one_step": None}
    for name in (*ALL_MODELS, "filter_g2"):
        src = "mfrpinp" if name.startswith("mfrpinp") else name
        if not traj[src]:
            continue
        X = np.concatenate(traj[src])
        good = np.all(np.isfinite(X), axis=1)
        e = state_error(X[good], R[good])
        tt = np.arange(int(good.sum())) * 1.0  # positions are already paired step by step
        ape = position_ape(tt, R[good][:, :2], tt, X[good][:, :2], 0.5) if good.any() else None
        models[name]["trajectory_rmse_position"] = ape["rmse"] if ape else None
        # Against the HF odometry's own un-denied trajectory: the error the denial adds,
        # without the HF odometry's drift against the world, which every estimator fed by it
        # shares at the denial's start (sim: up to 0.1 rad of heading late in a log).
        fin = good & np.all(np.isfinite(HF), axis=1)
        th = np.arange(int(fin.sum())) * 1.0
        ape_hf = position_ape(th, HF[fin][:, :2], th, X[fin][:, :2], 0.5) if fin.any() else None
        models[name]["trajectory_rmse_position_vs_hf"] = ape_hf["rmse"] if ape_hf else None
        models[name]["trajectory_rmse_state"] = paper_rmse(e) if good.any() else None
        models[name]["trajectory_rmse_per_state"] = [float(v) for v in rmse_by_state(e)]
        models[name]["step_latency_ms"] = _percentiles(lat.get(src, []))
        if src in std_traj and name != "mfrpinp_aci":
            # The band each would publish: SC scales the filter's σ by the q̂ of each step's
            # horizon calibrated above; the others are Gaussian boxes (Šidák z) on their own σ.
            S = np.concatenate(std_traj[src])[good]
            if name == "mfrpinp_sc":
                age = np.concatenate(age_traj[src])[good]
                mult = sc_mult(age, np.concatenate(learned_traj[src])[good])
            else:
                mult = z
            # Against the simulator's truth the band is the world band: the calibrated σ
            # with the HF odometry's drift (z·drift_std) in quadrature, because the truth
            # does not share that drift. A reference made from the HF odometry (fused
            # states, ICP poses) shares it, so there the band is the calibrated one alone.
            drift = z * np.concatenate(drift_traj[src])[good]
            odom = trajectory_coverage(e, mult * S, D[good])
            world = trajectory_coverage(e, world_std(mult * S, drift), D[good])
            models[name].update(world if sc.reference == "truth" else odom)
            models[name]["trajectory_coverage_joint_without_drift"] = odom[
                "trajectory_coverage_joint"
            ]
            models[name]["trajectory_drift_std_mean"] = [
                float(v) for v in np.mean(drift / z, axis=0)
            ]
    models["mfrpinp_sc"]["q_hat_one_step"] = q_sc
    models["mfrpinp_sc"]["q_hat"] = q_traj["mfrpinp"]
    models["mfrpinp_sc"]["q_hat_by_horizon"] = dict(
        zip((f"{e:g}" for e in edges), q_hor["mfrpinp"], strict=True)
    )
    models["dkf"]["q_hat_trajectory"] = q_traj["dkf"]
    for name in ("mfrpinp", "mfrpinp_sc", "mfrpinp_aci"):
        models[name]["process_noise_scale"] = q_scale["mfrpinp"]
    models["dkf"]["process_noise_scale"] = q_scale["dkf"]
    for name in fallbacks:
        models[name]["trajectory_physics_fallback_steps"] = fallbacks[name]
    for name in ("mfrpinp", "mfrpinp_sc", "mfrpinp_aci"):
        models[name]["selected_iteration"] = selected_iteration
    models["dkf"]["selected_iteration"] = dkf_selected_iteration
    models["mfrpinp_sc"]["deployment"] = {
        "served": deployed,
        "calib_denial_rmse_position_learned": best["mfrpinp"][0],
        "calib_denial_rmse_position_physics_filter": physics_cal,
    }
    models["mfrpinp"]["recursion_samples"] = rec_added["mfrpinp"]
    models["dkf"]["recursion_samples"] = rec_added["dkf"]
    models["mfrpinp"]["train_seconds"] = train_s["mfrpinp"]
    models["dkf"]["train_seconds"] = train_s["dkf"]
    sig_first = None
    if std_traj["mfrpinp"]:
        sig_first = sc_mult(age_traj["mfrpinp"][0], learned_traj["mfrpinp"][0])
        sig_first = sig_first * std_traj["mfrpinp"][0]

    report: dict[str, Any] = {
        "scenario": sc.name,
        "description": sc.description,
        "seed": int(seed),
        "iterations": iterations,
        "batch_size": cfg.train.batch_size,
        "alpha": alpha,
        "labels": "truth" if labels == "truth" and sl.truth is not None else "ukf",
        "label_operator": (
            "truth"
            if labels == "truth" and sl.truth is not None
            else "fused"
            if cfg.train.labels == "fused"
            else f"smoothed (RTS, tau {cfg.train.label_smoothing_s:g} s)"
        ),
        "reference": sc.reference,
        "samples": {"train": len(sp.train), "calib": len(sp.calib), "test": len(sp.test)},
        "segments": seg_info,
        "models": models,
        "curves": curves,
        "identified": identified,
        "terrain_change_s": sc.terrain_change_s,
        "notes": notes,
        "seconds": time.perf_counter() - t_start,
    }
    report["goals"] = goals(report)
    (out / "report.json").write_text(json.dumps(_jsonable(report), indent=2) + "\n")
    # Plots: convergence, the first segment's trajectories, rolling coverage.
    first = {k: v[0] for k, v in traj.items() if v}
    write_plots(
        out,
        curves,
        first,
        ref_traj[0] if ref_traj else None,
        sig_first,
        rolling,
        (stamps_test[ROLLING_WINDOW - 1 :] - int(w.stamp_ns[0])) / NS
        if len(stamps_test) >= ROLLING_WINDOW
        else (stamps_test[-1:] - int(w.stamp_ns[0])) / NS,
        alpha,
        sc.terrain_change_s,
    )
    write_markdown(out, report)
    return report


def icp_reference(wheel_ns: np.ndarray, icp, fused) -> tuple[np.ndarray, np.ndarray]:
    """The raw ICP poses as a trajectory reference at wheel rows: ``[K, 6]`` and ``ok [K]``.

    A real log has no truth, and the full-sensor UKF fuses the same wheels and gyro as every
    estimator it would judge; the LiDAR's own poses do not. Each ICP pose is put at the wheel
    row nearest its stamp (within half a wheel period; only those rows are scored) as
    ``[x, y, θ]``; the velocities there are the UKF's (ICP measures none), so position and
    heading figures are against ICP, velocity figures against the UKF.
    """
    wheel_ns = np.asarray(wheel_ns, dtype=np.int64)
    ref = np.full((wheel_ns.size, 6), np.nan)
    ok = np.zeros(wheel_ns.size, dtype=bool)
    if wheel_ns.size < 2 or len(icp.stamp_ns) == 0:
        return ref, ok
    half = int(np.median(np.diff(wheel_ns)) // 2)
    vel, vel_ok = align_states(wheel_ns, fused.stamp_ns, fused.state, 0.1)
    j = np.clip(np.searchsorted(wheel_ns, icp.stamp_ns), 1, wheel_ns.size - 1)
    j = np.where(
        np.abs(wheel_ns[j - 1] - icp.stamp_ns) <= np.abs(wheel_ns[j] - icp.stamp_ns), j - 1, j
    )
    near = (np.abs(wheel_ns[j] - icp.stamp_ns) <= half) & np.all(np.isfinite(icp.pose), axis=1)
    j, pose = j[near], np.asarray(icp.pose, dtype=float)[near]
    keep = vel_ok[j]
    j, pose = j[keep], pose[keep]
    ref[j, :3] = pose
    ref[j, 3:] = vel[j, 3:]
    ok[j] = True
    return ref, ok


def _calib_segments(
    wheel_ns: np.ndarray, sc: Scenario, cuts: tuple[int, int], starts: int = 1
) -> list[tuple[int, int]]:
    """Denial windows in the calibration part: ``segment_s`` long, or the whole part when it is
    shorter (then longer horizons are calibrated by the shape of the propagated P alone).

    ``starts > 1``: also denials starting at ``k/starts`` of the part (k = 1 … starts−1), each
    to its end or ``segment_s``. One long denial is a single draw of the anchor's error and
    of the drift that follows it (seen: the trajectory q̂ 1.0 at one seed, 2.9 at the next);
    staggered starts give the band's calibration several, from the same held-out data."""
    a, b = cuts
    seg = min(sc.segment_s, (b - a) / NS)
    out = _segments(wheel_ns, sc, a, b, seg)
    if not out:
        return out
    for k in range(1, starts):
        t0 = a + (b - a) * k // starts
        i0 = int(np.searchsorted(wheel_ns, t0))
        i1 = int(np.searchsorted(wheel_ns, min(t0 + int(seg * NS), b), side="right")) - 1
        if i1 > i0 + 1:
            out.append((i0, i1))
    return out


def _segments(
    wheel_ns: np.ndarray,
    sc: Scenario,
    start: int,
    t1: int | None = None,
    segment_s: float | None = None,
) -> list[tuple[int, int]]:
    """Wheel-index ranges ``(i0, i1)`` of consecutive ``segment_s`` windows in ``[start, t1]``
    (default ``t1``: the log's end, so from the calibration cut: the test part)."""
    t1 = int(wheel_ns[-1]) if t1 is None else t1
    seg = int((sc.segment_s if segment_s is None else segment_s) * NS)
    out = []
    while start + seg <= t1:
        i0 = int(np.searchsorted(wheel_ns, start))
        i1 = int(np.searchsorted(wheel_ns, start + seg, side="right")) - 1
        if i1 > i0 + 1:
            out.append((i0, i1))
        start += seg
    return out


def _ukf_step_latency(
    sensor_log, cfg: Config, seg: tuple[int, int], wheel_ns: np.ndarray
) -> list[float]:
    """Compute [ms] of each measurement an encoders+IMU UKF fuses over one segment (one
    ``feed_*`` call: predict to the stamp, update, and any grid outputs that became due)."""
    from mfrpinp.core.groundtruth import GroundTruthFuser
    from mfrpinp.core.streams import merged_events

    lf_cfg = cfg.model_copy(
        update={"groundtruth": cfg.groundtruth.model_copy(update={"sources": ("wheels", "imu")})}
    )
    fuser = GroundTruthFuser(lf_cfg)
    lo, hi = int(wheel_ns[seg[0]]), int(wheel_ns[seg[1]])
    ms: list[float] = []
    for ev in merged_events(sensor_log, ("wheels", "imu")):
        if ev.stamp_ns < lo or ev.stamp_ns > hi:
            continue
        t0 = time.perf_counter()
        if ev.stream == "wheels":
            fuser.feed_wheels(ev.stamp_ns, sensor_log.wheels.omega[ev.index])
        else:
            im = sensor_log.imu
            mag = None if im.mag is None else im.mag[ev.index]
            fuser.feed_imu(ev.stamp_ns, im.gyro[ev.index], im.accel[ev.index], mag)
        ms.append((time.perf_counter() - t0) * 1e3)
    return ms[2:]  # the first samples initialise the filter


def _jsonable(o: Any) -> Any:
    if isinstance(o, dict):
        return {k: _jsonable(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, float | np.floating):
        v = float(o)
        return v if math.isfinite(v) else None
    return o


def goals(r: dict[str, Any]) -> list[dict[str, Any]]:
    """The goals of issue #13 that this scenario can measure, each with its value and met."""
    m = r["models"]
    out: list[dict[str, Any]] = []

    def ratio(a: float | None, b: float | None) -> float | None:
        return None if a is None or b is None or b == 0 else a / b

    def add(goal: str, value: float | None, met: bool | None) -> None:
        out.append({"goal": goal, "value": value, "met": met})

    tp = {k: m[k].get("trajectory_rmse_position") for k in m}
    sc = m["mfrpinp_sc"]
    best = None
    # A real log (scored against its own ICP/VO poses): its robot parameters are identified,
    # so the physics model g2 is a baseline as well.
    real = r["reference"] in ("icp", "vo")
    if real:
        best = min((tp[k] for k in ("g2", "ukf_lf") if tp.get(k) is not None), default=None)
        q = ratio(tp["mfrpinp_sc"], best)
        add(
            "trajectory position RMSE <= 0.8x min(LF-only UKF, g2)",
            q,
            None if q is None else q <= 0.8,
        )
    else:
        q = ratio(tp["mfrpinp_sc"], tp["ukf_lf"])
        add("trajectory position RMSE <= 0.8x LF-only UKF", q, None if q is None else q <= 0.8)
    # As deployed: the physics filter where the gate (calibration denials) refuses the model.
    dep = sc.get("deployment", {}).get("served", "learned")
    tp_dep = tp["mfrpinp_sc"] if dep == "learned" else tp.get("filter_g2")
    base = best if real else tp["ukf_lf"]
    q = ratio(tp_dep, base)
    add(
        f"as deployed ({dep}): trajectory position RMSE <= 0.8x "
        + ("min(LF-only UKF, g2)" if real else "LF-only UKF"),
        q,
        None if q is None else q <= 0.8,
    )
    q = ratio(tp["mfrpinp_sc"], tp["dkf"])
    add("trajectory position RMSE <= 0.6x DKF", q, None if q is None else q <= 0.6)
    q = ratio(m["mfrpinp"]["rmse_one_step"], m["g2"]["rmse_one_step"])
    add("one-step RMSE <= 0.7x g2", q, None if q is None else q <= 0.7)
    if r["reference"] == "truth":
        c = sc.get("trajectory_coverage_joint")
        by = sc.get("coverage_by_horizon_s", {})
        ok = c is not None and 0.85 <= c <= 0.95 and all(0.85 <= v <= 0.95 for v in by.values())
        add("trajectory joint coverage of the truth in [0.85, 0.95], every horizon", c, ok)
    qh = sc.get("q_hat")
    add("q-hat of the SC model in [0.5, 3]", qh, None if qh is None else 0.5 <= qh <= 3)
    p99 = m["mfrpinp"]["step_latency_ms"]["p99"]
    add("estimator p99 <= 2 ms per step", p99, None if p99 is None else p99 <= 2.0)
    return out
