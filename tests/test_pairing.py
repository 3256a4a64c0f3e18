"""Pairing estimates with truth: interpolation, out-of-sample rule."""

import math

import numpy as np
import pytest

from mfrpinp.core.pairing import EstimateTruthPairer, interpolate_state


def test_interpolation_wraps_theta():
    a, b = np.zeros(6), np.zeros(6)
    a[2], b[2] = math.pi - 0.1, -math.pi + 0.1
    a[0], b[0] = 0.0, 1.0
    mid = interpolate_state(0, a, 10, b, 5)
    assert mid[0] == pytest.approx(0.5)
    assert abs(abs(mid[2]) - math.pi) < 1e-9  # through π, not through 0


def test_pairs_only_out_of_sample_estimates():
    p = EstimateTruthPairer(max_gap_ns=100)
    assert p.add_estimate(15, np.ones(6), np.ones(6))
    assert p.add_truth(10, np.zeros(6)) == []
    pairs = p.add_truth(20, np.full(6, 2.0))
    assert len(pairs) == 1 and pairs[0].stamp_ns == 15
    np.testing.assert_allclose(pairs[0].truth[[0, 1, 3, 4, 5]], 1.0)
    # An estimate arriving after its truth is paired at once from the buffer.
    late = p.add_estimate(18, np.ones(6), np.ones(6))
    assert late.stamp_ns == 18 and p.counters["late_paired"] == 1
    np.testing.assert_allclose(late.truth[0], 1.6)
    # Exact stamp match pairs without interpolation.
    assert p.add_estimate(30, np.ones(6), np.ones(6))
    (pair,) = p.add_truth(30, np.full(6, 3.0))
    np.testing.assert_allclose(pair.truth, 3.0)
    # A truth gap longer than max_gap_ns is not interpolated across.
    assert p.add_estimate(200, np.ones(6), np.ones(6))
    assert p.add_truth(400, np.zeros(6)) == []
    assert p.counters["unpairable"] == 1
