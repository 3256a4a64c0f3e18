"""The Bus and the topic monitor on its inbox: real Zenoh sessions through a real router."""

from __future__ import annotations

import json
import threading

import pytest

from conftest import wait_for
from mfrpinp.apps.monitor import TopicMonitor
from mfrpinp.bus.bus import Bus
from mfrpinp.bus.qos import SENSOR_LOSSLESS
from mfrpinp.bus.session import zenoh_config
from mfrpinp.config import ZenohConfig
from mfrpinp.schemas import Wheels, encode

KEY = "mfrpinp/test/sensors/wheels"


def _wheels(seq: int) -> Wheels:
    return Wheels(stamp_ns=1_000_000 * (seq + 1), seq=seq, omega=(1.0, 2.0))


def test_a_slow_handler_loses_the_oldest_samples_counted_and_sees_the_latest(router):
    zc = router.zenoh()
    seen: list[int] = []
    entered, release = threading.Event(), threading.Event()

    def slow(msg: Wheels, _key: str) -> None:
        entered.set()
        assert release.wait(10)
        seen.append(msg.seq)

    with Bus(zc, name="sub") as sub, Bus(zc, name="pub") as pub:
        sub.subscribe(KEY, Wheels, slow, queue_depth=2)
        p = pub.publisher(KEY, SENSOR_LOSSLESS)
        # Until the router knows the subscription, samples vanish: send until one arrives.
        n = 0
        while not entered.wait(0.05):
            assert n < 200, "the subscription never got a sample"
            p.put(_wheels(n))
            n += 1
        first = n  # 0..first-1 sent; one of them is in the blocked handler
        for i in range(first, first + 10):
            p.put(_wheels(i))
        last = first + 9
        wait_for(lambda: sub.dropped()[KEY] >= 8, 10, "the full inbox to drop")
        release.set()
        wait_for(lambda: len(seen) == 3, 10, "the two queued samples")
        assert seen[1:] == [last - 1, last]  # latest wins
        assert sub.counters.get(f"rx:{KEY}") == 3
        assert sub.dropped()[KEY] == last - 2 - seen[0]
    sub.close()  # idempotent after the with block


def test_invalid_payloads_are_rejected_typed_and_delivered_raw(router):
    zc = router.zenoh()
    typed: list[int] = []
    raw: list[bytes] = []
    with Bus(zc, name="sub") as sub, Bus(zc, name="pub") as pub:
        sub.subscribe(KEY, Wheels, lambda m, _k: typed.append(m.seq))
        sub.subscribe_raw(KEY, lambda b, _k: raw.append(b))
        p = pub.publisher(KEY, SENSOR_LOSSLESS)
        wait_for(lambda: p.put(_wheels(0)) or typed, 10, "the subscription")
        assert sub.counters.get(f"rejected:{KEY}") == 0
        pub.session.put(KEY, b"not a message")
        p.put(_wheels(7))
        wait_for(lambda: b"not a message" in raw and 7 in typed, 10, "both samples")
        assert encode(_wheels(7)) in raw  # the raw handler gets the bytes as sent
        assert sub.counters.get(f"rejected:{KEY}") == 1
        assert set(typed) == {0, 7}  # the typed handler never sees the invalid one


def test_the_monitor_counts_on_the_bus_dispatcher_valid_or_not(router):
    zc = router.zenoh()
    mon = TopicMonitor(zc, prefix="mfrpinp")
    try:
        with Bus(zc, name="pub") as pub:
            p = pub.publisher(KEY, SENSOR_LOSSLESS)

            def count() -> int:
                rows = {r.key: r for r in mon.rows()}
                return rows[KEY].count if KEY in rows else 0

            # No rows() call drains anything any more: counts grow on their own.
            wait_for(lambda: p.put(_wheels(0)) or count() > 0, 10, "the monitor to see a sample")
            before = {r.key: r for r in mon.rows()}[KEY]
            pub.session.put(KEY, b"\x00garbage")
            wait_for(lambda: {r.key: r for r in mon.rows()}[KEY].invalid == before.invalid + 1,
                     10, "the invalid sample")  # fmt: skip
            row = {r.key: r for r in mon.rows()}[KEY]
            assert row.count >= before.count + 1
            assert row.hz_stamp >= 0.0
    finally:
        mon.close()


def test_drop_wait_reaches_zenoh_in_microseconds():
    """A droppable message waits ``zenoh.drop_wait_ms`` for a full link queue (Zenoh's own 1 ms
    lost estimates on a loaded machine); the unit is µs on Zenoh's side, and 0 is allowed."""
    key = "transport/link/tx/queue/congestion_control/drop/wait_before_drop"
    assert json.loads(zenoh_config(ZenohConfig()).get_json(key)) == 20_000
    assert json.loads(zenoh_config(ZenohConfig(drop_wait_ms=2.5)).get_json(key)) == 2_500
    assert json.loads(zenoh_config(ZenohConfig(drop_wait_ms=0)).get_json(key)) == 0
    with pytest.raises(ValueError):
        ZenohConfig(drop_wait_ms=-1)


def test_token_appearances_reach_a_worker_whose_requery_takes_the_published_path(router):
    """``on_liveliness`` reports a token each time it appears (again after it vanished, as a
    partitioned peer's comes back), on a worker that is not the dispatcher; ``requery`` from
    there hands the replies to the subscription's handler on the dispatcher, validated as a
    published sample is (an invalid reply is rejected and counted, never handled)."""
    zc = router.zenoh()
    token = "mfrpinp/test/alive/holder"
    appeared: list[tuple[str, str, int]] = []  # (token key, thread, replies handed on)
    handled: list[tuple[int, str]] = []  # (seq, thread)
    with Bus(zc, name="sub") as sub:
        sub.subscribe(
            KEY, Wheels, lambda m, _k: handled.append((m.seq, threading.current_thread().name))
        )

        def on_appear(key: str) -> None:
            appeared.append((key, threading.current_thread().name, sub.requery(KEY, 2.0)))

        sub.on_liveliness("mfrpinp/test/alive/*", on_appear)
        for seq in (5, 6):  # appears, vanishes with its session, appears again
            with Bus(zc, name="holder") as holder:
                # The queryable first, so the token's appearance finds something to ask.
                holder.serve_latest(KEY, lambda seq=seq: _wheels(seq))
                holder.liveliness_token(token)
                wait_for(lambda seq=seq: (seq, "sub-dispatch") in handled, 10, f"reply {seq}")
        assert [a[:2] for a in appeared] == [(token, "sub-liveliness")] * 2  # vanishing: none
        assert [a[2] for a in appeared] == [1, 1]
        assert handled == [(5, "sub-dispatch"), (6, "sub-dispatch")]  # never published
        assert sub.counters.get(f"rx:{KEY}") == 2

        with Bus(zc, name="bad") as bad:
            bad.session.declare_queryable(KEY, lambda q: q.reply(KEY, b"not a message"))
            bad.liveliness_token(token)
            wait_for(lambda: sub.counters.get(f"rejected:{KEY}") == 1, 10, "the bad reply")
        wait_for(lambda: len(appeared) == 3, 10, "the third appearance's requery")
        assert appeared[2][2] == 1 and len(handled) == 2  # handed on, rejected by validation

        # Not on the dispatcher: a query waited on there would hold up every handler.
        errors: list[BaseException] = []

        def requery_on_dispatcher(_m: Wheels, _k: str) -> None:
            try:
                sub.requery(KEY, 0.1)
            except RuntimeError as exc:
                errors.append(exc)

        other = "mfrpinp/test/sensors/other"
        sub.subscribe(other, Wheels, requery_on_dispatcher)
        with Bus(zc, name="pub") as pub:
            p = pub.publisher(other, SENSOR_LOSSLESS)
            wait_for(lambda: p.put(_wheels(0)) or errors, 10, "the refused requery")
        with pytest.raises(ValueError):
            sub.requery("mfrpinp/test/nobody/subscribes", 0.1)
