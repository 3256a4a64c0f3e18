"""Pairing estimates with truth: the training label operator, out-of-sample rule."""

import numpy as np

from mfrpinp.core.features import align_states
from mfrpinp.core.pairing import EstimateTruthPairer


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
