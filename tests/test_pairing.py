"""Pairing estimates with truth: the training label operator, out-of-sample rule."""

import numpy as np

from mfrpinp.core.features import align_states
from mfrpinp.core.pairing import EstimateTruthPairer
from mfrpinp.core.units import NS

MS = 1_000_000


def _truth(x: float, vx: float) -> np.ndarray:
    s = np.zeros(6)
    s[0], s[3] = x, vx
    return s


def test_pairs_read_the_truth_with_the_training_label_operator():
    p = EstimateTruthPairer(max_age_s=0.05, reset_ns=2 * NS)
    ms = 1_000_000
    assert p.add_estimate(15 * ms, np.ones(6), np.ones(6))
    assert p.add_truth(10 * ms, _truth(0.0, 2.0)) == []
    # The next truth is far off (a LiDAR correction): it must not leak into the label.
    (pair,) = p.add_truth(20 * ms, _truth(5.0, 2.0))
    assert pair.stamp_ns == 15 * ms
    want, ok = align_states(np.array([15 * ms]), np.array([10 * ms]), _truth(0.0, 2.0)[None], 0.05)
    assert ok[0]
    np.testing.assert_allclose(pair.truth, want[0])
    np.testing.assert_allclose(pair.truth[0], 0.01)  # 2 m/s for 5 ms, not towards 5.0
    # An estimate arriving after its truth is paired at once from the buffer, same operator.
    late = p.add_estimate(18 * ms, np.ones(6), np.ones(6))
    assert late.stamp_ns == 18 * ms and p.counters["late_paired"] == 1
    np.testing.assert_allclose(late.truth[0], 0.016)
    # Exact stamp match: the truth itself.
    assert p.add_estimate(30 * ms, np.ones(6), np.ones(6))
    (pair,) = p.add_truth(30 * ms, _truth(3.0, 0.0))
    np.testing.assert_allclose(pair.truth, _truth(3.0, 0.0))
    # A truth older than max_age_s before the target gives no label.
    assert p.add_estimate(200 * ms, np.ones(6), np.ones(6))
    assert p.add_truth(400 * ms, np.zeros(6)) == []
    assert p.counters["unpairable"] == 1


def _stream(p: EstimateTruthPairer, t0: int, n: int, x0: float) -> list:
    """``n`` steps of 20 ms from ``t0``: the estimate for each step, then its truth (at x0 + k)."""
    pairs = []
    for k in range(n):
        t = t0 + k * 20 * MS
        r = p.add_estimate(t, np.ones(6), np.ones(6))
        if not isinstance(r, bool) and r is not None:
            pairs.append(r)
        pairs += p.add_truth(t, _truth(x0 + k, 0.0))
    return pairs


def test_a_restarted_clock_starts_pairing_afresh():
    """Estimates and truths replayed from an earlier stamp (the sensors' clock restarted) pair
    with the new time line's truth at once — never with an old truth of the same stamp, and
    not refused as stale until the old clock is caught up."""
    p = EstimateTruthPairer(max_age_s=0.05, reset_ns=2 * NS)
    old = _stream(p, 60 * NS, 100, 1000.0)
    assert len(old) == 100 and p.counters["clock_resets"] == 0
    p.add_estimate(60 * NS + 100 * 20 * MS, np.ones(6), np.ones(6))  # pending at the restart
    new = _stream(p, 10 * NS, 100, 0.0)
    assert len(new) == 100 and p.counters["clock_resets"] == 1
    assert p.counters["restart_dropped"] == 1 and p.counters["unpairable"] == 0
    np.testing.assert_allclose([q.truth[0] for q in new], np.arange(100.0))  # new truths only
    assert [q.stamp_ns for q in new] == [10 * NS + k * 20 * MS for k in range(100)]


def test_truth_first_then_estimates_restart_and_a_straggler():
    """The truth stream restarts first; one estimate of the old time line is still on the way;
    then the new estimates: pairing recovers (two restarts counted, nothing silently lost)."""
    p = EstimateTruthPairer(max_age_s=0.05, reset_ns=2 * NS)
    _stream(p, 60 * NS, 50, 1000.0)
    t = 10 * NS
    assert p.add_truth(t, _truth(0.0, 0.0)) == [] and p.counters["clock_resets"] == 1
    assert p.add_estimate(61 * NS, np.ones(6), np.ones(6)) is True  # old straggler: pending
    new = _stream(p, t + 20 * MS, 50, 1.0)
    assert len(new) == 50 and p.counters["clock_resets"] == 2
    assert p.counters["restart_dropped"] == 1  # the straggler
    np.testing.assert_allclose([q.truth[0] for q in new], np.arange(1.0, 51.0))


def test_stale_truth_is_dropped_and_counted():
    p = EstimateTruthPairer(max_age_s=0.05, reset_ns=2 * NS)
    assert p.add_truth(100 * MS, _truth(0.0, 0.0)) == []
    assert p.add_truth(100 * MS, _truth(9.0, 0.0)) == []  # duplicate
    assert p.add_truth(90 * MS, _truth(9.0, 0.0)) == []  # late
    assert p.counters["stale_truth"] == 2 and p.counters["clock_resets"] == 0
    (pair,) = [p.add_estimate(100 * MS, np.ones(6), np.ones(6))]
    np.testing.assert_allclose(pair.truth, _truth(0.0, 0.0))  # the first truth kept
