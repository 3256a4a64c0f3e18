"""``mfrpinp bench``'s ``system`` section (:mod:`mfrpinp.apps.benchmark`):

* ``system`` — the five services as separate processes through a router on a free loopback
  port, the simulated robot at 50 Hz in real time: sensor-publish → estimate-received latency
  (the wheel sample's stamp is its publish time; latency = receive time of the estimate for it
  minus that stamp) p50/p99 over the window in which the trainer is training (its iteration
  counter rising), each service's resident memory (VmRSS, MiB) at the end, and then the
  start of a fresh inference process to its first estimate (and first learned one) [s].
"""

from __future__ import annotations

import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from mfrpinp.apps.benchmark.compute import _pct


def _rss_mib(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _fresh_inference(
    procs: dict[str, subprocess.Popen],
    specs: list,
    common: list[str],
    tmp: Path,
    lat: list[tuple[float, float, str]],
    lock: threading.Lock,
    timeout_s: float = 60.0,
) -> dict[str, float | None]:
    """Stop the inference service, start a fresh one (same command) and time its first
    estimate, and its first learned one, from the start of the process [s] (the restart gap).
    Estimates received in the first 50 ms are the old process's, still in flight."""
    old = procs["inference"]
    old.terminate()
    old.wait(15)
    spec = next(sp for sp in specs if sp.name == "inference")
    t_spawn = time.monotonic()
    with (tmp / "inference-fresh.log").open("ab") as fh:
        procs["inference"] = subprocess.Popen(
            [sys.executable, "-m", "mfrpinp", *spec.args, *common], stdout=fh, stderr=fh
        )
    first = first_learned = None
    while time.monotonic() - t_spawn < timeout_s and first_learned is None:
        with lock:
            new = [(t, mode) for t, _, mode in lat if t > t_spawn + 0.05]
        if new and first is None:
            first = new[0][0] - t_spawn
        learned = [t for t, mode in new if mode == "learned"]
        if learned:
            first_learned = learned[0] - t_spawn
        time.sleep(0.02)  # polling the callback's list: the figure is 20 ms fine
    return {"first_estimate": first, "first_learned_estimate": first_learned}


def bench_system(seconds: float = 30.0, warmup_timeout_s: float = 240.0) -> dict[str, Any]:
    """The services over Zenoh at 50 Hz while the trainer trains (module docstring)."""
    from mfrpinp.apps.launcher import ephemeral_key_sets, process_specs, stop_all, wait_port
    from mfrpinp.bus.bus import Bus
    from mfrpinp.config import load_config
    from mfrpinp.schemas import Estimate, Health

    with socket.socket() as so:
        so.bind(("127.0.0.1", 0))
        port = so.getsockname()[1]
    ep = f"tcp/127.0.0.1:{port}"
    sets = [f'zenoh.connect=["{ep}"]', "trainer.warmup_samples=500"]
    cfg = load_config(overrides=sets, env={})
    tmp = Path(tempfile.mkdtemp(prefix="mfrpinp-bench-"))
    sets += ephemeral_key_sets(cfg.security, tmp / "keys")  # signed, as `up` runs it
    duration = warmup_timeout_s + seconds + 30
    specs = process_specs(1.0, duration, True, ep, str(tmp / "trainer"))
    common = ["--log-level", "warning"] + [a for s in sets for a in ("--set", s)]
    procs: dict[str, subprocess.Popen] = {}
    lat: list[tuple[float, float, str]] = []  # (receive monotonic, latency ms, mode)
    iters: list[tuple[float, int]] = []
    lock = threading.Lock()

    def on_est(m: Estimate, _k: str) -> None:
        with lock:
            lat.append((time.monotonic(), (time.time_ns() - m.target_stamp_ns) * 1e-6, m.mode))

    def on_health(m: Health, _k: str) -> None:
        with lock:
            iters.append((time.monotonic(), int(m.counters.get("trainer.iteration", 0))))

    try:
        for spec in specs:
            if spec.name == "sensors":
                bus = Bus(cfg.zenoh, "bench-system")
                from mfrpinp.schemas.keys import Keys

                keys = Keys(cfg.key_prefix, cfg.robot_id)
                bus.subscribe(keys.estimate, Estimate, on_est)
                bus.subscribe(keys.health("trainer"), Health, on_health)
                time.sleep(1.0)
            log_fh = (tmp / f"{spec.name}.log").open("ab")
            procs[spec.name] = subprocess.Popen(
                [sys.executable, "-m", "mfrpinp", *spec.args, *common],
                stdout=log_fh,
                stderr=subprocess.STDOUT,
            )
            if spec.name == "router" and not wait_port("127.0.0.1", port, 15.0, procs["router"]):
                raise RuntimeError("the router did not start")
        t_wait = time.monotonic()
        while time.monotonic() - t_wait < warmup_timeout_s:
            with lock:
                training = len(iters) >= 2 and iters[-1][1] > 0
            if training:
                break
            time.sleep(0.5)
        else:
            raise RuntimeError("the trainer did not start training in time")
        t0 = time.monotonic()
        time.sleep(seconds)
        t1 = time.monotonic()
        rss = {name: _rss_mib(p.pid) for name, p in procs.items()}
        with lock:
            window = [(ms, mode) for t, ms, mode in lat if t0 <= t <= t1]
            it = [(t, i) for t, i in iters if t0 - 2 <= t <= t1 + 2]
        restart = _fresh_inference(procs, specs, common, tmp, lat, lock)
        bus.close()
    finally:
        codes = stop_all(procs)
    a = [ms for ms, _ in window]
    modes = {m: sum(1 for _, mm in window if mm == m) for m in ("learned", "physics")}
    it_gain = (it[-1][1] - it[0][1]) if len(it) >= 2 else 0
    return {
        "sensor_to_estimate_ms": _pct(a) if a else None,
        "estimates_in_window": len(a),
        "estimates_per_s": len(a) / seconds,
        "modes": modes,
        "trainer_iterations_in_window": it_gain,
        "trainer_was_training": it_gain > 0,
        "window_s": seconds,
        "rss_mib": rss,
        "inference_start_to_first_estimate_s": restart,
        "exit_codes": codes,
        "logs": str(tmp),
    }
