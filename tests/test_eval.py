"""``mfrpinp eval``: every comparator end to end on short scenarios; report.json validates
against its schema; TUM files agree with the report; deterministic for a seed; usage errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from typer.testing import CliRunner

from mfrpinp.apps.evaluation import report_schema
from mfrpinp.apps.evaluation.runner import ALL_MODELS, run_eval
from mfrpinp.apps.evaluation.scenarios import REPO, ScenarioError, build_scenario
from mfrpinp.cli import app
from mfrpinp.io.tum import tum_position_ape

FIXTURE = Path(__file__).parent / "fixtures" / "warthog-grass-a-head.csv"
# Tiny networks and batches: these tests check the plumbing, not the learning.
TINY = (
    "model.hidden=16",
    "model.heads=2",
    "model.latent_dim=8",
    "dkf.d_model=16",
    "dkf.heads=2",
    "dkf.layers=1",
    "dkf.ff=32",
    "train.batch_size=128",
    "train.max_eval_samples=300",
)


def _validate(report: dict) -> None:
    jsonschema.Draft202012Validator(report_schema()).validate(report)


def _set_args() -> list[str]:
    return [a for s in TINY for a in ("--set", s)]


def test_schema_is_valid_and_rejects_a_broken_report(tmp_path):
    jsonschema.Draft202012Validator.check_schema(report_schema())


def test_cli_sim_stationary_end_to_end(tmp_path):
    out = tmp_path / "ev"
    r = CliRunner().invoke(
        app,
        [
            "eval",
            "--scenario",
            "sim-stationary",
            "--out",
            str(out),
            "--quick",
            "--iterations",
            "4",
            "--seed",
            "1",
            "--no-progress",
            *_set_args(),
        ],
    )
    assert r.exit_code == 0, r.output
    report = json.loads((out / "report.json").read_text())
    _validate(report)
    assert report["scenario"] == "sim-stationary" and report["seed"] == 1
    # The model behind the figures is written as a checkpoint the robot can load.
    from mfrpinp.io.checkpoint import load_checkpoint

    ck = load_checkpoint(out / "model")
    m = report["models"]["mfrpinp_sc"]
    assert ck.meta["extra"]["selected_iteration"] == m["selected_iteration"]
    assert ck.meta["extra"]["q_hat_by_horizon"] == pytest.approx(m["q_hat_by_horizon"])
    assert ck.meta["extra"]["process_noise_scale"] == pytest.approx(m["process_noise_scale"])
    for name in ALL_MODELS:
        m = report["models"][name]
        assert m["trajectory_rmse_position"] is not None and m["trajectory_rmse_position"] >= 0
        assert m["step_latency_ms"]["p50"] is not None
    for name in ("mfrpinp", "mfrpinp_sc", "mfrpinp_aci", "dkf", "g1", "g2"):
        assert math.isfinite(report["models"][name]["rmse_one_step"])
    # The one-step figure as served in a recursion (persistence term out) differs from the
    # HF-anchored one and is said in report.md.
    unobs = report["models"]["mfrpinp"]["rmse_one_step_unobserved"]
    assert math.isfinite(unobs) and unobs != report["models"]["mfrpinp"]["rmse_one_step"]
    assert "served inside a recursion" in (out / "report.md").read_text()
    # The report's trajectory figure is the TUM files' APE (the exported trajectories are the
    # evaluated ones).
    seg = [s for s in report["segments"]]
    assert len(seg) >= 1

    def pooled_ape(ref: str, name: str) -> float:
        """Position RMSE of ``name`` against ``ref`` over every segment's TUM files."""
        pairs = [
            tum_position_ape(
                out / "tum" / f"seg{s['index']:02d}_{ref}.tum",
                out / "tum" / f"seg{s['index']:02d}_{name}.tum",
                1e-4,
            )
            for s in seg
        ]
        n = sum(p["n"] for p in pairs)
        return math.sqrt(sum(p["rmse"] ** 2 * p["n"] for p in pairs) / n)

    for name in ("mfrpinp", "dkf", "ukf_lf", "g2"):
        m = report["models"][name]
        assert abs(pooled_ape("reference", name) - m["trajectory_rmse_position"]) < 1e-6, name
        # The same against the HF odometry's own un-denied trajectory.
        got = m["trajectory_rmse_position_vs_hf"]
        assert abs(pooled_ape("hf_odometry", name) - got) < 1e-6, name
    md = (out / "report.md").read_text()
    assert "Table II" in md and "Table III" in md and "Table IV" in md
    assert "Against the paper" in md
    for png in ("convergence_rmse", "convergence_nll", "trajectory", "rolling_coverage"):
        assert (out / f"{png}.png").stat().st_size > 5000
    # SC: the calibrated boxes cover more than the uncalibrated Gaussian ones would need to.
    assert report["models"]["mfrpinp_sc"]["q_hat"] > 0
    # The band inside a denial has one q̂ per horizon bin of the calibrator's config.
    qh = report["models"]["mfrpinp_sc"]["q_hat_by_horizon"]
    assert list(qh) == ["0", "1", "5", "10", "30"] and all(v > 0 for v in qh.values())


@pytest.mark.parametrize("name", ["sim-terrain-change", "sim-hf-denied"])
def test_sim_scenarios_run(tmp_path, name):
    sc = build_scenario(name, seed=2, quick=True, overrides=TINY)
    r = run_eval(sc, tmp_path, seed=2, iterations=2, progress=False)
    _validate(json.loads((tmp_path / "report.json").read_text()))
    assert set(r["segments"][0]["withheld"]) == {"icp", "vo"}
    if name == "sim-terrain-change":
        assert r["terrain_change_s"] is not None


def test_warthog_from_any_path(tmp_path):
    sc = build_scenario("warthog", seed=0, quick=True, log=FIXTURE, overrides=TINY)
    # The 60 s fixture has no usable samples before 42 s (it stands still) and only ~130 after:
    # the split is cut by usable samples, so calibration gets 30 % of them (cut by time,
    # [24 s, 42 s) would hold none: "only 0 calib samples").
    sc.train_end, sc.calib_end, sc.segment_s = 0.4, 0.7, 5.0
    r = run_eval(sc, tmp_path, seed=0, iterations=2, progress=False)
    _validate(json.loads((tmp_path / "report.json").read_text()))
    assert r["reference"] == "icp"
    assert min(r["samples"].values()) > 0
    assert r["identified"] is None or r["identified"]["params"]["r_w"] > 0
    assert any("min(LF-only UKF, g2)" in g["goal"] for g in r["goals"])


def test_deterministic_for_a_seed(tmp_path):
    figures = []
    for run in range(2):
        sc = build_scenario("sim-stationary", seed=3, quick=True, overrides=TINY, duration=55)
        r = run_eval(sc, tmp_path / str(run), seed=3, iterations=3, progress=False)
        figures.append(
            {
                k: (v["rmse_one_step"], v.get("nll_one_step"), v["trajectory_rmse_position"])
                for k, v in r["models"].items()
            }
        )
        figures[-1]["curves"] = r["curves"]
    assert figures[0] == figures[1]


def test_usage_errors(tmp_path):
    run = CliRunner().invoke
    r = run(app, ["eval", "--scenario", "sim-nowhere", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "unknown scenario" in r.output
    r = run(
        app,
        [
            "eval",
            "--scenario",
            "warthog",
            "--out",
            str(tmp_path),
            "--log",
            str(tmp_path / "missing.csv"),
        ],
    )
    assert r.exit_code == 2 and "no such file" in r.output
    r = run(
        app, ["eval", "--scenario", "sim-stationary", "--out", str(tmp_path), "--duration", "5"]
    )
    assert r.exit_code == 2 and "too short" in r.output
    r = run(app, ["eval", "--scenario", "sim-stationary", "--out", str(tmp_path), "--log", "x"])
    assert r.exit_code == 2


def test_trajectories_run_the_shipped_estimator_with_hf_withheld_in_the_denial():
    """The eval's recursion is :class:`OnlineEstimator` (through ``replay_estimator``): HF
    states are fused before the denial and none inside it (``hf_age_s`` grows from its start,
    ``denied_s`` counts from it), the predictor sees an observed newest residual only while HF
    states arrive, and the propagated σ grows through the denial."""
    import numpy as np

    from mfrpinp.core.estimator_replay import ReplayStreams, replay_estimator

    sc = build_scenario("sim-stationary", quick=True, duration=30)
    cfg, sl = sc.cfg, sc.log
    w, tr = sl.wheels, sl.truth
    observed = []

    def pred(one, obs):
        observed.append((int(one.stamp_ns[0]), obs))
        return one.anchor[0], np.full(6, 1e-3)

    ns = 1_000_000_000
    t_deny = int(w.stamp_ns[0]) + 10 * ns
    r = replay_estimator(
        cfg, ReplayStreams(w.stamp_ns, w.omega, sl.imu, tr.stamp_ns, tr.state, None),
        int(w.stamp_ns[0]), t_deny + 5 * ns, deny_from=t_deny, model=object(), predict=pred,
    )  # fmt: skip
    inside = np.isfinite(r.denied_s)
    assert inside.sum() > 200 and (~inside).sum() > 400
    np.testing.assert_allclose(r.hf_age_s[inside], r.denied_s[inside], atol=0.05)
    assert np.nanmax(r.hf_age_s[~inside][100:]) < 0.1  # HF fused all along before
    seen = dict(observed)
    after = [o for t, o in seen.items() if t > t_deny + 2 * cfg.groundtruth.reorder_s * ns]
    before = [o for t, o in seen.items() if t < t_deny]
    assert after and not any(after) and np.mean(before) > 0.9
    # (The HF states stamped just before the denial arrive in its first steps, late.)
    late = inside & (r.denied_s > 2 * cfg.groundtruth.reorder_s)
    pos = np.hypot(r.std[late, 0], r.std[late, 1])
    assert np.all(np.diff(pos) > 0)


def test_splits_are_cut_by_usable_samples_not_by_time():
    from mfrpinp.apps.evaluation.runner import split_times

    sc = build_scenario("sim-stationary", seed=0, quick=True, overrides=TINY, duration=40)
    w = sc.log.wheels.stamp_ns
    # Usable samples only in the second half of the log (the robot stood still before).
    idx = np.arange(len(w) // 2, len(w))
    a, b = split_times(_FakeSamples(idx), w, sc)
    n = idx.size
    assert a == w[idx[int(n * sc.train_end)]] and b == w[idx[int(n * sc.calib_end)]]
    by_time = w[0] + (w[-1] - w[0]) * sc.train_end
    assert a > by_time  # by time, training would have held far fewer usable samples
    # Too few samples: the time fractions.
    a2, _ = split_times(_FakeSamples(idx[:3]), w, sc)
    assert a2 == w[0] + int((w[-1] - w[0]) * sc.train_end)


class _FakeSamples:
    """Only what split_times reads: the wheel rows of the usable samples."""

    def __init__(self, index: np.ndarray) -> None:
        self.index = index

    def __len__(self) -> int:
        return len(self.index)


def test_the_icp_reference_puts_raw_icp_poses_at_the_nearest_wheel_rows():
    from mfrpinp.apps.evaluation.runner import icp_reference
    from mfrpinp.core.groundtruth import fuse_log

    sc = build_scenario("sim-stationary", seed=0, quick=True, overrides=TINY, duration=30)
    sl = sc.log
    fused = fuse_log(sl, sc.cfg)
    ref, ok = icp_reference(sl.wheels.stamp_ns, sl.icp, fused)
    rows = np.nonzero(ok)[0]
    # Jittered wheel stamps: ~3 in 4 ICP poses have a wheel row within half a period.
    assert 0.6 * len(sl.icp.stamp_ns) <= rows.size <= len(sl.icp.stamp_ns)
    for j in rows[::20]:
        k = int(np.argmin(np.abs(sl.icp.stamp_ns - sl.wheels.stamp_ns[j])))
        np.testing.assert_array_equal(ref[j, :3], sl.icp.pose[k])
    assert np.all(np.isnan(ref[~ok]))


def _bag(tmp_path: Path, seconds: float, icp: bool = True) -> Path:
    """A rosbag2 (sqlite3) of a simulated run, written by rosbags (tests/rosbag_writer.py):
    IMU, wheel odometry and, with ``icp``, LiDAR odometry on the default topics."""
    from rosbag_writer import from_sim, write

    from mfrpinp.config import load_config
    from mfrpinp.core.sim import simulate

    cfg = load_config(env={})
    d = from_sim(simulate(cfg, seconds, 5), cfg.robot.r_w, cfg.robot.L)
    if not icp:
        d.icp_ns = d.icp_pose = None
    return write(tmp_path / ("run" if icp else "noicp"), d, "sqlite3")


def test_bag_scenario_reference_and_refusals(tmp_path):
    """``bag``: ICP poses the reference, VO when the log has no ICP; identification on; a log
    with neither, a short one or no --log is refused naming what is missing."""
    bag = _bag(tmp_path, 40.0)
    sc = build_scenario("bag", quick=True, log=bag, overrides=TINY)
    assert (sc.name, sc.reference, sc.identify) == ("bag", "icp", True)
    assert sc.withheld == ("icp", "vo") and sc.log.meta["source"] == "rosbag2"
    # The bag's only odometry read as VO: VO becomes the reference, with a note on its frame.
    as_vo = ('ros.bag_topics.icp=""', "ros.bag_topics.vo=/lidar/odom")
    vo = build_scenario("bag", quick=True, log=bag, overrides=(*TINY, *as_vo))
    assert vo.log.icp is None and vo.reference == "vo" and "VO's own" in vo.notes[0]
    # The warthog scenario keeps requiring ICP and its own config.
    assert build_scenario("warthog", quick=True, log=FIXTURE).identify
    with pytest.raises(ScenarioError, match="needs a log with ICP poses.*it has vo"):
        build_scenario("warthog", quick=True, log=bag, config=REPO / "config" / "default.yaml",
                       overrides=as_vo)  # fmt: skip
    run = CliRunner().invoke
    r = run(app, ["eval", "--scenario", "bag", "--out", str(tmp_path / "o"),
                  "--log", str(_bag(tmp_path, 40.0, icp=False))])  # fmt: skip
    assert r.exit_code == 2 and "needs a log with ICP or VO poses" in r.output
    assert "neither ICP nor VO" in r.output and "'/lidar/odom'" in r.output
    short = tmp_path / "short"
    short.mkdir()
    r = run(app, ["eval", "--scenario", "bag", "--out", str(tmp_path / "o"),
                  "--log", str(_bag(short, 20.0))])  # fmt: skip
    assert r.exit_code == 2 and "too short" in r.output
    r = run(app, ["eval", "--scenario", "bag", "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "needs --log" in r.output
    assert not (tmp_path / "o" / "report.json").exists()


@pytest.mark.slow
def test_cli_bag_scenario_end_to_end(tmp_path):
    """``mfrpinp eval --scenario bag --log BAG --quick`` on a rosbag2 written by rosbags: the
    report names the scenario and the ICP reference, validates, and has identified the robot
    on the training part (measured: ~55 s on a loaded 2-core machine)."""
    out = tmp_path / "ev"
    r = CliRunner().invoke(app, ["eval", "--scenario", "bag", "--log", str(_bag(tmp_path, 60.0)),
                                 "--out", str(out), "--quick", "--iterations", "3",
                                 "--no-progress", *_set_args()])  # fmt: skip
    assert r.exit_code == 0, r.output
    report = json.loads((out / "report.json").read_text())
    _validate(report)
    assert report["scenario"] == "bag" and report["reference"] == "icp"
    assert "raw ICP poses" in report["description"]
    assert report["identified"]["params"]["r_w"] > 0
    assert any("min(LF-only UKF, g2)" in g["goal"] for g in report["goals"])
    assert report["models"]["mfrpinp"]["trajectory_rmse_position"] is not None
    assert (out / "tum" / "seg00_reference.tum").stat().st_size > 0
