"""Conformal calibration: exact rank, coverage on exchangeable data, ACI through a shift."""

import math

import numpy as np
import pytest

from mfrpinp.core.conformal import (
    ConformalCalibrator,
    conformal_rank,
    joint_scores,
    split_conformal_quantile,
)


def test_rank_is_finite_sample():
    assert conformal_rank(500, 0.1) == math.ceil(501 * 0.9)  # 451, not 450
    assert conformal_rank(19, 0.05) == 19
    assert conformal_rank(9, 0.1) == 9
    assert conformal_rank(8, 0.1) == 9  # > n: too few scores


def test_q_hat_is_exactly_the_kth_smallest_score():
    rng = np.random.default_rng(0)
    s = rng.permutation(np.arange(1, 101, dtype=float))  # scores 1..100 shuffled
    # n=100, alpha=0.1 -> k = ceil(101*0.9) = 91 -> the 91st smallest = 91.0
    assert split_conformal_quantile(s, 0.1) == 91.0
    assert split_conformal_quantile(s, 0.1) != np.quantile(s, 0.9)
    with pytest.raises(ValueError, match="too few"):
        split_conformal_quantile(s[:5], 0.1)


def test_scores_wrap_theta():
    mu = np.zeros(6)
    mu[2] = math.pi - 0.05
    y = np.zeros(6)
    y[2] = -math.pi + 0.05  # 0.1 rad apart across the wrap, not 2π − 0.1
    s = joint_scores(y, mu, np.full(6, 0.1))
    assert s == pytest.approx(1.0)


def test_joint_coverage_on_stationary_stream_is_one_minus_alpha():
    rng = np.random.default_rng(1)
    cal = ConformalCalibrator(alpha=0.1, window=500)
    sigma_true = np.array([0.1, 0.1, 0.02, 0.2, 0.2, 0.05])
    covered = []
    for _ in range(3000):
        mu = rng.normal(size=6)
        y = mu + rng.normal(size=6) * sigma_true
        sigma_raw = sigma_true * 0.5  # a model that is 2x overconfident
        q = cal.q_hat()
        if q is not None:
            covered.append(np.all(np.abs(y - mu) <= q * sigma_raw))
        cal.add(y, mu, sigma_raw)
    held_out = np.array(covered[500:])
    assert len(held_out) >= 2000
    assert abs(held_out.mean() - 0.9) <= 0.03
    st = cal.state()
    assert st.n == 500 and abs(st.coverage_joint - 0.9) <= 0.04
    assert all(c >= st.coverage_joint - 1e-12 for c in st.coverage_per_state)


def test_aci_recovers_coverage_after_a_shift_where_split_lags():
    rng = np.random.default_rng(2)
    runs = {}
    for mode in ("split", "aci"):
        cal = ConformalCalibrator(alpha=0.1, window=500, mode=mode, gamma=0.02)
        hits = []
        for t in range(4000):
            scale = 1.0 if t < 2000 else 3.0  # terrain change: errors triple
            mu = np.zeros(6)
            y = rng.normal(size=6) * 0.1 * scale
            q = cal.q_hat()
            if q is not None and t >= 2000:
                hits.append(np.all(np.abs(y) <= q * 0.1))
            cal.add(y, mu, np.full(6, 0.1))
        runs[mode] = np.array(hits[:400]).mean()  # the 400 steps right after the change
    assert runs["aci"] > runs["split"] + 0.1
    assert runs["aci"] > 0.75


def test_bad_pairs_refused():
    cal = ConformalCalibrator()
    with pytest.raises(ValueError):
        cal.add(np.full(6, np.nan), np.zeros(6), np.ones(6))
    with pytest.raises(ValueError):
        cal.add(np.zeros(6), np.zeros(6), np.zeros(6))
    with pytest.raises(ValueError):
        ConformalCalibrator(alpha=1.5)


def test_coverage_of_a_trained_model_on_a_simulated_stream():
    """Real estimates: MFR-PINP trained on the first part of a simulated log (UKF labels, as
    online), then every held-out one-step estimate is scored by the calibrator *before* its
    label joins the window (out-of-sample, as the calibrator service does)."""
    import torch

    from mfrpinp.config import Config, ModelConfig, TrainConfig
    from mfrpinp.core import features as F  # noqa: N812
    from mfrpinp.core.feature_stats import FeatureStats
    from mfrpinp.core.groundtruth import fuse_log
    from mfrpinp.core.model import Trainer
    from mfrpinp.core.model.trainer import predict_states
    from mfrpinp.core.sim import simulate

    torch.set_num_threads(1)
    cfg = Config(model=ModelConfig(context_len=4, hidden=16, heads=2, latent_dim=4))
    log = simulate(cfg, 110.0, seed=21)
    hf = fuse_log(log, cfg)
    s = F.samples_from_hf(
        log.wheels.stamp_ns, log.wheels.omega, hf.stamp_ns, hf.state, cfg.robot, 4, 0.05,
        imu=F.log_imu_features(log.wheels.stamp_ns, log.imu, cfg.model.imu_age),
    )  # fmt: skip
    s = s.select(s.has_label)
    train, held = F.split_heldout(s, 0.7)
    tr = Trainer(cfg.model, TrainConfig(batch_size=500, seed=0), FeatureStats.fit(train))
    tr.add(train)
    for _ in range(60):
        tr.step()
    pred = predict_states(tr.model, held)
    y = held.label_state()
    cal = ConformalCalibrator(alpha=0.1, window=500)
    covered = []
    for yi, mu, sd in zip(y, pred["mu"], pred["sigma"], strict=True):
        q = cal.q_hat()
        if q is not None:
            e = np.abs(yi - mu)
            e[2] = abs(math.remainder(yi[2] - mu[2], 2 * math.pi))
            covered.append(bool(np.all(e <= q * sd)))
        cal.add(yi, mu, sd)
    covered = np.array(covered)
    print(f"joint coverage {covered.mean():.3f} over {len(covered)} held-out estimates")
    assert len(covered) >= 2000
    assert abs(covered.mean() - 0.9) <= 0.03, covered.mean()


def _shifted_stream(cal: ConformalCalibrator, seed: int) -> np.ndarray:
    """Joint coverage hits of ``cal`` over a stream whose errors triple at t = 2000 and halve
    back at t = 4000; hits from t = 500 on."""
    rng = np.random.default_rng(seed)
    hits = []
    for t in range(6000):
        scale = 3.0 if 2000 <= t < 4000 else 1.0
        y = rng.normal(size=6) * 0.1 * scale
        q = cal.q_hat()
        if q is not None and t >= 500:
            hits.append(np.all(np.abs(y) <= q * 0.1))
        cal.add(y, np.zeros(6), np.full(6, 0.1))
    return np.array(hits, dtype=float)


def test_dtaci_holds_the_200_step_rolling_target_where_the_default_aci_step_cannot():
    """Through both shifts DtACI keeps the 200-step rolling coverage within 0.05 of 1 − α
    almost everywhere (measured 0.97 of windows); ACI with the default step (0.005, its
    Gibbs-Candès bound vacuous at T = 200) over-covers for long stretches after the errors
    halve back (rolling 1.0) and is within the band for ~0.84 of windows."""
    share, top = {}, {}
    for mode in ("aci", "dtaci"):
        hits = _shifted_stream(ConformalCalibrator(0.1, 500, mode, gamma=0.005), seed=4)
        rolling = np.convolve(hits, np.ones(200) / 200, mode="valid")
        share[mode] = float(np.mean(np.abs(rolling - 0.9) <= 0.05))
        top[mode] = float(rolling.max())
        assert abs(hits.mean() - 0.9) < 0.02  # both are right in the long run
    assert share["dtaci"] >= 0.95
    assert share["dtaci"] > share["aci"] + 0.08
    assert top["aci"] > 0.99 and top["dtaci"] < 0.96


def test_seeding_fills_the_window_without_counting_coverage():
    cal = ConformalCalibrator(0.1, 100, "dtaci")
    cal.seed(np.linspace(0.0, 1.0, 101)[1:])
    assert cal.q_hat() == pytest.approx(split_conformal_quantile(np.linspace(0, 1, 101)[1:], 0.1))
    assert cal.state().coverage_joint is None and cal.alpha_t == 0.1
    with pytest.raises(ValueError):
        cal.seed(np.array([np.nan]))
    with pytest.raises(ValueError):
        ConformalCalibrator(0.1, 100, "dtaci", gammas=())
