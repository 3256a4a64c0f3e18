"""The online estimator's outputs on a recorded run, held to what they were before the speed work
(issue 14): every optimisation of ``OnlineEstimator.on_wheels`` (feature ring, analytic
Jacobian, fewer allocations) must leave what it computes equal within 1e-9.

The reference ``fixtures/estimator_regression.npz`` was recorded with main's estimator (commit
5d3f923, before the optimisations) by ``python tests/test_estimator_regression.py --record``:
a tiny MFR-PINP trained briefly on a simulated log (its float32 weights are in the file, so the
test needs no torch and no training), driven by the sensors of a second simulated log through
HF updates, an HF denial, an IMU dropout, a non-finite wheel sample, a long step (0.3 s, still a
step), a gap (1 s: the recursion restarts), and a clock reset (stamps 14 s back), with and
without IMU features, and the physics filter without a model. Stamps, modes, the pattern of
None outputs and the counters must match exactly; every float within 1e-9 absolute with the
covariance predict's F by central differences (``inference.jacobian: central``, main's method).
With the analytic F (the default) F itself differs by the central differences' truncation
error (<= ~4e-10 relative); propagated, that moves the covariance by <= ~3e-9 and, where it
flips the last bit of a float32 model input, the learned mean by ~3e-8: held to 1e-7 there.
The learned variants are held to 1e-7 with either F: the estimator's step runs the fused
one-row forward (``mfrpinp.core.serving_fused``, its own parity test against torch), whose
float32 rounding differs from the recorded reference forward's by <= ~3e-8 in the outputs.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from mfrpinp.config import Config, ModelConfig
from mfrpinp.core.estimator import COUNTERS, OnlineEstimator
from mfrpinp.core.serving import NumpyMFRPINP
from mfrpinp.core.sim import simulate

REF = Path(__file__).parent / "fixtures" / "estimator_regression.npz"
ATOL = {"central": 1e-9, "analytic": 1e-7}
LEARNED_ATOL = 1e-7  # the fused forward's float32 rounding (module docstring)
# hide_own_residuals (a science change made after the recording) off, as the recorded run.
TINY = ModelConfig(
    context_len=4, hidden=16, heads=2, latent_dim=4, embed_layers=1, decoder_layers=2,
    hide_own_residuals=False,
)  # fmt: skip
VARIANTS = {"imu": {}, "no_imu": {"imu_features": False}}
FLOATS = ("mean", "std_raw", "prior", "cov", "hf_age_s", "gyro_bias", "drift_std")
SIZES = {"mean": 6, "std_raw": 6, "prior": 6, "cov": 36, "drift_std": 3}
S = 1_000_000_000


def _remap(t: int) -> int:
    """The recorded stamps: +0.3 s from 6 s on (a long step), +1 s more from 10 s on (a gap that
    restarts the recursion), and from 16 s on 14 s back (a clock reset)."""
    t = int(t)
    if t >= 6 * S:
        t += 3 * S // 10
    if t >= 10 * S + 3 * S // 10:
        t += S
    if t >= 17 * S + 3 * S // 10:
        t -= 14 * S
    return t


def _events(log) -> list[tuple[int, int, int, str]]:
    """(original stamp, kind order, row, kind): IMU, then wheels, then HF at equal stamps, HF
    states every 5th truth sample delivered 20 ms late, none in the denial 12–17 s, no IMU in
    7–7.4 s."""
    ev = []
    for i, t in enumerate(log.wheels.stamp_ns.tolist()):
        ev.append((t, 1, i, "w"))
    for i, t in enumerate(log.imu.stamp_ns.tolist()):
        if not 7 * S <= t < 7 * S + 4 * S // 10:
            ev.append((t, 0, i, "i"))
    for i, t in enumerate(log.truth.stamp_ns.tolist()):
        if i % 5 == 0 and not 12 * S <= t < 17 * S:
            ev.append((t + 20_000_000, 2, i, "h"))
    ev.sort()
    return ev


def run(cfg: Config, log, model: NumpyMFRPINP | None) -> dict[str, np.ndarray]:
    """Drive a fresh estimator over ``log``; every StepEstimate field stacked (NaN rows where
    ``on_wheels`` returned None)."""
    est = OnlineEstimator(cfg)
    if model is not None:
        est.set_model(model, 3)
    rows: dict[str, list] = {k: [] for k in (*FLOATS, "stamp_ns", "from_stamp_ns", "mode")}
    rows["none"] = []
    for t, _, i, kind in _events(log):
        if kind == "i":
            est.on_imu(_remap(t), log.imu.gyro[i], log.imu.accel[i])
        elif kind == "h":
            st = log.truth.stamp_ns[i]
            est.on_hf(_remap(st), log.truth.state[i])
        else:
            u = log.wheels.omega[i].copy()
            if i == 400:
                u[0] = np.nan
            out = est.on_wheels(_remap(t), u)
            rows["none"].append(out is None)
            if out is None:
                for k in FLOATS:
                    rows[k].append(np.full(SIZES.get(k, 1), np.nan))
                rows["stamp_ns"].append(-1)
                rows["from_stamp_ns"].append(-1)
                rows["mode"].append("")
                continue
            for k in FLOATS:
                v = getattr(out, k)
                rows[k].append(np.ravel(np.nan if v is None else np.asarray(v, dtype=float)))
            rows["stamp_ns"].append(out.stamp_ns)
            rows["from_stamp_ns"].append(out.from_stamp_ns)
            rows["mode"].append(out.mode)
    res = {k: np.stack(rows[k]) for k in FLOATS}
    res["stamp_ns"] = np.asarray(rows["stamp_ns"], dtype=np.int64)
    res["from_stamp_ns"] = np.asarray(rows["from_stamp_ns"], dtype=np.int64)
    res["mode"] = np.asarray(rows["mode"])
    res["none"] = np.asarray(rows["none"], dtype=bool)
    res["counters"] = np.asarray(json.dumps(est.counters, sort_keys=True))
    return res


def _config(variant: str | None, jacobian: str = "central") -> Config:
    mc = TINY if variant is None else TINY.model_copy(update=VARIANTS[variant])
    cfg = Config()
    # The bias window and the velocity floor (science changes made after the recording) are
    # off: this test holds the step's computation to the recorded run.
    inf = cfg.inference.model_copy(
        update={"jacobian": jacobian, "gyro_bias_window_s": 0.0, "hf_velocity_floor": False}
    )
    return cfg.model_copy(update={"model": mc, "inference": inf})


def _drive_log():
    return simulate(Config(), 24.0, seed=11)


def _record() -> None:
    """Train the tiny models and record the runs (needs torch; run on main's estimator)."""
    from mfrpinp.config import TrainConfig
    from mfrpinp.core import features as F  # noqa: N812
    from mfrpinp.core.feature_stats import FeatureStats
    from mfrpinp.core.model import Trainer

    train_log = simulate(Config(), 20.0, seed=5)
    drive = _drive_log()
    out: dict[str, np.ndarray] = {}
    for variant in VARIANTS:
        cfg = _config(variant)
        mc = cfg.model
        w, tr = train_log.wheels, train_log.truth
        imu = F.log_imu_features(w.stamp_ns, train_log.imu, mc.imu_age)
        s = F.samples_from_hf(w.stamp_ns, w.omega, tr.stamp_ns, tr.state, cfg.robot,
                              mc.context_len, 0.05, imu=imu)  # fmt: skip
        tc = TrainConfig(batch_size=256, freeze_every=5, seed=1, multistep_k=1)  # as recorded
        t = Trainer(mc, tc, FeatureStats.fit(s))
        t.add(s)
        for _ in range(60):
            t.step()
        sd = {k: v.detach().numpy().astype(np.float32) for k, v in t.model.state_dict().items()}
        for k, v in sd.items():
            out[f"{variant}/w/{k}"] = v
        res = run(cfg, drive, NumpyMFRPINP(mc, sd))
        for k, v in res.items():
            out[f"{variant}/{k}"] = v
    for k, v in run(_config(None), drive, None).items():
        out[f"physics/{k}"] = v
    np.savez_compressed(REF, **out)


@pytest.fixture(scope="module")
def ref():
    with np.load(REF, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def drive():
    return _drive_log()


def _model(ref, variant: str) -> NumpyMFRPINP:
    p = f"{variant}/w/"
    return NumpyMFRPINP(_config(variant).model, {k[len(p):]: v for k, v in ref.items()
                                                 if k.startswith(p)})  # fmt: skip


@pytest.mark.parametrize("jacobian", ["central", "analytic"])
@pytest.mark.parametrize("variant", [*VARIANTS, "physics"])
def test_on_wheels_outputs_equal_the_recorded_run(ref, drive, variant, jacobian):
    model = None if variant == "physics" else _model(ref, variant)
    got = run(_config(None if variant == "physics" else variant, jacobian), drive, model)
    want = {k[len(variant) + 1 :]: v for k, v in ref.items() if k.startswith(variant + "/")
            and "/w/" not in k}  # fmt: skip
    # The run exercises what it claims to (else the comparison proves little).
    counters = json.loads(str(want["counters"]))
    assert counters["restarts"] >= 1 and counters["clock_resets"] >= 1
    assert counters["reanchors"] > 100 and want["none"].sum() >= 2
    if variant != "physics":
        assert counters["learned"] > 500
    if variant == "imu":
        assert counters.get("imu_stale", 0) >= 1
    # The recording predates the IMU stream's own restart counter (the stream clock): the run's
    # IMU clock restarts once, with the wheels'; every recorded counter is held as it was, and
    # every counter the recording lacks (it predates all counters existing from the start) is 0.
    # The reasons why a step is not the model's came later still: with the guard rails'
    # refusals they add up to the recorded steps that were not learned (physics or refused as
    # non-finite), none of them for want of a model when one is set.
    got_counters = json.loads(str(got["counters"]))
    why = {k: got_counters.pop(k) for k in ("physics_no_model", "physics_filling",
                                            "physics_long_step")}  # fmt: skip
    not_learned = counters["steps"] - counters["learned"]
    assert sum(why.values()) + counters.get("model_rejected", 0) == not_learned, why
    assert (why["physics_no_model"] == 0) == (model is not None), why
    want_counters = {**dict.fromkeys(COUNTERS, 0), **counters, "imu_clock_resets": 1}
    for k in why:
        del want_counters[k]
    assert got_counters == want_counters
    for k in ("none", "stamp_ns", "from_stamp_ns", "mode"):
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    atol = ATOL[jacobian] if variant == "physics" else max(ATOL[jacobian], LEARNED_ATOL)
    for k in FLOATS:
        np.testing.assert_allclose(got[k], want[k], rtol=0, atol=atol, err_msg=k)


if __name__ == "__main__":
    if "--record" in sys.argv:
        _record()
        print(f"recorded {REF}")
