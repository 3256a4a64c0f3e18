"""TUM export round trip, and our position APE against evo's to 1e-6."""

from __future__ import annotations

import numpy as np
import pytest

from mfrpinp.config import Config
from mfrpinp.core.geometry import quaternion_to_yaw
from mfrpinp.core.physics import g2
from mfrpinp.core.sim import simulate
from mfrpinp.io.tum import (
    associate,
    position_ape,
    read_tum,
    tum_position_ape,
    write_tum,
)


@pytest.fixture(scope="module")
def trajectories():
    cfg = Config()
    log = simulate(cfg, 20.0, seed=4)
    t, x = log.truth.stamp_ns, log.truth.state
    # A dead-reckoned estimate (drifts), on a thinned subset of the stamps.
    est = [x[0]]
    w = log.wheels
    for k in range(1, len(t)):
        est.append(g2(est[-1], w.omega[k - 1], (t[k] - t[k - 1]) * 1e-9, cfg.robot))
    est = np.asarray(est)
    return t, x, t[::3], est[::3]


def test_roundtrip_and_yaw(tmp_path, trajectories):
    t, x, _, _ = trajectories
    p = write_tum(tmp_path / "truth.tum", t, x)
    ts, xyz, q = read_tum(p)
    assert ts.shape == (len(t),)
    assert np.allclose(ts, t * 1e-9, atol=1e-9, rtol=0)
    assert np.allclose(xyz[:, :2], x[:, :2], atol=1e-8) and np.all(xyz[:, 2] == 0)
    assert np.allclose(np.linalg.norm(q, axis=1), 1, atol=1e-8)
    d = np.angle(np.exp(1j * (quaternion_to_yaw(*q.T) - x[:, 2])))
    assert np.max(np.abs(d)) < 1e-8
    first = p.read_text().splitlines()[1].split()
    assert len(first) == 8


def test_association_picks_nearest_within_max_diff():
    i, j = associate(np.array([0.0, 1.0, 2.0, 3.0]), np.array([0.004, 1.02, 1.995]), 0.01)
    assert i.tolist() == [0, 2] and j.tolist() == [0, 2]


def test_position_ape_matches_evo(tmp_path, trajectories):
    evo_file = pytest.importorskip("evo.tools.file_interface")
    from evo.core import metrics, sync

    t, x, te, est = trajectories
    ref_p = write_tum(tmp_path / "ref.tum", t, x)
    est_p = write_tum(tmp_path / "est.tum", te + 2_000_000, est)  # stamps 2 ms late
    ours = tum_position_ape(ref_p, est_p, max_diff=0.01)
    traj_ref = evo_file.read_tum_trajectory_file(str(ref_p))
    traj_est = evo_file.read_tum_trajectory_file(str(est_p))
    traj_ref, traj_est = sync.associate_trajectories(traj_ref, traj_est, max_diff=0.01)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    stats = ape.get_all_statistics()
    assert ours["n"] == traj_est.num_poses
    assert ours["rmse"] > 0.05  # dead reckoning really drifted: the check is not trivial
    for key in ("rmse", "mean", "median", "max"):
        assert abs(ours[key] - stats[key]) <= 1e-6, (key, ours[key], stats[key])
    # In memory (no files) gives the same figure.
    mem = position_ape(t * 1e-9, x[:, :2], (te + 2_000_000) * 1e-9, est[:, :2], 0.01)
    assert abs(mem["rmse"] - ours["rmse"]) < 1e-6
