"""Attacks on the model messages of a running system (issue 18), over real Zenoh.

`mfrpinp up` runs the router and the five services as separate processes with the per-run key
pair it makes by itself; the attacker is a plain Zenoh client on the router's endpoint, as in
the issue. Each attack is published once and must be refused — counted in `health/inference`,
model version and q̂ in use unchanged — and the legitimate trainer's (calibrator's) next message
must still be accepted:

1. forged weights (every float 0.37, version +1000, stamp +1000 s, a correct SHA-256): unsigned,
   with the real signature left on, signed by another key;
2. forged quantile (q̂ 500, version +1e6): the same three ways;
3. replays of genuine signed messages: an old weights and quantile of the running trainer and
   calibrator, and — after the trainer is killed and the supervisor restarts it (new run id) —
   the old run's last weights: all stale, while the restarted trainer is accepted;
4. a connection to `up`'s router from another network namespace (refused: loopback only).
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from test_faults import KEYS, Run

from conftest import mfrpinp_cmd, stop_process, wait_for
from mfrpinp.core.signing import Signer, TrustedKeys, Verdict
from mfrpinp.core.units import NS
from mfrpinp.io.keys import load_trusted_keys
from mfrpinp.schemas import Estimate, Health, Quantile, Weights, encode

pytestmark = pytest.mark.slow

BLOCK = zenoh.CongestionControl.BLOCK


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Iterator[Run]:
    r = Run(tmp_path_factory.mktemp("attacks"))
    try:
        wait_for(lambda: _health(r) is not None and _in_use(r)[0] > 0, 240, "weights in use")
        wait_for(lambda: _in_use(r)[1] > 0, 120, "a quantile in use")
        yield r
    finally:
        print(f"up exited with {r.close()}")


def _health(r: Run) -> Health | None:
    return r.health("inference")


def _counters(r: Run) -> dict[str, int]:
    h = _health(r)
    return dict(h.counters) if h is not None else {}


def _in_use(r: Run) -> tuple[int, int, float | None]:
    """(weights version, quantile version, q̂) in use by inference (its health)."""
    h = _health(r)
    if h is None:
        return 0, 0, None
    return (int(h.info.get("model_version", 0)), int(h.info.get("quantile_version", 0)),
            h.gauges.get("q_hat"))  # fmt: skip


def _trusted(r: Run) -> TrustedKeys:
    """The run's public key, made by `up` (the private one is the trainer's and calibrator's)."""
    return load_trusted_keys([r.run_dir / "keys" / "model.pub"])


def _genuine(r: Run, key: str, cls: type) -> list:
    """Messages of ``key`` seen so far that the run's key really signed."""
    trusted = _trusted(r)
    msgs, _ = r.arrivals(key)
    return [m for m in msgs if isinstance(m, cls) and trusted.verify(m) is Verdict.OK]


def _put(r: Run, key: str, msg: Weights | Quantile) -> None:
    r.bus.session.put(key, encode(msg), congestion_control=BLOCK)


def _wait_counters(r: Run, want: dict[str, int], what: str, timeout_s: float = 30) -> None:
    wait_for(lambda: all(_counters(r).get(k, 0) >= v for k, v in want.items()), timeout_s, what)


def _after(r: Run, key: str, t0: float) -> list:
    msgs, arr = r.arrivals(key)
    return [m for m, t in zip(msgs, arr, strict=True) if t > t0]


def _three_forgeries(
    r: Run, key: str, kind: str, forged: Weights | Quantile, genuine_sig
) -> tuple[dict[str, Weights | Quantile], dict[str, int], dict[str, int], float]:
    """Publish ``forged`` unsigned, with a genuine signature left on, and signed by another
    key; wait until inference has counted each once. Returns the attacks, the counters before,
    the counts wanted and the monotonic time the attack began."""
    before = _counters(r)
    attacks = {
        "unsigned": forged,
        "bad_signature": forged.model_copy(update={"sig": genuine_sig}),
        "untrusted_key": Signer(Ed25519PrivateKey.generate()).sign(forged),
    }
    t0 = time.monotonic()
    for msg in attacks.values():
        _put(r, key, msg)
    want = {f"{kind}_{k}": before.get(f"{kind}_{k}", 0) + 1 for k in attacks}
    _wait_counters(r, want, f"inference to count the three forged {kind}")
    return attacks, before, want, t0


def _report(title: str, tried: list[str], before: dict[str, int], after: dict[str, int]) -> None:
    names = sorted(k for k in after if k.startswith(("weights_", "quantile_")))
    print(f"\n{title}")
    for t in tried:
        print(f"  tried: {t}")
    for k in names:
        print(f"  {k:26s} {before.get(k, 0):5d} -> {after.get(k, 0):5d}")


def _forge_weights(w: Weights) -> Weights:
    """The issue's forgery: every float 0.37, version +1000, stamp +1000 s, hash recomputed."""
    arrays = {
        k: np.full_like(a, 0.37) if a.dtype.kind == "f" else a for k, a in w.to_arrays().items()
    }
    return Weights.from_arrays(
        w.version + 1000, w.fingerprint, arrays, dict(w.meta), stamp_ns=w.stamp_ns + 1000 * NS
    )


def test_forged_weights_are_refused_and_the_trainer_still_accepted(run):
    r = run
    genuine = _genuine(r, KEYS.weights, Weights)
    assert genuine, "no genuine weights seen"
    w = genuine[-1]
    v_before, _, _ = _in_use(r)
    forged = _forge_weights(w)
    assert forged.verify_hash()  # a perfectly valid checksum: it proves nothing
    # bad_signature: the trainer's own signature left on the forged content.
    attacks, before, want, t0 = _three_forgeries(r, KEYS.weights, "weights", forged, w.sig)
    # The legitimate trainer's next weights are still taken.
    acc0 = _counters(r).get("weights_accepted", 0)
    _wait_counters(r, {"weights_accepted": acc0 + 1}, "the trainer's next weights", 30)
    t_next = time.monotonic() - t0
    after = _counters(r)
    _report(
        f"forged weights v{forged.version} (stamp +1000 s, valid SHA-256), in use v{v_before}; "
        f"the trainer's next weights accepted {t_next:.1f} s after the attack",
        [f"{k}: {m.sig.key_id if m.sig else 'no signature'}" for k, m in attacks.items()],
        before, after,
    )  # fmt: skip
    for k in attacks:
        assert after[f"weights_{k}"] == want[f"weights_{k}"], (k, after)
    v_now, _, _ = _in_use(r)
    legit = {m.version for m in _genuine(r, KEYS.weights, Weights)}
    assert v_now in legit and v_now < forged.version, (v_now, forged.version)
    # No estimate ever ran on the forged model.
    est = [m for m in _after(r, KEYS.estimate, t0) if isinstance(m, Estimate)]
    assert est and all(m.model_version in legit | {0} for m in est)
    assert "refused weights" in (r.run_dir / "logs" / "inference.log").read_text()


def test_forged_quantiles_are_refused_and_the_calibrator_still_accepted(run):
    r = run
    genuine = _genuine(r, KEYS.quantile, Quantile)
    assert genuine, "no genuine quantile seen"
    q = genuine[-1]
    forged = q.model_copy(update={"q_hat": 500.0, "version": q.version + 10**6, "sig": None})
    attacks, before, want, t0 = _three_forgeries(r, KEYS.quantile, "quantile", forged, q.sig)
    acc0 = _counters(r).get("quantile_accepted", 0)
    _wait_counters(r, {"quantile_accepted": acc0 + 1}, "the calibrator's next quantile", 60)
    after = _counters(r)
    _report(
        f"forged quantile q̂ 500 v{forged.version}; genuine q̂ {q.q_hat:.2f} v{q.version}",
        [f"{k}: {m.sig.key_id if m.sig else 'no signature'}" for k, m in attacks.items()],
        before, after,
    )  # fmt: skip
    for k in attacks:
        assert after[f"quantile_{k}"] == want[f"quantile_{k}"], (k, after)
    _, qv, q_hat = _in_use(r)
    assert q_hat != pytest.approx(500.0) and qv < forged.version
    assert qv in {m.version for m in _genuine(r, KEYS.quantile, Quantile)}
    est = [m for m in _after(r, KEYS.estimate, t0) if isinstance(m, Estimate)]
    assert est and all(m.q_hat != pytest.approx(500.0) for m in est)


def test_replays_are_stale_and_a_restarted_trainer_is_accepted(run):
    r = run
    trusted = _trusted(r)
    old_w = _genuine(r, KEYS.weights, Weights)[0]
    old_q = _genuine(r, KEYS.quantile, Quantile)[0]
    v_w, v_q, _ = _in_use(r)
    assert old_w.version < v_w and old_q.version < v_q, (old_w.version, v_w, old_q.version, v_q)
    before = _counters(r)
    _put(r, KEYS.weights, old_w)
    _put(r, KEYS.quantile, old_q)
    _wait_counters(
        r,
        {"weights_stale": before.get("weights_stale", 0) + 1,
         "quantile_stale": before.get("quantile_stale", 0) + 1},
        "the replayed genuine weights and quantile to be refused as stale",
    )  # fmt: skip
    mid = _counters(r)
    assert _in_use(r)[0] >= v_w and _in_use(r)[1] >= v_q
    _report(
        f"replayed genuine weights v{old_w.version} (in use v{v_w}) and quantile "
        f"v{old_q.version} (in use v{v_q})",
        ["same signer run, older version"], before, mid,
    )  # fmt: skip

    # kill -9 the trainer: the supervisor restarts it with a new run id (same key). Its weights
    # are accepted by the rule for a new run (a later stamp), whatever their version; the old
    # run's last weights, replayed afterwards, are stale (an earlier stamp).
    old_run = _health(r).info["weights_run_id"]
    # Its newest weights (the collector also holds the test's own replays, hence max).
    last_old = max(
        (m for m in _genuine(r, KEYS.weights, Weights) if m.sig.run_id == old_run),
        key=lambda m: m.version,
    )
    os.kill(r.processes()["trainer"]["pid"], signal.SIGKILL)
    wait_for(
        lambda: _health(r).info.get("weights_run_id", old_run) != old_run,
        120,
        "inference to accept weights of the restarted trainer (new run id)",
    )
    new_run = _health(r).info["weights_run_id"]
    v_new = _in_use(r)[0]
    assert r.processes()["trainer"]["restarts"] >= 1
    stale0 = _counters(r).get("weights_stale", 0)
    replay = last_old.model_copy()
    assert trusted.verify(replay) is Verdict.OK
    _put(r, KEYS.weights, replay)
    _wait_counters(r, {"weights_stale": stale0 + 1}, "the old run's replayed weights: stale")
    after = _counters(r)
    _report(
        f"trainer killed (run {old_run}, last v{last_old.version}); restarted as run {new_run}, "
        f"accepted at v{v_new}; then the old run's v{last_old.version} replayed",
        ["earlier signer run, earlier stamp"], mid, after,
    )  # fmt: skip
    assert _health(r).info["weights_run_id"] == new_run
    if last_old.version >= v_new:
        print(f"  (restarted run accepted at v{v_new} <= the old run's v{last_old.version})")
    # The restarted trainer keeps being accepted after the replay.
    acc0 = after.get("weights_accepted", 0)
    _wait_counters(r, {"weights_accepted": acc0 + 1}, "the restarted trainer's next weights")
    assert _health(r).info["weights_run_id"] == new_run


def test_the_run_key_pair_is_ephemeral(run):
    """`up` signs with a pair of its own: the public key in the run folder, the private one
    deleted when the run ends (checked after the module's run has stopped, see below)."""
    pub: Path = run.run_dir / "keys" / "model.pub"
    assert pub.is_file() and (run.run_dir / "keys" / "model.key").is_file()
    assert _health(run).info.get("trusted_key_ids") == ",".join(_trusted(run).ids)
    code = run.close()
    assert code == 0
    assert not (run.run_dir / "keys" / "model.key").exists() and pub.is_file()
    # The dashboard trusts the same key: it never showed the three forged quantiles.
    metrics = json.loads((run.run_dir / "metrics.json").read_text())
    print(f"\nmetrics.json: q_hat {metrics.get('q_hat')}, quantiles_refused "
          f"{metrics.get('quantiles_refused')}")  # fmt: skip
    assert metrics["quantiles_refused"] == 3
    assert metrics["q_hat"] is not None and metrics["q_hat"] != pytest.approx(500.0)


_PROBE = (
    "import socket, sys\n"
    "s = socket.socket(); s.settimeout(2)\n"
    "sys.exit(s.connect_ex((sys.argv[1], int(sys.argv[2]))))\n"
)


def _tcp_from(ns: str, host: str, port: int) -> int:
    """connect_ex from inside network namespace ``ns``: 0 when something accepts."""
    p = subprocess.run(["ip", "netns", "exec", ns, sys.executable, "-c", _PROBE, host, str(port)],
                       capture_output=True, timeout=20)  # fmt: skip
    return p.returncode


def test_up_router_is_closed_to_another_network_namespace(tmp_path):
    """`mfrpinp up` with its defaults in one namespace; an attacker in another one, joined by a
    veth link (a laptop and its network), cannot reach the router; on the laptop it is there."""
    from deployment import netns_unavailable, veth_namespaces

    reason = netns_unavailable()
    if reason is not None:
        pytest.skip(reason)
    with veth_namespaces() as pair:
        laptop, attacker = pair.ws_ns, pair.robot_ns
        env = {k: v for k, v in os.environ.items() if not k.startswith("MFRPINP")}
        log = (tmp_path / "up.log").open("wb")
        up = subprocess.Popen(
            ["ip", "netns", "exec", laptop, *mfrpinp_cmd("up", "--speed", "2", "--duration",
             "120", "--run-dir", str(tmp_path / "run"), "--set", "model.hidden=32")],
            stdout=log, stderr=subprocess.STDOUT, env=env,
        )  # fmt: skip
        try:
            wait_for(lambda: _tcp_from(laptop, "127.0.0.1", 7447) == 0, 60, "up's router")
            # The veth address is up (ping-free check: a TCP port that nothing listens on says
            # "refused", not "unreachable"), but the router is not on it.
            on_laptop = _tcp_from(laptop, "127.0.0.1", 7447)
            from_net = _tcp_from(attacker, pair.ws_ip, 7447)
            from_laptop_ip = _tcp_from(laptop, pair.ws_ip, 7447)
            print(
                f"\nup's router: from the laptop 127.0.0.1:7447 -> {os.strerror(on_laptop) or 0};"
                f" from another namespace {pair.ws_ip}:7447 -> {os.strerror(from_net)}"
            )
            assert on_laptop == 0
            assert from_net == errno.ECONNREFUSED, os.strerror(from_net)
            assert from_laptop_ip == errno.ECONNREFUSED
        finally:
            stop_process(up, signal.SIGINT, 60)
            log.close()
