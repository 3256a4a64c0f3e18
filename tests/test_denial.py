"""HF denial: the sensors' schedule, the ground-truth filter marking encoders+IMU-only states,
and the dashboard's denial figures."""

from __future__ import annotations

import numpy as np
import pytest

from mfrpinp.apps.dashboard import denial_figures
from mfrpinp.config import ConfigError, load_config
from mfrpinp.core.groundtruth import GroundTruthFuser
from mfrpinp.core.sim import simulate
from mfrpinp.core.streams import merged_events
from mfrpinp.core.units import NS


def test_the_denial_schedule_withholds_the_end_of_every_period():
    sim = load_config(overrides=["sim.deny_hf_period_s=60", "sim.deny_hf_s=15"], env={}).sim
    assert not sim.hf_denied(0.0) and not sim.hf_denied(44.9)
    assert sim.hf_denied(45.0) and sim.hf_denied(59.9) and not sim.hf_denied(60.0)
    assert sim.hf_denied(105.0)
    assert not load_config(env={}).sim.hf_denied(59.0)  # off by default
    with pytest.raises(ConfigError):
        load_config(overrides=["sim.deny_hf_period_s=10", "sim.deny_hf_s=15"], env={})


def test_fused_states_without_a_recent_lidar_pose_are_marked_lf_only():
    cfg = load_config(env={})
    log = simulate(cfg, 20.0, seed=4)
    t0 = int(log.wheels.stamp_ns[0])
    cut = t0 + 10 * NS
    denied = log.withheld("icp", cut, t0 + 30 * NS).withheld("vo", cut, t0 + 30 * NS)
    fuser = GroundTruthFuser(cfg)
    marks = []
    for ev in merged_events(denied):
        i, t = ev.index, ev.stamp_ns
        if ev.stream == "wheels":
            outs = fuser.feed_wheels(t, denied.wheels.omega[i])
        elif ev.stream == "imu":
            outs = fuser.feed_imu(t, denied.imu.gyro[i], denied.imu.accel[i])
        else:
            o = getattr(denied, ev.stream)
            outs = fuser.feed_odom(ev.stream, t, o.pose[i], o.pose_cov[i])
        marks += [(o.stamp_ns, fuser.is_high_fidelity(o.stamp_ns)) for o in outs]
    fresh = cfg.groundtruth.hf_fresh_s * NS
    before = [h for s, h in marks if t0 + 2 * NS < s < cut]
    after = [h for s, h in marks if s > cut + fresh + NS // 5]
    assert before and all(before)
    assert after and not any(after)


def test_denial_figures_compare_the_last_denial_and_count_coverage():
    rows = []
    truth = np.zeros(6)
    for k in range(300):
        t = k * NS // 50
        age = None if k < 100 else (k - 100) / 50 + 0.02  # denied from step 100 on
        mean = truth.copy()
        mean[0] = 0.1 if k >= 100 else 0.0  # 10 cm off during the denial
        std = np.full(6, 0.2 if k < 200 else 0.05)  # the band holds the error until step 200
        prior = truth.copy()
        prior[1] = 0.3
        rows.append((t, "learned", 1, mean, std, prior, truth.copy(), age))
    lf = [(k * NS // 50, np.array([0.0, 0.2, 0, 0, 0, 0])) for k in range(300)]
    f = denial_figures(rows, lf, fresh_s=1.0)
    assert f["denials"] == 1
    denied = [r for r in rows if r[7] is not None and r[7] > 1.0]
    assert f["denial_coverage"] == pytest.approx(np.mean([r[0] < 200 * NS // 50 for r in denied]))
    assert f["last_denial_rmse_learned_m"] == pytest.approx(0.1)
    assert f["last_denial_rmse_physics_m"] == pytest.approx(0.3)
    assert f["last_denial_rmse_lf_ukf_m"] == pytest.approx(0.2)
    assert denial_figures(rows[:100], lf, 1.0) == {"denials": 0}
