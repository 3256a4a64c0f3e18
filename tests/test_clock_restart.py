"""The sensors' clock restarts (a recorded log replayed again from its start, its stamps kept):
ground truth, estimates, the trainer's samples and the calibrator's pairs all recover.

Real processes over a real router on loopback: groundtruth, trainer, calibrator and inference
as services, and the sensors service replaying one recorded log twice with ``--keep-stamps``.
The second run's stamps jump back to the log's start, far more than ``rates.clock_reset_s``:
each consumer must see a restarted source (its health counts it) and keep producing on the new
time line — before the stream clock, the groundtruth service's reorder buffer dropped the
whole replay as too late, and the trainer's samples and the calibrator's pairs stopped until
the old clock was caught up.
"""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest

from conftest import wait_for
from mfrpinp.config import load_config
from mfrpinp.core.sim import simulate
from mfrpinp.core.stream_clock import reset_ns
from mfrpinp.io.simlog import save_log
from mfrpinp.schemas import Health, Keys

pytestmark = pytest.mark.slow

KEYS = Keys("mfrpinp", "sim0")
SERVICES = ("groundtruth", "trainer", "calibrator", "inference")
# A small model, no denials of the calibrator's own: this is about stream time, on 2 cores.
SMALL = [
    "--set", "model.hidden=32", "--set", "model.heads=2", "--set", "model.latent_dim=8",
    "--set", "trainer.warmup_samples=400", "--set", "trainer.batch_size=256",
    "--set", "trainer.publish_every_iterations=10", "--set", "calibrator.publish_every=10",
    "--set", "calibrator.window=200", "--set", "calibrator.denial_every_s=0",
    # At its default niceness (10) the trainer yields to everything else on the machine; on a
    # loaded CI machine (the compose images build beside pytest) its dispatcher then fell
    # minutes behind, dropping ~40 % of its inputs, and this test is about stream time.
    "--set", "trainer.nice=0",
]  # fmt: skip


def _counters(got, service: str) -> dict[str, int]:
    msgs = got.msgs.get(KEYS.health(service))
    if not msgs:
        return {}
    h = msgs[-1]
    assert isinstance(h, Health)
    return h.counters


def _info(got, service: str, name: str) -> str | None:
    msgs = got.msgs.get(KEYS.health(service))
    return msgs[-1].info.get(name) if msgs else None


def _all_counters(got) -> dict[str, dict[str, int]]:
    return {s: _counters(got, s) for s in SERVICES}


def _waiter(got):
    """``wait_for`` that says, on a timeout, where every service stood (its counters)."""

    def wait(pred, timeout_s: float, what: str) -> None:
        try:
            wait_for(pred, timeout_s, what)
        except AssertionError as e:
            raise AssertionError(f"{e}; counters now: {_all_counters(got)}") from None

    return wait


def _after(got, key: str, t_wall: float) -> list:
    """Messages on ``key`` that arrived after ``t_wall`` (monotonic)."""
    with got.lock:
        return [m for m, t in zip(got.msgs.get(key, []), got.arrivals.get(key, []), strict=True)
                if t > t_wall]  # fmt: skip


def test_a_restarted_sensor_clock_and_everything_recovers(
    router, spawn, collector, tmp_path, model_keys
):
    cfg = load_config(env={})
    back = reset_ns(cfg)
    ov = [*router.overrides(), *SMALL, *model_keys]
    got = collector([KEYS.estimate, KEYS.groundtruth, *(KEYS.health(s) for s in SERVICES)])
    wait = _waiter(got)
    seed_log, drive = tmp_path / "seed.npz", tmp_path / "drive.npz"
    save_log(simulate(cfg, 60.0, seed=11), seed_log)  # starts the trainer at once
    save_log(simulate(cfg, 90.0, seed=3), drive)
    for s in SERVICES:
        extra = ["--state-dir", str(tmp_path / "trainer"), "--seed-log", str(seed_log)]
        spawn("service", s, *(extra if s == "trainer" else []), *ov)
    wait(lambda: all(_counters(got, s) for s in SERVICES), 60, "all four services' health")
    # The drive lasts 45 s: it starts once inference holds weights, else a trainer slowed by
    # the machine's load (torch import, the seed log's fusion) can publish its first weights
    # after the drive ended, and no estimate of the first run is learned (seen in CI: 4499
    # physics steps, then 153 weights sets accepted with no wheel sample left to step).
    wait(lambda: _info(got, "inference", "model_version") is not None, 180,
             "the first weights at inference")  # fmt: skip

    # First run of the log: until learned estimates are paired and the trainer builds samples.
    run1 = spawn("service", "sensors", "--source", str(drive), "--keep-stamps", "--speed", "2",
                 *router.overrides())  # fmt: skip

    def span_s() -> float:
        with got.lock:
            s = [m.stamp_ns for m in got.msgs.get(KEYS.groundtruth, [])]
        return (max(s) - min(s)) / 1e9 if s else 0.0

    def flowing() -> bool:
        # The first run must also cover 20 s of log time: the second run's messages are told
        # apart by stamps more than `back` behind the first run's newest, so the first run's
        # span less `back` is the room the second run has to show its 200 fused states.
        return (
            span_s() >= 20.0
            and _counters(got, "calibrator").get("pairs.paired", 0) >= 50
            and _counters(got, "trainer").get("samples.hf_samples", 0) >= 50
        )

    wait(flowing, 180, "learned estimates paired and trainer samples on the first run")
    run1.send_signal(signal.SIGTERM)
    assert run1.wait(10) == 0
    # What is still in flight of the first run is told apart by its stamp (new_line below).
    t_old = max(m.stamp_ns for m in got.msgs[KEYS.groundtruth])
    t0 = min(m.stamp_ns for m in got.msgs[KEYS.groundtruth])
    assert t_old - t0 > 5 * back, "the first run must have gone far past the reset distance"
    base = {s: dict(_counters(got, s)) for s in SERVICES}
    t_restart = time.monotonic()

    # Second run of the same log: its stamps start again at the log's start.
    spawn("service", "sensors", "--source", str(drive), "--keep-stamps", "--speed", "2",
          *router.overrides())  # fmt: skip

    def new_line(key: str) -> list:
        """Messages of the new time line (stamps far behind the old clock) since the restart."""
        stamp = "target_stamp_ns" if key == KEYS.estimate else "stamp_ns"
        return [m for m in _after(got, key, t_restart) if getattr(m, stamp) < t_old - back]

    def grew(service: str, key: str, n: int) -> bool:
        return _counters(got, service).get(key, 0) >= base[service].get(key, 0) + n

    wait(lambda: len(new_line(KEYS.groundtruth)) >= 200, 60, "fused states after it")
    wait(
        lambda: sum(m.mode == "learned" for m in new_line(KEYS.estimate)) >= 200,
        60,
        "learned estimates after it",
    )
    # Counted from the moment each saw the restart: before it, a busy trainer may still be
    # working through the first run's backlog (its samples would grow on the old time line).
    for service, reset, made in (
        ("trainer", "samples.clock_resets", "samples.hf_samples"),
        ("calibrator", "pairs.clock_resets", "pairs.paired"),
    ):
        wait(lambda s=service, r=reset: grew(s, r, 1), 60, f"the {service} to see the restart")
        base[service][made] = _counters(got, service)[made]
        wait(lambda s=service, m=made: grew(s, m, 100), 120, f"{service}'s {made} after it")

    # Each consumer saw a restarted source, and says so in its health.
    wait(lambda: _counters(got, "groundtruth").get("ukf.clock_resets", 0) >= 1, 10, "gt")
    gt = _counters(got, "groundtruth")
    assert gt["reorder.restarts"] >= 1, gt
    assert _counters(got, "inference").get("estimator.clock_resets", 0) >= 1
    assert _counters(got, "trainer")["samples.clock_resets"] >= 1
    assert _counters(got, "calibrator")["pairs.clock_resets"] >= 1
    # The new time line is whole and in order, and nothing non-finite came out.
    fused = new_line(KEYS.groundtruth)
    stamps = np.array([m.stamp_ns for m in fused], dtype=np.int64)
    assert np.all(np.diff(stamps) > 0) and stamps[0] - t0 < 5 * 10**9
    assert all(np.all(np.isfinite(m.mean)) for m in fused)
    est = new_line(KEYS.estimate)
    assert all(np.all(np.isfinite(m.mean)) and np.all(np.isfinite(m.std)) for m in est)
    now = {s: _counters(got, s) for s in ("trainer", "calibrator")}
    d_samples = now["trainer"]["samples.hf_samples"] - base["trainer"]["samples.hf_samples"]
    d_pairs = now["calibrator"]["pairs.paired"] - base["calibrator"]["pairs.paired"]
    print(
        f"\nclock restart: jump back {(t_old - t0) * 1e-9:.1f} s; after it {len(fused)} fused "
        f"states, {len(est)} estimates, trainer +{d_samples} HF samples, calibrator "
        f"+{d_pairs} pairs; groundtruth reorder.too_late {gt['reorder.too_late']}"
    )
