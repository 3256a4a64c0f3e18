"""The shared summary statistics (mfrpinp.core.stats) on values worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mfrpinp.core.stats import (
    box_coverage,
    covered_rows,
    gaussian_nll,
    latency_percentiles,
    paper_rmse,
    rmse_by_state,
)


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


def test_box_coverage_counts_rows_inside_on_every_column_and_drops_nonfinite_on_request():
    half = np.ones((4, 2))
    err = np.array([[0.5, -1.0], [1.0, 1.5], [np.nan, 0.0], [-0.2, 0.2]])
    # The boundary is inside; row 1 misses on its second column; row 2 has no reference.
    np.testing.assert_array_equal(covered_rows(err, half), [True, False, False, True])
    assert box_coverage(err, half) == pytest.approx(2 / 4)
    assert box_coverage(err, half, drop_nonfinite=True) == pytest.approx(2 / 3)
    assert box_coverage(err[:, :1], half[:, :1]) == pytest.approx(3 / 4)  # a column subset
    assert box_coverage(err, 1.0) == pytest.approx(2 / 4)  # a scalar half broadcasts
    assert math.isnan(box_coverage(err[:0], half[:0]))
    assert math.isnan(box_coverage(err[2:3], half[2:3], drop_nonfinite=True))
