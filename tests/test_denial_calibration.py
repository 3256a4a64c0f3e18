"""The band inside an HF denial: scores by horizon, per-horizon q̂s, and the wire rule."""

from __future__ import annotations

import numpy as np
import pytest

from mfrpinp.config import load_config
from mfrpinp.core.conformal import (
    HorizonCalibrator,
    fill_bins,
    horizon_bins,
    horizon_quantiles,
    joint_scores,
    sidak_z,
    split_conformal_quantile,
)
from mfrpinp.core.denial_calibration import denial_scores, online_denial_scores
from mfrpinp.core.estimator_replay import ReplayStreams, replay_estimator
from mfrpinp.core.features import align_states
from mfrpinp.core.label_smoother import hf_label_states
from mfrpinp.core.recursion_samples import RecentStreams
from mfrpinp.core.sim import simulate
from mfrpinp.core.stream_clock import reset_ns
from mfrpinp.core.units import NS
from mfrpinp.schemas import Quantile
from mfrpinp.schemas.codec import decode, encode

EDGES = (0.0, 1.0, 5.0, 10.0)
CFG = load_config(overrides=["calibrator.denial_s=6", "calibrator.denial_warm_s=2"], env={})


@pytest.fixture(scope="module")
def log():
    return simulate(CFG, 16.0, seed=3)


def test_horizon_bins_follow_the_edges():
    h = np.array([-0.1, 0.0, 0.99, 1.0, 4.9, 5.0, 9.99, 10.0, 1e6])
    assert horizon_bins(h, EDGES).tolist() == [0, 0, 0, 1, 1, 2, 2, 3, 3]


def test_the_wire_rule_is_the_bins_rule():
    q = Quantile(
        stamp_ns=1, seq=1, version=1, alpha=0.1, q_hat=9.0, n=50, mode="split",
        horizon_edges_s=EDGES, q_hat_by_horizon=(1.0, 2.0, 3.0, 4.0),
    )  # fmt: skip
    for h in (0.0, 0.5, 1.0, 3.0, 5.0, 7.5, 10.0, 40.0):
        assert q.q_hat_at(h) == q.q_hat_by_horizon[int(horizon_bins(np.array([h]), EDGES)[0])]
    assert q.q_hat_at(None) == 9.0 and q.q_hat_at(float("nan")) == 9.0
    assert decode(encode(q), Quantile).q_hat_by_horizon == (1.0, 2.0, 3.0, 4.0)
    plain = Quantile(stamp_ns=1, seq=1, version=1, alpha=0.1, q_hat=2.5, n=50, mode="dtaci")
    assert plain.q_hat_at(12.0) == 2.5


@pytest.mark.parametrize(
    "edges,qs",
    [
        ((0.0, 1.0), (1.0,)),  # lengths differ
        ((1.0, 2.0), (1.0, 1.0)),  # does not start at 0
        ((0.0, 3.0, 2.0), (1.0, 1.0, 1.0)),  # not increasing
        ((0.0, 1.0), (1.0, 0.0)),  # q̂ must be > 0
        ((0.0, 1.0), None),  # one without the other
    ],
)
def test_malformed_horizon_quantiles_are_refused(edges, qs):
    with pytest.raises(ValueError):
        Quantile(
            stamp_ns=1, seq=1, version=1, alpha=0.1, q_hat=1.0, n=50, mode="split",
            horizon_edges_s=edges, q_hat_by_horizon=qs,
        )  # fmt: skip


def test_empty_bins_take_the_nearest_shorter_horizon():
    assert fill_bins([None, 2.0, None, 5.0, None]) == (2.0, 2.0, 2.0, 5.0, 5.0)
    assert fill_bins([None, None]) is None


def test_per_horizon_quantiles_are_each_bins_split_conformal_quantile():
    rng = np.random.default_rng(0)
    h = rng.uniform(0, 12, 4000)
    s = np.abs(rng.normal(size=h.size)) * (1 + h)  # the score grows with the horizon
    q = horizon_quantiles(s, h, EDGES, 0.1)
    b = horizon_bins(h, EDGES)
    for k in range(len(EDGES)):
        assert q[k] == split_conformal_quantile(s[b == k], 0.1)
    assert list(q) == sorted(q)  # it follows the growth a single q̂ would average away
    cal = HorizonCalibrator(0.1, EDGES, window=100_000)
    assert cal.add(np.r_[h, np.nan], np.r_[s, 1.0]) == h.size  # the NaN horizon is skipped
    assert cal.q_hats() == q
    assert sum(cal.counts()) == h.size
    short = HorizonCalibrator(0.1, EDGES, window=30)
    short.add(h, s)
    assert max(short.counts()) == 30  # per bin: a long denial cannot push out short horizons
    with pytest.raises(ValueError):
        HorizonCalibrator(0.1, (0.5, 1.0))


def test_denial_scores_are_the_propagated_band_against_the_hf_states(log):
    w, tr = log.wheels, log.truth
    hc = np.tile(np.eye(6) * 1e-4, (len(tr.stamp_ns), 1, 1))
    t0 = int(w.stamp_ns[0]) + 4 * NS
    t1 = t0 + 8 * NS
    streams = ReplayStreams(w.stamp_ns, w.omega, log.imu, tr.stamp_ns, tr.state, hc)
    ds = denial_scores(CFG, streams, t0, t1, 2.0)
    assert ds.scores.size > 300 and np.all(np.isfinite(ds.scores))
    # Every scored step is inside the denial, at its horizon since the last HF state.
    t = w.stamp_ns[ds.index]
    assert np.all((t > t0) & (t <= t1))
    assert np.all(ds.horizon_s >= (t - t0) / NS - 1e-9)
    assert np.all(ds.horizon_s <= (t - t0) / NS + 0.2)
    # The same numbers by hand from the replay: joint-box score on its raw propagated σ.
    r = replay_estimator(CFG, streams, t0 - 2 * NS, t1, deny_from=t0)
    # The reference: the HF states through the training label operator (smoothed).
    lab = hf_label_states(CFG, tr.stamp_ns, tr.state)
    ref, ok = align_states(w.stamp_ns, tr.stamp_ns, lab, CFG.model.hf_max_age_s)
    pos = np.searchsorted(r.index, ds.index)
    want = joint_scores(ref[ds.index], r.mean[pos], r.std[pos])
    np.testing.assert_allclose(ds.raw, want, rtol=1e-12)
    # The score the band is calibrated on: at least the anchor floor (z · the largest share of
    # σ that is the last fused state's own error, which the HF references share).
    share = np.max(np.minimum(r.anchor_std[pos] / r.std[pos], 1.0), axis=1)
    floor = sidak_z(CFG.calibrator.alpha) * share
    np.testing.assert_allclose(ds.scores, np.maximum(want, floor), rtol=1e-12)
    # The recursion's error grows in a denial, and so do the scores of a σ that lags it.
    assert np.median(ds.ratio[ds.horizon_s > 6, :2]) > np.median(ds.ratio[ds.horizon_s < 1, :2])


def test_the_anchor_floor_lifts_the_first_seconds_of_a_denial_only(log):
    """Against HF states that share the anchor's error, the start of a denial scores near 0:
    the floor lifts it to about the Gaussian z there; late in the denial, where the estimate's
    own error dominates σ, the floor rarely binds. Off, the scores are raw."""
    w, tr = log.wheels, log.truth
    hc = np.tile(np.diag([4e-4, 4e-4, 1e-4, 4e-3, 4e-3, 1e-3]), (len(tr.stamp_ns), 1, 1))
    t0 = int(w.stamp_ns[0]) + 4 * NS
    streams = ReplayStreams(w.stamp_ns, w.omega, log.imu, tr.stamp_ns, tr.state, hc)
    on = denial_scores(CFG, streams, t0, t0 + 8 * NS, 2.0)
    off_cfg = load_config(
        overrides=["calibrator.denial_s=6", "calibrator.denial_warm_s=2",
                   "calibrator.anchor_floor=false"], env={},
    )  # fmt: skip
    off = denial_scores(off_cfg, streams, t0, t0 + 8 * NS, 2.0)
    np.testing.assert_array_equal(off.scores, off.raw)
    np.testing.assert_allclose(on.raw, off.raw, rtol=1e-12)
    z = sidak_z(CFG.calibrator.alpha)
    early, late = on.horizon_s < 0.2, on.horizon_s > 6.0
    assert np.median(on.raw[early]) < 0.5 * z  # what the HF references see
    assert np.median(on.scores[early]) > 0.8 * z  # the anchor's own error, at z
    lifted = on.scores > on.raw
    assert lifted[early].all() and lifted[late].mean() < 0.5


def test_the_online_denial_is_the_offline_one_over_the_same_window(log):
    w, tr, imu = log.wheels, log.truth, log.imu
    recent = RecentStreams(
        CFG.calibrator.denial_s + CFG.calibrator.denial_warm_s + 2.0, reset_ns(CFG)
    )
    assert online_denial_scores(CFG, recent) is None  # nothing yet
    for t, u in zip(w.stamp_ns, w.omega, strict=True):
        recent.add_wheels(int(t), u)
    for t, g, a in zip(imu.stamp_ns, imu.gyro, imu.accel, strict=True):
        recent.add_imu(int(t), g, a)
    for t, s in zip(tr.stamp_ns, tr.state, strict=True):
        recent.add_hf(int(t), s, np.eye(6) * 1e-4)
    got = online_denial_scores(CFG, recent)
    assert got is not None
    on, end = got
    assert on.scores.size > 200
    lo, hi = recent.window(CFG.calibrator.denial_s, CFG.calibrator.denial_warm_s)
    assert end == hi
    off = denial_scores(CFG, recent.streams(), lo, hi, CFG.calibrator.denial_warm_s)
    np.testing.assert_array_equal(on.scores, off.scores)
    np.testing.assert_array_equal(on.horizon_s, off.horizon_s)
    # No HF state since (a real denial): the same window is not scored twice.
    t_last = int(w.stamp_ns[-1])
    for k in range(1, 200):
        recent.add_wheels(t_last + k * NS // 50, w.omega[-1])
    assert online_denial_scores(CFG, recent, after_ns=end) is None
