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
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mfrpinp.apps.evaluation.goals import goals
from mfrpinp.apps.evaluation.metrics import (
    ALL_MODELS,
    HORIZONS_S,
    LEARNED,
    ROLLING_WINDOW,
    lowest_train_figures,
    one_step_models,
    trajectory_coverage,
    trajectory_models,
)
from mfrpinp.apps.evaluation.pipeline import (
    PROCESS_NOISE_SCALES,
    Band,
    Trained,
    calibrate_band,
    make_trainers,
    save_served_model,
    train_and_select,
)
from mfrpinp.apps.evaluation.prepare import EvalData, EvalInputError, prepare
from mfrpinp.apps.evaluation.scenarios import Scenario
from mfrpinp.apps.evaluation.splits import CALIB_STARTS, Split, split_times
from mfrpinp.apps.evaluation.trajectories import (
    ESTIMATORS,
    SegmentRuns,
    icp_reference,
    run_segments,
    trajectory_reference,
)
from mfrpinp.core.conformal import sidak_z
from mfrpinp.core.units import NS

# The names other code and tests import from here; the work is done in the modules above.
__all__ = [
    "ALL_MODELS",
    "CALIB_STARTS",
    "ESTIMATORS",
    "HORIZONS_S",
    "LEARNED",
    "PROCESS_NOISE_SCALES",
    "ROLLING_WINDOW",
    "STATE_NAMES",
    "EvalInputError",
    "Split",
    "goals",
    "icp_reference",
    "run_eval",
    "split_times",
    "trajectory_coverage",
]

STATE_NAMES = ("x", "y", "theta", "xdot", "ydot", "thetadot")


def run_eval(
    sc: Scenario,
    out: str | Path,
    seed: int = 0,
    iterations: int | None = None,
    progress: bool = True,
    labels: str = "ukf",
) -> dict[str, Any]:
    """Evaluate scenario ``sc``; write everything into ``out``; return the report dict.

    ``labels``: "ukf" (the fused states, through the training label operator) or "truth"
    (the simulator's, where the log has it) for training and the one-step figures.

    Raises:
        EvalInputError: the log is too short for a part, a segment or the band.
    """
    from mfrpinp.apps.evaluation.report import write_markdown

    torch.set_num_threads(1)  # comparable per-step latencies, and a fair share of the CPU
    torch.manual_seed(seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    iterations = sc.cfg.train.iterations if iterations is None else int(iterations)

    # 1. Full-sensor fused states (the training labels, and the reference on real logs), the
    # robot identified on the training part, the split, the LF-only UKF's test denials.
    data = prepare(sc, labels, progress)
    # 2. Train MFR-PINP and the DKF: same samples, optimiser, batch, iterations and seed;
    # select checkpoints on the calibration denials.
    tr, replay = make_trainers(sc, data, seed)
    trained = train_and_select(sc, data, tr, replay, iterations, progress)
    mf, dk = (t.model for t in tr)
    # 3. One-step metrics on the test samples.
    models, rolling, q_sc = one_step_models(data.cfg, data.split, mf, dk)
    data.notes.append(
        "ukf_lf has no one-step figures: a filter's estimate at k+1 already fuses the k+1 "
        "encoder/IMU samples, so it is compared on the trajectories only"
    )
    lowest_train_figures(models, trained.curves)
    # 4. Trajectories on the HF-withheld test segments, by the shipped estimator, with the
    # band calibrated on the calibration denials first.
    ref, ref_ok = trajectory_reference(sc, data)
    mf.eval()
    dk.eval()
    band = calibrate_band(sc, data, replay)
    save_served_model(out / "model", sc, seed, mf, replay, band, trained.selected["mfrpinp"])
    runs = run_segments(sc, data, replay, ref, ref_ok, out / "tum", progress)
    trajectory_models(models, runs, band, sidak_z(data.cfg.calibrator.alpha), sc.reference)
    _model_summaries(models, trained, band, runs, q_sc)

    report = _report(sc, data, seed, iterations, labels, models, trained, runs)
    report["seconds"] = time.perf_counter() - t_start
    report["goals"] = goals(report)
    (out / "report.json").write_text(json.dumps(_jsonable(report), indent=2) + "\n")
    _plots(out, sc, data, trained, runs, band, rolling)
    write_markdown(out, report)
    return report


def _model_summaries(
    models: dict[str, dict[str, Any]],
    trained: Trained,
    band: Band,
    runs: SegmentRuns,
    q_sc: float,
) -> None:
    """The calibration, selection and training figures of the learned models, into
    ``models``: SC's quantiles, process-noise scales, physics-fallback steps, selected
    iterations, the deployment gate, recursion samples and training seconds."""
    mfrpinp = ("mfrpinp", "mfrpinp_sc", "mfrpinp_aci")
    sc = models["mfrpinp_sc"]
    sc["q_hat_one_step"] = q_sc
    sc["q_hat"] = band.q_traj["mfrpinp"]
    sc["q_hat_by_horizon"] = dict(
        zip((f"{e:g}" for e in band.edges), band.q_hor["mfrpinp"], strict=True)
    )
    models["dkf"]["q_hat_trajectory"] = band.q_traj["dkf"]
    for name in mfrpinp:
        models[name]["process_noise_scale"] = band.q_scale["mfrpinp"]
    models["dkf"]["process_noise_scale"] = band.q_scale["dkf"]
    for name, steps in runs.fallbacks.items():
        models[name]["trajectory_physics_fallback_steps"] = steps
    for name in mfrpinp:
        models[name]["selected_iteration"] = trained.selected["mfrpinp"]
    models["dkf"]["selected_iteration"] = trained.selected["dkf"]
    sc["deployment"] = {
        "served": trained.deployed,
        "calib_denial_rmse_position_learned": trained.best_rmse["mfrpinp"],
        "calib_denial_rmse_position_physics_filter": trained.physics_cal,
    }
    for name in ("mfrpinp", "dkf"):
        models[name]["recursion_samples"] = trained.recursion_samples[name]
    for name in ("mfrpinp", "dkf"):
        models[name]["train_seconds"] = trained.train_s[name]


def _report(
    sc: Scenario,
    data: EvalData,
    seed: int,
    iterations: int,
    labels: str,
    models: dict[str, dict[str, Any]],
    trained: Trained,
    runs: SegmentRuns,
) -> dict[str, Any]:
    """report.json's fields, up to ``notes`` (the caller adds ``seconds`` and ``goals``)."""
    cfg, sp = data.cfg, data.split
    truth_labels = labels == "truth" and sc.log.truth is not None
    if truth_labels:
        label_operator = "truth"
    elif cfg.train.labels == "fused":
        label_operator = "fused"
    else:
        label_operator = f"smoothed (RTS, tau {cfg.train.label_smoothing_s:g} s)"
    return {
        "scenario": sc.name,
        "description": sc.description,
        "seed": int(seed),
        "iterations": iterations,
        "batch_size": cfg.train.batch_size,
        "alpha": cfg.calibrator.alpha,
        "labels": "truth" if truth_labels else "ukf",
        "label_operator": label_operator,
        "reference": sc.reference,
        "samples": {"train": len(sp.train), "calib": len(sp.calib), "test": len(sp.test)},
        "segments": runs.info,
        "models": models,
        "curves": trained.curves,
        "identified": data.identified,
        "terrain_change_s": sc.terrain_change_s,
        "notes": data.notes,
    }


def _plots(
    out: Path,
    sc: Scenario,
    data: EvalData,
    trained: Trained,
    runs: SegmentRuns,
    band: Band,
    rolling: dict[str, np.ndarray],
) -> None:
    """Plots: convergence, the first segment's trajectories with MFR-PINP+SC's band, and the
    rolling one-step coverage against the test samples' log time [s]."""
    from mfrpinp.apps.evaluation.plots import write_plots

    sig_first = None
    if runs.std["mfrpinp"]:
        sig_first = band.sc_mult(runs.age["mfrpinp"][0], runs.learned["mfrpinp"][0])
        sig_first = sig_first * runs.std["mfrpinp"][0]
    t0 = int(sc.log.wheels.stamp_ns[0])
    stamps_test = data.split.test.stamp_ns
    if len(stamps_test) >= ROLLING_WINDOW:
        rolling_t = (stamps_test[ROLLING_WINDOW - 1 :] - t0) / NS
    else:
        rolling_t = (stamps_test[-1:] - t0) / NS
    write_plots(
        out,
        trained.curves,
        {k: v[0] for k, v in runs.states.items() if v},
        runs.ref[0] if runs.ref else None,
        sig_first,
        rolling,
        rolling_t,
        data.cfg.calibrator.alpha,
        sc.terrain_change_s,
    )


def _jsonable(o: Any) -> Any:
    """``o`` with numpy arrays and scalars as JSON types and non-finite floats as None."""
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
