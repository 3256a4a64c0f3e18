"""``mfrpinp bench``'s in-process compute sections (:mod:`mfrpinp.apps.benchmark`):

* ``inference`` — per-step compute on one thread (``torch.set_num_threads(1)``), p50/p99 [ms]:
  MFR-PINP through the online estimator (:class:`~mfrpinp.core.estimator.OnlineEstimator`:
  ``on_wheels`` end to end — feature window + forward + guard rails + the filter's covariance
  and gyro updates — with the IMU fed as the service feeds it, untimed) on the shipped numpy
  serving forward (``mfrpinp``) and on the eager torch forward (``mfrpinp_eager``), two
  estimators on the same stream, interleaved step by step (rotating which goes first) so
  the machine's load falls on both alike, and their ratio; beside them the shipped path with
  the covariance predict's F by central differences (``mfrpinp_central_jacobian``,
  ``inference.jacobian: central``) and F alone both ways (``jacobian_ms``); the network
  forward alone on the same one-row samples, interleaved: eager torch, ``torch.jit.trace`` +
  ``freeze``, numpy (``forward``, with the largest difference to eager); what a weights swap costs
  (``weights_swap_build``: decode, verify, build the forward; vs the torch model); the DKF
  through the same estimator, and the encoders+IMU UKF per fused measurement
  (:class:`~mfrpinp.core.groundtruth.GroundTruthFuser`). MFR-PINP is trained briefly (60
  iterations at batch 256) so that the guard rails accept learned steps (their counters are
  reported); the DKF's weights are untrained (the cost does not depend on their values).
* ``max_rate`` — the highest wheel rate the estimator (shipped numpy forward, the same
  briefly trained model) sustains without falling behind, in process: the estimator is fed a
  stream at rate R (stamps 1/R apart) for a few seconds and keeps up when its p99 step
  compute (best of three runs) is below 1/R; R is doubled from 50 Hz until it does not, then
  bisected.
* ``train`` — MFR-PINP (and DKF) training iterations/s at batch 2000, one thread.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from mfrpinp.core.stats import latency_percentiles


def _pct(ms: list[float] | np.ndarray) -> dict[str, float | int | None]:
    """The report's latency figures [ms]: the shared p50/p99 plus the mean and the count."""
    a = np.asarray(ms, dtype=float)
    return {**latency_percentiles(a), "mean": float(a.mean()), "n": int(a.size)}


def _setup(seconds: float):
    import torch

    from mfrpinp.config import Config
    from mfrpinp.core.baselines import DkfTrainer
    from mfrpinp.core.feature_stats import FeatureStats
    from mfrpinp.core.features import log_imu_features, samples_from_hf
    from mfrpinp.core.model import Trainer
    from mfrpinp.core.sim import simulate

    torch.set_num_threads(1)
    cfg = Config()
    log = simulate(cfg, max(30.0, seconds), seed=0)
    w, tr = log.wheels, log.truth
    mc = cfg.model
    # With the IMU features, as the trainer builds them (a model fitted on zeros there would
    # see the estimator's real IMU samples as outliers of ~1e6 standard deviations).
    imu = log_imu_features(w.stamp_ns, log.imu, mc.imu_age)
    s = samples_from_hf(
        w.stamp_ns, w.omega, tr.stamp_ns, tr.state, cfg.robot, mc.context_len, mc.hf_max_age_s,
        imu=imu,
    )  # fmt: skip
    stats = FeatureStats.fit(s)
    mf = Trainer(mc, cfg.train, stats)
    dk = DkfTrainer(cfg.dkf, mc, cfg.train, stats)
    return cfg, log, s, mf, dk


def _estimator_steps(
    cfg, model, stamps: np.ndarray, omega: np.ndarray, x0: np.ndarray, predict=None
) -> list:
    from mfrpinp.core.estimator import OnlineEstimator

    est = OnlineEstimator(cfg)
    est.set_model(model, 1, predict)
    est.on_hf(int(stamps[0]), x0)
    ms = []
    for t, u in zip(stamps.tolist(), omega, strict=True):
        t0 = time.perf_counter()
        est.on_wheels(int(t), u)
        ms.append((time.perf_counter() - t0) * 1e3)
    return ms[cfg.model.context_len + 2 :]


def _interleaved_on_wheels(
    cfg: Any,
    log: Any,
    model: Any,
    predictors: dict[str, Any],
    t_end: int,
    cfgs: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """``on_wheels`` [ms] of one estimator per predictor over the same stream (wheels + IMU
    in stamp order), stepped alternately so load bursts fall on all of them alike. ``cfgs``:
    a config of its own for some of them (default ``cfg``)."""
    from mfrpinp.core.estimator import OnlineEstimator
    from mfrpinp.core.streams import merged_events

    w, im = log.wheels, log.imu
    ests = {}
    for name, pred in predictors.items():
        e = OnlineEstimator((cfgs or {}).get(name, cfg))
        e.set_model(model, 1, pred)
        e.on_hf(int(w.stamp_ns[0]), log.truth.state[0])
        ests[name] = e
    ms: dict[str, list[float]] = {name: [] for name in ests}
    k = 0
    for ev in merged_events(log, ("wheels", "imu")):
        if ev.stamp_ns > t_end:
            break
        if ev.stream == "imu":
            for e in ests.values():
                e.on_imu(ev.stamp_ns, im.gyro[ev.index], im.accel[ev.index])
            continue
        order = list(ests)[k % len(ests) :] + list(ests)[: k % len(ests)]  # rotate who leads
        k += 1
        for name in order:
            t0 = time.perf_counter()
            ests[name].on_wheels(ev.stamp_ns, w.omega[ev.index])
            ms[name].append((time.perf_counter() - t0) * 1e3)
    skip = cfg.model.context_len + 2  # before the window is full no model runs
    out: dict[str, Any] = {name: _pct(v[skip:]) for name, v in ms.items()}
    out["counters"] = {name: dict(e.counters) for name, e in ests.items()}
    return out


def _jit_predictor(model: Any, sample: Any) -> Callable:
    """``torch.jit.trace`` + ``freeze`` of the model's inference forward (fixed context size),
    as a :data:`~mfrpinp.core.estimator.Predict`; compared in the bench, not shipped."""
    import torch

    from mfrpinp.core.features import Samples
    from mfrpinp.core.increments import from_increment
    from mfrpinp.core.model import to_tensors
    from mfrpinp.core.model.batch import Batch

    class Forward(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.m = model

        def forward(self, *xs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            b = dict(zip(Samples.INPUTS, xs[:-1], strict=True))
            B = xs[-1].shape[0]
            # The batch's label fields, which predict never reads (placeholders for the trace).
            b |= {"label": torch.zeros(B, 6), "has_label": torch.zeros(B, dtype=torch.bool),
                  "anchor": torch.zeros(B, 6, dtype=torch.float64)}  # fmt: skip
            b["residual_observed"] = xs[-1]
            p = self.m.predict(Batch.of(b))
            return p.mu, p.sigma

    def args(s, observed: bool) -> list:
        b = to_tensors(s)
        return [b[k] for k in Samples.INPUTS] + [torch.tensor([float(observed)])]

    model.eval()
    with torch.no_grad():
        traced = torch.jit.freeze(torch.jit.trace(Forward().eval(), args(sample, True)))

    def predict(s, observed: bool):
        with torch.no_grad():
            mu, sig = traced(*args(s, observed))
        return from_increment(mu.double().numpy(), s.anchor)[0], sig.double().numpy()[0]

    return predict


def bench_forward(cfg: Any, model: Any, samples: Any, n: int = 2000) -> dict[str, Any]:
    """The network forward alone on one-row samples [ms], interleaved: eager torch, jit
    trace+freeze, the numpy reference forward (``NumpyMFRPINP.predict``, torch's operations
    one for one) and the shipped one (``numpy``: its fused one-row plan).
    ``max_abs_diff_vs_eager``: over (μ, σ_inc)."""
    from mfrpinp.core.increments import from_increment_one
    from mfrpinp.core.predictors import eager_predictor, mfrpinp_predictor
    from mfrpinp.core.serving import NumpyMFRPINP

    ref = NumpyMFRPINP(model.cfg, {k: v.detach().numpy() for k, v in model.state_dict().items()})

    def reference(s: Any, observed: bool) -> tuple[np.ndarray, np.ndarray]:
        p = ref.predict(s, np.array([observed]))
        mu = from_increment_one(p.mu[0].astype(np.float64).tolist(), s.anchor[0].tolist())
        return np.array(mu), p.sigma[0].astype(np.float64)

    rows = [samples.select(slice(i, i + 1)) for i in range(min(n, len(samples)))]
    preds: dict[str, Any] = {
        "eager": eager_predictor(model),
        "numpy_reference": reference,
        "numpy": mfrpinp_predictor(model),
    }
    out: dict[str, Any] = {}
    try:
        preds["jit_freeze"] = _jit_predictor(model, rows[0])
    except Exception as exc:  # an engine that cannot run the model is reported
        out["jit_freeze"] = {"error": f"{type(exc).__name__}: {exc}"}
    ms: dict[str, list[float]] = {k: [] for k in preds}
    diff = {k: 0.0 for k in preds}
    for i, s in enumerate(rows):
        got = {}
        for name in list(preds) if i % 2 == 0 else list(reversed(preds)):
            t0 = time.perf_counter()
            got[name] = preds[name](s, True)
            ms[name].append((time.perf_counter() - t0) * 1e3)
        mu0, sig0 = got["eager"]
        for name, (mu, sig) in got.items():
            d = float(np.max(np.abs(np.r_[mu - mu0, sig - sig0])))
            diff[name] = max(diff[name], d)
    for name in preds:
        out[name] = _pct(ms[name][20:])  # the first calls warm caches (and jit's profiler)
        if name != "eager":
            out[name]["max_abs_diff_vs_eager"] = diff[name]
    out["speedup_p50_vs_eager"] = {
        k: out["eager"]["p50"] / out[k]["p50"] for k in preds if k != "eager"
    }
    return out


def bench_swap_build(cfg: Any, model: Any, n: int = 20) -> dict[str, Any]:
    """What a weights swap costs the inference service [ms]: decode the message, verify it and
    build the serving forward and its predictor (``numpy``), vs rebuilding the torch model
    (``torch``, what it did before)."""
    from mfrpinp.core.predictors import mfrpinp_predictor
    from mfrpinp.io.checkpoint import model_from_weights, model_to_weights
    from mfrpinp.io.weights import forward_from_weights
    from mfrpinp.schemas import Weights
    from mfrpinp.schemas.codec import decode, encode

    blob = encode(model_to_weights(model, cfg, version=1))
    builds = {
        "numpy": lambda: mfrpinp_predictor(forward_from_weights(decode(blob, Weights), cfg)),
        "torch": lambda: model_from_weights(decode(blob, Weights), cfg),
    }
    ms: dict[str, list[float]] = {k: [] for k in builds}
    for i in range(n):
        for name in list(builds) if i % 2 == 0 else list(reversed(builds)):
            t0 = time.perf_counter()
            builds[name]()
            ms[name].append((time.perf_counter() - t0) * 1e3)
    return {**{k: _pct(v) for k, v in ms.items()}, "message_bytes": len(blob)}


def bench_jacobian(cfg: Any, log: Any, n: int = 2000) -> dict[str, Any]:
    """F of the covariance predict alone [ms] on the log's states, interleaved: g2's analytic
    Jacobian (with its g2 step, as the estimator gets both) vs g2 plus central differences
    (what it was), and their largest difference relative to the largest entry."""
    from mfrpinp.core.kalman import numeric_jacobian
    from mfrpinp.core.physics import g2, g2_jacobian, g2_one

    robot, dt = cfg.robot, 1.0 / cfg.rates.wheels_hz
    eps = np.array([1e-5, 1e-5, 1e-6, 1e-5, 1e-5, 1e-6])
    ms: dict[str, list[float]] = {"analytic": [], "central": []}
    worst = 0.0
    rows = range(min(n, len(log.wheels.stamp_ns)))
    for i in rows:
        x, u = log.truth.state[i], log.wheels.omega[i]
        t0 = time.perf_counter()
        _, J = g2_jacobian(x, u, dt, robot)
        t1 = time.perf_counter()
        g2_one(x, u, dt, robot)
        Jn = numeric_jacobian(lambda X, u=u: g2(X, u, dt, robot), x, eps)
        t2 = time.perf_counter()
        ms["analytic"].append((t1 - t0) * 1e3)
        ms["central"].append((t2 - t1) * 1e3)
        worst = max(worst, float(np.abs(J - Jn).max() / max(np.abs(J).max(), 1e-12)))
    return {**{k: _pct(v) for k, v in ms.items()}, "max_rel_diff": worst}


def _briefly_trained(cfg: Any, samples: Any, stats: Any) -> Any:
    """MFR-PINP after 60 iterations at batch 256 (a few seconds): untrained weights would
    have the guard rails refuse every learned step, so the timed path would not be the
    learned one (the compute does not depend on the weights' values otherwise)."""
    from mfrpinp.core.model import Trainer

    t = Trainer(cfg.model, cfg.train.model_copy(update={"batch_size": 256}), stats)
    t.add(samples)
    for _ in range(60):
        t.step()
    return t.model.eval()


def bench_inference(seconds: float = 20.0) -> dict[str, Any]:
    from mfrpinp.core.baselines import dkf_predictor
    from mfrpinp.core.groundtruth import GroundTruthFuser
    from mfrpinp.core.predictors import eager_predictor, mfrpinp_predictor
    from mfrpinp.core.streams import merged_events

    cfg, log, s, mf, dk = _setup(seconds)
    w, tr = log.wheels, log.truth
    n = min(len(w.stamp_ns), int(seconds * cfg.rates.wheels_hz))
    out: dict[str, Any] = {}
    model = _briefly_trained(cfg, s, mf.model.stats())
    # The shipped path, the eager torch path (the ratio), and the shipped path with F by
    # central differences (inference.jacobian: central) to weigh the analytic Jacobian.
    central = cfg.model_copy(
        update={"inference": cfg.inference.model_copy(update={"jacobian": "central"})}
    )
    both = _interleaved_on_wheels(
        cfg,
        log,
        model,
        {
            "mfrpinp": mfrpinp_predictor(model),
            "mfrpinp_eager": eager_predictor(model),
            "mfrpinp_central_jacobian": mfrpinp_predictor(model),
        },
        int(w.stamp_ns[n - 1]),
        {"mfrpinp_central_jacobian": central},
    )
    for name in ("mfrpinp", "mfrpinp_eager", "mfrpinp_central_jacobian"):
        out[name] = both[name]
    out["on_wheels_eager_over_numpy"] = {
        q: both["mfrpinp_eager"][q] / both["mfrpinp"][q] for q in ("p50", "p99", "mean")
    }
    out["estimator_counters"] = both["counters"]["mfrpinp"]
    out["jacobian_ms"] = bench_jacobian(cfg, log)
    out["forward"] = bench_forward(cfg, model, s)
    out["weights_swap_build"] = bench_swap_build(cfg, model)
    # DKF: the same estimator (one recursion) around its forward.
    out["dkf"] = _pct(
        _estimator_steps(
            cfg, dk.model, w.stamp_ns[:n], w.omega[:n], tr.state[0], dkf_predictor(dk.model)
        )
    )
    lf = cfg.model_copy(
        update={"groundtruth": cfg.groundtruth.model_copy(update={"sources": ("wheels", "imu")})}
    )
    fu = GroundTruthFuser(lf)
    t_end = int(w.stamp_ns[n - 1])
    ms = []
    for ev in merged_events(log, ("wheels", "imu")):
        if ev.stamp_ns > t_end:
            break
        t0 = time.perf_counter()
        if ev.stream == "wheels":
            fu.feed_wheels(ev.stamp_ns, w.omega[ev.index])
        else:
            im = log.imu
            fu.feed_imu(ev.stamp_ns, im.gyro[ev.index], im.accel[ev.index], im.mag[ev.index])
        ms.append((time.perf_counter() - t0) * 1e3)
    out["ukf_lf_per_measurement"] = _pct(ms[2:])
    out["threads"] = 1
    return out


def bench_max_rate(seconds: float = 3.0) -> dict[str, Any]:
    """Highest wheel rate [Hz] the online estimator keeps up with (p99 compute < period)."""
    cfg, log, s, mf, _ = _setup(10.0)
    model = _briefly_trained(cfg, s, mf.model.stats())
    w, tr = log.wheels, log.truth
    tried: dict[str, float] = {}

    def keeps_up(rate: float) -> bool:
        n = max(int(seconds * rate), 200)
        reps = int(np.ceil(n / len(w.stamp_ns)))
        omega = np.tile(w.omega, (reps, 1))[:n]
        stamps = (np.arange(n) * (1e9 / rate)).astype(np.int64) + 1
        c = cfg.model_copy(
            update={"model": cfg.model.model_copy(update={"max_step_s": max(0.5, 2.0 / rate)})}
        )
        # Best of three runs: on a shared machine another process's burst would otherwise
        # decide the figure; the estimator's own capacity is what is asked for.
        p99 = min(
            float(np.percentile(_estimator_steps(c, model, stamps, omega, tr.state[0]), 99))
            for _ in range(3)
        )
        tried[f"{rate:.0f}"] = p99
        return p99 < 1e3 / rate

    lo, hi = 0.0, 50.0
    while keeps_up(hi) and hi < 20000:
        lo, hi = hi, hi * 2
    for _ in range(5):
        if lo == 0.0:
            break
        mid = 0.5 * (lo + hi)
        if keeps_up(mid):
            lo = mid
        else:
            hi = mid
    return {
        "sustained_hz": lo,
        "p99_ms_by_rate": tried,
        "method": "in-process, best-of-3 p99 step compute < period",
    }


def bench_train(seconds: float = 10.0) -> dict[str, Any]:
    cfg, _, s, mf, dk = _setup(60.0)
    mf.add(s)
    dk.add(s)
    out: dict[str, Any] = {"batch_size": cfg.train.batch_size, "threads": 1}
    for name, step in (("mfrpinp", mf.step), ("dkf", dk.step)):
        step()
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds or n < 3:
            step()
            n += 1
        out[f"{name}_iterations_per_s"] = n / (time.perf_counter() - t0)
    return out
