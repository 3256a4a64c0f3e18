"""``mfrpinp eval``: train every learned comparator on one scenario, run all of them on its
held-out part, write report.json / report.md / plots / TUM files.

Comparators (``models.<name>`` in report.json):

* ``mfrpinp`` — MFR-PINP, σ uncalibrated (intervals: Gaussian joint box, Šidák per-state z);
* ``mfrpinp_sc`` — the same predictions, σ scaled by the split-conformal ``q̂`` of the
  calibration part (:func:`mfrpinp.core.conformal.split_conformal_quantile`, joint-box scores);
* ``mfrpinp_aci`` — the same predictions, ``q̂_t`` from adaptive conformal inference run over
  the test stream in time order (:class:`~mfrpinp.core.conformal.ConformalCalibrator`, ``aci``,
  seeded with the calibration scores; each step uses the ``q̂`` in force before its truth);
* ``dkf`` — the transformer deep Kalman filter (:mod:`mfrpinp.core.baselines.dkf`), trained on
  the same samples with the same optimiser, batch, iterations and seed;
* ``ukf_lf`` — the project's UKF fusing encoders + IMU only during the test segments (the full
  filter with the HF streams withheld there; it starts from its own fused state);
* ``g1`` / ``g2`` — dead reckoning with the physics priors.

Metrics. *One-step* (``rmse_one_step``, ``nll_one_step``, coverage, widths): on the held-out
test samples of the shared feature builder, anchors and labels being the full-sensor fused
states (the learned models' training-label source), so every model predicts the same steps.
*Trajectory* (``trajectory_rmse_position``, ``trajectory_rmse_state``): on the HF-withheld test
segments, each estimator recursive from the fused state at the segment start, against the
reference (simulator truth, or the full-sensor UKF on real logs). ``lowest_train_*``: the lowest
held-out one-step RMSE / NLL reached at the evaluations during training (the paper's Tables
I–II). ``step_latency_ms``: per-step compute of each estimator in the trajectory recursion (one
thread).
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
from mfrpinp.core.baselines import DkfTrainer, dkf_predict_states
from mfrpinp.core.conformal import (
    ConformalCalibrator,
    joint_scores,
    residuals,
    split_conformal_quantile,
)
from mfrpinp.core.estimator import plausible_step
from mfrpinp.core.features import (
    FeatureStats,
    FeatureStream,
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
from mfrpinp.core.model import Trainer, physics_baselines, predict_states
from mfrpinp.core.physics import g1, g2
from mfrpinp.evaluation.scenarios import NS, Scenario
from mfrpinp.io.tum import position_ape, write_tum

log = logging.getLogger(__name__)

LEARNED = ("mfrpinp", "mfrpinp_sc", "mfrpinp_aci", "dkf")
ALL_MODELS = ("mfrpinp", "mfrpinp_sc", "mfrpinp_aci", "dkf", "ukf_lf", "g1", "g2")
STATE_NAMES = ("x", "y", "theta", "xdot", "ydot", "thetadot")
ROLLING_WINDOW = 200


class EvalInputError(ValueError):
    """The scenario's data cannot be evaluated (too few samples, no HF states …)."""


def sidak_z(alpha: float, dims: int = 6) -> float:
    """Per-dimension Gaussian z for a joint box of coverage ``1 − α`` over ``dims`` independent
    dimensions (Šidák): ``Φ⁻¹(1 − (1 − (1 − α)^{1/d}) / 2)``."""
    from statistics import NormalDist

    per = (1 - alpha) ** (1 / dims)
    return NormalDist().inv_cdf(1 - (1 - per) / 2)


@dataclass
class Split:
    train: Samples
    calib: Samples
    test: Samples
    t_train_end: int
    t_calib_end: int
    t_end: int


def _split(s: Samples, wheel_ns: np.ndarray, sc: Scenario) -> Split:
    """Time split by the anchor's wheel index; parts are separated by ``N + 1`` steps so no
    window or label of one part is a label of another."""
    t0, t1 = int(wheel_ns[0]), int(wheel_ns[-1])
    a = t0 + int((t1 - t0) * sc.train_end)
    b = t0 + int((t1 - t0) * sc.calib_end)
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


def _recursive(
    predict: Callable[[Samples, bool], tuple[np.ndarray, np.ndarray]] | None,
    physics: Callable | None,
    wheel_ns: np.ndarray,
    omega: np.ndarray,
    anchors: np.ndarray,
    i0: int,
    i1: int,
    cfg: Config,
    imu: Any = None,
    out_scale: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, list[float], int]:
    """Run one estimator recursively from the anchor at wheel index ``i0`` to ``i1``.

    ``predict`` (a learned model: one-row :class:`Samples` and whether its newest context
    residual was observed, i.e. ``residual_observed`` of
    :func:`~mfrpinp.core.model.trainer.predict_states` → inertial ``(μ [6], σ [6])``) runs
    on the shared :class:`FeatureStream`, warmed with the fused anchors of the ``N`` steps
    before ``i0`` (past data, HF); afterwards each estimate is the next step's anchor. Both
    learned models get the online estimator's guard rails
    (:func:`~mfrpinp.core.estimator.plausible_step`, with ``out_scale`` the model's correction
    unit or None); a refused step, or one
    the window cannot cover (a wheel gap longer than ``model.max_step_s``), is a g2 step,
    counted in the returned int. ``physics`` (g1 or g2) is used when ``predict`` is None.
    ``imu`` (the log's IMU stream): its samples stamped ≤ each step enter the window in stamp
    order when ``model.imu_features`` is on (the IMU is not withheld: it is low fidelity).

    Returns ``(states [i1−i0+1, 6], σ [i1−i0+1, 6] (NaN where none), per-step ms, fallbacks)``.
    """
    N = cfg.model.context_len
    use_imu = imu is not None and cfg.model.imu_features
    fs = FeatureStream(cfg.robot, N, cfg.model.max_step_s, cfg.model.imu_age if use_imu else None)
    ji = [0]

    def imu_until(t: int) -> None:
        # Every IMU sample stamped <= t, in stamp order (what the online estimator receives).
        if not use_imu:
            return
        st = imu.stamp_ns
        while ji[0] < st.size and int(st[ji[0]]) <= t:
            fs.push_imu(int(st[ji[0]]), float(imu.gyro[ji[0], 2]), imu.accel[ji[0], :2])
            ji[0] += 1

    if use_imu:
        lo = int(wheel_ns[max(0, i0 - N)]) - int(cfg.model.imu_max_age_s * NS) - 1
        ji[0] = int(np.searchsorted(imu.stamp_ns, lo))
    for j in range(max(0, i0 - N), i0 + 1):
        imu_until(int(wheel_ns[j]))
        if np.all(np.isfinite(anchors[j])):
            fs.push(int(wheel_ns[j]), omega[j], anchors[j], hf=True)
    x = anchors[i0].copy()
    out, sig, ms = [x.copy()], [np.full(6, np.nan)], []
    fallbacks = 0
    for k in range(i0, i1):
        t_next = int(wheel_ns[k + 1])
        dt = (t_next - int(wheel_ns[k])) / NS
        t0 = time.perf_counter()
        sd = np.full(6, np.nan)
        mu = None
        if predict is not None and fs.ready and dt <= cfg.model.max_step_s:
            mu, sd = predict(fs.sample(t_next), fs.newest_residual_observed())
            phys = np.asarray(g2(x, omega[k], dt, cfg.robot), dtype=float)
            kin = np.asarray(g1(x, omega[k], dt, cfg.robot), dtype=float)
            if not plausible_step(mu, sd, phys, kin, x, cfg, out_scale):
                mu, sd = None, np.full(6, np.nan)
        if mu is None:
            if predict is not None:
                fallbacks += 1
            mu = _physics(physics or g2, x, omega[k], dt, cfg)
        imu_until(t_next)
        fs.push(t_next, omega[k + 1], mu)
        ms.append((time.perf_counter() - t0) * 1e3)
        x = mu
        out.append(x.copy())
        sig.append(sd)
    return np.asarray(out), np.asarray(sig), ms, fallbacks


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

    # 1. Full-sensor fused states: the training labels (and the reference on real logs).
    with tqdm(total=3, desc=f"{sc.name}: fuse", disable=not progress, leave=False) as bar:
        fused = fuse_log(sl, cfg)
        bar.update()
        identified = None
        if sc.name == "warthog":
            from mfrpinp.core.identify import IdentifyError, identify

            t_w0, t_w1 = int(w.stamp_ns[0]), int(w.stamp_ns[-1])
            cut = t_w0 + int((t_w1 - t_w0) * sc.train_end)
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
        # HF withheld on every test segment: what the LF-only UKF comparator sees there.
        segs = _segments(w.stamp_ns, sc)
        if not segs:
            raise EvalInputError(f"{sc.name}: the test part is shorter than one segment")
        denied = sl
        for i0, i1 in segs:
            for stream in sc.withheld:
                denied = denied.withheld(stream, int(w.stamp_ns[i0]) + 1, int(w.stamp_ns[i1]) + 1)
        fused_denied = fuse_log(denied, cfg)
        bar.update()

    if labels == "truth" and sl.truth is not None:
        hf_ns, hf_x = sl.truth.stamp_ns, sl.truth.state
    else:
        hf_ns, hf_x = fused.stamp_ns, fused.state
    mc = cfg.model
    imu_feat = log_imu_features(w.stamp_ns, sl.imu, mc.imu_age)
    s = samples_from_hf(
        w.stamp_ns,
        w.omega,
        hf_ns,
        hf_x,
        cfg.robot,
        mc.context_len,
        mc.hf_max_age_s,
        mc.max_step_s,
        imu=imu_feat,
    )
    s = s.select(s.has_label)
    sp = _split(s, w.stamp_ns, sc)
    for part in ("train", "calib", "test"):
        n_min = 2 if part != "calib" else ConformalCalibrator(cfg.calibrator.alpha).min_scores
        if len(getattr(sp, part)) < n_min:
            raise EvalInputError(
                f"{sc.name}: only {len(getattr(sp, part))} {part} samples; the log is too short"
            )
    stats = FeatureStats.fit(sp.train)
    alpha = cfg.calibrator.alpha
    test_eval = _even(sp.test, cfg.train.max_eval_samples)
    calib_eval = _even(sp.calib, cfg.train.max_eval_samples)

    # 2. Train MFR-PINP and the DKF: same samples, optimiser, batch, iterations and seed.
    mf = Trainer(cfg.model, cfg.train, stats, seed=seed)
    mf.add(sp.train)
    dk = DkfTrainer(cfg.dkf, cfg.model, cfg.train, stats, seed=seed)
    dk.add(sp.train)
    curves: dict[str, list] = {"iteration": [], "mfrpinp_rmse": [], "mfrpinp_nll": []}
    curves.update({"mfrpinp_sc_nll": [], "dkf_rmse": [], "dkf_nll": [], "q_hat": []})
    train_s = {"mfrpinp": 0.0, "dkf": 0.0}

    def record(it: int) -> None:
        y = test_eval.label_state()
        p = predict_states(mf.model, test_eval)
        e = state_error(p["mu"], y)
        pc = predict_states(mf.model, calib_eval)
        q = split_conformal_quantile(
            joint_scores(calib_eval.label_state(), pc["mu"], pc["sigma"]), alpha
        )
        d = dkf_predict_states(dk.model, test_eval)
        ed = state_error(d["mu"], y)
        curves["iteration"].append(it)
        curves["mfrpinp_rmse"].append(paper_rmse(e))
        curves["mfrpinp_nll"].append(gaussian_nll(e, p["sigma"]))
        curves["mfrpinp_sc_nll"].append(gaussian_nll(e, q * p["sigma"]))
        curves["q_hat"].append(q)
        curves["dkf_rmse"].append(paper_rmse(ed))
        curves["dkf_nll"].append(gaussian_nll(ed, d["sigma"]))

    record(0)
    every = max(1, min(cfg.train.eval_every, max(1, iterations // 10)))
    bar = tqdm(range(1, iterations + 1), desc=f"{sc.name}: train", disable=not progress)
    for it in bar:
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

    # 3. One-step metrics on the test samples.
    models: dict[str, dict[str, Any]] = {}
    y = sp.test.label_state()
    pm = predict_states(mf.model, sp.test)
    pc = predict_states(mf.model, sp.calib)
    calib_scores = joint_scores(sp.calib.label_state(), pc["mu"], pc["sigma"])
    q_sc = split_conformal_quantile(calib_scores, alpha)
    z = sidak_z(alpha)
    e_m = state_error(pm["mu"], y)
    # ACI over the test stream in time order, warmed with the calibration scores.
    aci = ConformalCalibrator(
        alpha, cfg.calibrator.window, "aci", cfg.calibrator.aci_gamma, ROLLING_WINDOW
    )
    for sc_ in calib_scores[-cfg.calibrator.window :]:
        aci._scores.append(float(sc_))  # noqa: SLF001 (seeding the window with calibration scores)
    aci._q = aci._quantile()  # noqa: SLF001
    q_aci = np.empty(len(sp.test))
    for i in range(len(sp.test)):
        q_aci[i] = aci.q_hat()
        aci.add(y[i], pm["mu"][i], pm["sigma"][i])
    sc_half = q_sc * pm["sigma"]
    aci_half = q_aci[:, None] * pm["sigma"]
    d = dkf_predict_states(dk.model, sp.test)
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

    # 4. Trajectories on the HF-withheld test segments.
    if sl.truth is not None and sc.reference == "truth":
        ref, ref_ok = align_states(w.stamp_ns, sl.truth.stamp_ns, sl.truth.state, 1e-3)
    else:
        ref, ref_ok = align_states(w.stamp_ns, fused.stamp_ns, fused.state, 0.1)
    anchors, _ = align_states(w.stamp_ns, fused.stamp_ns, fused.state, 0.1)
    lfu, lfu_ok = align_states(w.stamp_ns, fused_denied.stamp_ns, fused_denied.state, 0.1)

    def mf_predict(one: Samples, observed: bool) -> tuple[np.ndarray, np.ndarray]:
        p = predict_states(mf.model, one, residual_observed=np.array([observed]))
        return p["mu"][0], p["sigma"][0]

    def dkf_predict(one: Samples, _observed: bool) -> tuple[np.ndarray, np.ndarray]:
        p = dkf_predict_states(dk.model, one)
        return p["mu"][0], p["sigma"][0]

    mf_scale = mf.model.out_scale.detach().double().numpy()
    traj: dict[str, list[np.ndarray]] = {k: [] for k in ("mfrpinp", "dkf", "g1", "g2", "ukf_lf")}
    sig_traj: list[np.ndarray] = []
    ref_traj: list[np.ndarray] = []
    lat: dict[str, list[float]] = {k: [] for k in ("mfrpinp", "dkf", "g1", "g2")}
    fallbacks = {"mfrpinp": 0, "dkf": 0}
    seg_info = []
    tum_dir = out / "tum"
    for si, (i0, i1) in enumerate(tqdm(segs, desc=f"{sc.name}: segments", disable=not progress)):
        if not np.all(np.isfinite(anchors[i0])):
            notes.append(f"segment {si} skipped: no fused state at its start")
            continue
        idx = np.arange(i0, i1 + 1)
        ok = ref_ok[idx]
        runs = {
            "mfrpinp": (mf_predict, None),
            "dkf": (dkf_predict, None),
            "g1": (None, g1),
            "g2": (None, g2),
        }
        seg_states = {}
        for name, (pred, phys) in runs.items():
            scale = mf_scale if name == "mfrpinp" else None
            st, sd, ms, fb = _recursive(
                pred, phys, w.stamp_ns, w.omega, anchors, i0, i1, cfg, sl.imu, scale
            )
            seg_states[name] = st
            lat[name].extend(ms)
            if name in fallbacks:
                fallbacks[name] += fb
            if name == "mfrpinp":
                sig_traj.append(sd[ok])
        lf = np.where(lfu_ok[idx, None], lfu[idx], np.nan)
        seg_states["ukf_lf"] = lf
        for name, st in seg_states.items():
            traj[name].append(st[ok])
            write_tum(tum_dir / f"seg{si:02d}_{name}.tum", w.stamp_ns[idx][ok], st[ok])
        ref_traj.append(ref[idx][ok])
        write_tum(tum_dir / f"seg{si:02d}_reference.tum", w.stamp_ns[idx][ok], ref[idx][ok])
        seg_info.append(
            {
                "index": si,
                "start_s": (int(w.stamp_ns[i0]) - int(w.stamp_ns[0])) / NS,
                "duration_s": (int(w.stamp_ns[i1]) - int(w.stamp_ns[i0])) / NS,
                "steps": int(ok.sum()),
                "withheld": list(sc.withheld),
            }
        )
    ukf_ms = _ukf_step_latency(denied, cfg, segs[0], w.stamp_ns)
    lat["ukf_lf"] = ukf_ms
    R = np.concatenate(ref_traj) if ref_traj else np.zeros((0, 6))
    for name in ALL_MODELS:
        src = "mfrpinp" if name.startswith("mfrpinp") else name
        if not traj[src]:
            continue
        X = np.concatenate(traj[src])
        good = np.all(np.isfinite(X), axis=1)
        e = state_error(X[good], R[good])
        tt = np.arange(int(good.sum())) * 1.0  # positions are already paired step by step
        ape = position_ape(tt, R[good][:, :2], tt, X[good][:, :2], 0.5) if good.any() else None
        models[name]["trajectory_rmse_position"] = ape["rmse"] if ape else None
        models[name]["trajectory_rmse_state"] = paper_rmse(e) if good.any() else None
        models[name]["trajectory_rmse_per_state"] = [float(v) for v in rmse_by_state(e)]
        models[name]["step_latency_ms"] = _percentiles(lat.get(src, []))
    for name in fallbacks:
        models[name]["trajectory_physics_fallback_steps"] = fallbacks[name]
    models["mfrpinp"]["train_seconds"] = train_s["mfrpinp"]
    models["dkf"]["train_seconds"] = train_s["dkf"]

    report: dict[str, Any] = {
        "scenario": sc.name,
        "description": sc.description,
        "seed": int(seed),
        "iterations": iterations,
        "batch_size": cfg.train.batch_size,
        "alpha": alpha,
        "labels": "truth" if labels == "truth" and sl.truth is not None else "ukf",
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
        sig_traj[0] if sig_traj else None,
        rolling,
        (stamps_test[ROLLING_WINDOW - 1 :] - int(w.stamp_ns[0])) / NS
        if len(stamps_test) >= ROLLING_WINDOW
        else (stamps_test[-1:] - int(w.stamp_ns[0])) / NS,
        alpha,
        sc.terrain_change_s,
    )
    write_markdown(out, report)
    return report


def _segments(wheel_ns: np.ndarray, sc: Scenario) -> list[tuple[int, int]]:
    """Wheel-index ranges ``(i0, i1)`` of consecutive ``segment_s`` windows in the test part."""
    t0, t1 = int(wheel_ns[0]), int(wheel_ns[-1])
    start = t0 + int((t1 - t0) * sc.calib_end)
    seg = int(sc.segment_s * NS)
    out = []
    while start + seg <= t1:
        i0 = int(np.searchsorted(wheel_ns, start))
        i1 = int(np.searchsorted(wheel_ns, start + seg, side="right")) - 1
        if i1 > i0 + 1:
            out.append((i0, i1))
        start += seg
    return out


def _ukf_step_latency(
    denied, cfg: Config, seg: tuple[int, int], wheel_ns: np.ndarray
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
    for ev in merged_events(denied, ("wheels", "imu")):
        if ev.stamp_ns < lo or ev.stamp_ns > hi:
            continue
        t0 = time.perf_counter()
        if ev.stream == "wheels":
            fuser.feed_wheels(ev.stamp_ns, denied.wheels.omega[ev.index])
        else:
            im = denied.imu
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
    """The issue's goals that this scenario can measure, each with its value and met or not."""
    m = r["models"]
    out: list[dict[str, Any]] = []

    def ratio(a: float | None, b: float | None) -> float | None:
        return None if a is None or b is None or b == 0 else a / b

    def add(goal: str, value: float | None, met: bool | None) -> None:
        out.append({"goal": goal, "value": value, "met": met})

    q = ratio(m["mfrpinp"]["rmse_one_step"], m["dkf"]["rmse_one_step"])
    add("one-step RMSE <= 0.5x DKF", q, None if q is None else q <= 0.5)
    q = ratio(m["mfrpinp"]["rmse_one_step"], m["g2"]["rmse_one_step"])
    add("one-step RMSE <= 0.7x g2", q, None if q is None else q <= 0.7)
    n_sc, n_un, n_d = (m[k]["nll_one_step"] for k in ("mfrpinp_sc", "mfrpinp", "dkf"))
    add("final one-step NLL: SC < uncalibrated < DKF", None, bool(n_sc < n_un < n_d))
    tp = {k: m[k].get("trajectory_rmse_position") for k in m}
    if r["scenario"] == "sim-hf-denied":
        q = ratio(tp["mfrpinp"], tp["dkf"])
        add("HF-denied trajectory RMSE <= 0.6x DKF", q, None if q is None else q <= 0.6)
        q = ratio(tp["mfrpinp"], tp["ukf_lf"])
        add("HF-denied trajectory RMSE <= 0.8x LF-only UKF", q, None if q is None else q <= 0.8)
    if r["scenario"] == "sim-stationary":
        c = m["mfrpinp_sc"]["coverage_joint"]
        add("joint coverage (SC, alpha 0.1) in [0.88, 0.92]", c, 0.88 <= c <= 0.92)
    if r["scenario"] == "sim-terrain-change":
        c = m["mfrpinp_aci"]["rolling_coverage_min"]
        add(f"rolling coverage (ACI, {ROLLING_WINDOW} steps) >= 0.85 throughout", c, c >= 0.85)
    if r["scenario"] == "warthog":
        best = min(tp[k] for k in ("g1", "g2", "ukf_lf") if tp[k] is not None)
        q = ratio(tp["mfrpinp"], best)
        add(
            "ICP-withheld trajectory better than g1, g2 and LF-only UKF", q, q is not None and q < 1
        )
    p99 = m["mfrpinp"]["step_latency_ms"]["p99"]
    add("inference p99 <= 2 ms per step", p99, None if p99 is None else p99 <= 2.0)
    return out
