"""The report's figures: one-step metrics on the held-out test samples, and the coverage and
error figures of the HF-denied trajectories (:mod:`mfrpinp.apps.evaluation.trajectories`).

Every array here is in the state order ``(x, y, θ, ẋ, ẏ, θ̇)`` [m, m, rad, m/s, m/s, rad/s];
errors are :func:`~mfrpinp.core.features.state_error` (θ wrapped).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from mfrpinp.apps.evaluation.splits import Split
from mfrpinp.config import Config
from mfrpinp.core.conformal import (
    ConformalCalibrator,
    joint_scores,
    residuals,
    sidak_z,
    split_conformal_quantile,
)
from mfrpinp.core.features import state_error
from mfrpinp.core.hf_drift import world_std
from mfrpinp.core.model import physics_baselines, predict_states
from mfrpinp.core.stats import (
    box_coverage,
    covered_rows,
    gaussian_nll,
    latency_percentiles,
    paper_rmse,
    rmse_by_state,
)
from mfrpinp.io.tum import position_ape

if TYPE_CHECKING:
    from mfrpinp.apps.evaluation.pipeline import Band
    from mfrpinp.apps.evaluation.trajectories import SegmentRuns

LEARNED = ("mfrpinp", "mfrpinp_sc", "mfrpinp_aci", "dkf")
ALL_MODELS = ("mfrpinp", "mfrpinp_sc", "mfrpinp_aci", "dkf", "ukf_lf", "g1", "g2")
ROLLING_WINDOW = 200  # steps of the rolling one-step coverage (the ACI target's window)
HORIZONS_S = (1, 5, 10, 30, 60)  # bins of coverage_by_horizon_s [s into the denial]


def interval_metrics(y: np.ndarray, mu: np.ndarray, half: np.ndarray) -> dict[str, Any]:
    """Coverage of the boxes ``μ ± half`` (``[B, 6]``) and their mean width per state;
    ``covered`` ``[B]`` bool: each box holds all six states (the caller pops it)."""
    e = residuals(y, mu)
    return {
        "coverage_joint": box_coverage(e, half),
        "coverage_per_state": _per_state_coverage(e, half),
        "mean_interval_width": [float(v) for v in np.mean(2 * half, axis=0)],
        "covered": covered_rows(e, half),
    }


def _per_state_coverage(err: np.ndarray, half: np.ndarray) -> list[float]:
    """Each state's own coverage ``[6]``: the share of rows of ``err`` ``[B, 6]`` whose state
    lies inside ``±half`` ``[B, 6]`` (NaN each when there are no rows)."""
    return [box_coverage(err[:, [j]], half[:, [j]]) for j in range(err.shape[1])]


def rolling(flags: np.ndarray, w: int) -> np.ndarray:
    """Mean of ``flags [B]`` over every window of ``w`` steps: ``[B − w + 1]`` (``w`` clipped to
    ``[1, B]``)."""
    if flags.size == 0:
        return flags.astype(float)
    w = max(1, min(w, flags.size))
    c = np.cumsum(np.concatenate([[0.0], flags.astype(float)]))
    return (c[w:] - c[:-w]) / w


def trajectory_coverage(err: np.ndarray, half: np.ndarray, into_s: np.ndarray) -> dict[str, Any]:
    """Coverage of published boxes ``μ ± half`` over trajectory steps.

    ``err`` / ``half``: ``[K, 6]`` (θ wrapped); ``into_s`` ``[K]``: time since the denial began.
    ``coverage_by_horizon_s["h"]`` covers the steps with ``into_s`` in ``(previous h, h]``
    (a bin left out when no step falls in it).
    """
    joint = covered_rows(err, half)
    by: dict[str, float] = {}
    lo = -np.inf
    for h in HORIZONS_S:
        m = (into_s > lo) & (into_s <= h)
        if m.any():
            by[str(h)] = float(np.mean(joint[m]))
        lo = h
    return {
        "trajectory_coverage_joint": float(np.mean(joint)) if joint.size else None,
        "trajectory_coverage_position": box_coverage(err[:, :2], half[:, :2])
        if joint.size
        else None,
        "trajectory_coverage_per_state": _per_state_coverage(err, half),
        "trajectory_mean_band_width": [float(v) for v in np.mean(2 * half, axis=0)],
        "coverage_by_horizon_s": by,
    }


# -- one step ---------------------------------------------------------------------------------


def one_step_models(
    cfg: Config, sp: Split, mf: torch.nn.Module, dk: torch.nn.Module
) -> tuple[dict[str, dict[str, Any]], dict[str, np.ndarray], float]:
    """One-step figures of every comparator on the test samples ``sp.test``.

    ``mf`` / ``dk``: the selected MFR-PINP and DKF. SC's ``q̂`` is the split-conformal quantile
    of MFR-PINP's joint-box scores on ``sp.calib``; ACI's ``q̂_t`` runs over the test stream.

    Returns ``(models, rolling, q_sc)``: ``models[name]`` the report's per-model dict (one-step
    part), ``rolling[name]`` the rolling coverage ``[B − ROLLING_WINDOW + 1]`` of each learned
    model's box, ``q_sc`` SC's one-step quantile.
    """
    alpha = cfg.calibrator.alpha
    y = sp.test.label_state()
    pm = predict_states(mf, sp.test)
    pc = predict_states(mf, sp.calib)
    calib_scores = joint_scores(sp.calib.label_state(), pc["mu"], pc["sigma"])
    q_sc = split_conformal_quantile(calib_scores, alpha)
    q_aci = _aci_quantiles(cfg, calib_scores, y, pm)
    d = predict_states(dk, sp.test)
    z = sidak_z(alpha)
    e_m, e_d = state_error(pm["mu"], y), state_error(d["mu"], y)
    models: dict[str, dict[str, Any]] = {}
    rolled: dict[str, np.ndarray] = {}
    for name, mu, err, sigma, half in (
        ("mfrpinp", pm["mu"], e_m, pm["sigma"], z * pm["sigma"]),
        ("mfrpinp_sc", pm["mu"], e_m, q_sc * pm["sigma"], q_sc * pm["sigma"]),
        ("mfrpinp_aci", pm["mu"], e_m, q_aci[:, None] * pm["sigma"], q_aci[:, None] * pm["sigma"]),
        ("dkf", d["mu"], e_d, d["sigma"], z * d["sigma"]),
    ):
        iv = interval_metrics(y, mu, half)
        rolled[name] = rolling(iv.pop("covered"), ROLLING_WINDOW)
        models[name] = {
            "rmse_one_step": paper_rmse(err),
            "nll_one_step": gaussian_nll(err, sigma),
            "rmse_one_step_per_state": [float(v) for v in rmse_by_state(err)],
            **iv,
            "rolling_coverage_min": float(rolled[name].min()) if rolled[name].size else None,
        }
    # The same test steps with the persistence term left out, as the step is served inside a
    # recursion (no observed residual): the one-step figure that a denial's accuracy follows.
    pu = predict_states(mf, sp.test, residual_observed=np.zeros(len(sp.test), dtype=bool))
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
    return models, rolled, q_sc


def _aci_quantiles(
    cfg: Config, calib_scores: np.ndarray, y: np.ndarray, pm: dict[str, np.ndarray]
) -> np.ndarray:
    """``[B]`` the ``q̂`` in force before each test step's truth: DtACI over the test stream in
    time order, warmed with the calibration scores (a fixed ACI step cannot hold the 200-step
    rolling target, see :mod:`mfrpinp.core.conformal`)."""
    c = cfg.calibrator
    aci = ConformalCalibrator(c.alpha, c.window, "dtaci", coverage_window=ROLLING_WINDOW)
    aci.seed(calib_scores[-c.window :])
    q = np.empty(len(y))
    for i in range(len(y)):
        q[i] = aci.q_hat()
        aci.add(y[i], pm["mu"][i], pm["sigma"][i])
    return q


def lowest_train_figures(models: dict[str, dict[str, Any]], curves: dict[str, list]) -> None:
    """``lowest_train_rmse`` / ``_nll`` of the learned models from the calibration-split curves
    (the paper's Tables I–II), into ``models``."""
    for name, nll_curve in (("mfrpinp", "mfrpinp_nll"), ("mfrpinp_sc", "mfrpinp_sc_nll")):
        # SC rescales σ only: its mean, hence its RMSE curve, is MFR-PINP's.
        models[name]["lowest_train_rmse"] = float(np.min(curves["mfrpinp_rmse"]))
        models[name]["lowest_train_nll"] = float(np.min(curves[nll_curve]))
    models["mfrpinp_aci"]["lowest_train_rmse"] = models["mfrpinp"]["lowest_train_rmse"]
    models["mfrpinp_aci"]["lowest_train_nll"] = None
    models["dkf"]["lowest_train_rmse"] = float(np.min(curves["dkf_rmse"]))
    models["dkf"]["lowest_train_nll"] = float(np.min(curves["dkf_nll"]))


# -- trajectories -----------------------------------------------------------------------------


def trajectory_errors(
    X: np.ndarray, R: np.ndarray, HF: np.ndarray
) -> tuple[dict[str, Any], np.ndarray, np.ndarray]:
    """Error figures of one comparator's denial states ``X [K, 6]`` against the reference
    ``R [K, 6]`` and the un-denied HF odometry ``HF [K, 6]`` (the same steps; NaN rows of
    ``X`` are left out, and of ``HF`` in its figure).

    Returns ``(figures, good, e)``: ``good [K]`` the finite rows of ``X``, ``e [G, 6]`` their
    errors against ``R``.
    """
    good = np.all(np.isfinite(X), axis=1)
    e = state_error(X[good], R[good])
    tt = np.arange(int(good.sum())) * 1.0  # positions are already paired step by step
    ape = position_ape(tt, R[good][:, :2], tt, X[good][:, :2], 0.5) if good.any() else None
    # Against the HF odometry's own un-denied trajectory: the error the denial adds, without
    # the HF odometry's drift against the world, which every estimator fed by it shares at
    # the denial's start (sim: up to 0.1 rad of heading late in a log).
    fin = good & np.all(np.isfinite(HF), axis=1)
    th = np.arange(int(fin.sum())) * 1.0
    ape_hf = position_ape(th, HF[fin][:, :2], th, X[fin][:, :2], 0.5) if fin.any() else None
    figures = {
        "trajectory_rmse_position": ape["rmse"] if ape else None,
        "trajectory_rmse_position_vs_hf": ape_hf["rmse"] if ape_hf else None,
        "trajectory_rmse_state": paper_rmse(e) if good.any() else None,
        "trajectory_rmse_per_state": [float(v) for v in rmse_by_state(e)],
    }
    return figures, good, e


def band_coverage(
    e: np.ndarray,
    half: np.ndarray,
    drift_std: np.ndarray,
    into_s: np.ndarray,
    z: float,
    reference: str,
) -> dict[str, Any]:
    """Coverage figures of a filter's published band over its denial steps.

    ``e`` ``[K, 6]`` errors against the reference; ``half`` ``[K, 6]`` the calibrated band
    (multiplier · σ); ``drift_std`` ``[K, 3]`` the HF odometry's drift std in ``[x, y, θ]``;
    ``into_s`` ``[K]`` s into the denial; ``z`` the Šidák z; ``reference`` the scenario's.
    """
    # Against the simulator's truth the band is the world band: the calibrated σ with the HF
    # odometry's drift (z·drift_std) in quadrature, because the truth does not share that
    # drift. A reference made from the HF odometry (fused states, ICP poses) shares it, so
    # there the band is the calibrated one alone.
    drift = z * drift_std
    odom = trajectory_coverage(e, half, into_s)
    world = trajectory_coverage(e, world_std(half, drift), into_s)
    out = dict(world if reference == "truth" else odom)
    out["trajectory_coverage_joint_without_drift"] = odom["trajectory_coverage_joint"]
    out["trajectory_drift_std_mean"] = [float(v) for v in np.mean(drift / z, axis=0)]
    return out


def trajectory_models(
    models: dict[str, dict[str, Any]], runs: SegmentRuns, band: Band, z: float, reference: str
) -> None:
    """Each comparator's trajectory figures over the test segments, into ``models[name]``
    (``filter_g2`` gets its entry here). The MFR-PINP variants share MFR-PINP's trajectory;
    a filter's band is published too: SC scales its σ by the q̂ of each step's horizon
    (``band``), the others are Gaussian boxes (Šidák ``z``) on their own σ; ACI has none."""

    def cat(parts: list[np.ndarray], shape: tuple[int, ...]) -> np.ndarray:
        return np.concatenate(parts) if parts else np.zeros(shape)

    R, HF, D = cat(runs.ref, (0, 6)), cat(runs.hf, (0, 6)), cat(runs.into_s, (0,))
    models["filter_g2"] = {"rmse_one_step": None, "nll_one_step": None}
    for name in (*ALL_MODELS, "filter_g2"):
        src = "mfrpinp" if name.startswith("mfrpinp") else name
        if not runs.states[src]:
            continue
        figures, good, e = trajectory_errors(np.concatenate(runs.states[src]), R, HF)
        models[name].update(figures)
        models[name]["step_latency_ms"] = latency_percentiles(runs.latency_ms.get(src, []))
        if src in runs.std and name != "mfrpinp_aci":
            S = np.concatenate(runs.std[src])[good]
            if name == "mfrpinp_sc":
                age = np.concatenate(runs.age[src])[good]
                mult = band.sc_mult(age, np.concatenate(runs.learned[src])[good])
            else:
                mult = z
            drift_std = np.concatenate(runs.drift[src])[good]
            models[name].update(band_coverage(e, mult * S, drift_std, D[good], z, reference))
