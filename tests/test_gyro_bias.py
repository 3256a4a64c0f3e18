"""The windowed gyro-bias measurement (core/gyro_bias.py) and its use in the estimator."""

from __future__ import annotations

import math

import numpy as np
import pytest
from sim_data import biased_gyro_log

from mfrpinp.core.estimator import OnlineEstimator
from mfrpinp.core.gyro_bias import HeadingWindowBias
from mfrpinp.core.units import NS

HZ = 50
DT_NS = NS // HZ


def _window(w: float = 10.0) -> HeadingWindowBias:
    return HeadingWindowBias(w, bias_rw=5e-4, gyro_std=0.01, max_gap_s=0.2, gyro_keep_s=1.5)


def _turning(seconds: float, bias: float, rate=lambda t: 0.4 * math.sin(0.3 * t)):
    """Stamps [N], true yaw rate [N] and true heading [N] (wrapping through ±π) of a robot
    whose gyro reads ``rate + bias``."""
    t = np.arange(int(seconds * HZ)) * DT_NS
    r = np.array([rate(k / NS) for k in t])
    th = np.concatenate([[3.0], 3.0 + np.cumsum(r[:-1]) / HZ])
    return t, r, th


def test_the_window_measures_the_bias_through_a_frame_offset_and_the_wrap():
    bias = 0.02
    t, r, th = _turning(60.0, bias)
    rng = np.random.default_rng(0)
    win, got = _window(), []
    for k in range(len(t)):
        win.add_gyro(int(t[k]), r[k] + bias + rng.normal(0, 0.01))
        # The HF odometry: a constant frame offset, 0.01 rad of noise, wrapped to (-π, π].
        hf = math.remainder(th[k] + 0.3 + rng.normal(0, 0.01), math.tau)
        m = win.add_hf(int(t[k]), hf, 0.01**2)
        if m is not None:
            got.append((t[k] / NS, *m))
    stamps = np.array([g[0] for g in got])
    # Nothing before one window; then one every W/4.
    assert stamps[0] >= 10.0 and stamps[0] < 10.1
    assert np.allclose(np.diff(stamps), 2.5, atol=0.03)
    b = np.array([g[1] for g in got])
    sd = np.sqrt([g[2] for g in got])
    assert np.all(np.abs(b - bias) < 3 * sd)
    # Its stated std is what the HF noise, the gyro noise and the wander make (x4 overlap).
    assert 0.001 < sd[0] < 0.01


def test_a_gyro_gap_or_a_reset_starts_a_fresh_window():
    t, r, th = _turning(30.0, 0.0)
    win = _window(5.0)
    emitted = []
    for k in range(len(t)):
        if 400 <= k < 420:  # 0.4 s without gyro: longer than max_gap_s
            m = win.add_hf(int(t[k]), th[k], 1e-4)
        else:
            win.add_gyro(int(t[k]), r[k])
            m = win.add_hf(int(t[k]), th[k], 1e-4)
        if m is not None:
            emitted.append(t[k] / NS)
    # The first measurement comes 5 s after the gap (8.4 s), not at 5 s + k·1.25 s across it.
    assert emitted[0] == pytest.approx(5.0, abs=0.03)
    after = [s for s in emitted if s > 8.0]
    assert after[0] == pytest.approx(8.4 + 5.0, abs=0.05)
    win.reset()
    assert win.add_hf(int(t[-1]) + DT_NS, 0.0, 1e-4) is None


def test_bad_input_is_ignored_and_a_bad_window_refused():
    win = _window()
    win.add_gyro(0, float("nan"))
    assert win.add_hf(0, 0.0, 1e-4) is None  # no gyro yet
    win.add_gyro(0, 0.1)
    win.add_gyro(DT_NS, 0.1)
    assert win.add_hf(DT_NS, float("inf"), 1e-4) is None
    assert win.add_hf(DT_NS, 0.0, -1.0) is None
    assert win.add_hf(DT_NS + NS, 0.0, 1e-4) is None  # 1 s beyond the newest gyro sample
    with pytest.raises(ValueError):
        HeadingWindowBias(0.0, 5e-4, 0.01, 0.2, 1.5)


def _drive(est: OnlineEstimator, sl, hf_every: int = 1) -> None:
    """Wheels, IMU and a UKF-like HF stream: its heading follows the *raw* gyro between pose
    fixes once a second (what a wheels+IMU+LiDAR odometry does), the rest is the truth."""
    w, tr, imu = sl.wheels, sl.truth, sl.imu
    truth = dict(zip(tr.stamp_ns.tolist(), tr.state, strict=True))
    j, hf_th, last_t = 0, None, None
    for k, (t, u) in enumerate(zip(w.stamp_ns.tolist(), w.omega, strict=True)):
        while j < len(imu.stamp_ns) and imu.stamp_ns[j] <= t:
            est.on_imu(int(imu.stamp_ns[j]), imu.gyro[j], imu.accel[j])
            j += 1
        est.on_wheels(t, u)
        if t in truth and k % hf_every == 0:
            s = truth[t].copy()
            if hf_th is None or k % HZ == 0:
                hf_th = float(s[2])  # a pose fix
            else:
                hf_th += float(imu.gyro[j - 1, 2]) * (t - last_t) / NS
            last_t = t
            s[2] = hf_th
            est.on_hf(t, s)


def test_the_estimator_learns_the_bias_from_an_odometry_that_follows_the_raw_gyro():
    bias = 0.02
    cfg, sl = biased_gyro_log(bias, 60.0)
    windowed = OnlineEstimator(cfg)
    _drive(windowed, sl)
    per_state = OnlineEstimator(
        cfg.model_copy(
            update={"inference": cfg.inference.model_copy(update={"gyro_bias_window_s": 0.0})}
        )
    )
    _drive(per_state, sl)
    assert windowed.counters["bias_updates"] >= 15
    assert abs(windowed.gyro_bias - bias) < 0.15 * bias
    # State by state, the odometry's heading turns with the raw gyro: the bias looks smaller.
    assert abs(per_state.gyro_bias - bias) > 2 * abs(windowed.gyro_bias - bias)


def test_a_consider_update_leaves_the_frozen_state_and_its_variance_alone():
    from mfrpinp.core.kalman import kalman_update

    rng = np.random.default_rng(1)
    A = rng.normal(size=(7, 7))
    P = A @ A.T + 0.1 * np.eye(7)
    x = rng.normal(size=7)
    H = np.eye(7)[[2]]  # a heading measurement, correlated with the bias through P
    z, R = np.array([x[2] + 0.5]), np.array([[0.01]])
    xf, Pf, _ = kalman_update(x, P, z, H, R, frozen=(6,))
    xu, Pu, _ = kalman_update(x, P, z, H, R)
    assert xf[6] == x[6] and Pf[6, 6] == pytest.approx(P[6, 6], rel=1e-12)
    assert xu[6] != x[6] and Pu[6, 6] < P[6, 6]  # unfrozen, the heading moves the bias
    assert xf[2] == pytest.approx(xu[2])  # the measured state is updated the same way
    assert np.all(np.linalg.eigvalsh(Pf) > 0) and np.allclose(Pf, Pf.T)
