"""One model interface, one training loop: MFR-PINP and the DKF are both a ``StateModel``,
trained by the same loop (IMU dropout, non-finite skip and restore), predicted and scored by the
same functions into the same types."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from sim_data import heldout_split

from mfrpinp.config import DkfConfig, ModelConfig, TrainConfig
from mfrpinp.core import features as F  # noqa: N812
from mfrpinp.core.baselines import DeepKalmanFilter, DkfTrainer, dkf_predictor
from mfrpinp.core.model import (
    MFRPINP,
    Batch,
    LossTerms,
    Metrics,
    OneStep,
    StateModel,
    StepRecord,
    Trainer,
    TrainingLoop,
    evaluate,
    predict_states,
    to_tensors,
)
from mfrpinp.core.stats import paper_rmse

CTX = 4
TINY = ModelConfig(
    context_len=CTX, hidden=16, heads=2, latent_dim=4, embed_layers=1, decoder_layers=1
)
SMALL_DKF = DkfConfig(d_model=16, heads=2, layers=1, ff=32)
TRAIN = TrainConfig(batch_size=128, seed=4)
IMU = slice(F.X_DIM - F.IMU_DIM, None)  # [g_z, a_x, a_y, flag] of ctx_x / tgt_x


@pytest.fixture(scope="module")
def data():
    """Samples with IMU features (the flag is 1 wherever a fresh IMU sample was there), split."""
    torch.set_num_threads(1)
    return heldout_split(20.0, seed=8, ctx=CTX, imu_age=TINY.imu_age)


def _trainers(stats, train_cfg: TrainConfig = TRAIN, **dkf_kw) -> dict[str, TrainingLoop]:
    return {
        "mfrpinp": Trainer(TINY, train_cfg, stats),
        "dkf": DkfTrainer(SMALL_DKF, TINY, train_cfg, stats, **dkf_kw),
    }


def test_both_models_implement_the_interface(data):
    train, held, stats = data
    rows = held.select(slice(0, 9))
    for name, t in _trainers(stats).items():
        assert isinstance(t, TrainingLoop), name
        m = t.model
        assert isinstance(m, StateModel), name
        assert torch.allclose(m.out_scale.double(), torch.as_tensor(stats.out_scale)), name
        b = Batch.from_samples(rows)
        with torch.no_grad():
            p = m.predict(b)
        assert isinstance(p, OneStep), name
        assert p.mu.shape == p.sigma.shape == (9, 6) and bool((p.sigma > 0).all()), name
        (head,) = p.heads()  # one partial prediction each: MFR-PINP's LF NP, the DKF's prior
        assert head == {"mfrpinp": "low", "dkf": "prior"}[name]
        # The to_tensors dict is read as the same batch (the boundary accepts both).
        with torch.no_grad():
            assert torch.equal(m.predict(to_tensors(rows)).mu, p.mu), name
        parts = m.loss(b, torch.Generator().manual_seed(0))
        assert isinstance(parts, LossTerms) and parts.loss.shape == (), name
        assert parts.terms() and all(v.shape == () for v in parts.terms().values()), name
        t.add(train)
        rec = t.step()
        assert isinstance(rec, StepRecord) and not rec.skipped, name
        assert set(rec.terms) == set(parts.terms()) and np.isfinite(rec.loss), name


def test_predict_states_and_evaluate_give_the_same_types_for_both_models(data):
    _, held, stats = data
    got = {}
    for name, t in _trainers(stats).items():
        p = predict_states(t.model, held)
        head = {"mfrpinp": "low", "dkf": "prior"}[name]
        assert set(p) == {"mu", "sigma", "sigma_inc", f"mu_{head}", f"sigma_{head}"}, name
        assert all(v.shape == (len(held), 6) and v.dtype == np.float64 for v in p.values())
        m = evaluate(t.model, held)
        assert type(m) is Metrics, name
        assert m.n == len(held) and np.isfinite(m.rmse) and np.isfinite(m.nll), name
        assert set(m.heads) == {head} and np.isfinite(m.heads[head].rmse), name
        # The metrics are those of predict_states' mean (one path for both models).
        e = F.state_error(p["mu"], held.label_state())
        assert m.rmse == pytest.approx(paper_rmse(e), rel=1e-12), name
        d = m.as_dict()
        assert d[f"rmse_{head}"] == m.heads[head].rmse and d["rmse"] == m.rmse, name
        got[name] = m
    assert type(got["mfrpinp"]) is type(got["dkf"])
    # The online predictor of a torch model: predict_states' mean and increment-space σ.
    dk = _trainers(stats)["dkf"].model
    one = held.select(slice(3, 4))
    mu, sig = dkf_predictor(dk)(one, True)
    p = predict_states(dk, one)
    assert np.array_equal(mu, p["mu"][0]) and np.array_equal(sig, p["sigma_inc"][0])


class _SpyDkf(DeepKalmanFilter):
    """A DKF that keeps every batch it is trained on (through the interface's ``loss``)."""

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.seen: list[Batch] = []

    def loss(self, b, generator=None, b_low=None):
        self.seen.append(Batch.of(b))
        return super().loss(b, generator, b_low)


def _spy(stats) -> _SpyDkf:
    torch.manual_seed(0)
    return _SpyDkf(SMALL_DKF, CTX, stats)


@pytest.mark.parametrize(("rate", "imu_features"), [(0.3, True), (0.0, True), (0.3, False)])
def test_the_dkf_trains_with_imu_dropout_at_the_configured_rate(data, rate, imu_features):
    train, _, stats = data
    assert float(train.tgt_x[:, -1].mean()) > 0.99  # the IMU is fresh at almost every step
    spy = _spy(stats)
    mc = TINY.model_copy(update={"imu_features": imu_features})
    # Its own rate (dkf.imu_dropout), whatever MFR-PINP's train.imu_dropout is.
    dc = SMALL_DKF.model_copy(update={"imu_dropout": rate})
    t = DkfTrainer(dc, mc, TRAIN.model_copy(update={"imu_dropout": 0.5 - rate}), model=spy)
    t.add(train)
    for _ in range(8):
        assert not t.step().skipped
    assert len(spy.seen) == 8
    want = rate if imu_features else 0.0
    for key in ("tgt_x", "ctx_x"):
        x = torch.cat([getattr(b, key).reshape(-1, F.X_DIM) for b in spy.seen])
        hidden = (x[:, IMU] == 0).all(-1)
        # A point loses all four IMU features (its flag included) or none of them.
        assert bool((hidden | (x[:, -1] == 1)).all()), key
        frac = float(hidden.double().mean())
        assert abs(frac - want) < 0.05, (key, frac, want)


def test_the_dkf_skips_a_non_finite_step_and_keeps_its_weights(data):
    train, _, stats = data
    t = DkfTrainer(SMALL_DKF, TINY, TRAIN, stats)
    t.add(train)
    t.step()

    def snapshot():
        return [p.detach().clone() for p in t.model.parameters()]

    def same(a, b) -> bool:
        return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))

    before, adam = snapshot(), {k: v.clone() for k, v in t.optimizer_arrays().items()}
    # A finite label no float32 loss can hold: the loss is not finite, the step is skipped.
    a = train.select(slice(0, 64)).arrays()
    a["label"] = a["label"] * 1e30
    rec = t.step(F.Samples(**a))
    assert rec.skipped and np.isnan(rec.loss) and t.counters["skipped"] == 1
    assert same(before, snapshot())
    after = t.optimizer_arrays()
    assert all(torch.equal(adam[k], after[k]) for k in adam)
    # A step that would leave non-finite weights (an infinite learning rate; the gradient is
    # finite): skipped, and the weights restored.
    lr = t.optimizer.param_groups[0]["lr"]
    t.optimizer.param_groups[0]["lr"] = float("inf")
    rec = t.step()
    assert rec.skipped and t.counters["skipped"] == 2 and t.counters["iteration"] == 3
    assert same(before, snapshot())
    assert all(bool(torch.isfinite(p).all()) for p in t.model.parameters())
    # Back to a sane rate, training goes on from the kept weights.
    t.optimizer.param_groups[0]["lr"] = lr
    rec = t.step()
    assert not rec.skipped and np.isfinite(rec.loss)
    assert not same(before, snapshot())


def test_batch_reads_a_dict_without_residual_observed_as_all_observed(data):
    _, held, stats = data
    d = to_tensors(held.select(slice(0, 5)))
    del d["residual_observed"]
    b = Batch.of(d)
    assert torch.equal(b.residual_observed, torch.ones(5))
    assert len(b) == 5 and len(b.select(b.has_label)) == int(held.has_label[:5].sum())
    torch.manual_seed(0)
    m = MFRPINP(TINY, stats)
    with torch.no_grad():
        assert torch.equal(
            m.predict(d).mu, m.predict(Batch.from_samples(held.select(slice(0, 5)))).mu
        )
