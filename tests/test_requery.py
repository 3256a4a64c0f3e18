"""Inference asks the trainer (calibrator) again when its liveliness token appears (issue #16).

A real inference process on a real router (loopback, explicit endpoint, multicast off) starts
alone, so its one question at start finds nobody. Then trainer-like and calibrator-like peers
in this test process declare the holder's liveliness token and serve weights (a quantile) on
the model key through a queryable, but never publish: inference can only get them by asking
when the token appears. Without that, it would keep the physics fallback until a publication.
"""

from __future__ import annotations

import signal
import subprocess
import time
from collections.abc import Callable, Iterator

import pytest
from deployment import KEYS, SMALL
from model_messages import random_weights

from conftest import Collected, Endpoint, stop_process, wait_for
from mfrpinp.bus.bus import Bus
from mfrpinp.config import Config, load_config
from mfrpinp.core.signing import Signer
from mfrpinp.io.keys import load_private_key
from mfrpinp.schemas import Health, Quantile, Weights

CFG = load_config(overrides=SMALL, env={})
# Answers within a few seconds of the token, on a loaded 2-core machine: the holder's token
# reaches inference through the router, inference asks, the reply is checked and swapped in.
WITHIN_S = 5.0


def _weights(signer: Signer, cfg: Config, version: int) -> Weights:
    """A valid signed weights message for ``cfg`` (random model seeded by ``version``)."""
    return signer.sign(random_weights(cfg, version, seed=version))


def _quantile(signer: Signer, version: int, q_hat: float) -> Quantile:
    return signer.sign(Quantile(
        stamp_ns=time.time_ns(), seq=version, version=version, alpha=0.1, q_hat=q_hat, n=100,
        coverage_joint=0.9, coverage_per_state=[0.9] * 6, mode="split",
    ))  # fmt: skip


@pytest.fixture
def inference(
    router: Endpoint, spawn: Callable[..., subprocess.Popen], model_keys: list[str], collector
) -> Iterator[tuple[subprocess.Popen, Collected, Signer]]:
    """Inference alone on the router, up (status ok: its question at start went unanswered)."""
    seen = collector([KEYS.health("inference")], Health)
    sets = [a for o in SMALL for a in ("--set", o)]
    proc = spawn("service", "inference", *router.overrides(), *model_keys, *sets,
                 "--set", "rates.health_hz=10", "--log-level", "info")  # fmt: skip
    wait_for(lambda: _health(seen) is not None and _health(seen).status == "ok", 60,
             "inference up")  # fmt: skip
    priv = next(a.split("=", 1)[1] for a in model_keys if a.startswith("security.signing_key="))
    yield proc, seen, Signer(load_private_key(priv))
    if proc.poll() is None:
        stop_process(proc, signal.SIGTERM, 5)


def _health(seen: Collected) -> Health | None:
    with seen.lock:
        msgs = seen.msgs.get(KEYS.health("inference"))
        return msgs[-1] if msgs else None


def _info(seen: Collected, name: str) -> str | None:
    h = _health(seen)
    return None if h is None else h.info.get(name)


def _counter(seen: Collected, name: str) -> int:
    h = _health(seen)
    return 0 if h is None else h.counters.get(name, 0)


def _holder(router: Endpoint, service: str, key: str, msg: object) -> Bus:
    """A peer that holds ``msg`` on ``key`` and declares ``service``'s token, never publishing.
    The queryable first, so the token's appearance finds it to ask."""
    bus = Bus(router.zenoh(), name=f"fake-{service}")
    bus.serve_latest(key, lambda: msg)
    bus.liveliness_token(KEYS.liveliness(service))
    return bus


def test_inference_asks_a_trainer_whose_token_appears_and_the_version_never_goes_back(
    router, inference
):
    proc, seen, signer = inference
    assert _info(seen, "model_version") is None and _counter(seen, "weights_requeries") == 0

    with _holder(router, "trainer", KEYS.weights, _weights(signer, CFG, 1)):
        wait_for(lambda: _info(seen, "model_version") == "1", WITHIN_S,
                 "inference to take v1 from the trainer's queryable")  # fmt: skip
    assert _counter(seen, "weights_accepted") == 1
    assert _counter(seen, "weights_requeries") >= 1
    assert _counter(seen, "weights_requery_replies") >= 1
    assert _counter(seen, f"rx:{KEYS.weights}") >= 1  # the subscription's own path

    # The trainer's token vanished with its session; a trainer that comes back (a restart, a
    # link that returns) holding v2 is asked again.
    w2 = _weights(signer, CFG, 2)
    with _holder(router, "trainer", KEYS.weights, w2):
        wait_for(lambda: _info(seen, "model_version") == "2", WITHIN_S,
                 "inference to take v2 when the token appears again")  # fmt: skip
    assert _counter(seen, "weights_requeries") >= 2

    # One that comes back still holding the set in use (it has not published since) is asked,
    # and its answer counted as in use — not as a stale replay.
    stale0, in_use0 = _counter(seen, "weights_stale"), _counter(seen, "weights_in_use")
    with _holder(router, "trainer", KEYS.weights, w2):
        wait_for(lambda: _counter(seen, "weights_in_use") > in_use0, WITHIN_S,
                 "the set in use, asked again, to be counted as in use")  # fmt: skip
    assert _counter(seen, "weights_stale") == stale0

    # One that comes back with an older version is asked too, and refused as stale.
    stale0 = _counter(seen, "weights_stale")
    with _holder(router, "trainer", KEYS.weights, _weights(signer, CFG, 1)):
        wait_for(lambda: _counter(seen, "weights_stale") > stale0, WITHIN_S,
                 "the older weights to be refused")  # fmt: skip
    assert _info(seen, "model_version") == "2"
    assert _counter(seen, "weights_accepted") == 2

    stop_process(proc, signal.SIGTERM, 5)
    log = proc.stderr.read().decode() + proc.stdout.read().decode()
    assert log.count(f"{KEYS.liveliness('trainer')} appeared: asked {KEYS.weights}") >= 4, log


def test_inference_asks_a_calibrator_whose_token_appears(router, inference):
    _, seen, signer = inference
    with _holder(router, "calibrator", KEYS.quantile, _quantile(signer, 1, 1.7)):
        wait_for(lambda: _info(seen, "quantile_version") == "1", WITHIN_S,
                 "inference to take the quantile from the calibrator's queryable")  # fmt: skip
    h = _health(seen)
    assert h is not None and h.gauges.get("q_hat") == pytest.approx(1.7)
    assert _counter(seen, "quantile_requeries") >= 1
    assert _counter(seen, "quantile_requery_replies") >= 1
    # The calibrator's token asks for the quantile only, not the weights.
    assert _counter(seen, "weights_requeries") == 0
