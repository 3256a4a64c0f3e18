"""The online system end to end: five services as real processes over a real router.

One run (the simulator sped up) checks, in order: weights and quantile versions and the
estimate rate; with high-fidelity data denied, the learned recursion beats the physics fallback
run on the same data (the paper's 6-state RMSE against the simulator's truth); a late-joining
inference; kill -9 of the trainer and its resume from checkpoint; a burst of malformed payloads
on every key.
"""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest

from conftest import wait_for
from mfrpinp.bus.bus import Bus
from mfrpinp.config import load_config
from mfrpinp.core.features import state_error
from mfrpinp.core.sim import simulate
from mfrpinp.core.stats import paper_rmse
from mfrpinp.io.simlog import save_log
from mfrpinp.schemas import Estimate, FusedState, Health, Keys, Quantile

pytestmark = pytest.mark.slow

KEYS = Keys("mfrpinp", "sim0")
# A small model and small batches: this is about the system, on a 2-core CI machine.
SMALL = [
    "--set", "model.hidden=32", "--set", "model.heads=2", "--set", "model.latent_dim=8",
    "--set", "trainer.warmup_samples=400", "--set", "trainer.batch_size=256",
    "--set", "trainer.publish_every_iterations=10", "--set", "trainer.checkpoint_every_s=5",
    "--set", "calibrator.publish_every=10", "--set", "calibrator.window=200",
    "--set", "calibrator.denial_every_s=10", "--set", "calibrator.denial_s=8",
    "--set", "calibrator.denial_warm_s=4",
]  # fmt: skip


def _health(got, service: str) -> Health | None:
    msgs = got.msgs.get(KEYS.health(service))
    return msgs[-1] if msgs else None


def _state_errors(got, estimates) -> tuple[np.ndarray, np.ndarray]:
    """Errors ``[n, 6]`` (θ wrapped) vs the simulator's truth of the estimates (all of them
    after weights: a step the guard rails refused is a g2 step from the learned state, part of
    the learned system) and of the physics fallback's shadow (``prior_mean``) on the same steps."""
    truth = {m.stamp_ns: np.asarray(m.mean) for m in got.msgs.get(KEYS.sim_truth, [])}
    learned, physics = [], []
    for m in estimates:
        y = truth.get(m.target_stamp_ns)
        if y is None:
            continue
        learned.append(state_error(np.asarray(m.mean), y))
        physics.append(state_error(np.asarray(m.prior_mean), y))
    return np.array(learned).reshape(-1, 6), np.array(physics).reshape(-1, 6)


def test_online_system(router, spawn, collector, tmp_path, model_keys):
    ov = [*router.overrides(), *SMALL, *model_keys]
    keys = [
        KEYS.estimate, KEYS.sim_truth, KEYS.quantile, KEYS.groundtruth,
        *(KEYS.health(s) for s in ("groundtruth", "trainer", "calibrator", "inference")),
    ]  # fmt: skip
    got = collector(keys)
    state = tmp_path / "trainer"
    # A recorded log (another seed of the simulator) starts the trainer at once, as a user with
    # yesterday's log would: the online data then refine a model that is already useful.
    seed_log = tmp_path / "seed.npz"
    save_log(simulate(load_config(env={}), 120.0, seed=11), seed_log)
    procs = {
        "groundtruth": spawn("service", "groundtruth", *ov),
        "trainer": spawn(
            "service", "trainer", "--state-dir", str(state), "--seed-log", str(seed_log), *ov
        ),
        "calibrator": spawn("service", "calibrator", *ov),
        "inference": spawn("service", "inference", *ov),
    }
    wait_for(lambda: all(_health(got, s) for s in procs), 60, "all four services to report health")
    spawn("service", "sensors", "--speed", "2", "--duration", "400", *router.overrides())

    # 1. Weights and quantile reach inference; it publishes at the LF rate.
    def versions() -> tuple[int, int]:
        est = got.msgs.get(KEYS.estimate, [])[-50:]
        return (
            max((m.model_version for m in est), default=0),
            max((m.quantile_version for m in est), default=0),
        )

    wait_for(lambda: versions()[0] >= 2 and versions()[1] >= 1, 150, "weights v2 + quantile v1")
    t_ready = time.monotonic()
    wait_for(lambda: time.monotonic() - t_ready > 20, 25, "20 s of learned estimates")
    est = [m for m in got.msgs[KEYS.estimate] if m.mode == "learned"]
    t = np.array([m.target_stamp_ns for m in est[-500:]], dtype=np.int64)
    rate = (len(t) - 1) / ((t[-1] - t[0]) * 1e-9)
    assert abs(rate - 50.0) <= 2.5, rate
    assert all(np.all(np.isfinite(m.mean)) and np.all(np.isfinite(m.std)) for m in est)

    # 1b. The calibrator runs denials of its own (HF withheld, the model in use): a quantile
    #     with a q̂ per horizon into a denial.
    def by_horizon() -> list[Quantile]:
        return [m for m in got.msgs.get(KEYS.quantile, []) if m.q_hat_by_horizon is not None]

    wait_for(lambda: len(by_horizon()) > 0, 60, "a quantile with q̂ by horizon")
    qh = by_horizon()[-1]
    print("q̂ by horizon", dict(zip(qh.horizon_edges_s, qh.q_hat_by_horizon, strict=True)))
    assert _health(got, "calibrator").counters.get("denials_run", 0) >= 1

    # 2. HF denied (groundtruth stopped) for 16 s of robot time: the learned recursion and the
    #    physics fallback run on the same data (its shadow, published as prior_mean); both are
    #    scored against the simulator's truth (the paper's 6-state RMSE) and printed.
    procs["groundtruth"].send_signal(signal.SIGTERM)
    assert procs["groundtruth"].wait(10) == 0
    n_gt = len(got.msgs[KEYS.groundtruth])
    n_est = len(got.msgs[KEYS.estimate])
    t_denied = time.monotonic()
    wait_for(lambda: time.monotonic() - t_denied > 8.0, 9, "8 s without high-fidelity states")
    denied = got.msgs[KEYS.estimate][n_est + 25 :]  # skip HF states still in flight
    refused = sum(m.mode != "learned" for m in denied)
    e_l, e_p = _state_errors(got, denied)
    print(
        f"HF denied: {len(denied)} estimates, {refused} refused by the guard rails,"
        f" {len(e_l)} matched to truth; inference:",
        {k: v for k, v in _health(got, "inference").counters.items() if "." in k},
    )
    assert len(got.msgs[KEYS.groundtruth]) - n_gt < 5
    assert len(e_l) > 300
    # Inside the denial each learned estimate's q̂ is its quantile's at its horizon (hf_age_s).
    qv = {m.version: m for m in got.msgs[KEYS.quantile]}
    deep = 0
    for m in denied:
        qm = qv.get(m.quantile_version)
        if m.mode != "learned" or qm is None or m.hf_age_s is None:
            continue
        assert m.q_hat == pytest.approx(qm.q_hat_at(m.hf_age_s), rel=1e-9)
        deep += qm.q_hat_by_horizon is not None and m.hf_age_s >= 1.0
    assert deep > 100, deep
    rmse_l, rmse_p = paper_rmse(e_l[:, :2]), paper_rmse(e_p[:, :2])
    six_l, six_p = paper_rmse(e_l), paper_rmse(e_p)
    print(
        f"HF denied 16 s: position RMSE learned {rmse_l:.3f} m, physics fallback {rmse_p:.3f} m;"
        f" 6-state RMSE learned {six_l:.3f}, physics {six_p:.3f}; heading RMSE learned "
        f"{np.sqrt(np.mean(e_l[:, 2] ** 2)):.3f}, physics {np.sqrt(np.mean(e_p[:, 2] ** 2)):.3f}"
    )
    assert np.all(np.isfinite(e_l)) and np.all(np.isfinite(e_p))
    assert not np.allclose(e_l, e_p)  # the shadow really is a separate recursion
    # The criterion, in the paper's metric. Seen over 44 runs of this test (idle and
    # loaded machine): learned 0.26-1.16 vs physics 0.92-3.00. Position alone is not always
    # better (13 of 38 runs, e.g. 0.95 vs 0.80 m): on a slow stretch g2's position can be as
    # good while its heading is off by ~1.5 rad. One earlier clean-clone run diverged (6.10 vs
    # 2.85, velocity drifting, 2 stale IMU steps): a stale IMU sample used to enter the network
    # as -1e6 (fixed: flag normalised to ±1, IMU dropout in training; see test_model).
    assert six_l < six_p, (six_l, six_p)
    procs["groundtruth"] = spawn("service", "groundtruth", *ov)

    # 3. Late joiner: a fresh inference gets the latest weights at once.
    procs["inference"].send_signal(signal.SIGTERM)
    assert procs["inference"].wait(10) == 0
    n_before = len(got.msgs[KEYS.estimate])
    procs["inference"] = spawn("service", "inference", *ov)
    wait_for(lambda: len(got.msgs[KEYS.estimate]) > n_before + 5, 30, "the new inference")
    first_t = time.monotonic()
    wait_for(
        lambda: any(m.mode == "learned" for m in got.msgs[KEYS.estimate][n_before:]),
        1.0 + 0.5,  # context window fill (N+1 steps at 50 Hz / speed 2) + margin
        "the late inference to use weights",
    )
    assert time.monotonic() - first_t <= 1.5

    # 4. kill -9 the trainer: estimates keep coming; a restart resumes from its checkpoint.
    h = _health(got, "trainer")
    version_before = int(h.gauges["weights_version"])
    wait_for(lambda: (state / "checkpoint" / "meta.json").is_file(), 30, "a trainer checkpoint")
    procs["trainer"].kill()
    procs["trainer"].wait()
    n0 = len(got.arrivals[KEYS.estimate])
    t_kill = time.monotonic()
    wait_for(lambda: time.monotonic() - t_kill > 3, 4, "3 s without a trainer")
    arr = np.array(got.arrivals[KEYS.estimate][n0 - 1 :])
    # Inference does not wait on the trainer: a blocked one would leave a gap of >= 3 s here.
    # The bound is wall time on a shared 2-core machine, where reclaiming the killed trainer's
    # ~1 GB costs CPU: a clean-clone CI run measured a 0.40 s gap (0.2 s was too tight).
    assert arr.size > 50 and np.max(np.diff(arr)) < 1.0
    procs["trainer"] = spawn("service", "trainer", "--state-dir", str(state), *ov)

    def resumed() -> bool:
        h2 = _health(got, "trainer")
        return h2 is not None and h2.counters.get("resumed") == 1 and h2.uptime_s < 60

    wait_for(resumed, 60, "the restarted trainer to report a resume")
    h2 = _health(got, "trainer")
    # Both replay buffers restored: HF samples, and LF samples anchored on the estimates.
    assert h2.counters["buffer"] > 0 and h2.counters["buffer_lf"] > 0
    wait_for(
        lambda: _health(got, "trainer").gauges["weights_version"] > version_before,
        60,
        "a higher weights version after resume",
    )

    # 5. Garbage on every key a service reads: rejected, counted, nobody dies.
    with Bus(router.zenoh(), "vandal") as bus:
        targets = [KEYS.wheels, KEYS.imu, KEYS.odom("icp"), KEYS.odom("vo"), KEYS.groundtruth,
                   KEYS.estimate, KEYS.weights, KEYS.quantile]  # fmt: skip
        pubs = [bus.session.declare_publisher(k) for k in targets]
        rng = np.random.default_rng(0)
        for i in range(400):
            junk = rng.bytes(int(rng.integers(0, 300)))
            pubs[i % len(pubs)].put(junk if i % 3 else b"\x82\xa1t\xa5Wheels\xa1v\x01")
        for p in pubs:
            p.undeclare()
    n1 = len(got.msgs[KEYS.estimate])
    wait_for(lambda: len(got.msgs[KEYS.estimate]) > n1 + 100, 30, "estimates after the burst")

    def rejects(service: str) -> int:
        h3 = _health(got, service)
        return sum(v for k, v in h3.counters.items() if k.startswith("rejected:"))

    wait_for(
        lambda: all(rejects(s) > 0 for s in ("groundtruth", "inference", "calibrator")),
        10,
        "every service to count the rejects",
    )
    for name, p in procs.items():
        assert p.poll() is None, f"{name} died"
    q = got.msgs[KEYS.quantile][-1]
    assert isinstance(q, Quantile) and q.q_hat > 0 and np.isfinite(q.q_hat)
    assert all(isinstance(m, Estimate) for m in got.msgs[KEYS.estimate])
    assert all(isinstance(m, FusedState) for m in got.msgs[KEYS.groundtruth])
