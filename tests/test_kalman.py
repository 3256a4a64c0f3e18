"""The Kalman update helpers of ``mfrpinp.core.kalman`` against each other."""

from __future__ import annotations

import numpy as np

from mfrpinp.core.kalman import kalman_update, kalman_update_scalar, sanitize


def _psd(rng: np.random.Generator, n: int) -> np.ndarray:
    A = rng.normal(size=(n, n))
    return A @ A.T + 1e-3 * np.eye(n)


def test_the_scalar_update_is_the_general_update_of_one_measurement():
    """The estimator's per-step gyro fusion takes the scalar path: the same state, covariance
    and gating distance as the general update with a 1-row H, for random states and
    measurement rows (the heading, index 2, wrapped alike)."""
    rng = np.random.default_rng(0)
    for _ in range(50):
        x = rng.normal(size=7) * [1, 1, 3, 1, 1, 1, 0.1]
        P = _psd(rng, 7)
        h = np.zeros(7)
        h[rng.choice(7, size=2, replace=False)] = rng.normal(size=2)
        z, r = float(rng.normal()), float(rng.uniform(1e-4, 1.0))
        xs, Ps, d2s = kalman_update_scalar(x, P, z, h, r)
        xg, Pg, d2g = kalman_update(x, P, np.array([z]), h[None, :], np.array([[r]]))
        np.testing.assert_allclose(xs, xg, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(Ps, Pg, rtol=1e-10, atol=1e-12)
        assert np.isclose(d2s, d2g, rtol=1e-12)
        assert np.array_equal(Ps, Ps.T)
        assert np.all(np.linalg.eigvalsh(sanitize(Ps)) > 0)
        assert -np.pi < xs[2] <= np.pi
    # It informs: the measured direction's variance shrinks, the others' do not grow.
    assert Ps[np.abs(h) > 0][:, np.abs(h) > 0].trace() < P[np.abs(h) > 0][:, np.abs(h) > 0].trace()
    assert np.all(np.diag(Ps) <= np.diag(P) + 1e-12)


def test_a_measurement_without_innovation_variance_is_refused_not_divided_by():
    P = np.diag([1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0])  # yaw rate and bias exactly known
    h = np.array([0.0, 0, 0, 0, 0, 1, 1])
    x = np.zeros(7)
    xs, Ps, d2 = kalman_update_scalar(x, P, 0.3, h, 0.0)
    assert d2 == np.inf and np.array_equal(xs, x) and np.array_equal(Ps, P)
    assert kalman_update_scalar(x, P, 0.3, h, float("nan"))[2] == np.inf
