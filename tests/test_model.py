"""The MFR-PINP model: shapes, σ floor, fusion, frozen decoder, leakage, training, checkpoints."""

from __future__ import annotations

import csv
import dataclasses
import json
import pickle

import numpy as np
import pytest
import torch

from mfrpinp.config import Config, ModelConfig, TrainConfig
from mfrpinp.core import features as F  # noqa: N812
from mfrpinp.core.feature_stats import FeatureStats
from mfrpinp.core.model import MFRPINP, Trainer, evaluate, physics_baselines, to_tensors
from mfrpinp.core.model.networks import LossParts
from mfrpinp.core.sim import simulate
from mfrpinp.io.checkpoint import (
    META_FILE,
    WEIGHTS_FILE,
    CheckpointError,
    load_checkpoint,
    model_from_weights,
    model_to_weights,
    save_checkpoint,
)

TINY = ModelConfig(
    context_len=4, hidden=16, heads=2, latent_dim=4, embed_layers=1, decoder_layers=1
)
SMALL_TRAIN = TrainConfig(batch_size=256, freeze_every=3, seed=3)


def _cfg(model: ModelConfig = TINY, **train: object) -> Config:
    return Config(model=model, train=SMALL_TRAIN.model_copy(update=train))


@pytest.fixture(scope="module")
def log():
    return simulate(Config(), 30.0, seed=11)


def _samples(log, n: int = TINY.context_len) -> F.Samples:
    w, tr = log.wheels, log.truth
    imu = F.log_imu_features(w.stamp_ns, log.imu, TINY.imu_age)
    return F.samples_from_hf(
        w.stamp_ns, w.omega, tr.stamp_ns, tr.state, Config().robot, n, 0.05, imu=imu
    )


@pytest.fixture(scope="module")
def samples(log):
    return _samples(log)


@pytest.fixture(scope="module")
def stats(samples):
    return FeatureStats.fit(samples)


def _rest(p: LossParts) -> list[torch.Tensor]:
    return [getattr(p, f.name) for f in dataclasses.fields(p)][1:]


def _model(stats, cfg: ModelConfig = TINY, seed: int = 0) -> MFRPINP:
    torch.manual_seed(seed)
    return MFRPINP(cfg, stats)


# -- shapes, σ, fusion -----------------------------------------------------------------------


@pytest.mark.parametrize("n_ctx", [1, 4])
@pytest.mark.parametrize("batch", [1, 7])
def test_shapes_dtypes_and_positive_sigma(log, n_ctx, batch):
    s = _samples(log, n_ctx).select(slice(0, batch))
    cfg = TINY.model_copy(update={"context_len": n_ctx})
    model = _model(FeatureStats.fit(_samples(log, n_ctx)), cfg)
    b = to_tensors(s)
    p = model.predict(b)
    for name in ("mu_low", "sigma_low", "mu_res", "sigma_res", "mu", "var", "sigma"):
        t = getattr(p, name)
        assert t.shape == (batch, 6) and t.dtype == torch.float32, name
        assert torch.isfinite(t).all(), name
    assert (p.sigma_low > 0).all() and (p.sigma_res > 0).all() and (p.sigma > 0).all()
    parts = model.loss(b, torch.Generator().manual_seed(0))
    assert parts.loss.shape == () and torch.isfinite(parts.loss)


def test_fusion_is_exactly_the_sum(samples, stats):
    p = _model(stats).predict(to_tensors(samples.select(slice(0, 64))))
    assert torch.equal(p.mu, p.mu_low + p.mu_res)
    assert torch.equal(p.var, p.sigma_low**2 + p.sigma_res**2)
    assert torch.equal(p.sigma, torch.sqrt(p.var))


def test_sigma_is_floored_even_for_extreme_raw_outputs(samples, stats):
    model = _model(stats)
    with torch.no_grad():
        for dec in (model.low.decoder, model.res.decoder):
            dec[-1].weight.zero_()
            dec[-1].bias.fill_(-1e4)
    p = model.predict(to_tensors(samples.select(slice(0, 32))))
    floor = TINY.sigma_floor * torch.as_tensor(stats.out_scale, dtype=torch.float32)
    for sig in (p.sigma_low, p.sigma_res):
        assert torch.all(sig >= floor * (1 - 1e-6))
        assert torch.allclose(sig, floor.expand_as(sig))


def test_every_parameter_gets_a_gradient(samples, stats):
    model = _model(stats)
    model.loss(
        to_tensors(samples.select(slice(0, 128))), torch.Generator().manual_seed(1)
    ).loss.backward()
    for name, p in model.named_parameters():
        if p.requires_grad:
            assert p.grad is not None and p.grad.abs().sum() > 0, name
        else:
            assert name.startswith("frozen_decoder.") and p.grad is None, name


def test_frozen_decoder_changes_only_on_refresh(samples, stats):
    t = Trainer(TINY, SMALL_TRAIN, stats)
    t.add(samples)

    def frozen():
        return [p.detach().clone() for p in t.model.frozen_decoder.parameters()]

    def live():
        return [p.detach().clone() for p in t.model.low.decoder.parameters()]

    f0 = frozen()
    for it in (1, 2):
        rec = t.step()
        assert not rec.refreshed and rec.iteration == it
        assert all(torch.equal(a, b) for a, b in zip(frozen(), f0, strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(live(), f0, strict=True))
    assert t.step().refreshed  # iteration 3 = freeze_every
    assert all(torch.equal(a, b) for a, b in zip(frozen(), live(), strict=True))
    assert t.counters["refreshes"] == 1


# -- leakage -----------------------------------------------------------------------------


def test_no_future_leakage_in_model_output(log, samples, stats):
    """The trained model's estimate for k+1 is bit-identical whatever happens after t_k."""
    t = Trainer(TINY, SMALL_TRAIN, stats)
    t.add(samples)
    for _ in range(5):
        t.step()
    model = t.model.eval()
    w, tr = log.wheels, log.truth
    rng = np.random.default_rng(2)
    for k in (TINY.context_len + 3, 700):
        omega, hf = w.omega.copy(), tr.state.copy()
        omega[w.stamp_ns > w.stamp_ns[k]] = rng.normal(scale=30.0, size=omega[k + 1 :].shape)
        hf[tr.stamp_ns > w.stamp_ns[k]] = rng.normal(scale=30.0, size=hf[k + 1 :].shape)
        gyro = log.imu.gyro[:, 2].copy()
        later = log.imu.stamp_ns > w.stamp_ns[k]
        gyro[later] = rng.normal(scale=30.0, size=int(later.sum()))
        imu = F.align_imu(w.stamp_ns, log.imu.stamp_ns, gyro, log.imu.accel[:, :2], 0.1)
        pert = F.samples_from_hf(
            w.stamp_ns, omega, tr.stamp_ns, hf, Config().robot, 4, 0.05, imu=imu
        )
        rows_a, rows_b = samples.index <= k, pert.index <= k
        a, b = to_tensors(samples.select(rows_a)), to_tensors(pert.select(rows_b))
        b["label"] = torch.full_like(b["label"], 1e6)  # predict must never read the label
        pa, pb = model.predict(a), model.predict(b)
        for name in ("mu", "sigma", "mu_low", "sigma_low"):
            assert torch.equal(getattr(pa, name)[-1], getattr(pb, name)[-1]), name
        # ...while the sample after k (whose inputs include t_{k+1}) does change.
        nxt_a = samples.select(samples.index == k + 1)
        nxt_b = pert.select(pert.index == k + 1)
        assert not torch.equal(
            model.predict(to_tensors(nxt_a)).mu, model.predict(to_tensors(nxt_b)).mu
        )


# -- training ----------------------------------------------------------------------------


def test_training_beats_physics_baselines_on_held_out_data():
    cfg = Config()
    sim = simulate(cfg, 300.0, seed=1)
    mc = ModelConfig(context_len=5, hidden=32, heads=2, latent_dim=8)
    w, tr = sim.wheels, sim.truth
    imu = F.log_imu_features(w.stamp_ns, sim.imu, mc.imu_age)
    s = F.samples_from_hf(w.stamp_ns, w.omega, tr.stamp_ns, tr.state, cfg.robot, 5, 0.05, imu=imu)
    train, held = F.split_heldout(s, 0.2)
    t = Trainer(mc, TrainConfig(batch_size=1000, seed=0), FeatureStats.fit(train))
    t.add(train)
    m0 = t.evaluate(held)
    for _ in range(300):
        t.step()
    m = t.evaluate(held)
    base = physics_baselines(cfg.robot, held, train)
    assert t.counters["skipped"] == 0
    # Held-out one-step RMSE: far below g1 dead reckoning and clearly below g2.
    assert m.rmse <= 0.5 * base["g1"]["rmse"], (m.rmse, base)
    assert m.rmse <= 0.7 * base["g2"]["rmse"], (m.rmse, base)
    # ...and training itself helped, in accuracy and in the calibration of σ.
    assert m.rmse <= 0.8 * m0.rmse, (m0.rmse, m.rmse)
    assert m.nll <= m0.nll - 3.0, (m0.nll, m.nll)
    assert m.nll < base["g2"]["nll"]
    assert len(m.rmse_per_state) == 6 and all(np.isfinite(m.nll_per_state))


def test_same_seed_same_curve_other_seed_other_curve(samples, stats):
    def run(seed):
        t = Trainer(TINY, SMALL_TRAIN, stats, seed=seed)
        t.add(samples)
        losses = [t.step().loss for _ in range(6)]
        return losses, [p.detach().clone() for p in t.model.parameters()]

    (l1, w1), (l2, w2), (l3, _) = run(4), run(4), run(5)
    assert l1 == l2
    assert all(torch.equal(a, b) for a, b in zip(w1, w2, strict=True))
    assert l1 != l3


def test_nan_batch_is_refused_and_never_trained_on(samples, stats):
    t = Trainer(TINY, SMALL_TRAIN, stats)
    arrs = samples.select(slice(0, 50)).arrays()
    arrs["ctx_res"] = arrs["ctx_res"].copy()
    arrs["ctx_res"][10, 0, 0] = np.nan
    bad = F.Samples(**arrs)
    before = [p.detach().clone() for p in t.model.parameters()]
    with pytest.raises(ValueError, match="non-finite value in samples.ctx_res"):
        t.add(bad)
    with pytest.raises(ValueError, match="non-finite"):
        t.step(bad)
    assert len(t.buffer) == 0 and t.counters["iteration"] == 0
    assert all(torch.equal(a, b) for a, b in zip(before, t.model.parameters(), strict=True))


def test_nonfinite_loss_or_gradient_skips_the_step(samples, stats, monkeypatch):
    t = Trainer(TINY, SMALL_TRAIN, stats)
    t.add(samples)
    t.step()
    before = [p.detach().clone() for p in t.model.trainable()]
    adam_before = {k: v.clone() for k, v in t.optimizer_arrays().items()}
    # Through the model interface: the loop trains on whatever ``model.loss`` returns.
    real = t.model.loss

    def inf_loss(batch, generator=None, low=None):
        p = real(batch, generator, low)
        return LossParts(p.loss * float("inf"), *_rest(p))

    monkeypatch.setattr(t.model, "loss", inf_loss)
    rec = t.step()
    assert rec.skipped and np.isnan(rec.loss) and t.counters["skipped"] == 1
    assert all(np.isnan(v) for v in rec.terms.values()) and len(rec.terms) == 4

    def nan_grad(batch, generator=None, low=None):
        p = real(batch, generator, low)
        w = t.model.res.decoder[0].weight
        return LossParts(p.loss + (w * float("nan")).sum() * 0.0, *_rest(p))

    monkeypatch.setattr(t.model, "loss", nan_grad)
    assert t.step().skipped and t.counters["skipped"] == 2
    assert all(torch.equal(a, b) for a, b in zip(before, t.model.trainable(), strict=True))
    after = t.optimizer_arrays()
    assert all(torch.equal(adam_before[k], after[k]) for k in adam_before)
    monkeypatch.setattr(t.model, "loss", real)
    rec = t.step()
    assert not rec.skipped and t.counters["iteration"] == 4
    assert not all(torch.equal(a, b) for a, b in zip(before, t.model.trainable(), strict=True))


# -- checkpoints -------------------------------------------------------------------------


@pytest.fixture
def no_pickle(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("unpickling attempted")

    for name in ("load", "loads", "Unpickler"):
        monkeypatch.setattr(pickle, name, boom)
    monkeypatch.setattr(torch, "load", boom)


@pytest.fixture
def trained(samples, stats):
    t = Trainer(TINY, SMALL_TRAIN, stats)
    t.add(samples)
    for _ in range(4):
        t.step()
    return t


def test_checkpoint_round_trip_identical_outputs(tmp_path, trained, samples, no_pickle):
    cfg = _cfg()
    save_checkpoint(
        tmp_path / "ck", trained.model, cfg, trained.counters, trained.optimizer_arrays()
    )
    ck = load_checkpoint(tmp_path / "ck", cfg)
    b = to_tensors(samples.select(slice(0, 100)))
    trained.model.eval()
    pa, pb = trained.model.predict(b), ck.model.predict(b)
    for name in ("mu", "sigma", "mu_low", "sigma_low", "mu_res", "sigma_res"):
        assert torch.equal(getattr(pa, name), getattr(pb, name)), name
    for p_a, p_b in zip(
        trained.model.frozen_decoder.parameters(), ck.model.frozen_decoder.parameters(), strict=True
    ):
        assert torch.equal(p_a, p_b)
    assert ck.meta["counters"]["iteration"] == 4
    assert ck.meta["fingerprint"] == cfg.fingerprint("robot", "model")
    np.testing.assert_allclose(
        ck.meta["feature_stats"]["out_scale"], trained.model.stats().out_scale
    )
    # The optimiser state comes back too: a resumed trainer takes the very same next step.
    resumed = Trainer(TINY, SMALL_TRAIN, model=ck.model.train(), seed=99)
    resumed.load_optimizer_arrays(ck.optimizer)
    ref = trained.optimizer_arrays()
    assert all(torch.equal(ref[k], v) for k, v in resumed.optimizer_arrays().items())


def test_checkpoint_rejects_tampering_and_mismatch(tmp_path, trained):
    cfg = _cfg()
    d = save_checkpoint(tmp_path / "ck", trained.model, cfg)
    # Another robot (or architecture) → refused.
    other = Config(model=TINY, robot=cfg.robot.model_copy(update={"m": 12.0}))
    with pytest.raises(CheckpointError, match="fingerprint"):
        load_checkpoint(d, other)
    # A flipped byte in the weights → hash mismatch.
    w = d / WEIGHTS_FILE
    blob = bytearray(w.read_bytes())
    blob[-3] ^= 0xFF
    w.write_bytes(bytes(blob))
    with pytest.raises(CheckpointError, match="SHA-256"):
        load_checkpoint(d, cfg)
    # Edited metadata: fingerprint no longer matches the recorded sections.
    d = save_checkpoint(tmp_path / "ck2", trained.model, cfg)
    meta = json.loads((d / META_FILE).read_text())
    meta["model_config"]["hidden"] = 32
    (d / META_FILE).write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="edited"):
        load_checkpoint(d)
    # ...and a consistent-looking edit is still caught by the tensor shapes.
    meta["fingerprint"] = Config(model=ModelConfig(**meta["model_config"])).fingerprint(
        "robot", "model"
    )
    (d / META_FILE).write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="architecture needs"):
        load_checkpoint(d)
    (d / META_FILE).write_text("{not json")
    with pytest.raises(CheckpointError, match="unreadable"):
        load_checkpoint(d)
    with pytest.raises(CheckpointError, match="not a checkpoint"):
        load_checkpoint(tmp_path / "nothing-here")


def test_weights_message_round_trip(trained, samples, no_pickle):
    from mfrpinp.schemas import Weights
    from mfrpinp.schemas.codec import decode, encode

    cfg = _cfg()
    msg = model_to_weights(trained.model, cfg, version=7)
    assert msg.verify_hash() and msg.fingerprint == cfg.fingerprint("robot", "model")
    assert all(a.dtype == "float32" for a in msg.arrays.values())
    back = model_from_weights(decode(encode(msg), Weights), cfg)
    b = to_tensors(samples.select(slice(0, 50)))
    trained.model.eval()
    assert torch.equal(trained.model.predict(b).mu, back.predict(b).mu)
    with pytest.raises(CheckpointError, match="fingerprint"):
        model_from_weights(msg, Config(model=TINY.model_copy(update={"sigma_floor": 0.2})))


def test_held_out_metrics_follow_the_paper_formulas(trained, samples):
    held = samples.select(slice(0, 300))
    m = evaluate(trained.model, held)
    from mfrpinp.core.model import predict_states

    p = predict_states(trained.model, held)
    e = F.state_error(p["mu"], held.label_state())
    assert m.rmse == pytest.approx(float(np.sqrt(np.mean(np.sum(e**2, 1)))))
    nll = np.mean(np.sum(np.log(2 * np.pi * p["sigma"] ** 2) + e**2 / p["sigma"] ** 2, 1)) / 2
    assert m.nll == pytest.approx(float(nll))
    assert sum(m.nll_per_state) == pytest.approx(m.nll)


# -- CLI ---------------------------------------------------------------------------------


@pytest.mark.slow
def test_train_cli_writes_checkpoint_curves_and_plots(tmp_path):
    from typer.testing import CliRunner

    from mfrpinp.cli import app
    from mfrpinp.io.simlog import save_log

    log_path = save_log(simulate(Config(), 40.0, seed=2), tmp_path / "sim.npz")
    sets = [
        "model.context_len=3",
        "model.hidden=16",
        "model.heads=2",
        "model.latent_dim=4",
        "train.batch_size=200",
        "train.eval_every=5",
    ]
    args = ["train", "--log", str(log_path), "--out", str(tmp_path / "run"), "--iterations", "12"]
    args += ["--seed", "1", "--hf", "truth", "--no-progress"]
    for s in sets:
        args += ["--set", s]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    out = tmp_path / "run"
    with (out / "curves.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["iteration"]) for r in rows] == list(range(13))
    evals = [int(r["iteration"]) for r in rows if r["heldout_rmse"]]
    assert evals == [0, 5, 10, 12]
    assert all(float(r["loss"]) == float(r["loss"]) for r in rows[1:])  # finite, logged each it
    for png in ("rmse.png", "nll.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    cfg = Config(
        model=ModelConfig(context_len=3, hidden=16, heads=2, latent_dim=4),
    )
    ck = load_checkpoint(out / "checkpoint", cfg)
    assert ck.meta["counters"]["iteration"] == 12
    summary = json.loads((out / "summary.json").read_text())
    assert summary["logs"][0]["hf_source"] == "truth"
    assert summary["final"]["rmse"] == pytest.approx(float(rows[-1]["heldout_rmse"]), rel=1e-6)
    assert "RMSE" in res.output


def test_train_cli_without_hf_states_fails_clearly(tmp_path):
    from typer.testing import CliRunner

    from mfrpinp.cli import app
    from mfrpinp.io.simlog import save_log

    sl = dataclasses.replace(simulate(Config(), 5.0, seed=2), truth=None)
    p = save_log(sl, tmp_path / "no-truth.npz")
    res = CliRunner().invoke(
        app, ["train", "--log", str(p), "--out", str(tmp_path / "o"), "--hf", "truth"]
    )
    assert res.exit_code == 2
    assert "no high-fidelity states" in res.output


def test_hf_source_is_the_ground_truth_filter_unless_truth_is_asked_for():
    from mfrpinp.core import log_samples
    from mfrpinp.core.groundtruth import fuse_log

    sl = simulate(Config(), 3.0, seed=4)
    stamp, state, src = log_samples.hf_states(sl, Config(), "auto")
    fused = fuse_log(sl, Config())
    assert src == "ukf" and np.array_equal(state, fused.state)
    assert np.array_equal(stamp, fused.stamp_ns)
    assert log_samples.hf_states(sl, Config(), "ukf")[2] == "ukf"
    stamp, state, src = log_samples.hf_states(sl, Config(), "truth")
    assert src == "truth" and np.array_equal(state, sl.truth.state)


def test_physics_gains_have_their_own_learning_rate(stats):
    t = Trainer(TINY, SMALL_TRAIN.model_copy(update={"gain_lr": 0.05}), stats)
    groups = t.optimizer.param_groups
    assert len(groups) == 2
    gains = {id(p) for p in t.model.gain_parameters()}
    assert {id(p) for p in groups[1]["params"]} == gains and len(gains) == 3  # α, β, γ
    assert groups[1]["lr"] == 0.05 and groups[1]["weight_decay"] == 0.0
    assert groups[0]["lr"] == SMALL_TRAIN.lr and not gains & {id(p) for p in groups[0]["params"]}
    n_all = len(t.model.trainable())
    assert len(groups[0]["params"]) + len(groups[1]["params"]) == n_all


# -- LF and HF replay buffers (Algorithm 1's D_rb^low, D_rb^high) ----------------------------


def _lf_samples(log, samples: F.Samples) -> F.Samples:
    """LF samples anchored on a perturbed trajectory (as inference estimates would be)."""
    w, tr = log.wheels, log.truth
    anchors, valid = F.align_states(w.stamp_ns, tr.stamp_ns, tr.state, 0.05)
    drifted = anchors + np.array([0.3, -0.2, 0.1, 0.05, 0.0, 0.02])
    nan = np.full_like(drifted, np.nan)
    return F.build_samples(
        w.stamp_ns, w.omega, drifted, valid, Config().robot, samples.context_len,
        labels=nan, label_valid=np.zeros(len(valid), dtype=bool),
    )  # fmt: skip


def test_lf_batch_carries_the_lf_elbo_and_hf_batch_the_residual(log, samples, stats):
    model = _model(stats)
    hf = to_tensors(samples.select(slice(0, 64)))
    lf_a = to_tensors(_lf_samples(log, samples).select(slice(0, 64)))
    lf_b = to_tensors(_lf_samples(log, samples).select(slice(200, 300)))
    g = torch.Generator
    base = model.loss(hf, g().manual_seed(1))
    a = model.loss(hf, g().manual_seed(1), lf_a)
    b = model.loss(hf, g().manual_seed(1), lf_b)
    # The residual ELBO depends on the HF batch only (same latent draws come first) ...
    assert torch.equal(a.loglik_res, base.loglik_res) and torch.equal(b.loglik_res, a.loglik_res)
    # ... the LF ELBO on the LF batch (which may have another size).
    assert not torch.equal(a.loglik_low, base.loglik_low)
    assert not torch.equal(a.loglik_low, b.loglik_low)
    # The LF batch's gradient reaches the LF NP.
    model.zero_grad()
    model.loss(hf, g().manual_seed(1), lf_a).loss.backward()
    ga = model.low.decoder[0].weight.grad.clone()
    model.zero_grad()
    model.loss(hf, g().manual_seed(1), lf_b).loss.backward()
    assert not torch.equal(ga, model.low.decoder[0].weight.grad)


def test_trainer_keeps_two_fifo_buffers_and_draws_lf_batches(log, samples, stats):
    cap = 300
    t = Trainer(TINY, SMALL_TRAIN.model_copy(update={"buffer_size": cap}), stats, seed=2)
    t.add(samples)
    lf = _lf_samples(log, samples)
    t.add_lf(lf)
    assert len(t.buffer) == cap and len(t.lf_buffer) == cap  # FIFO: the newest cap rows
    assert t.counters["lf_samples_added"] == len(lf)
    newest = torch.as_tensor(lf.anchor[-cap:], dtype=torch.float64)
    assert torch.equal(t.lf_buffer.rows()["anchor"], newest)
    assert not bool(t.lf_buffer.rows()["has_label"].any())  # labels are never kept for LF
    with_lf = [t.step().loss for _ in range(3)]
    t2 = Trainer(TINY, SMALL_TRAIN.model_copy(update={"buffer_size": cap}), stats, seed=2)
    t2.add(samples)
    without = [t2.step().loss for _ in range(3)]
    assert all(np.isfinite(with_lf)) and with_lf != without
    bad = Trainer(TINY.model_copy(update={"lf_target": "hf"}), SMALL_TRAIN, stats)
    with pytest.raises(ValueError, match="lf_target"):
        bad.add_lf(lf)


# -- a late or missing IMU sample ------------------------------------------------------------


def _imu_hidden_at_target(s: F.Samples) -> F.Samples:
    a = s.arrays()
    a["tgt_x"] = a["tgt_x"].copy()
    a["tgt_x"][:, F.X_DIM - F.IMU_DIM :] = 0.0  # what FeatureStream gives with no fresh IMU
    return F.Samples(**a)


def test_a_stale_imu_sample_does_not_blow_up_the_prediction(log):
    """Logs with a healthy IMU have the fresh flag always 1; normalised by its data std (the
    1e-6 floor) one stale sample online would enter the network as -1e6 (seen: error 120 vs
    0.002). The flag is normalised to ±1, and IMU dropout in training shows the model the
    stale case: with the target's IMU hidden, held-out predictions stay better than g2's."""
    s = _samples(log)
    train, held = F.split_heldout(s, 0.2)
    stats = FeatureStats.fit(train)
    assert stats.x_mean[-1] == 0.5 and stats.x_std[-1] == 0.5  # flag 1 -> +1, 0 -> -1
    t = Trainer(TINY, SMALL_TRAIN, stats)
    t.add(train)
    for _ in range(60):
        t.step()
    base = physics_baselines(Config().robot, held, train)
    fresh, stale = evaluate(t.model, held), evaluate(t.model, _imu_hidden_at_target(held))
    assert stale.rmse < base["g2"]["rmse"], (stale.rmse, fresh.rmse, base["g2"]["rmse"])


def test_a_log_with_perfectly_regular_steps_does_not_make_a_late_step_blow_up(samples):
    """Stamps exactly on a fixed grid (std 0): a doubled step online enters the network at
    ~10, not at the 1e-6 floor's 2e4."""
    a = samples.arrays()
    a["ctx_x"], a["tgt_x"] = a["ctx_x"].copy(), a["tgt_x"].copy()
    a["ctx_x"][..., 2] = a["tgt_x"][:, 2] = 0.02
    regular = F.Samples(**a)
    stats = FeatureStats.fit(regular)
    assert stats.x_std[2] >= 0.002
    late = to_tensors(regular.select(slice(0, 4)))
    late["tgt_x"][:, 2] = 0.04
    xt = _model(stats).standardised_inputs(late)["xt"]
    assert float(xt[:, 2].abs().max()) <= 10.0 + 1e-6


def test_imu_dropout_hides_whole_points_and_nothing_else(samples):
    from mfrpinp.core.model.trainer import hide_imu

    b = to_tensors(samples)
    before = {k: v.clone() for k, v in b.items()}
    out = hide_imu(b, 0.3, torch.Generator().manual_seed(0)).as_dict()
    assert all(torch.equal(b[k], before[k]) for k in b)  # the input batch is untouched
    imu = slice(F.X_DIM - F.IMU_DIM, None)
    for key in ("tgt_x", "ctx_x"):
        x, y = before[key], out[key]
        assert torch.equal(x[..., : F.X_DIM - F.IMU_DIM], y[..., : F.X_DIM - F.IMU_DIM])
        hidden = (y[..., imu] == 0).all(-1)
        kept = (y[..., imu] == x[..., imu]).all(-1)
        assert bool((hidden | kept).all())  # a point loses all of its IMU features or none
        frac = float(hidden.double().mean())
        assert 0.2 < frac < 0.4, (key, frac)
    same = hide_imu(b, 0.0, torch.Generator().manual_seed(0)).as_dict()
    assert all(torch.equal(same[k], before[k]) for k in b)


def test_persistence_dropout_hides_the_term_in_a_share_of_rows(samples):
    from mfrpinp.core.model.trainer import hide_persistence

    b = to_tensors(samples)
    before = {k: v.clone() for k, v in b.items()}
    out = hide_persistence(b, 0.3, torch.Generator().manual_seed(0)).as_dict()
    assert all(torch.equal(b[k], before[k]) for k in b)  # the input batch is untouched
    assert all(torch.equal(out[k], b[k]) for k in b if k != "residual_observed")
    obs = out["residual_observed"]
    assert set(obs.unique().tolist()) <= {0.0, 1.0}
    assert 0.2 < float((obs == 0).double().mean()) < 0.4
    # A row already unobserved (a recursion sample) stays so.
    b["residual_observed"][:10] = 0
    assert not bool(hide_persistence(b, 0.0, torch.Generator()).residual_observed[:10].any())


def test_with_full_persistence_dropout_beta_gets_no_gradient(samples, stats):
    """β is trained only on rows where the term is in: with every row hidden it stays at its
    initial 0; with none hidden it moves."""
    moved = {}
    for p in (1.0, 0.0):
        torch.manual_seed(0)
        # The multi-step chains (their own persistence setting) are off: this is the dropout's.
        tc = SMALL_TRAIN.model_copy(update={"persistence_dropout": p, "multistep_k": 1})
        t = Trainer(TINY, tc, stats)
        t.buffer.add(samples)
        for _ in range(5):
            t.step()
        moved[p] = float(t.model.res.persist.detach().abs().max())
    assert moved[1.0] == 0.0
    assert moved[0.0] > 0.0


@pytest.mark.parametrize("hide", [True, False])
def test_own_residuals_are_hidden_inside_a_recursion(samples, stats, hide):
    """With ``hide_own_residuals`` a row whose newest residual is not observed does not depend
    on its residual context (it would be the model's own corrections), in the torch model and
    in the numpy serving forward alike; an observed row does. Off, both depend on it."""
    from mfrpinp.core.model.trainer import predict_states
    from mfrpinp.core.serving import NumpyMFRPINP

    cfg = TINY.model_copy(update={"hide_own_residuals": hide})
    model = _model(stats, cfg)
    model.eval()
    s = samples.select(slice(0, 64))
    noisy = dataclasses.replace(s, ctx_res=s.ctx_res + np.random.default_rng(0).normal(
        0, 0.05, s.ctx_res.shape))  # fmt: skip
    fwd = NumpyMFRPINP(cfg, {k: v.detach().numpy() for k, v in model.state_dict().items()})
    for observed in (True, False):
        obs = np.full(len(s), observed)
        a = predict_states(model, s, residual_observed=obs)["mu"]
        b = predict_states(model, noisy, residual_observed=obs)["mu"]
        na, nb = fwd.predict(s, obs).mu, fwd.predict(noisy, obs).mu
        independent = hide and not observed
        assert np.array_equal(a, b) == independent
        assert np.array_equal(na, nb) == independent


@pytest.mark.parametrize("self_attention", [True, False])
def test_batch_first_attention_is_torchs_multihead_attention(self_attention):
    """The model's :class:`Attention` (a faster batch-first forward) holds the same parameters
    under the same names as ``nn.MultiheadAttention(batch_first=True)`` — checkpoints, wire
    weights and the numpy serving forward read them by name — and computes the same outputs
    and gradients, for self-attention (one packed projection) and cross-attention."""
    from mfrpinp.core.model.layers import Attention

    torch.manual_seed(3)
    ref = torch.nn.MultiheadAttention(32, 4, batch_first=True)
    mine = Attention(32, 4)
    assert list(mine.state_dict()) == list(ref.state_dict())
    mine.load_state_dict(ref.state_dict())
    kv = torch.randn(7, 9, 32, requires_grad=True)
    q = kv if self_attention else torch.randn(7, 1, 32, requires_grad=True)
    grads = []
    for m in (ref, mine):
        m.zero_grad()
        out, _ = m(q, kv, kv, need_weights=False)
        (out.square().sum()).backward()
        grads.append([p.grad.clone() for p in m.parameters()])
        assert out.shape == q.shape
    want, _ = ref(q, kv, kv, need_weights=False)
    got, none = mine(q, kv, kv)
    assert none is None
    torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
    for g_ref, g_mine in zip(*grads, strict=True):
        torch.testing.assert_close(g_mine, g_ref, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="no attention weights"):
        mine(q, kv, kv, need_weights=True)


def test_an_untrained_model_is_exactly_the_g2_prior(samples, stats):
    # train.zero_init_corrections: the decoders' mean corrections start at 0, so the fused mean
    # of a fresh model is g2's step (random initial corrections made it worse than g2 there).
    base = physics_baselines(Config().robot, samples)["g2"]
    fresh = Trainer(TINY, SMALL_TRAIN, stats).evaluate(samples)
    assert fresh.rmse == pytest.approx(base["rmse"], rel=1e-4)
    np.testing.assert_allclose(fresh.rmse_per_state, base["rmse_per_state"], rtol=1e-3, atol=1e-9)
    random_start = TrainConfig(**{**SMALL_TRAIN.model_dump(), "zero_init_corrections": False})
    other = Trainer(TINY, random_start, stats).evaluate(samples)
    assert abs(other.rmse - base["rmse"]) > 0.01 * base["rmse"]
    # ...and it learns from there: the zeroed rows get gradients through the hidden layers.
    t = Trainer(TINY, SMALL_TRAIN, stats)
    t.add(samples)
    for _ in range(5):
        t.step()
    assert float(t.model.res.decoder[-1].weight[:6].detach().abs().sum()) > 0
