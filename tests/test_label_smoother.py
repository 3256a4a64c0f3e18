"""The label smoother: fused poses → a smoothed trajectory whose derivatives are the velocities."""

from __future__ import annotations

import numpy as np
import pytest

from mfrpinp.core.geometry import wrap_angle
from mfrpinp.core.label_smoother import smooth_states
from mfrpinp.core.units import NS

DT_NS = 20_000_000  # 50 Hz


def _circle(n: int, omega: float = 0.5, radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A robot on a circle at constant speed: stamps [n], true states [n, 6]."""
    t = np.arange(n) * DT_NS
    th = omega * t / NS
    v = omega * radius
    x = np.stack(
        [
            radius * np.cos(th),
            radius * np.sin(th),
            wrap_angle(th + np.pi / 2),
            -v * np.sin(th),
            v * np.cos(th),
            np.full(n, omega),
        ],
        axis=1,
    )
    return t, x


def _err(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    e = a - b
    e[:, 2] = wrap_angle(e[:, 2])
    return e


def test_noisy_poses_give_accurate_velocities_through_a_heading_wrap():
    """1 cm / 10 mrad pose noise, a fused velocity that is biased (+0.05 m/s forward, as a UKF's
    own wheel model makes it): the smoothed pose is closer to the truth than the input, and its
    velocities are unbiased and accurate to a few mm/s — finite differences of the poses are off
    by ~0.7 m/s. The heading passes ±π several times without a jump."""
    t, truth = _circle(3000)
    rng = np.random.default_rng(1)
    noisy = truth.copy()
    noisy[:, :3] += rng.normal(0, [0.01, 0.01, 0.01], (len(t), 3))
    noisy[:, 2] = wrap_angle(noisy[:, 2])
    noisy[:, 3:5] *= 1.1  # the input's velocities are not read
    s = smooth_states(t, noisy, 0.2)
    inner = slice(100, -100)  # away from the two ends (one-sided there)
    e = _err(s, truth)[inner]
    rms = np.sqrt(np.mean(e**2, axis=0))
    assert np.all(rms[:3] < 0.004), rms
    assert np.all(rms[3:] < 0.01), rms
    assert abs(np.mean(e[:, 3])) < 2e-3 and abs(np.mean(e[:, 4])) < 2e-3
    fd = np.diff(noisy[:, 0]) / (DT_NS / NS)
    assert np.sqrt(np.mean((fd - truth[1:, 3]) ** 2)) > 0.3
    assert np.all(np.abs(s[:, 2]) <= np.pi)
    assert np.max(np.abs(_err(s[1:], s[:-1])[:, 2])) < 0.05  # no wrap jump


def test_a_longer_time_scale_smooths_more():
    t, truth = _circle(1500)
    noisy = truth.copy()
    noisy[:, :2] += np.random.default_rng(2).normal(0, 0.02, (len(t), 2))
    rms = [
        np.sqrt(np.mean(_err(smooth_states(t, noisy, tau), truth)[100:-100, 3] ** 2))
        for tau in (0.05, 0.2)
    ]
    assert rms[1] < 0.5 * rms[0], rms


def test_a_gap_splits_the_runs_and_bad_rows_stay_missing():
    """A 2 s gap with a 1 m jump across it (a reset of the HF odometry): the states before the
    gap are those of smoothing that run alone. A non-finite row comes back NaN; its neighbours
    are still smoothed."""
    t, truth = _circle(800)
    t2 = t.copy()
    t2[400:] += 2 * NS
    x = truth.copy()
    x[400:, 0] += 1.0
    x[200] = np.nan
    s = smooth_states(t2, x, 0.2)
    alone = smooth_states(t2[:400], x[:400], 0.2)
    np.testing.assert_allclose(s[:400], alone, equal_nan=True)
    assert np.all(np.isnan(s[200])) and np.all(np.isfinite(s[199])) and np.all(np.isfinite(s[201]))
    assert np.all(np.isfinite(s[400:]))
    assert abs(s[410, 0] - x[410, 0]) < 0.01  # the jump is not smeared over the gap


def test_too_few_states_come_back_missing():
    t, x = _circle(2)
    assert np.all(np.isnan(smooth_states(t, x, 0.2)))


@pytest.mark.parametrize(
    ("stamps", "states", "tau", "match"),
    [
        (np.array([0, 2, 1]), np.zeros((3, 6)), 0.2, "strictly increasing"),
        (np.array([0, 1, 2]), np.zeros((3, 5)), 0.2, r"\[M, 6\]"),
        (np.array([0, 1, 2]), np.zeros((3, 6)), 0.0, "smoothing_s"),
    ],
)
def test_bad_input_is_refused_with_a_clear_error(stamps, states, tau, match):
    with pytest.raises(ValueError, match=match):
        smooth_states(stamps, states, tau)
