"""The trainer's online sample builder: the same samples as offline, each once; LF samples."""

from __future__ import annotations

import numpy as np
import pytest

from mfrpinp.config import load_config
from mfrpinp.core import features as F  # noqa: N812
from mfrpinp.core.increments import to_increment
from mfrpinp.core.online_samples import OnlineSampleBuilder
from mfrpinp.core.sim import simulate
from mfrpinp.core.units import NS


@pytest.fixture(scope="module")
def cfg():
    return load_config(
        overrides=[
            "model.context_len=4",
            "trainer.build_every=7",
            "trainer.history_s=2",
            "train.labels=fused",
        ],
        env={},
    )


@pytest.fixture(scope="module")
def log(cfg):
    return simulate(cfg, 12.0, seed=5)


def _feed(cfg, log, estimates=None, b=None, shift_ns=0):
    """Stream the log into a builder (HF state right after its wheel sample, as over the bus),
    its stamps ``shift_ns`` later; a fresh builder unless ``b`` is given."""
    b = OnlineSampleBuilder(cfg) if b is None else b
    w, tr = log.wheels, log.truth
    truth = dict(zip(tr.stamp_ns.tolist(), tr.state, strict=True))
    hf, lf = [], []
    imu, i_next = log.imu, 0
    for t, u in zip(w.stamp_ns.tolist(), w.omega, strict=True):
        while i_next < len(imu.stamp_ns) and imu.stamp_ns[i_next] <= t:
            b.add_imu(
                int(imu.stamp_ns[i_next]) + shift_ns, imu.gyro[i_next, 2], imu.accel[i_next, :2]
            )
            i_next += 1
        if estimates is not None and t in estimates:
            b.add_estimate(t + shift_ns, estimates[t])
        h, low = b.add_wheels(t + shift_ns, u)
        hf += [h] if h is not None else []
        lf += [low] if low is not None else []
        if t in truth:
            b.add_hf(t + shift_ns, truth[t])
    return hf, lf


def test_hf_samples_match_the_offline_builder_each_stamp_once(cfg, log):
    hf, _ = _feed(cfg, log)
    online = F.Samples.concat(hf)
    assert np.all(np.diff(online.stamp_ns) > 0)  # every target stamp once, in order
    w, tr = log.wheels, log.truth
    mc = cfg.model
    offline = F.samples_from_hf(
        w.stamp_ns, w.omega, tr.stamp_ns, tr.state, cfg.robot, mc.context_len,
        mc.hf_max_age_s, mc.max_step_s,
        imu=F.log_imu_features(w.stamp_ns, log.imu, mc.imu_age),
    )  # fmt: skip
    assert np.all(offline.tgt_x[:, 7] == 1.0)  # IMU features on and used
    offline = offline.select(offline.has_label)
    pos = np.searchsorted(offline.stamp_ns, online.stamp_ns)
    assert np.array_equal(offline.stamp_ns[pos], online.stamp_ns)
    assert len(online) > 0.9 * len(offline)  # only the very end and the warm-up are missing
    for name in F.Samples.INPUTS + ("anchor", "label"):
        # Equal up to float rounding (numpy's SIMD paths depend on the array length).
        a, b = getattr(online, name), getattr(offline, name)[pos]
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12, err_msg=name)


def test_smoothed_labels_online_agree_with_the_whole_log_smoothed(cfg, log):
    """With ``train.labels=smoothed`` the online builder smooths its 2 s history and emits a
    sample only once it is ``label_lag_s`` behind the newest HF state: its anchors and labels
    are those of smoothing the whole log (offline training) to well under the noise the
    smoother removes, and every target stamp comes once."""
    from mfrpinp.core.label_smoother import hf_label_states, label_lag_s

    c = cfg.model_copy(update={"train": cfg.train.model_copy(update={"labels": "smoothed"})})
    assert label_lag_s(c) == pytest.approx(1.0)
    hf, _ = _feed(c, log)
    online = F.Samples.concat(hf)
    assert np.all(np.diff(online.stamp_ns) > 0)
    w, tr = log.wheels, log.truth
    mc = c.model
    smoothed = hf_label_states(c, tr.stamp_ns, tr.state)
    offline = F.samples_from_hf(
        w.stamp_ns, w.omega, tr.stamp_ns, smoothed, c.robot, mc.context_len,
        mc.hf_max_age_s, mc.max_step_s,
        imu=F.log_imu_features(w.stamp_ns, log.imu, mc.imu_age),
    )  # fmt: skip
    offline = offline.select(offline.has_label)
    pos = np.searchsorted(offline.stamp_ns, online.stamp_ns)
    assert np.array_equal(offline.stamp_ns[pos], online.stamp_ns)
    assert len(online) > 0.8 * len(offline)
    da = np.abs(online.anchor - offline.anchor[pos])
    assert np.max(da[:, :2]) < 1e-3 and np.max(da[:, 3:5]) < 5e-3, da.max(axis=0)
    dl = np.abs(online.label - offline.label[pos])
    assert np.max(dl[:, 3:5]) < 5e-3, dl.max(axis=0)
    # Not the fused states themselves: the smoother moved them (it is not a no-op).
    moved = np.abs(smoothed[:, 3:5] - tr.state[:, 3:5]).max()
    assert moved > 1e-3


def test_lf_samples_are_anchored_on_the_estimates_without_labels(cfg, log):
    w = log.wheels
    rng = np.random.default_rng(0)
    est = {
        int(t): s + rng.normal(0, 0.05, 6)
        for t, s in zip(log.truth.stamp_ns.tolist(), log.truth.state, strict=True)
    }
    _, lf = _feed(cfg, log, est)
    s = F.Samples.concat(lf)
    assert len(s) > 0.8 * len(w.stamp_ns) and np.all(np.diff(s.stamp_ns) > 0)
    assert not s.has_label.any() and np.all(np.isnan(s.label))
    k = w.stamp_ns[np.searchsorted(w.stamp_ns, s.stamp_ns) - 1]  # the anchor's stamp t_k
    # θ goes through wrap_angle: equal up to rounding.
    np.testing.assert_allclose(s.anchor, np.stack([est[int(t)] for t in k]), rtol=0, atol=1e-12)
    # The LF target (g1 of the anchor) is computed from the estimate, not from any HF state.
    from mfrpinp.core.physics import g1

    dt = s.tgt_x[:, 2]
    g = to_increment(g1(s.anchor, s.tgt_x[:, :2], dt, cfg.robot), s.anchor)
    np.testing.assert_allclose(s.prior_g1, g, atol=1e-12)


def test_no_estimates_no_lf_samples_and_late_stamps_ignored(cfg, log):
    b = OnlineSampleBuilder(cfg)
    w = log.wheels
    for t, u in zip(w.stamp_ns[:50].tolist(), w.omega[:50], strict=True):
        h, low = b.add_wheels(t, u)
        assert low is None
    assert b.add_wheels(int(w.stamp_ns[10]), w.omega[10]) == (None, None)  # stale: ignored
    assert b.counters()["stale_wheels"] == 1 and b.counters()["clock_resets"] == 0


def test_a_restarted_clock_builds_the_new_time_line_from_its_start(cfg, log):
    """The log replayed from its start after it ran 60 s later in its clock (the sensors'
    clock restarted): the builder clears its history and returns the replay's HF and LF
    samples as a fresh builder would — not nothing until the old clock is caught up."""
    est = {int(t): s for t, s in zip(log.truth.stamp_ns.tolist(), log.truth.state, strict=True)}
    b = OnlineSampleBuilder(cfg)
    hf1, lf1 = _feed(cfg, log, est, b, shift_ns=60 * NS)
    hf2, lf2 = _feed(cfg, log, est, b)
    assert b.counters()["clock_resets"] == 1 and hf1 and lf1
    hf_fresh, lf_fresh = _feed(cfg, log, est)
    for got, want in ((hf2, hf_fresh), (lf2, lf_fresh)):
        got, want = F.Samples.concat(got), F.Samples.concat(want)
        np.testing.assert_array_equal(got.stamp_ns, want.stamp_ns)
        for name in F.Samples.INPUTS + ("anchor",):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    # Nothing of the old time line leaks in: every returned stamp is the replay's.
    assert F.Samples.concat(hf2).stamp_ns.max() <= log.wheels.stamp_ns[-1]
    c = b.counters()
    assert c["stale_wheels"] == c["stale_hf"] == c["stale_estimates"] == c["stale_imu"] == 0
    n_hf = sum(len(x) for x in hf1 + hf2)
    assert c["hf_samples"] == n_hf and c["lf_samples"] == sum(len(x) for x in lf1 + lf2)


def test_hf_states_lagging_beyond_the_history_still_make_samples(cfg, log):
    """HF states that arrive 3 s behind the wheels (more than history_s = 2 s; the ground truth's
    reorder buffer and backlog on a loaded machine): the builder still labels the wheels they
    belong to, and each sample equals the one built without the lag (before, the wheels had been
    trimmed by the time their labels came, and no HF sample was built at all)."""
    ref = F.Samples.concat(_feed(cfg, log)[0])
    lag = 3 * NS
    b = OnlineSampleBuilder(cfg)
    w, tr, imu = log.wheels, log.truth, log.imu
    pending = list(zip(tr.stamp_ns.tolist(), tr.state, strict=True))
    out, i_next = [], 0
    for t, u in zip(w.stamp_ns.tolist(), w.omega, strict=True):
        while i_next < len(imu.stamp_ns) and imu.stamp_ns[i_next] <= t:
            b.add_imu(int(imu.stamp_ns[i_next]), imu.gyro[i_next, 2], imu.accel[i_next, :2])
            i_next += 1
        while pending and pending[0][0] <= t - lag:
            b.add_hf(*pending.pop(0))
        h, _ = b.add_wheels(t, u)
        out += [h] if h is not None else []
    lagged = F.Samples.concat(out)
    span_s = (w.stamp_ns[-1] - w.stamp_ns[0]) / NS
    assert len(lagged) >= 0.7 * len(ref) * (span_s - 3.5) / span_s, (len(lagged), len(ref))
    idx = np.searchsorted(ref.stamp_ns, lagged.stamp_ns)
    assert np.array_equal(ref.stamp_ns[idx], lagged.stamp_ns)
    for name in F.Samples.INPUTS + ("anchor", "label"):
        a, r = getattr(lagged, name), getattr(ref.select(idx), name)
        np.testing.assert_allclose(a, r, rtol=1e-12, atol=1e-12, err_msg=name)
