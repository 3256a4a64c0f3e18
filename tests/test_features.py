"""The feature builder: increments, HF alignment, no future leakage, streaming == batch."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mfrpinp.config import Config, RobotParams
from mfrpinp.core import features as F  # noqa: N812
from mfrpinp.core.feature_stats import FeatureStats
from mfrpinp.core.feature_stream import FeatureStream
from mfrpinp.core.increments import from_increment, std_from_increment, to_increment
from mfrpinp.core.sim import simulate

P = RobotParams()
N = 6
MAX_AGE = 0.05


@pytest.fixture(scope="module")
def log():
    return simulate(Config(), 20.0, seed=5)


def _build(wheel_ns, omega, hf_ns, hf_state, n=N):
    return F.samples_from_hf(wheel_ns, omega, hf_ns, hf_state, P, n, MAX_AGE)


def _row(s: F.Samples, k: int) -> int:
    hits = np.nonzero(s.index == k)[0]
    assert hits.size == 1, f"no sample anchored at k={k}"
    return int(hits[0])


def test_increment_round_trip_and_rigid_invariance():
    rng = np.random.default_rng(0)
    anchor = rng.normal(size=(50, 6))
    anchor[:, 2] = rng.uniform(-math.pi, math.pi, 50)
    state = anchor + rng.normal(scale=0.3, size=(50, 6))
    state[:, 2] = F.wrap_angle(state[:, 2])
    inc = to_increment(state, anchor)
    np.testing.assert_allclose(from_increment(inc, anchor), state, atol=1e-12)
    # The same motion seen after moving and turning the whole world: identical increments.
    phi, t = 1.3, np.array([5.0, -2.0])
    c, s = math.cos(phi), math.sin(phi)

    def move(x):
        y = x.copy()
        y[:, 0] = c * x[:, 0] - s * x[:, 1] + t[0]
        y[:, 1] = s * x[:, 0] + c * x[:, 1] + t[1]
        y[:, 2] = F.wrap_angle(x[:, 2] + phi)
        y[:, 3] = c * x[:, 3] - s * x[:, 4]
        y[:, 4] = s * x[:, 3] + c * x[:, 4]
        return y

    np.testing.assert_allclose(to_increment(move(state), move(anchor)), inc, atol=1e-12)


def test_heading_difference_is_wrapped():
    a = np.array([0, 0, math.pi - 0.01, 0, 0, 0.0])
    x = np.array([0, 0, -math.pi + 0.01, 0, 0, 0.0])
    assert to_increment(x, a)[2] == pytest.approx(0.02)


def test_std_from_increment_rotates_variances():
    anchor = np.array([0, 0, math.pi / 2, 0, 0, 0.0])
    std = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    out = std_from_increment(std, anchor)
    # A quarter turn swaps the body x/y axes onto inertial y/x.
    np.testing.assert_allclose(out, [2.0, 1.0, 3.0, 5.0, 4.0, 6.0], atol=1e-12)


def test_alignment_uses_latest_past_state_moved_by_its_velocity():
    hf_ns = np.array([0, 20_000_000, 40_000_000], dtype=np.int64)
    hf = np.zeros((3, 6))
    hf[:, 3] = 1.0  # 1 m/s along x
    hf[:, 0] = [0.0, 0.02, 0.04]
    hf[2, 0] = 99.0  # a future sample that must not be used for the query at 30 ms
    q = np.array([30_000_000, 20_000_000, 200_000_000, -1], dtype=np.int64)
    out, ok = F.align_states(q, hf_ns, hf, max_age_s=0.05)
    assert ok.tolist() == [True, True, False, False]
    assert out[0, 0] == pytest.approx(0.02 + 0.01)  # from the 20 ms sample, moved 10 ms
    assert out[1, 0] == pytest.approx(0.02)  # an exact stamp is used as is
    assert np.isnan(out[2]).all() and np.isnan(out[3]).all()


def test_shapes_and_context_of_one(log):
    w, tr = log.wheels, log.truth
    for n in (1, N):
        s = _build(w.stamp_ns, w.omega, tr.stamp_ns, tr.state, n)
        B = len(s)
        assert len(w.stamp_ns) - 1 - n == B  # every k in [n, K-2]
        assert s.ctx_x.shape == (B, n, F.X_DIM) and s.ctx_f.shape == (B, n, F.F_DIM)
        assert s.ctx_lf.shape == (B, n, 6) and s.ctx_res.shape == (B, n, F.RES_DIM)
        assert s.tgt_x.shape == (B, F.X_DIM) and s.label.shape == (B, 6)
        assert s.has_label.all()
        # τ: the newest context transition starts one step before the anchor; target τ = 0.
        k = s.index[0]
        assert s.ctx_x[0, -1, 3] == pytest.approx((w.stamp_ns[k - 1] - w.stamp_ns[k]) * 1e-9)
        assert np.all(s.tgt_x[:, 3] == 0)
        np.testing.assert_array_equal(s.stamp_ns, w.stamp_ns[s.index + 1])


def test_priors_and_label_match_the_physics(log):
    w, tr = log.wheels, log.truth
    s = _build(w.stamp_ns, w.omega, tr.stamp_ns, tr.state)
    k = s.index
    dt = (w.stamp_ns[k + 1] - w.stamp_ns[k]) * 1e-9
    p1 = F.g1(tr.state[k], w.omega[k], dt, P)
    np.testing.assert_allclose(from_increment(s.prior_g1, s.anchor), p1, atol=1e-9)
    np.testing.assert_allclose(s.label_state(), tr.state[k + 1], atol=1e-9)


def test_no_future_leakage_in_features(log):
    """The sample for k+1 is bit-identical whatever the data stamped after t_k contains."""
    w, tr = log.wheels, log.truth
    base = _build(w.stamp_ns, w.omega, tr.stamp_ns, tr.state)
    rng = np.random.default_rng(1)
    for k in (N, 137, 500, len(w.stamp_ns) - 3):
        tk = w.stamp_ns[k]
        future_w = w.stamp_ns > tk
        future_h = tr.stamp_ns > tk
        omega = w.omega.copy()
        omega[future_w] = rng.normal(scale=50.0, size=omega[future_w].shape)
        hf = tr.state.copy()
        hf[future_h] = rng.normal(scale=100.0, size=hf[future_h].shape)
        # Later stamps move too (all but t_{k+1}, which is the query instant itself).
        wns = w.stamp_ns.copy()
        wns[k + 2 :] += 7_000_000
        hns = tr.stamp_ns.copy()
        hns[future_h] += 3_000_000
        pert = _build(wns, omega, hns, hf)
        i, j = _row(base, k), _row(pert, k)
        for name in (*F.Samples.INPUTS, "anchor", "stamp_ns"):
            np.testing.assert_array_equal(getattr(pert, name)[j], getattr(base, name)[i], name)
        # The perturbation is real: it reaches the label, and the next sample's inputs.
        assert not np.allclose(pert.label[j], base.label[i])
        if k + 1 <= base.index.max():
            assert not np.array_equal(pert.tgt_x[_row(pert, k + 1)], base.tgt_x[_row(base, k + 1)])


def test_features_do_react_to_data_at_k(log):
    # Sanity for the leakage test: data stamped exactly t_k *is* an input of the k+1 sample.
    w, tr = log.wheels, log.truth
    k = 300
    base = _build(w.stamp_ns, w.omega, tr.stamp_ns, tr.state)
    omega = w.omega.copy()
    omega[k] += 1.0
    hf = tr.state.copy()
    hf[k, 5] += 0.1
    pert = _build(w.stamp_ns, omega, tr.stamp_ns, hf)
    i = _row(base, k)
    assert not np.array_equal(pert.tgt_x[i], base.tgt_x[i])
    assert not np.array_equal(pert.ctx_res[i], base.ctx_res[i])


def test_streaming_equals_batch(log):
    w, tr = log.wheels, log.truth
    batch = _build(w.stamp_ns, w.omega, tr.stamp_ns, tr.state)
    anchors, _ = F.align_states(w.stamp_ns, tr.stamp_ns, tr.state, MAX_AGE)
    fs = FeatureStream(P, N)
    seen = 0
    for k in range(len(w.stamp_ns) - 1):
        fs.push(int(w.stamp_ns[k]), w.omega[k], anchors[k])
        if not fs.ready:
            assert k < N
            continue
        one = fs.sample(int(w.stamp_ns[k + 1]))
        i = _row(batch, k)
        for name in (*F.Samples.INPUTS, "anchor", "stamp_ns"):
            np.testing.assert_array_equal(one.arrays()[name][0], batch.arrays()[name][i], name)
        seen += 1
    assert seen == len(batch)


def test_stream_resets_on_bad_input():
    fs = FeatureStream(P, 2)
    for k in range(3):
        fs.push(k * 20_000_000, np.ones(2), np.zeros(6))
    assert fs.ready
    fs.push(10_000_000, np.ones(2), np.zeros(6))  # stamp went backwards
    assert not fs.ready
    with pytest.raises(RuntimeError):
        fs.sample(20_000_000)
    fs.push(30_000_000, np.array([np.nan, 1.0]), np.zeros(6))
    assert not fs.ready


def test_missing_or_nonfinite_hf_drops_only_affected_samples(log):
    w, tr = log.wheels, log.truth
    hf = tr.state.copy()
    hf[400] = np.nan
    s = _build(w.stamp_ns, w.omega, tr.stamp_ns, hf)
    full = _build(w.stamp_ns, w.omega, tr.stamp_ns, tr.state)
    # With the NaN row gone, step 400 is anchored at 399 moved by 20 ms: still valid, but the
    # samples whose windows contain it are no longer built from the NaN.
    assert np.all(np.isfinite(s.ctx_res)) and np.all(np.isfinite(s.anchor))
    assert len(s) == len(full)
    omega = w.omega.copy()
    omega[400] = np.inf
    s2 = _build(w.stamp_ns, omega, tr.stamp_ns, tr.state)
    bad = (s2.index >= 400) & (s2.index <= 400 + N)
    assert not bad.any() and len(s2) == len(full) - (N + 1)


def test_check_finite_names_the_array(log):
    w, tr = log.wheels, log.truth
    s = _build(w.stamp_ns, w.omega, tr.stamp_ns, tr.state)
    arrs = s.arrays()
    arrs["ctx_f"] = arrs["ctx_f"].copy()
    arrs["ctx_f"][3, 1, 2] = np.nan
    with pytest.raises(ValueError, match=r"ctx_f \(row 3\)"):
        F.Samples(**arrs).check_finite()


def test_split_heldout_leaves_a_gap(log):
    w, tr = log.wheels, log.truth
    s = _build(w.stamp_ns, w.omega, tr.stamp_ns, tr.state)
    train, held = F.split_heldout(s, 0.25)
    assert train.index.max() + N + 1 < held.index.min()
    assert len(held) == pytest.approx(0.25 * len(s), abs=2)


def test_feature_stats_round_trip_and_validation(log):
    w, tr = log.wheels, log.truth
    st = FeatureStats.fit(_build(w.stamp_ns, w.omega, tr.stamp_ns, tr.state))
    back = FeatureStats.from_dict(st.to_dict())
    for name, v in st.to_dict().items():
        np.testing.assert_array_equal(getattr(back, name), v)
    assert np.all(st.out_scale > 0)
    bad = st.to_dict()
    bad["out_scale"] = [-1.0] * 6
    with pytest.raises(ValueError, match="out_scale"):
        FeatureStats.from_dict(bad)
    bad = st.to_dict()
    bad["x_std"] = [1.0, 2.0]
    with pytest.raises(ValueError, match="x_std"):
        FeatureStats.from_dict(bad)


def test_long_gaps_are_not_steps_in_batch_and_stream_alike(log):
    w, tr = log.wheels, log.truth
    wns = w.stamp_ns.copy()
    for g in (100, 101, 400):  # two gaps back to back, then one more
        wns[g:] += 2_000_000_000
    hns = wns  # truth at the wheel stamps
    max_step = 0.1
    batch = F.samples_from_hf(wns, w.omega, hns, tr.state, P, N, MAX_AGE, max_step)
    full = F.samples_from_hf(wns, w.omega, hns, tr.state, P, N, MAX_AGE)
    assert np.all(np.diff(wns)[batch.index] <= max_step * 1e9)
    assert np.all(batch.ctx_x[..., 2] <= max_step)
    assert len(full) - len(batch) == (N + 2) + (N + 1)  # the gaps at 100/101 overlap
    anchors, _ = F.align_states(wns, hns, tr.state, MAX_AGE)
    fs = FeatureStream(P, N, max_step_s=max_step)
    got = []
    for k in range(len(wns) - 1):
        fs.push(int(wns[k]), w.omega[k], anchors[k])
        if fs.ready:
            try:
                one = fs.sample(int(wns[k + 1]))
            except ValueError:
                assert wns[k + 1] - wns[k] > max_step * 1e9
                continue
            i = _row(batch, k)
            np.testing.assert_array_equal(one.ctx_res[0], batch.ctx_res[i])
            np.testing.assert_array_equal(one.tgt_x[0], batch.tgt_x[i])
            got.append(k)
    assert got == batch.index.tolist()


# -- IMU features ----------------------------------------------------------------------------

IMU_AGE = 0.1


def _imu_feats(log, imu_ns=None, gyro=None):
    imu = log.imu
    imu_ns = imu.stamp_ns if imu_ns is None else imu_ns
    gyro = imu.gyro[:, 2] if gyro is None else gyro
    return F.align_imu(log.wheels.stamp_ns, imu_ns, gyro, imu.accel[:, :2], IMU_AGE)


def test_align_imu_takes_the_latest_sample_not_after_and_respects_the_age():
    q = np.array([100, 200, 300, 1_000_000_000], dtype=np.int64)
    t = np.array([90, 200, 250], dtype=np.int64)
    f = F.align_imu(q, t, np.array([1.0, 2.0, 3.0]), np.zeros((3, 2)), 0.5)
    np.testing.assert_array_equal(f[:, 0], [1.0, 2.0, 3.0, 0.0])  # 200 → its own, never 250
    np.testing.assert_array_equal(f[:, 3], [1, 1, 1, 0])  # 1 s later: too old → missing
    assert np.all(F.align_imu(q, t[:0], np.zeros(0), np.zeros((0, 2)), 0.5) == 0)


def test_imu_stamped_after_k_never_changes_the_sample_for_k_plus_1(log):
    w, tr = log.wheels, log.truth
    base = F.samples_from_hf(w.stamp_ns, w.omega, tr.stamp_ns, tr.state, P, N, MAX_AGE,
                             imu=_imu_feats(log))  # fmt: skip
    k = 300
    gyro = log.imu.gyro[:, 2].copy()
    gyro[log.imu.stamp_ns > w.stamp_ns[k]] = 123.0  # change every IMU sample after t_k
    pert = F.samples_from_hf(w.stamp_ns, w.omega, tr.stamp_ns, tr.state, P, N, MAX_AGE,
                             imu=_imu_feats(log, gyro=gyro))  # fmt: skip
    i = _row(base, k)
    for name in F.Samples.INPUTS:
        np.testing.assert_array_equal(getattr(pert, name)[i], getattr(base, name)[i], name)
    # ... and it does enter the sample once it is stamped ≤ t_k.
    j = _row(base, k + 1)
    assert pert.tgt_x[j, 4] == 123.0 and base.tgt_x[j, 4] != 123.0
    assert np.all(base.tgt_x[:, 7] == 1.0)  # the simulator's IMU is always fresh


def test_streaming_equals_batch_with_imu(log):
    w, tr, imu = log.wheels, log.truth, log.imu
    batch = F.samples_from_hf(w.stamp_ns, w.omega, tr.stamp_ns, tr.state, P, N, MAX_AGE,
                              imu=_imu_feats(log))  # fmt: skip
    anchors, _ = F.align_states(w.stamp_ns, tr.stamp_ns, tr.state, MAX_AGE)
    fs = FeatureStream(P, N, imu_max_age_s=IMU_AGE)
    i_next, seen = 0, 0
    for k in range(len(w.stamp_ns) - 1):
        # IMU samples arrive in stamp order, each before the next wheel sample after it.
        while i_next < len(imu.stamp_ns) and imu.stamp_ns[i_next] <= w.stamp_ns[k]:
            fs.push_imu(int(imu.stamp_ns[i_next]), imu.gyro[i_next, 2], imu.accel[i_next, :2])
            i_next += 1
        fs.push(int(w.stamp_ns[k]), w.omega[k], anchors[k])
        if not fs.ready:
            continue
        one = fs.sample(int(w.stamp_ns[k + 1]))
        i = _row(batch, k)
        for name in (*F.Samples.INPUTS, "anchor"):
            np.testing.assert_array_equal(one.arrays()[name][0], batch.arrays()[name][i], name)
        seen += 1
    assert seen == len(batch)


def _stream_rows(fs, wns, omega, anchors, imu, imu_lag_ns, reanchor):
    """Feed a stream as a bus would deliver it: IMU samples ``imu_lag_ns`` late (so some arrive
    after the wheel sample they precede), wheel samples at their stamps; with ``reanchor`` each
    step is pushed with a wrong anchor and then re-anchored on the right one. Returns the
    sample for every k the stream gives (k → sample)."""
    out, ii = {}, 0
    for k in range(len(wns)):
        if k and fs.ready:
            # Sampled just before step k is pushed (as the estimator does): everything that has
            # arrived by t_k, IMU stamped after t_{k-1} included (it must not enter).
            while ii < len(imu.stamp_ns) and imu.stamp_ns[ii] + imu_lag_ns <= wns[k]:
                fs.push_imu(int(imu.stamp_ns[ii]), imu.gyro[ii, 2], imu.accel[ii, :2])
                ii += 1
            if wns[k] - wns[k - 1] <= fs.max_step_ns:  # else not one step (nor in the batch)
                out[k - 1] = fs.sample(int(wns[k]))
        while ii < len(imu.stamp_ns) and imu.stamp_ns[ii] + imu_lag_ns <= wns[k]:
            fs.push_imu(int(imu.stamp_ns[ii]), imu.gyro[ii, 2], imu.accel[ii, :2])
            ii += 1
        if reanchor:
            fs.push(int(wns[k]), omega[k], anchors[k] + 0.5)
            fs.replace_anchor(anchors[k])
        else:
            fs.push(int(wns[k]), omega[k], anchors[k])
    return out


@pytest.mark.parametrize("imu_on", [True, False], ids=["imu", "no_imu"])
def test_one_step_stream_is_bit_for_bit_the_batch_across_gaps_resets_and_late_imu(log, imu_on):
    """The one-step ring (FeatureStream) against the trainer's batch builder on a simulated log
    with gaps longer than max_step_s, a clock reset (the log fed again from its start: the
    stamps go back, the ring and the IMU history restart), IMU samples delivered 15 ms late,
    and re-anchored steps: every sample the batch has, the stream gives, exactly equal."""
    w, tr, imu = log.wheels, log.truth, log.imu
    wns = w.stamp_ns.copy()
    for g in (150, 151, 500):
        wns[g:] += 700_000_000  # 0.7 s gaps (> max_step_s), two back to back
    max_step = 0.1
    anchors, valid = F.align_states(wns, wns, tr.state, MAX_AGE)
    age = IMU_AGE if imu_on else None
    imu_ns = imu.stamp_ns.copy()
    imu_ns[imu_ns >= w.stamp_ns[150]] += 700_000_000  # the IMU shares the wheels' clock
    imu_ns[imu_ns >= w.stamp_ns[500] + 700_000_000] += 700_000_000
    imu_s = type(imu)(stamp_ns=imu_ns, gyro=imu.gyro, accel=imu.accel)
    feats = F.log_imu_features(wns, imu_s, age)
    batch = F.build_samples(wns, w.omega, anchors, valid, P, N, max_step_s=max_step, imu=feats)
    fs = FeatureStream(P, N, max_step_s=max_step, imu_max_age_s=age)
    first = _stream_rows(fs, wns, w.omega, anchors, imu_s, 15_000_000, reanchor=False)
    # The clock reset: the same log again from its start, re-anchored this time.
    fs.reset(imu=True)
    second = _stream_rows(fs, wns, w.omega, anchors, imu_s, 15_000_000, reanchor=True)
    for got in (first, second):
        assert sorted(got) == batch.index.tolist()
        for i, k in enumerate(batch.index.tolist()):
            for name in (*F.Samples.INPUTS, "anchor", "stamp_ns"):
                np.testing.assert_array_equal(
                    getattr(got[k], name)[0], getattr(batch, name)[i], f"{name} at k={k}"
                )
    if imu_on:  # the late delivery mattered: IMU features present, some filled in late
        assert batch.tgt_x[:, 7].mean() > 0.9


def test_a_returned_sample_is_not_changed_by_later_pushes(log):
    """The one-step rings are reused; a sample must own its arrays."""
    w, tr = log.wheels, log.truth
    anchors, _ = F.align_states(w.stamp_ns, tr.stamp_ns, tr.state, MAX_AGE)
    fs = FeatureStream(P, N, imu_max_age_s=IMU_AGE)
    for k in range(N + 1):
        fs.push(int(w.stamp_ns[k]), w.omega[k], anchors[k])
    one = fs.sample(int(w.stamp_ns[N + 1]))
    kept = {k: v.copy() for k, v in one.arrays().items()}
    for k in range(N + 1, 3 * N):
        fs.push_imu(int(w.stamp_ns[k]) - 1, 1.0, np.ones(2))
        fs.push(int(w.stamp_ns[k]), w.omega[k] + 1.0, anchors[k] + 1.0)
        fs.replace_anchor(anchors[k])
    for k, v in one.arrays().items():
        np.testing.assert_array_equal(v, kept[k], k)
