"""Fault tolerance of a running system (`mfrpinp up`, its supervisor, a real router).

1. kill -9 each service in turn: the others keep working, the supervisor restarts the killed
   one, and it resumes (the trainer from its checkpoint); the gap in estimates and the time to
   recover are printed as a table.
2. 10 000 malformed payloads (seeded) on each key a service reads: nobody crashes, nothing
   non-finite is published, and each consumer's reject counters account for every payload.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from deployment import SMALL

from conftest import Collected, free_port, mfrpinp_cmd, wait_for
from mfrpinp.apps.launcher import wait_port
from mfrpinp.bus.bus import Bus
from mfrpinp.config import ZenohConfig
from mfrpinp.schemas import SUPPORTED_VERSIONS, Health, Keys, Weights, encode

pytestmark = pytest.mark.slow

KEYS = Keys("mfrpinp", "sim0")
KILL_ORDER = ("groundtruth", "calibrator", "trainer", "inference", "sensors")
FLOOD_N = 10_000
# Who reads which key (the services' subscriptions).
CONSUMERS = {
    KEYS.wheels: ("groundtruth", "trainer", "inference"),
    KEYS.imu: ("groundtruth",),
    KEYS.odom("icp"): ("groundtruth",),
    KEYS.odom("vo"): ("groundtruth",),
    KEYS.groundtruth: ("trainer", "inference", "calibrator"),
    KEYS.estimate: ("calibrator",),
    KEYS.weights: ("inference",),
    KEYS.quantile: ("inference",),
}


class Run:
    """`mfrpinp up` on a free port with a small model, and what the test sees on its bus."""

    def __init__(self, work: Path) -> None:
        port = free_port()
        self.ep = f"tcp/127.0.0.1:{port}"
        self.run_dir = work / "run"
        sets = [f'zenoh.connect=["{self.ep}"]', "rates.health_hz=5", *SMALL]
        args = ["up", "--speed", "2", "--duration", "900", "--run-dir", str(self.run_dir)]
        for s in sets:
            args += ["--set", s]
        self.out = (work / "up.log").open("wb")
        env = {k: v for k, v in os.environ.items() if not k.startswith("MFRPINP")}
        self.proc = subprocess.Popen(
            mfrpinp_cmd(*args), stdout=self.out, stderr=subprocess.STDOUT, env=env
        )
        assert wait_port("127.0.0.1", port, 30, self.proc), "up's router did not start"
        self.bus = Bus(ZenohConfig(connect=(self.ep,)), name="fault-test")
        self.seen = Collected()
        keys = [KEYS.estimate, KEYS.groundtruth, KEYS.quantile, KEYS.weights, KEYS.wheels,
                *(KEYS.health(s) for s in KILL_ORDER)]  # fmt: skip
        for k in keys:
            self.bus.subscribe(k, None, self.seen.add, queue_depth=10**7)

    def processes(self) -> dict:
        path = self.run_dir / "processes.json"
        return json.loads(path.read_text()) if path.exists() else {}

    def health(self, service: str) -> Health | None:
        msgs = self.seen.msgs.get(KEYS.health(service))
        return msgs[-1] if msgs else None

    def arrivals(self, key: str) -> tuple[list, list[float]]:
        with self.seen.lock:
            return list(self.seen.msgs.get(key, [])), list(self.seen.arrivals.get(key, []))

    def first_after(self, key: str, t0: float, pred: Callable = lambda m: True) -> float | None:
        msgs, arr = self.arrivals(key)
        return next((t for m, t in zip(msgs, arr, strict=True) if t > t0 and pred(m)), None)

    def close(self) -> int:
        if self.proc.returncode is not None:
            return self.proc.returncode
        self.bus.close()
        self.proc.send_signal(signal.SIGINT)
        try:
            code = self.proc.wait(90)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            code = self.proc.wait()
        self.out.close()
        return code


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Iterator[Run]:
    r = Run(tmp_path_factory.mktemp("faults"))
    try:
        yield r
    finally:
        code = r.close()
        print(f"up exited with {code}")


def _versions(r: Run) -> tuple[int, int]:
    est = r.seen.msgs.get(KEYS.estimate, [])[-20:]
    return (max((m.model_version for m in est), default=0),
            max((m.quantile_version for m in est), default=0))  # fmt: skip


OUTPUT = {"groundtruth": KEYS.groundtruth, "calibrator": KEYS.quantile, "trainer": KEYS.weights,
          "inference": KEYS.estimate, "sensors": KEYS.wheels}  # fmt: skip


def _back(r: Run, name: str, t_in: float) -> float | None:
    """When the restarted service's own output first arrived (only it publishes that key)."""
    return r.first_after(OUTPUT[name], t_in)


def _used(r: Run, name: str, t_in: float, v_w: int) -> float | None:
    """When an estimate first used what the restarted service provides."""
    t_back = _back(r, name, t_in)
    if t_back is None:
        return None
    if name == "calibrator":  # a quantile of the new calibrator is in use by inference
        msgs, arr = r.arrivals(KEYS.quantile)
        new = {(q.version, q.q_hat) for q, t in zip(msgs, arr, strict=True) if t > t_in}
        return r.first_after(KEYS.estimate, t_back, lambda m: (m.quantile_version, m.q_hat) in new)
    if name == "trainer":
        # Weights of the resumed trainer: a version it published, other than the one in use at
        # the kill (it resumes from its last checkpoint, so its versions may repeat older ones).
        msgs, arr = r.arrivals(KEYS.weights)
        new = {w.version for w, t in zip(msgs, arr, strict=True) if t > t_in}
        return r.first_after(
            KEYS.estimate, t_back, lambda m: m.model_version != v_w and m.model_version in new
        )
    if name == "inference":  # learned again at once (late-joiner query for the weights)
        return r.first_after(KEYS.estimate, t_back, lambda m: m.mode == "learned")
    return r.first_after(KEYS.estimate, t_back)


def test_kill9_each_service_in_turn(run):
    r = run
    wait_for(lambda: all(v >= 1 for v in _versions(r)), 180, "learned estimates with a quantile")
    rows = []
    for name in KILL_ORDER:
        before = r.processes()
        pid = before[name]["pid"]
        others = {n: p["pid"] for n, p in before.items() if n != name}
        _, arr = r.arrivals(KEYS.estimate)
        v_w, _ = _versions(r)
        if name == "trainer":
            ck = r.run_dir / "trainer" / "checkpoint" / "meta.json"
            wait_for(ck.is_file, 30, "a trainer checkpoint to resume from")
        if name == "calibrator":  # far ahead of the version a restarted calibrator starts at
            wait_for(lambda: _versions(r)[1] >= 60, 60, "quantile version 60")
        os.kill(pid, signal.SIGKILL)
        t_kill = time.monotonic()
        t_in = t_kill + 0.3  # anything later is from the new process (or the survivors)

        wait_for(
            lambda: r.processes()[name]["pid"] != pid and r.processes()[name]["running"],  # noqa: B023
            30,
            f"the supervisor to restart {name}",
        )
        assert r.processes()[name]["last_exit"] == -signal.SIGKILL
        # The killed service resumes: its own output again, then the system uses it.
        wait_for(lambda: _back(r, name, t_in) is not None, 60, f"{name} to publish again")  # noqa: B023
        t_back = _back(r, name, t_in)
        # A restarted simulator restamps from the wall clock, which at --speed 2 lies behind the
        # stamps already seen; groundtruth and inference treat a jump back of more than
        # rates.clock_reset_s as a restarted source (the margin is kept for smaller leads).
        lead_s = max(0.0, (r.seen.msgs[KEYS.estimate][-1].target_stamp_ns - time.time_ns()) * 1e-9)
        wait_for(
            lambda: _used(r, name, t_in, v_w) is not None,  # noqa: B023
            60 + (lead_s if name == "sensors" else 0.0),
            f"estimates using the restarted {name}",
        )
        t_used = _used(r, name, t_in, v_w)
        if name == "trainer":  # it resumed from its checkpoint (says its health)
            wait_for(
                lambda: r.health("trainer").counters.get("resumed") == 1, 20, "trainer resumed"
            )
        msgs, arr = r.arrivals(KEYS.estimate)
        window = [(m, t) for m, t in zip(msgs, arr, strict=True) if t_kill - 1.0 <= t <= t_used]
        gap = float(np.max(np.diff([t for _, t in window]))) if len(window) > 1 else math.inf
        # ... and in measurement time: was any wheel step left without an estimate?
        stamps = np.array([m.target_stamp_ns for m, _ in window], dtype=np.int64)
        stamp_gap = float(np.max(np.diff(stamps)) * 1e-9) if len(stamps) > 1 else math.inf
        # The others kept running (same PIDs) and kept reporting health meanwhile.
        now = r.processes()
        for n, p in others.items():
            assert now[n]["pid"] == p and now[n]["running"], (n, now[n])
        for n in KILL_ORDER:
            if n != name:
                assert r.first_after(KEYS.health(n), t_kill) is not None, f"{n} went silent"
        rows.append((name, gap, stamp_gap, t_back - t_kill, t_used - t_kill))
        if name == "sensors":
            print(f"\n(sensors: the simulator's stamps led the wall clock by {lead_s:.1f} s)")
    print(
        "\nservice killed | estimate gap, wall [s] | estimate gap, stamps [s] | "
        "back (first output) [s] | in use [s]"
    )
    for name, gap, stamp_gap, back, used_t in rows:
        print(f"{name:14s} | {gap:22.3f} | {stamp_gap:24.3f} | {back:23.2f} | {used_t:10.2f}")
    for name, gap, stamp_gap, _, _ in rows:
        if name not in ("inference", "sensors"):  # those two *are* the estimate path
            # Estimates kept coming (stamps are 20 ms apart when nothing is lost). Bounds are
            # loose on purpose: on a loaded 2-core machine (load 10 seen) the restarted process
            # importing torch starves the others, and sensor-QoS samples (DROP) are lost.
            assert stamp_gap < 2.0, (name, stamp_gap)
            assert gap < 2.0, (name, gap)
    for name, _, _, back, used_t in rows:
        if name in ("calibrator", "trainer"):
            # inference takes a restarted calibrator's quantile (versions from 1 again) and a
            # resumed trainer's weights (versions from its last checkpoint) at once
            assert used_t - back < 3.0, (name, back, used_t)


# -- malformed payloads ----------------------------------------------------------------------


def _first_float_path(d: dict) -> list | None:
    stack: list[tuple[list, object]] = [([], d)]
    while stack:
        path, x = stack.pop()
        if type(x) is float:
            return path
        if isinstance(x, dict):
            stack.extend(([*path, k], v) for k, v in x.items())
        elif isinstance(x, list):
            stack.extend(([*path, i], v) for i, v in enumerate(x))
    return None


def _set(d: dict, path: list, value: object) -> None:
    for p in path[:-1]:
        d = d[p]
    d[path[-1]] = value


def malformed(template: bytes, n: int, seed: int) -> Iterator[bytes]:
    """``n`` payloads that must all be refused, derived from a valid ``template`` message."""
    rng = np.random.default_rng(seed)
    env = msgpack.unpackb(template, raw=False)
    fpath = _first_float_path(env["d"])
    other = "Imu" if env["t"] != "Imu" else "Wheels"
    for i in range(n):
        kind = i % 8
        if kind == 0:
            yield rng.bytes(int(rng.integers(0, 200)))
        elif kind == 1:
            yield template[: int(rng.integers(0, len(template)))]
        elif kind == 7:
            yield msgpack.packb([int(x) for x in rng.integers(0, 9, 3)])  # not an envelope
        else:
            e = msgpack.unpackb(template, raw=False)
            if kind == 2:
                e["t"] = other if rng.random() < 0.5 else "NoSuchMessage"
            elif kind == 3:
                # A version this code does not read (0, or past the newest it writes).
                bad = [0, *range(max(SUPPORTED_VERSIONS) + 1, 1000)]
                e["v"] = int(bad[int(rng.integers(0, len(bad)))])
            elif kind == 4 and fpath is not None:
                _set(e["d"], fpath, [math.nan, math.inf, -math.inf][i % 3])
            elif kind == 5:
                e["d"].pop("stamp_ns")
            else:
                e["d"]["seq"] = "not a number" if rng.random() < 0.5 else -int(rng.integers(1, 9))
            yield msgpack.packb(e, use_bin_type=True)


def _counts(r: Run, service: str, key: str) -> tuple[int, int]:
    h = r.health(service)
    return h.counters.get(f"rejected:{key}", 0), h.counters.get(f"dropped:{key}", 0)


def test_malformed_flood_on_every_input_key(run):
    r = run
    wait_for(lambda: all(v >= 1 for v in _versions(r)), 180, "learned estimates with a quantile")
    wait_for(lambda: all(r.health(s) for s in KILL_ORDER), 30, "health of every service")
    pids = {n: p["pid"] for n, p in r.processes().items()}
    templates = {k: encode(r.seen.msgs[k][-1]) for k in CONSUMERS if k != KEYS.weights
                 and r.seen.msgs.get(k) and k != KEYS.wheels}  # fmt: skip
    templates[KEYS.wheels] = encode(r.seen.msgs[KEYS.wheels][-1])
    for k in (KEYS.imu, KEYS.odom("icp"), KEYS.odom("vo")):
        r.bus.subscribe(k, None, r.seen.add)
    aux = (KEYS.imu, KEYS.odom("icp"), KEYS.odom("vo"))
    wait_for(lambda: all(r.seen.msgs.get(k) for k in aux), 20, "IMU, ICP and VO templates")
    for k in (KEYS.imu, KEYS.odom("icp"), KEYS.odom("vo")):
        templates[k] = encode(r.seen.msgs[k][-1])
    # A small but well-formed weights message: its corruptions are what a flood would carry.
    templates[KEYS.weights] = encode(Weights.from_arrays(1, "f" * 16, {"a": np.zeros(4, "<f4")}))
    base = {(s, k): _counts(r, s, k) for k, ss in CONSUMERS.items() for s in ss}
    n_est = r.seen.count(KEYS.estimate)

    t0 = time.monotonic()
    session = r.bus.session
    for j, (key, template) in enumerate(sorted(templates.items())):
        # BLOCK: zenoh must not drop them on the way, so each consumer receives every one.
        pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        bulk = key in (KEYS.weights, KEYS.quantile)  # their inboxes are 16 deep
        chunk = 8 if bulk else 100
        for i, payload in enumerate(malformed(template, FLOOD_N, seed=j)):
            pub.put(payload)
            if i % chunk == chunk - 1:
                time.sleep(0.002 if bulk else 0.005)  # pace: let the consumers keep up
        pub.undeclare()
    t_flood = time.monotonic() - t0

    def accounted() -> bool:
        return all(
            sum(_counts(r, s, k)) - sum(base[(s, k)]) >= FLOOD_N
            for k, ss in CONSUMERS.items()
            for s in ss
        )

    wait_for(accounted, 60, "every consumer to account for every malformed payload")
    rows = []
    for k, ss in CONSUMERS.items():
        legit = sum(1 for t in r.arrivals(k)[1] if t >= t0)  # real messages meanwhile
        for s in ss:
            (rej, drop), (rej0, drop0) = _counts(r, s, k), base[(s, k)]
            errors = r.health(s).counters.get(f"handler_errors:{k}", 0)
            rows.append((s, k, rej - rej0, drop - drop0, legit, errors))
    print(f"\nflood: {len(templates)} keys x {FLOOD_N} payloads in {t_flood:.1f} s")
    print("consumer     | key               | rejected | dropped unread | real msgs meanwhile")
    for s, k, rej, drop, legit, _ in rows:
        print(f"{s:12s} | {k.rsplit('sim0/', 1)[1]:17s} | {rej:8d} | {drop:14d} | {legit:6d}")
    for s, k, rej, drop, legit, errors in rows:
        # Every payload is refused by the codec or, the bounded inbox overflowing (latest
        # wins), dropped unread; never accepted. Drops may include real messages of the key
        # published meanwhile: at most all of those the test itself received since t0.
        assert rej <= FLOOD_N <= rej + drop <= FLOOD_N + legit, (s, k, rej, drop, legit)
        if drop == 0:
            assert rej == FLOOD_N, (s, k, rej)
        assert errors == 0, (s, k, errors)

    # Nobody died or restarted; estimates keep coming, finite (a message with a NaN cannot even
    # be built, and the test's bus would refuse one on arrival).
    assert {n: p["pid"] for n, p in r.processes().items()} == pids
    t_end = time.monotonic()

    def late(k: str) -> list:
        msgs, arr = r.arrivals(k)
        return [m for m, t in zip(msgs, arr, strict=True) if t > t_end]

    wait_for(
        lambda: len(late(KEYS.estimate)) > 100 and late(KEYS.groundtruth) and late(KEYS.quantile),
        30,
        "estimates, ground truth and quantiles after the flood",
    )
    assert r.seen.count(KEYS.estimate) > n_est
    for k in (KEYS.estimate, KEYS.groundtruth, KEYS.quantile):
        for m in late(k):
            arrays = [getattr(m, f) for f in ("mean", "std", "std_raw") if hasattr(m, f)]
            assert all(np.all(np.isfinite(np.asarray(a, dtype=float))) for a in arrays)


def test_up_stops_cleanly_after_the_faults(run):
    # Ctrl-C: every process (restarted ones included) exits 0, the trainer after its checkpoint.
    code = run.close()
    out = (run.run_dir.parent / "up.log").read_text()[-1500:]
    assert code == 0, out


def test_supervisor_restarts_abnormal_exits_only(tmp_path):
    """The supervisor alone: a process that fails is restarted with back-off, a clean exit is
    left alone, and processes.json says so."""
    from mfrpinp.apps.launcher import ProcessSpec, Supervisor, _spawn

    specs = [ProcessSpec("fails", ("no-such-command",)), ProcessSpec("done", ("config",))]
    procs = {s.name: _spawn(s, [], tmp_path) for s in specs}
    logged: list[str] = []
    sup = Supervisor(specs, [], tmp_path, procs, tmp_path / "processes.json", logged.append)
    first = procs["fails"].pid
    wait_for(lambda: procs["done"].poll() == 0 and procs["fails"].poll() is not None, 60, "exits")
    wait_for(lambda: "fails" in sup.check(), 10, "the restart of the failed process")
    state = json.loads((tmp_path / "processes.json").read_text())
    assert state["fails"]["restarts"] == 1 and state["fails"]["last_exit"] == 2
    assert state["fails"]["pid"] == procs["fails"].pid != first
    assert state["done"]["restarts"] == 0 and state["done"]["last_exit"] is None
    assert any("fails exited with status 2; restarting in 0.5 s" in m for m in logged), logged
    # A second failure within the minute waits twice as long.
    procs["fails"].wait(60)
    sup.check()
    assert any("restarting in 1.0 s" in m for m in logged), logged
