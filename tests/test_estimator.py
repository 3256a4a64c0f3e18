"""The online estimator (pure core): physics fallback, stale stamps, clock resets, gaps, IMU."""

from __future__ import annotations

import numpy as np
import pytest
from sim_data import biased_gyro_log

from mfrpinp.config import load_config
from mfrpinp.core.estimator import OnlineEstimator
from mfrpinp.core.groundtruth import GroundTruthFuser
from mfrpinp.core.physics import g2
from mfrpinp.core.sim import simulate
from mfrpinp.core.streams import merged_events
from mfrpinp.core.units import NS

CFG = load_config(overrides=["model.context_len=4"], env={})


@pytest.fixture(scope="module")
def log():
    return simulate(CFG, 12.0, seed=8)


def _drive(est: OnlineEstimator, log, shift_ns: int = 0, until_s: float | None = None):
    """Wheels then the HF (truth) state of the same stamp, as over the bus; IMU in stamp order."""
    w, tr, imu = log.wheels, log.truth, log.imu
    truth = dict(zip(tr.stamp_ns.tolist(), tr.state, strict=True))
    outs, j = [], 0
    t_end = None if until_s is None else int(w.stamp_ns[0] + until_s * NS)
    for t, u in zip(w.stamp_ns.tolist(), w.omega, strict=True):
        if t_end is not None and t > t_end:
            break
        while j < len(imu.stamp_ns) and imu.stamp_ns[j] <= t:
            est.on_imu(int(imu.stamp_ns[j]) + shift_ns, imu.gyro[j], imu.accel[j])
            j += 1
        outs.append(est.on_wheels(t + shift_ns, u))
        if t in truth:
            est.on_hf(t + shift_ns, truth[t])
    return outs


def test_physics_fallback_is_g2_from_the_filtered_state(log):
    """With a near-exact HF state on all six components and the gyro off, the filter's update
    is (almost) the HF state, so each physics estimate is one g2 step from the truth; its σ is
    the propagated covariance's, the physics process noise, never a model's q̂."""
    cfg = load_config(
        overrides=[
            "model.context_len=4",
            "inference.fuse_gyro=false",
            "inference.hf_update_states=[x, y, theta, xdot, ydot, thetadot]",
        ],
        env={},
    )
    est = OnlineEstimator(cfg)
    w, tr = log.wheels, log.truth
    truth = dict(zip(tr.stamp_ns.tolist(), tr.state, strict=True))
    outs = []
    for t, u in zip(w.stamp_ns.tolist(), w.omega, strict=True):
        if t > w.stamp_ns[0] + 2 * NS:
            break
        outs.append(est.on_wheels(t, u))
        if t in truth:
            est.on_hf(t, truth[t], np.eye(6) * 1e-14)
    assert outs[0] is None and all(o is not None for o in outs[1:])
    assert {o.mode for o in outs[1:]} == {"physics"}
    for k in (10, 50, 90):
        o = outs[k + 1]
        dt = (w.stamp_ns[k + 1] - w.stamp_ns[k]) / NS
        x = g2(log.truth.state[k], w.omega[k], dt, cfg.robot)
        np.testing.assert_allclose(o.mean, x, atol=1e-6)
        np.testing.assert_allclose(o.std_raw, np.sqrt(np.diag(o.cov)))
        # One physics step of process noise on top of a near-zero P.
        q = np.asarray(cfg.inference.physics_process_std) ** 2 * dt
        np.testing.assert_allclose(np.diag(o.cov), q, rtol=0.05, atol=1e-9)
        np.testing.assert_allclose(o.prior, o.mean, atol=1e-9)  # no model: shadow ≈ estimate


def test_covariance_is_symmetric_psd_and_grows_through_a_denial(log):
    est = OnlineEstimator(CFG)
    outs = _drive(est, log, until_s=4.0)  # HF after every wheel sample
    w = log.wheels
    n = len(outs)
    stds, ages = [], []
    j = int(np.searchsorted(log.imu.stamp_ns, w.stamp_ns[n - 1], side="right"))
    for i in range(n, n + 300):  # 6 s without HF
        t = int(w.stamp_ns[i])
        while j < len(log.imu.stamp_ns) and log.imu.stamp_ns[j] <= t:
            est.on_imu(int(log.imu.stamp_ns[j]), log.imu.gyro[j], log.imu.accel[j])
            j += 1
        o = est.on_wheels(t, w.omega[i])
        assert o is not None and np.all(np.isfinite(o.mean)) and np.all(np.isfinite(o.cov))
        np.testing.assert_allclose(o.cov, o.cov.T, atol=1e-15)
        assert np.linalg.eigvalsh(o.cov).min() >= 0
        stds.append(np.hypot(o.std_raw[0], o.std_raw[1]))
        ages.append(o.hf_age_s)
    assert np.all(np.diff(stds) > 0)  # position uncertainty only grows without HF
    assert ages[-1] > 5.5 and np.all(np.diff(ages) > 0)
    # The next HF state is fused: the position σ collapses back towards the HF's.
    t = int(w.stamp_ns[n + 299])
    est.on_hf(t, log.truth.state[n + 299], np.eye(6) * 1e-4)
    o = est.on_wheels(int(w.stamp_ns[n + 300]), w.omega[n + 300])
    assert np.hypot(o.std_raw[0], o.std_raw[1]) < 0.2 * stds[-1]


def test_an_hf_state_is_fused_by_its_covariance_not_snapped(log):
    def offset_after(cov_scale: float) -> float:
        est = OnlineEstimator(CFG)
        _drive(est, log, until_s=2.0)
        t = est.stamp_ns
        x = est.state[:6]
        x[0] += 1.0  # an HF state 1 m ahead in x
        est.on_hf(t, x, np.eye(6) * cov_scale)
        return float(est.state[0] - (x[0] - 1.0))

    tight, loose = offset_after(1e-8), offset_after(1.0)
    assert tight > 0.99  # a near-certain HF state wins
    assert 0.0 < loose < 0.5  # an uncertain one moves the estimate only part of the way
    est = OnlineEstimator(CFG)
    _drive(est, log, until_s=1.0)
    before = est.state
    bad = np.eye(6)
    bad[0, 0] = np.nan
    est.on_hf(est.stamp_ns, before[:6] + 1.0, bad)
    np.testing.assert_array_equal(est.state, before)  # refused, counted
    assert est.counters["hf_rejected"] == 1


def test_the_gyro_bias_is_learned_while_hf_arrives_and_held_in_a_denial():
    bias = 0.03  # rad/s, constant
    cfg, sl = biased_gyro_log(bias, 30.0)
    est = OnlineEstimator(cfg)
    outs = _drive(est, sl, until_s=25.0)
    assert abs(est.gyro_bias - bias) < 0.3 * bias
    # The filter's yaw rate is the de-biased gyro, not the raw one.
    o = [x for x in outs if x is not None][-1]
    i = int(np.searchsorted(sl.truth.stamp_ns, o.stamp_ns))
    assert abs(o.mean[5] - sl.truth.state[i, 5]) < 0.5 * bias
    off = load_config(overrides=["model.context_len=4", "inference.gyro_bias=false"], env={})
    est2 = OnlineEstimator(off)
    _drive(est2, sl, until_s=25.0)
    assert est2.gyro_bias == 0.0


def test_stale_and_duplicated_stamps_are_dropped(log):
    est = OnlineEstimator(CFG)
    outs = _drive(est, log, until_s=1.0)
    t_last = int(log.wheels.stamp_ns[len(outs) - 1])
    assert est.on_wheels(t_last, np.ones(2)) is None  # duplicate
    assert est.on_wheels(t_last - NS // 2, np.ones(2)) is None  # 0.5 s back: stale
    assert est.counters["clock_resets"] == 0
    assert est.counters["stale_wheels"] == 2  # dropped, not silently
    assert est.on_wheels(t_last + NS // 50, np.ones(2)) is not None  # the recursion goes on


def test_every_counter_exists_from_construction_and_no_key_appears_later(log):
    """Health consumers see one fixed set of counter names from the first message: each starts
    at 0, and driving the estimator through what it counts adds no key."""
    from mfrpinp.core.estimator import COUNTERS
    from mfrpinp.core.feature_stats import FeatureStats
    from mfrpinp.core.log_samples import log_samples
    from mfrpinp.core.model.networks import MFRPINP

    assert len(set(COUNTERS)) == len(COUNTERS)
    est = OnlineEstimator(CFG)
    assert est.counters == dict.fromkeys(COUNTERS, 0)
    samples, _ = log_samples(log, CFG, "truth")
    est.set_model(MFRPINP(CFG.model, FeatureStats.fit(samples)), 1)  # untrained: some refused
    outs = _drive(est, log, until_s=3.0)
    assert set(est.counters) == set(COUNTERS)
    t = est.stamp_ns
    est.on_wheels(t, np.ones(2))  # duplicate: stale
    est.on_imu(int(log.imu.stamp_ns[0]), log.imu.gyro[0], log.imu.accel[0])  # long past: stale
    bad = np.eye(6)
    bad[1, 1] = np.nan
    est.on_hf(t, est.state[:6], bad)  # refused
    est.on_hf(t, est.state[:6] + np.array([50.0, 0, 0, 0, 0, 0]), np.eye(6) * 1e-4)  # far: reset
    assert set(est.counters) == set(COUNTERS)
    _drive(est, log, until_s=1.0)  # the source restarts from its beginning: clock resets
    assert set(est.counters) == set(COUNTERS)
    c = est.counters
    assert c["steps"] >= len(outs) - 1 and c["reanchors"] > 0
    assert c["learned"] + c["model_rejected"] > 0
    for name in ("stale_wheels", "stale_imu", "hf_rejected", "hf_resets", "clock_resets"):
        assert c[name] >= 1, name
    assert c["imu_clock_resets"] == 1


def test_a_restarted_source_restarts_the_recursion(log):
    est = OnlineEstimator(CFG)
    first = _drive(est, log, shift_ns=60 * NS)  # the source ran once, 60 s later in its clock
    again = _drive(est, log)  # ... and restarts from its beginning
    assert est.counters["clock_resets"] == 1
    assert est.counters["imu_clock_resets"] == 1  # the IMU's clock, judged on its own
    assert est.counters["stale_wheels"] == 0 and est.counters["stale_imu"] == 0
    assert again[0] is None and all(o is not None for o in again[1:])  # not stuck as stale
    # The fresh recursion is the same as a fresh estimator's (the old one left no trace).
    fresh = _drive(OnlineEstimator(CFG), log)
    for a, b in zip(again[1:], fresh[1:], strict=True):
        np.testing.assert_array_equal(a.mean, b.mean)
    assert len(first) == len(again)


def test_a_gap_longer_than_max_step_is_stepped_with_physics(log):
    est = OnlineEstimator(CFG)
    outs = _drive(est, log, until_s=1.0)
    t = int(log.wheels.stamp_ns[len(outs) - 1])
    gap = int(0.45 * NS)  # < inference.max_gap_s, so no restart, but it is a long step
    o = est.on_wheels(t + gap, np.array([5.0, 5.0]))
    assert o is not None and o.mode == "physics" and np.all(np.isfinite(o.mean))


def test_ground_truth_fuser_restarts_on_a_clock_reset(log):
    def run(fuser, shift_ns=0):
        n = 0
        for ev in merged_events(log):
            i, t = ev.index, ev.stamp_ns + shift_ns
            if ev.stream == "wheels":
                n += len(fuser.feed_wheels(t, log.wheels.omega[i]))
            elif ev.stream == "imu":
                n += len(fuser.feed_imu(t, log.imu.gyro[i], log.imu.accel[i]))
            else:
                o = getattr(log, ev.stream)
                n += len(fuser.feed_odom(ev.stream, t, o.pose[i], o.pose_cov[i]))
        return n

    fuser = GroundTruthFuser(CFG)
    n1 = run(fuser, shift_ns=60 * NS)
    n2 = run(fuser)  # replayed from the start: a fresh filter, the same outputs again
    assert fuser.counters()["clock_resets"] == 1
    assert n1 > 500 and n2 == n1


def test_newest_residual_is_observed_only_between_hf_anchors(log):
    est = OnlineEstimator(CFG)
    _drive(est, log, until_s=1.0)  # HF (truth) after every wheel sample: re-anchored
    assert est.stream.newest_residual_observed()
    w = log.wheels
    t = int(w.stamp_ns[51])
    est.on_wheels(t + 20_000_000, w.omega[51])  # no HF for this one: anchored on an estimate
    assert not est.stream.newest_residual_observed()
    est.on_wheels(t + 40_000_000, w.omega[51])
    assert not est.stream.newest_residual_observed()  # a recursion: our own corrections


def test_guard_rails_refuse_a_velocity_correction_far_beyond_the_training_scale():
    """A learned step whose velocity correction to the g2 step exceeds
    ``max_velocity_correction_scales`` × out_scale (body frame) is refused; one within it, and
    any when no out_scale is known, passes; non-finite or σ ≤ 0 never does."""
    from mfrpinp.core.guard_rails import plausible_step
    from mfrpinp.core.increments import from_increment, to_increment
    from mfrpinp.core.physics import g1

    x = np.array([1.0, 2.0, 0.7, 0.3, 0.25, 0.2])  # heading 0.7: body ≠ inertial axes
    u, dt = np.array([3.0, 3.5]), 0.02
    phys, kin = g2(x, u, dt, CFG.robot), g1(x, u, dt, CFG.robot)
    scale = np.full(6, 0.01)
    k = CFG.inference.max_velocity_correction_scales
    std = np.full(6, 0.1)

    def corrected(dvy_b: float) -> np.ndarray:
        inc = to_increment(phys, x)
        inc[4] += dvy_b  # lateral body velocity
        return from_increment(inc, x)

    assert plausible_step(corrected(0.5 * k * 0.01), std, phys, kin, x, CFG, scale)
    assert not plausible_step(corrected(1.5 * k * 0.01), std, phys, kin, x, CFG, scale)
    assert plausible_step(corrected(1.5 * k * 0.01), std, phys, kin, x, CFG, None)
    assert not plausible_step(corrected(0.0), np.zeros(6), phys, kin, x, CFG, scale)
    bad = corrected(0.0)
    bad[3] = np.nan
    assert not plausible_step(bad, std, phys, kin, x, CFG, scale)


def test_the_estimator_takes_the_correction_scale_from_the_model(log):
    from mfrpinp.core.feature_stats import FeatureStats
    from mfrpinp.core.log_samples import log_samples
    from mfrpinp.core.model.networks import MFRPINP

    samples, _ = log_samples(log, CFG, "truth")
    model = MFRPINP(CFG.model, FeatureStats.fit(samples))
    est = OnlineEstimator(CFG)
    est.set_model(model, 3)
    assert np.array_equal(est.out_scale, model.out_scale.double().numpy())
    assert np.allclose(est.out_scale, FeatureStats.fit(samples).out_scale, rtol=1e-6)


def test_velocity_floor_raises_only_what_is_below_and_stays_psd():
    from mfrpinp.core.kalman import velocity_floor

    rng = np.random.default_rng(3)
    for _ in range(50):
        A = rng.normal(size=(6, 6))
        P = A @ A.T * rng.uniform(1e-4, 1.0)
        B = rng.normal(size=(2, 2))
        R = B @ B.T * rng.uniform(1e-4, 1.0)
        out = velocity_floor(P, R)
        np.testing.assert_allclose(out, out.T, atol=1e-14)
        assert np.linalg.eigvalsh(out - P).min() >= -1e-12  # only adds
        assert np.linalg.eigvalsh(out[3:5, 3:5] - R).min() >= -1e-12  # covers R
        keep = np.ones((6, 6), bool)
        keep[3:5, 3:5] = False
        np.testing.assert_array_equal(out[keep], P[keep])  # nothing outside the block
    P = np.diag([1.0, 1, 1, 0.5, 0.5, 1])
    assert velocity_floor(P, np.diag([0.1, 0.2])) is P  # already covered: untouched


def test_a_denial_publishes_at_least_the_fused_velocity_covariance(log):
    """The learned velocity is taught the fused velocities, whose own error does not leave
    through a denial: the published velocity block stays ⪰ the last fused state's R_vv. With
    the floor off and a small step noise (as a learned step's) it falls below it, F taking the
    velocity from the wheels again."""
    R = np.diag([1e-4, 1e-4, 1e-4, 4e-3, 4e-3, 1e-3])
    mins = {}
    for floor in (True, False):
        cfg = load_config(
            overrides=[
                "model.context_len=4",
                f"inference.hf_velocity_floor={floor}",
                "inference.physics_process_std=[0.001, 0.001, 0.001, 0.001, 0.001, 0.001]",
            ],
            env={},
        )
        est = OnlineEstimator(cfg)
        w, tr = log.wheels, log.truth
        n = 200
        for i in range(n):
            est.on_wheels(int(w.stamp_ns[i]), w.omega[i])
            est.on_hf(int(tr.stamp_ns[i]), tr.state[i], R)
        low = []
        for i in range(n, n + 150):  # 3 s without HF
            o = est.on_wheels(int(w.stamp_ns[i]), w.omega[i])
            assert o is not None and np.all(np.isfinite(o.cov))
            low.append(np.linalg.eigvalsh(o.cov[3:5, 3:5] - R[3:5, 3:5]).min())
        mins[floor] = min(low)
    assert mins[True] >= -1e-12
    assert mins[False] < -1e-4


def test_the_anchor_part_of_sigma_is_the_fused_states_own_error_propagated(log):
    """``anchor_std``: the last fused state's R on its fused rows right after it (velocity at
    least R_vv), carried through F in a denial, never above the published σ; while the
    estimate's own error grows, its share of σ falls."""
    R = np.diag([4e-4, 4e-4, 1e-4, 4e-3, 4e-3, 1e-3])
    est = OnlineEstimator(CFG)
    w, tr = log.wheels, log.truth
    for i in range(100):
        est.on_wheels(int(w.stamp_ns[i]), w.omega[i])
        est.on_hf(int(tr.stamp_ns[i]), tr.state[i], R)
    shares = []
    for i in range(100, 400):  # 6 s without HF
        o = est.on_wheels(int(w.stamp_ns[i]), w.omega[i])
        assert o is not None and np.all(np.isfinite(o.anchor_std))
        assert np.all(o.anchor_std <= o.std_raw * (1 + 1e-12))
        if i == 100:  # one step after the fused state: its R, moved by one step's F
            rows = [0, 1, 2, 3, 4]  # inference.hf_update_states' default: x, y, θ, ẋ, ẏ
            assert len(CFG.inference.hf_update_states) == 5
            np.testing.assert_allclose(o.anchor_std[rows], np.sqrt(np.diag(R))[rows], rtol=0.05)
            assert o.anchor_std[5] == 0.0  # the yaw rate is not fused
            assert np.all(o.anchor_std[3:5] >= np.sqrt(R[3, 3]) * (1 - 1e-12))
        shares.append(o.anchor_std[0] / o.std_raw[0])
    assert shares[0] > 0.5 and shares[-1] < 0.5 * shares[0]


def test_every_physics_step_says_why(log):
    """A step taken by the physics fallback is counted under its reason: no model yet, the
    context ring still filling after a (re)start, a step longer than model.max_step_s, or the
    guard rails (model_rejected); the reasons add up to the steps that were not learned."""
    from mfrpinp.core.feature_stats import FeatureStats
    from mfrpinp.core.log_samples import log_samples
    from mfrpinp.core.model.networks import MFRPINP

    cfg = load_config(overrides=["model.context_len=4", "inference.max_gap_s=2"], env={})
    bare = OnlineEstimator(cfg)
    _drive(bare, log, until_s=1.0)
    assert bare.counters["physics_no_model"] == bare.counters["steps"] > 0

    est = OnlineEstimator(cfg)
    samples, _ = log_samples(log, cfg, "truth")
    est.set_model(MFRPINP(cfg.model, FeatureStats.fit(samples)), 1)
    outs = _drive(est, log, until_s=1.0)
    N = cfg.model.context_len
    c = est.counters
    assert c["physics_no_model"] == 0 and c["physics_long_step"] == 0
    assert c["physics_filling"] == N  # steps 2 .. N+1 see a ring of 1 .. N steps
    assert c["learned"] + c["model_rejected"] == c["steps"] - N
    t = int(log.wheels.stamp_ns[len(outs) - 1])
    est.on_wheels(t + NS, np.array([5.0, 5.0]))  # 1 s: longer than max_step_s, not a restart
    assert est.counters["physics_long_step"] == 1 and est.counters["restarts"] == 0
    for k in range(1, N + 3):  # the long step restarted the ring: it fills again
        est.on_wheels(t + NS + k * NS // 50, np.array([5.0, 5.0]))
    c = est.counters
    assert c["physics_filling"] == 2 * N
    reasons = ("physics_no_model", "physics_filling", "physics_long_step", "model_rejected")
    assert c["steps"] - c["learned"] == sum(c[r] for r in reasons)  # physics or non-finite
