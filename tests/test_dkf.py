"""The transformer deep Kalman filter baseline: it learns, its covariance is PSD, it is causal."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from sim_data import heldout_split

from mfrpinp.config import DkfConfig, ModelConfig, TrainConfig
from mfrpinp.core import features as F  # noqa: N812
from mfrpinp.core.baselines import DeepKalmanFilter, DkfTrainer
from mfrpinp.core.model import evaluate, predict_states, to_tensors

SMALL = DkfConfig(d_model=16, heads=2, layers=1, ff=32)
MODEL = ModelConfig(context_len=4)
TRAIN = TrainConfig(batch_size=256, seed=5)


@pytest.fixture(scope="module")
def split():
    torch.set_num_threads(1)
    return heldout_split(40.0, seed=21, ctx=4)


def _trainer(stats, seed: int = 5) -> DkfTrainer:
    return DkfTrainer(SMALL, MODEL, TRAIN, stats, seed=seed)


def _heldout_loss(model: DeepKalmanFilter, held: F.Samples) -> float:
    with torch.no_grad():
        return float(model.loss(to_tensors(held)).loss)


def test_dkf_learns_heldout_loss_falls(split):
    train, held, stats = split
    t = _trainer(stats)
    t.add(train)
    before, m0 = _heldout_loss(t.model, held), evaluate(t.model, held)
    for _ in range(60):
        rec = t.step()
        assert not rec.skipped
    after, m1 = _heldout_loss(t.model, held), evaluate(t.model, held)
    # The held-out (never trained on) full-covariance NLL and the paper's RMSE both fall.
    assert after < before - 0.05 * abs(before), (before, after)
    assert m1.rmse < m0.rmse, (m0.rmse, m1.rmse)
    assert np.isfinite(m1.nll)


def test_dkf_covariance_psd_and_shapes(split):
    train, held, stats = split
    t = _trainer(stats)
    t.add(train)
    for _ in range(5):
        t.step()
    b = to_tensors(held.select(slice(0, 300)))
    with torch.no_grad():
        out = t.model(b)
    assert out.mean.shape == (300, 6) and out.cov.shape == (300, 6, 6)
    assert out.gain.shape == (300, 6, 3) and out.H.shape == (300, 3, 6)
    for P in (out.cov, out.prior_cov, out.R):
        assert torch.allclose(P, P.transpose(1, 2), atol=1e-6 * float(P.abs().max()))
        ev = torch.linalg.eigvalsh(P.double())
        assert float(ev.min()) > 0.0, float(ev.min())
    # The Kalman update can only shrink the uncertainty of the measured directions.
    d_post = torch.diagonal(out.cov, dim1=1, dim2=2)
    d_prior = torch.diagonal(out.prior_cov, dim1=1, dim2=2)
    assert bool((d_post <= d_prior * (1 + 1e-4)).all())
    p = predict_states(t.model, held.select(slice(0, 300)))
    assert p["mu"].shape == (300, 6) and bool((p["sigma"] > 0).all())


def test_dkf_is_causal_and_ignores_label(split):
    _, held, stats = split
    model = _trainer(stats).model
    b = to_tensors(held.select(slice(0, 8)))
    tok = model.tokens(b)
    h = model.process(tok)
    tok2 = tok.clone()
    tok2[:, -1] += 3.0  # change only the newest (target) token
    h2 = model.process(tok2)
    assert torch.allclose(h[:, :-1], h2[:, :-1], atol=1e-6)  # earlier positions never see it
    assert not torch.allclose(h[:, -1], h2[:, -1])
    b2 = dict(b)
    b2["label"] = b["label"] + 100.0
    with torch.no_grad():
        assert torch.equal(model(b).mean, model(b2).mean)


def test_dkf_deterministic_for_a_seed(split):
    train, _, stats = split
    losses = []
    for _ in range(2):
        t = _trainer(stats, seed=9)
        t.add(train)
        losses.append([t.step().loss for _ in range(3)])
    assert losses[0] == losses[1]


def test_dkf_refuses_other_context(split):
    train, _, stats = split
    t = DkfTrainer(SMALL, ModelConfig(context_len=6), TRAIN, stats)
    with pytest.raises(ValueError, match="context"):
        t.add(train)
