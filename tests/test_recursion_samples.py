"""Samples anchored on the estimator's own recursion: offline (eval) and online (trainer)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from mfrpinp.config import load_config
from mfrpinp.core.estimator_replay import ReplayStreams
from mfrpinp.core.features import align_states
from mfrpinp.core.increments import to_increment
from mfrpinp.core.label_smoother import hf_label_states
from mfrpinp.core.recursion_samples import (
    RecentStreams,
    denial_windows,
    online_recursion_samples,
    recursion_samples,
)
from mfrpinp.core.sim import simulate
from mfrpinp.core.stream_clock import reset_ns
from mfrpinp.core.units import NS

CFG = load_config(
    overrides=[
        "model.context_len=4",
        "model.hidden=16",
        "model.heads=2",
        "model.latent_dim=4",
        "train.recursion_deny_s=4",
        "train.recursion_warm_s=2",
        "train.batch_size=64",
        "trainer.warmup_samples=50",
    ],
    env={},
)


@pytest.fixture(scope="module")
def log():
    return simulate(CFG, 14.0, seed=5)


def _hf(log):
    """The simulator's truth as the HF stream, with a small covariance."""
    tr = log.truth
    return tr.stamp_ns, tr.state, np.tile(np.eye(6) * 1e-4, (len(tr.stamp_ns), 1, 1))


def test_samples_are_anchored_on_the_recursion_and_labelled_with_the_hf_motion(log):
    w = log.wheels
    hn, hs, hc = _hf(log)
    wins = denial_windows(int(w.stamp_ns[0]), int(w.stamp_ns[-1]), 4.0, 2.0)
    assert len(wins) == 2 and wins[0][0] == int(w.stamp_ns[0]) + 2 * NS
    streams = ReplayStreams(w.stamp_ns, w.omega, log.imu, hn, hs, hc)
    s = recursion_samples(CFG, streams, wins, 2.0)
    assert len(s) > 200
    assert not s.residual_observed.any() and s.has_label.all()
    # Labels: the HF motion read through the label operator (smoothed by default); the
    # estimator itself was fed the fused states.
    lab = hf_label_states(CFG, hn, hs)
    assert np.abs(lab[:, 3:5] - hs[:, 3:5]).max() > 1e-4
    hf, _ = align_states(w.stamp_ns, hn, lab, CFG.model.hf_max_age_s)
    np.testing.assert_allclose(s.label, to_increment(hf[s.index + 1], hf[s.index]), atol=1e-12)
    raw = recursion_samples(CFG, streams, wins, 2.0, label_state=hs)
    np.testing.assert_allclose(raw.anchor, s.anchor, atol=1e-12)  # same recursion
    hf_raw, _ = align_states(w.stamp_ns, hn, hs, CFG.model.hf_max_age_s)
    np.testing.assert_allclose(
        raw.label, to_increment(hf_raw[raw.index + 1], hf_raw[raw.index]), atol=1e-12
    )
    # Every target lies inside a denial, and its anchor is the recursion's, not the HF state.
    t = w.stamp_ns[s.index]
    assert all(any(a < x <= b for a, b in wins) for x in t)
    gap = np.hypot(*(s.anchor[:, :2] - hf[s.index, :2]).T)
    assert np.median(gap) > 1e-3  # the physics filter drifts from the truth in a denial


def test_the_online_streams_give_the_offline_samples_of_the_same_window(log):
    w, imu = log.wheels, log.imu
    hn, hs, hc = _hf(log)
    recent = RecentStreams(
        CFG.train.recursion_deny_s + CFG.train.recursion_warm_s + 2.0, reset_ns(CFG)
    )
    assert recent.window(4.0, 2.0) is None
    # Fed one message at a time (as the trainer's dispatcher does), up to 12 s in.
    t_end = int(w.stamp_ns[0]) + 12 * NS
    for t, u in zip(w.stamp_ns, w.omega, strict=True):
        if t <= t_end:
            recent.add_wheels(int(t), u)
    for i, t in enumerate(imu.stamp_ns):
        if t <= t_end:
            recent.add_imu(int(t), imu.gyro[i], imu.accel[i])
    for i, t in enumerate(hn):
        if t <= t_end:
            recent.add_hf(int(t), hs[i], hc[i])
    late = int(recent.wheels[-1][0]) - NS // 10
    recent.add_wheels(late, w.omega[0])  # late (0.1 s): dropped, counted
    assert recent.dropped == 1 and recent.restarts == 0
    win = recent.window(4.0, 2.0)
    assert win is not None and win[1] - win[0] == 4 * NS
    # Only the last keep_s is kept.
    wn = recent.streams().wheel_ns
    assert wn[-1] - wn[0] <= recent.keep_ns and wn[0] > w.stamp_ns[0]
    on = online_recursion_samples(CFG, recent)
    # A replayed log (the clock far back) clears what is kept instead of refusing it forever.
    again = recent.snapshot()
    again.add_wheels(int(w.stamp_ns[0]), w.omega[0])
    assert again.restarts == 1 and len(again.wheels) == 1 and not again.hf
    assert len(recent.wheels) > 1  # the snapshot is a copy
    off = recursion_samples(CFG, recent.streams(), [win], 2.0)
    assert on is not None and len(on) == len(off) > 100
    np.testing.assert_array_equal(on.anchor, off.anchor)
    np.testing.assert_array_equal(on.label, off.label)


def test_the_trainer_adds_samples_from_its_models_own_recursion(log):
    from mfrpinp.core.features import log_imu_features, samples_from_hf
    from mfrpinp.services.trainer.service import TrainerState

    w = log.wheels
    hn, hs, hc = _hf(log)
    mc = CFG.model
    base = samples_from_hf(
        w.stamp_ns, w.omega, hn, hs, CFG.robot, mc.context_len, mc.hf_max_age_s, mc.max_step_s,
        imu=log_imu_features(w.stamp_ns, log.imu, mc.imu_age),
    )  # fmt: skip
    st = TrainerState(CFG, None)
    recent = RecentStreams(8.0, reset_ns(CFG))
    lock = threading.Lock()
    assert st.add_recursion_samples(recent, lock) == 0  # no model yet
    st.seed(base.select(base.has_label), "sim")
    assert st.step()
    for t, u in zip(w.stamp_ns, w.omega, strict=True):
        recent.add_wheels(int(t), u)
    for i, t in enumerate(log.imu.stamp_ns):
        recent.add_imu(int(t), log.imu.gyro[i], log.imu.accel[i])
    for i, t in enumerate(hn):
        recent.add_hf(int(t), hs[i], hc[i])
    before = len(st.trainer.buffer)
    n = st.add_recursion_samples(recent, lock)
    assert n > 100 and st.counters["recursion_samples"] == n
    assert st.trainer.model.training  # back in training mode
    assert st.step() and len(st.trainer.buffer) == before + n  # drained into the HF buffer


def _feed_recent(recent: RecentStreams, log, shift_ns: int = 0) -> None:
    w, imu = log.wheels, log.imu
    hn, hs, hc = _hf(log)
    for t, u in zip(w.stamp_ns, w.omega, strict=True):
        recent.add_wheels(int(t) + shift_ns, u)
    for i, t in enumerate(imu.stamp_ns):
        recent.add_imu(int(t) + shift_ns, imu.gyro[i], imu.accel[i])
    for i, t in enumerate(hn):
        recent.add_hf(int(t) + shift_ns, hs[i], hc[i])


def test_recent_streams_restart_at_the_configured_clock_reset(log):
    """A stamp within ``rates.clock_reset_s`` behind is late (dropped); further is a restarted
    source, after which the replay gives what a fresh buffer gives (window and arrays)."""
    keep = CFG.train.recursion_deny_s + CFG.train.recursion_warm_s + 2.0
    recent = RecentStreams(keep, reset_ns(CFG))
    _feed_recent(recent, log, shift_ns=60 * NS)
    newest = int(recent.wheels[-1][0])
    recent.add_wheels(newest - reset_ns(CFG), np.zeros(2))  # exactly the distance: late
    assert recent.dropped == 1 and recent.restarts == 0
    _feed_recent(recent, log)  # replayed from the start
    assert recent.restarts == 1 and recent.dropped == 1
    fresh = RecentStreams(keep, reset_ns(CFG))
    _feed_recent(fresh, log)
    assert recent.window(4.0, 2.0) == fresh.window(4.0, 2.0) is not None
    a, b = recent.streams(), fresh.streams()
    for name in ("wheel_ns", "omega", "hf_ns", "hf_state", "hf_cov"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_array_equal(a.imu.stamp_ns, b.imu.stamp_ns)
