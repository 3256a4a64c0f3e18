"""The shared summary statistics (mfrpinp.core.stats) on values worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mfrpinp.core.stats import gaussian_nll, latency_percentiles, paper_rmse, rmse_by_state


def test_latency_percentiles_interpolate_linearly_and_say_none_without_samples():
    # 1..100: the 50th percentile sits halfway between 50 and 51, the 99th at 99 + 0.01.
    got = latency_percentiles(list(range(100, 0, -1)))
    assert got == {"p50": pytest.approx(50.5), "p99": pytest.approx(99.01)}
    assert latency_percentiles([]) == {"p50": None, "p99": None}


def test_rmse_row_norms_versus_per_state_columns():
    e = np.array([[3.0, 4.0], [0.0, 0.0]])
    assert paper_rmse(e) == pytest.approx(math.sqrt(25.0 / 2))  # mean of |row|², then √
    np.testing.assert_allclose(rmse_by_state(e), [math.sqrt(4.5), math.sqrt(8.0)])
    assert math.isnan(paper_rmse(np.zeros((0, 6))))


def test_gaussian_nll_is_the_mean_row_negative_log_density():
    rng = np.random.default_rng(1)
    err, std = rng.normal(size=(50, 6)), rng.uniform(0.2, 3.0, (50, 6))
    density = np.exp(-(err**2) / (2 * std**2)) / (std * math.sqrt(2 * math.pi))
    assert gaussian_nll(err, std) == pytest.approx(-np.mean(np.sum(np.log(density), axis=1)))
