"""The multi-step loss: chains of consecutive steps in the replay buffer, the summed-error NLL,
and a trainer that optimises it."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from sim_data import hf_samples

from mfrpinp.config import Config, ModelConfig
from mfrpinp.core import features as F  # noqa: N812
from mfrpinp.core.feature_stats import FeatureStats
from mfrpinp.core.model.networks import MFRPINP
from mfrpinp.core.model.trainer import ReplayBuffer, Trainer, multistep_nll

CTX = 4


@pytest.fixture(scope="module")
def samples() -> F.Samples:
    return hf_samples(6.0, seed=3, ctx=CTX)


def _steps(buf: ReplayBuffer, k: int, n: int = 400) -> np.ndarray:
    """``[n, k]`` the wheel-step indices of drawn chains (decoded from the anchors' rows)."""
    w = buf.sample_windows(k, n, torch.Generator().manual_seed(0))
    assert w is not None
    return w.anchor[..., 0].numpy()


def test_chains_follow_consecutive_steps_across_adds_and_never_cross_a_gap(samples):
    s = samples.select(np.r_[0:20, 25:40])  # a gap of 5 steps after row 19
    buf = ReplayBuffer(100)
    buf.add(s.select(slice(0, 30)))
    buf.add(s.select(slice(30, 35)))  # the next steps, in a separate add (as online)
    starts = buf.window_starts(4).numpy()
    idx = s.index
    for r in starts:
        assert np.all(np.diff(idx[r : r + 4]) == 1), r
    # 20 steps before the gap give 17 chains of 4, the 15 after it 12.
    assert len(starts) == 17 + 12
    buf.add(s.select(slice(0, 5)))  # steps from before: they do not chain on
    assert len(buf.window_starts(4)) == 17 + 12 + 2
    # A row in a recursion (its residual not observed) is not chained.
    a = s.select(slice(0, 10)).arrays()
    a["residual_observed"] = np.ones(10, dtype=bool)
    a["residual_observed"][5] = False
    other = ReplayBuffer(100)
    other.add(F.Samples(**a))
    assert set(other.window_starts(3).tolist()) == {0, 1, 2, 6, 7}
    # Every drawn chain holds 4 consecutive rows of the stream (anchors match row by row).
    xs = _steps(buf, 4)
    anchor_x = s.anchor[:, 0]
    for row in xs:
        j = int(np.nonzero(anchor_x == row[0])[0][0])
        assert np.array_equal(row, anchor_x[j : j + 4])
    assert buf.sample_windows(40, 3, torch.Generator()) is None


def test_overwritten_rows_break_chains_and_a_restored_buffer_keeps_them(samples):
    buf = ReplayBuffer(10)
    buf.add(samples.select(slice(0, 10)))
    assert len(buf.window_starts(3)) == 8
    buf.add(samples.select(slice(50, 52)))  # overwrites rows 0, 1 (oldest) with other steps
    starts = set(buf.window_starts(3).tolist())
    # Rows 2..9 still chain (6 starts); the new rows 0-1 chain to each other but not on to 2.
    assert starts == {2, 3, 4, 5, 6, 7}
    back = ReplayBuffer.from_rows(buf.rows(), 10)
    assert len(back.window_starts(3)) == 6
    # A buffer file from before chains were stored: no chain is made up.
    rows = {k: v for k, v in buf.rows().items() if k != "chain_next"}
    old = ReplayBuffer.from_rows(rows, 10)
    old.add(samples.select(slice(60, 63)))
    assert len(old.window_starts(3)) == 1  # only the three just added


def test_multistep_nll_scores_the_summed_world_error():
    torch.manual_seed(0)
    W, K = 5, 6
    label = torch.randn(W, K, 6) * 0.01
    anchor = torch.zeros(W, K, 6, dtype=torch.float64)
    anchor[..., 2] = torch.rand(W, K, dtype=torch.float64) * 6
    sigma = torch.full((W, K, 6), 0.002)
    scale = torch.ones(6)
    bias = torch.tensor([0.001, -0.0005])
    mu = label.clone()
    mu[..., :2] += bias
    got = multistep_nll(mu, sigma, label, anchor, scale)
    # By hand: e = Σ R(θ_j) b, S = K σ² I (isotropic σ is rotation-invariant).
    th = anchor[..., 2].float()
    ex = (torch.cos(th) * bias[0] - torch.sin(th) * bias[1]).sum(-1)
    ey = (torch.sin(th) * bias[0] + torch.cos(th) * bias[1]).sum(-1)
    u = K  # the chain's unit: mean scale² · K
    v = K * 0.002**2 / u
    want = 0.5 * ((ex**2 + ey**2) / u / v + 2 * math.log(v)) + math.log(2 * math.pi)
    assert torch.allclose(got, want, rtol=1e-5)
    # A bias that keeps its sign costs more than white errors of the same size per step.
    signs = torch.tensor([1.0, -1.0]).repeat(K // 2)[None, :, None]
    white = label.clone()
    white[..., :2] += bias * signs
    anchor[..., 2] = 0.3
    assert bool((multistep_nll(mu, sigma, label, anchor, scale)
                 > multistep_nll(white, sigma, label, anchor, scale)).all())  # fmt: skip
    # K = 1, axis-aligned: the one-step 2-D Gaussian NLL.
    one = multistep_nll(mu[:, :1], sigma[:, :1], label[:, :1], anchor[:, :1] * 0, scale)
    e = bias / 1.0
    want1 = 0.5 * float((e**2).sum()) / 0.002**2 + 2 * math.log(0.002) + math.log(2 * math.pi)
    assert torch.allclose(one, torch.full((W,), want1), rtol=1e-5)


def test_trainer_optimises_the_multistep_term_and_reports_it(samples):
    mc = ModelConfig(context_len=CTX, hidden=16, latent_dim=4, heads=2)
    stats = FeatureStats.fit(samples)
    on = Config(train={"multistep_k": 5, "multistep_windows": 32, "batch_size": 64}).train
    off = on.model_copy(update={"multistep_k": 1})
    tr_on = Trainer(mc, on, stats, seed=1)
    tr_off = Trainer(mc, off, stats, seed=1)
    for tr in (tr_on, tr_off):
        tr.add(samples)
    rec_on, rec_off = tr_on.step(), tr_off.step()
    assert math.isfinite(rec_on.multistep) and math.isnan(rec_off.multistep)
    # Same seed, same data: the extra term is what makes the two models differ.
    pa = dict(tr_on.model.named_parameters())
    assert any(not torch.equal(p, pa[n]) for n, p in tr_off.model.named_parameters())
    ms = [rec_on.multistep] + [tr_on.step().multistep for _ in range(119)]
    first, last = float(np.mean(ms[:10])), float(np.mean(ms[-20:]))
    assert last < first - 1.0, (first, last)  # measured: 4.6 -> about 0.4
    assert isinstance(tr_on.model, MFRPINP)


def test_chains_are_served_as_a_recursion_past_their_first_step(samples, monkeypatch):
    mc = ModelConfig(context_len=CTX, hidden=16, latent_dim=4, heads=2)
    stats = FeatureStats.fit(samples)
    seen: list[torch.Tensor] = []
    for as_rec, want_first, want_rest in ((True, 1.0, 0.0), (False, 1.0, 1.0)):
        # 8 chains: given, or by default batch_size // K (as many rows as the one-step batch).
        windows = {"multistep_windows": 8} if as_rec else {"batch_size": 32}
        tc = Config(train={"multistep_k": 4, "multistep_as_recursion": as_rec, **windows}).train
        tr = Trainer(mc, tc, stats, seed=2)
        tr.add(samples)
        real = tr.model.predict

        def spy(b, generator=None, real=real):
            seen.append(b.residual_observed.reshape(8, 4).clone())
            return real(b, generator)

        monkeypatch.setattr(tr.model, "predict", spy)
        tr.step()
        obs = seen.pop()
        assert bool((obs[:, 0] == want_first).all()) and bool((obs[:, 1:] == want_rest).all())
