"""Security of the split deployment, on loopback: the committed router configs and access
control (config/zenoh/), the certificates of scripts/gen-certs, a real inference service.

Only the trainer's identity gets weights accepted by inference and only the calibrator's a
quantile, only the groundtruth service's ground truth and only the sensors service's wheels
reach it: a client without credentials, with a wrong password, with a certificate from another
CA, or with another service's identity cannot — even with a perfectly valid weights message of
a higher version. Weights with a bad hash, another fingerprint, another architecture or
non-finite values are rejected and counted, and the old weights stay.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import msgpack
import numpy as np
import pytest
import zenoh
from deployment import KEYS, SMALL, Deployment, Side, gen_certs
from model_messages import random_weights

from conftest import Collected, free_port, wait_for
from mfrpinp.bus.bus import BULK, Bus
from mfrpinp.bus.session import zenoh_config
from mfrpinp.config import Config, ConfigError, ZenohConfig, load_config
from mfrpinp.core.signing import Signer
from mfrpinp.io.keys import load_private_key
from mfrpinp.schemas import (
    FusedState,
    Health,
    NamedArray,
    Quantile,
    Weights,
    Wheels,
    encode,
    weights_sha256,
)

pytestmark = pytest.mark.slow

CFG = load_config(overrides=SMALL, env={})
# Every put blocks rather than drops under congestion (as weights do in the system): a refusal
# must be the access control's doing, not a full queue's.
BLOCK = zenoh.CongestionControl.BLOCK


# The deployment's signing key (set by the `deploy` fixture). The messages of these tests are
# signed with it: what is tested here is that the access control stops even a validly signed
# message from the wrong identity, and that the model checks refuse a signed bad model
# (signatures themselves: tests/test_attacks.py).
_SIGNER: list[Signer] = []


def _weights(cfg: Config, version: int, seed: int = 0) -> Weights:
    """A valid weights message for ``cfg`` (random model, neutral feature statistics)."""
    return _SIGNER[0].sign(random_weights(cfg, version, seed))


def _quantile(version: int, q_hat: float) -> Quantile:
    return _SIGNER[0].sign(Quantile(
        stamp_ns=time.time_ns(), seq=version, version=version, alpha=0.1, q_hat=q_hat, n=100,
        coverage_joint=0.9, coverage_per_state=[0.9] * 6, mode="split",
    ))  # fmt: skip


@pytest.fixture(scope="module")
def deploy(tmp_path_factory) -> Iterator[Deployment]:
    work = tmp_path_factory.mktemp("sec")
    link = f"tls/127.0.0.1:{free_port()}"
    d = Deployment.create(
        work,
        robot=Side("robot", free_port(), None, work / "robot.sock"),
        workstation=Side("workstation", free_port(), None, work / "ws.sock"),
        link=link,
        link_listen=link,
        workstation_san="DNS:workstation,IP:127.0.0.1",
    )
    _SIGNER[:] = [Signer(load_private_key(work / "keys" / "model.key"))]
    try:
        d.start_routers()
        d.start("inference")
        yield d
    finally:
        d.close()


def _as(d: Deployment, side: Side, user: str, **kw: object) -> ZenohConfig:
    return ZenohConfig(
        connect=(side.local,), user=user,
        password_file=str(d.work / "certs" / f"{user}.password"), **kw,
    )  # fmt: skip


def _try_open(zc: ZenohConfig) -> zenoh.Session | None:
    """Open a session, giving up after 3 s instead of retrying for ever (as services do)."""
    conf = zenoh_config(zc)
    conf.insert_json5("connect/timeout_ms", "3000")
    conf.insert_json5("connect/exit_on_failure", "true")
    try:
        return zenoh.open(conf)
    except zenoh.ZError:
        return None


def _inference_health(seen: Collected) -> Health | None:
    msgs = seen.msgs.get(KEYS.health("inference"))
    return msgs[-1] if msgs else None


def _counter(seen: Collected, name: str) -> int:
    h = _inference_health(seen)
    return 0 if h is None else h.counters.get(name, 0)


@pytest.fixture(scope="module")
def seen(deploy) -> Collected:
    c = Collected()
    deploy.bus(deploy.robot).subscribe(KEYS.health("inference"), Health, c.add, queue_depth=10**6)
    wait_for(lambda: _inference_health(c) is not None, 60, "inference health on the robot")
    return c


def test_only_trainer_and_calibrator_identities_are_accepted(deploy, seen, tmp_path):
    d = deploy
    trainer = Bus(_as(d, d.workstation, "trainer"), name="trainer")
    calibrator = Bus(_as(d, d.workstation, "calibrator"), name="calibrator")
    sessions: list[zenoh.Session] = []
    try:
        # The legitimate path works (so the refusals below mean something).
        w1 = _weights(CFG, 1)
        trainer.publisher(KEYS.weights, BULK).put(w1)
        calibrator.publisher(KEYS.quantile, BULK).put(_quantile(1, 1.7))
        wait_for(
            lambda: (
                _counter(seen, "weights_accepted") == 1
                and _inference_health(seen).gauges.get("q_hat") == pytest.approx(1.7)
            ),
            20,
            "inference to accept the trainer's weights v1 and the calibrator's quantile",
        )

        # Refused at connection: no credentials, a wrong password, plain TCP or no client
        # certificate on the TLS port, a certificate from another CA (even with the right user).
        certs = d.work / "certs"
        rogue = tmp_path / "rogue"
        gen_certs(rogue, "DNS:workstation,IP:127.0.0.1")
        bad_pw = tmp_path / "bad.password"
        bad_pw.write_text("not-the-password\n")
        tls = dict(tls_root_ca=str(certs / "ca.crt"))
        refused = {
            "no credentials (robot)": ZenohConfig(connect=(d.robot.local,)),
            "no credentials (workstation)": ZenohConfig(connect=(d.workstation.local,)),
            "wrong password for trainer": ZenohConfig(
                connect=(d.workstation.local,), user="trainer", password_file=str(bad_pw)
            ),
            "plain tcp on the TLS port": ZenohConfig(
                connect=(d.link.replace("tls/", "tcp/"),), user="robot",
                password_file=str(certs / "robot.password"),
            ),
            "TLS without a client certificate": ZenohConfig(
                connect=(d.link,), user="robot", password_file=str(certs / "robot.password"),
                **tls,
            ),
            "client certificate from another CA": ZenohConfig(
                connect=(d.link,), user="robot", password_file=str(certs / "robot.password"),
                tls_cert=str(rogue / "robot.crt"), tls_key=str(rogue / "robot.key"), **tls,
            ),
        }  # fmt: skip
        for what, zc in refused.items():
            s = _try_open(zc)
            if s is not None:
                sessions.append(s)
            assert s is None, f"{what}: the session opened"

        # Authenticated, but not the trainer/calibrator: valid messages, higher versions.
        evil_w, evil_q = encode(_weights(CFG, 100, seed=1)), encode(_quantile(100, 99.0))
        for side, user in ((d.robot, "sensors"), (d.robot, "inference"),
                           (d.workstation, "groundtruth"), (d.workstation, "monitor"),
                           (d.workstation, "calibrator")):  # fmt: skip
            s = _try_open(_as(d, side, user))
            assert s is not None, f"{user} could not connect"
            sessions.append(s)
            s.put(KEYS.weights, evil_w, congestion_control=BLOCK)
            if user != "calibrator":
                s.put(KEYS.quantile, evil_q, congestion_control=BLOCK)
        # The trainer may not publish a quantile either.
        trainer.session.put(KEYS.quantile, evil_q, congestion_control=BLOCK)
        # An impostor answering late-joiner queries for weights is not heard either.
        impostor = _try_open(_as(d, d.workstation, "groundtruth"))
        assert impostor is not None
        sessions.append(impostor)
        qbl = impostor.declare_queryable(KEYS.weights, lambda q: q.reply(KEYS.weights, evil_w))
        with Bus(d.monitor_zenoh(d.robot), name="late-joiner") as probe:
            assert probe.get_latest(KEYS.weights, Weights, timeout_s=1.5) is None
        qbl.undeclare()

        # A marker from the real trainer after the attacks: once it is in, the attacks are done.
        trainer.publisher(KEYS.weights, BULK).put(_weights(CFG, 2))
        wait_for(lambda: _counter(seen, "weights_accepted") == 2, 20, "the trainer's weights v2")
        t = time.monotonic()
        wait_for(lambda: time.monotonic() - t > 1.5, 2, "in-flight messages to land")
        h = _inference_health(seen)
        assert h.counters.get("weights_accepted") == 2 and h.info.get("model_version") == "2"
        assert h.counters.get("weights_rejected", 0) == 0
        assert h.counters.get(f"rx:{KEYS.weights}") == 2, h.counters  # nothing else arrived
        assert h.counters.get(f"rx:{KEYS.quantile}") == 1, h.counters
        assert h.gauges.get("q_hat") == pytest.approx(1.7)
        assert all(
            m.info.get("model_version") in (None, "1", "2")
            for m in seen.msgs[KEYS.health("inference")]
        )
    finally:
        for s in sessions:
            s.close()
        trainer.close()
        calibrator.close()


def _raw_with_arrays(msg: Weights, change) -> bytes:
    """``msg`` re-encoded with its arrays changed by ``change(arrays)``, the hash recomputed and
    signed again (bypassing validation: this is what a buggy trainer with the key could send)."""
    env = msgpack.unpackb(encode(msg), raw=False)
    arrays = env["d"]["arrays"]
    change(arrays)
    named = {k: NamedArray.model_construct(**{**a, "shape": tuple(a["shape"])})
             for k, a in arrays.items()}  # fmt: skip
    unchecked = Weights.model_construct(
        **{**dict(msg), "arrays": named, "sha256": weights_sha256(named), "sig": None}
    )
    return encode(_SIGNER[0].sign(unchecked))


def test_bad_weights_are_rejected_and_counted(deploy, seen):
    d = deploy
    with Bus(_as(d, d.workstation, "trainer"), name="trainer") as trainer:
        base = _counter(seen, "weights_accepted")
        version = int(_inference_health(seen).info.get("model_version", "0"))
        rx0, rej0 = _counter(seen, f"rx:{KEYS.weights}"), _counter(seen, f"rejected:{KEYS.weights}")
        v = version + 10
        good = _weights(CFG, v)
        bad_hash = good.model_copy(update={"sha256": "0" * 64})
        other_robot = _weights(load_config(overrides=[*SMALL, "robot.m=12.5"], env={}), v + 1)
        other_arch = _weights(load_config(overrides=[*SMALL, "model.hidden=16"], env={}), v + 2)
        # Right fingerprint, one tensor dropped: the architecture check must refuse it.
        name0 = sorted(good.arrays)[0]
        missing = _raw_with_arrays(good, lambda a: a.pop(name0))

        def nan(a: dict) -> None:
            k = next(k for k, x in a.items() if x["dtype"] == "float32" and len(x["data"]) >= 4)
            a[k]["data"] = np.full(len(a[k]["data"]) // 4, np.nan, "<f4").tobytes()

        non_finite = _raw_with_arrays(good, nan)
        pub = trainer.session.declare_publisher(KEYS.weights, congestion_control=BLOCK)
        decode_rejects = [encode(bad_hash), non_finite]  # refused by the codec
        model_rejects = [encode(other_robot), encode(other_arch), missing]  # by the model check
        for payload in [*decode_rejects, *model_rejects]:
            pub.put(payload)
        pub.put(encode(_weights(CFG, v + 5)))  # a good one last: the old weights stay till then
        pub.undeclare()
        wait_for(
            lambda: _counter(seen, "weights_accepted") == base + 1,
            20,
            "the good weights after the bad ones",
        )
        h = _inference_health(seen)
        assert h.counters.get(f"rejected:{KEYS.weights}", 0) - rej0 == len(decode_rejects)
        assert h.counters.get("rejected_bad_hash", 0) >= 1
        assert h.counters.get("weights_rejected", 0) == len(model_rejects), h.counters
        assert h.counters.get(f"rx:{KEYS.weights}", 0) - rx0 == len(model_rejects) + 1
        assert h.info.get("model_version") == str(v + 5)


def test_each_data_key_has_one_author(deploy, seen):
    """Forged ground truth (+10 m in x, the issue's try) and sensor data from every identity
    that is not their author never reach inference; the authors' own messages do."""
    d = deploy
    gt_key, wh_key = KEYS.groundtruth, KEYS.wheels
    rx0 = {k: _counter(seen, f"rx:{k}") for k in (gt_key, wh_key)}
    now = time.time_ns()
    forged_gt = encode(FusedState(stamp_ns=now, seq=1, mean=[10.0, 0, 0, 0, 0, 0],
                                  cov=np.eye(6) * 1e-4))  # fmt: skip
    forged_wh = encode(Wheels(stamp_ns=now, seq=1, omega=[50.0, -50.0]))
    attackers = {
        gt_key: [(d.robot, "sensors"), (d.robot, "inference"), (d.robot, "monitor"),
                 (d.workstation, "trainer"), (d.workstation, "calibrator"),
                 (d.workstation, "monitor")],
        wh_key: [(d.robot, "inference"), (d.robot, "monitor"), (d.workstation, "groundtruth"),
                 (d.workstation, "trainer"), (d.workstation, "calibrator"),
                 (d.workstation, "monitor")],
    }  # fmt: skip
    sessions: list[zenoh.Session] = []
    try:
        for key, who in attackers.items():
            payload = forged_gt if key == gt_key else forged_wh
            for side, user in who:
                s = _try_open(_as(d, side, user))
                assert s is not None, f"{user} could not connect"
                sessions.append(s)
                s.put(key, payload, congestion_control=BLOCK)
        # Markers from the authors, after the attacks: once they are in, the attacks landed.
        gt = _try_open(_as(d, d.workstation, "groundtruth"))
        sensors = _try_open(_as(d, d.robot, "sensors"))
        sessions += [gt, sensors]
        gt.put(
            gt_key,
            encode(FusedState(stamp_ns=now + 1, seq=2, mean=[0.0] * 6, cov=np.eye(6) * 1e-4)),
            congestion_control=BLOCK,
        )
        sensors.put(wh_key, encode(Wheels(stamp_ns=now + 1, seq=2, omega=[0.0, 0.0])),
                    congestion_control=BLOCK)  # fmt: skip
        wait_for(
            lambda: all(_counter(seen, f"rx:{k}") >= rx0[k] + 1 for k in rx0),
            20,
            "the authors' ground truth and wheels at inference",
        )
        t = time.monotonic()
        wait_for(lambda: time.monotonic() - t > 1.5, 2, "in-flight messages to land")
        got = {k: _counter(seen, f"rx:{k}") - rx0[k] for k in rx0}
        print(f"\nforged state/groundtruth from {[u for _, u in attackers[gt_key]]}, "
              f"sensors/wheels from {[u for _, u in attackers[wh_key]]}; "
              f"received by inference: {got} (1 each: the authors' markers)")  # fmt: skip
        assert got == {gt_key: 1, wh_key: 1}, got
    finally:
        for s in sessions:
            if s is not None:
                s.close()


def test_security_config_errors_name_the_field(tmp_path):
    with pytest.raises(ValueError, match="tls_root_ca"):
        ZenohConfig(connect=("tls/127.0.0.1:7448",))
    with pytest.raises(ValueError, match="password_file"):
        ZenohConfig(user="trainer")
    with pytest.raises(ValueError, match="tls_key"):
        ZenohConfig(tls_cert="a.crt")
    with pytest.raises(ConfigError, match="zenoh.password_file"):
        zenoh_config(ZenohConfig(user="trainer", password_file=str(tmp_path / "missing")))
    bad = tmp_path / "acl.json5"
    bad.write_text("{ enabled: true, default_permission: 'sometimes' }")
    with pytest.raises(ConfigError, match="access_control_file"):
        zenoh_config(ZenohConfig(access_control_file=str(bad)))
