"""The one inbox (bounded lanes + one worker thread): overflow and close policies, handler
errors, ordering. Real threads; every wait is on a condition with a timeout."""

from __future__ import annotations

import logging
import threading

import pytest

from conftest import wait_for
from mfrpinp.bus.inbox import Inbox

T = 5.0  # seconds any single wait may take before the test fails


class Gate:
    """A handler that records items and blocks on ``release`` while ``closed``."""

    def __init__(self) -> None:
        self.seen: list[object] = []
        self.entered = threading.Event()  # the worker is inside the handler
        self.release = threading.Event()
        self._cv = threading.Condition()

    def __call__(self, item: object) -> None:
        self.entered.set()
        assert self.release.wait(T), "the test never released the handler"
        with self._cv:
            self.seen.append(item)
            self._cv.notify_all()

    def wait_seen(self, n: int) -> list[object]:
        with self._cv:
            assert self._cv.wait_for(lambda: len(self.seen) >= n, T), self.seen
            return list(self.seen)


def _blocked(inbox: Inbox, gate: Gate, maxlen: int, overflow: str, queued: int = 0):
    """A lane whose worker holds item 0 in its (blocked) handler, with items 1..queued queued."""
    lane = inbox.lane("l", gate, maxlen, overflow)  # type: ignore[arg-type]
    assert lane.put(0)
    assert gate.entered.wait(T)
    for i in range(1, queued + 1):
        assert lane.put(i)
    return lane


def _closing(inbox: Inbox) -> tuple[threading.Thread, list[bool]]:
    """close() started on another thread (it waits for the blocked handler); its result."""
    result: list[bool] = []
    closer = threading.Thread(target=lambda: result.append(inbox.close()))
    closer.start()
    return closer, result


def test_drop_oldest_keeps_the_latest_and_counts_the_drops():
    inbox, gate = Inbox("t", on_close="discard"), Gate()
    lane = _blocked(inbox, gate, 2, "drop_oldest")
    assert all(lane.put(i) for i in (1, 2, 3, 4))  # 1 and 2 are pushed out
    assert inbox.dropped() == {"l": 2} and inbox.pending() == 2
    gate.release.set()
    assert gate.wait_seen(3) == [0, 3, 4]
    assert inbox.wait_idle(T)
    assert inbox.close()


def test_drop_newest_keeps_what_is_queued_and_refuses_the_rest():
    inbox, gate = Inbox("t", on_close="drain"), Gate()
    lane = _blocked(inbox, gate, 2, "drop_newest")
    assert [lane.put(i) for i in (1, 2, 3, 4)] == [True, True, False, False]
    assert inbox.dropped() == {"l": 2}
    gate.release.set()
    assert gate.wait_seen(3) == [0, 1, 2]
    assert inbox.close()
    assert gate.seen == [0, 1, 2]


@pytest.mark.parametrize(
    ("policy", "handled", "discarded"), [("drain", [0, 1, 2, 3, 4, 5], 0), ("discard", [0], 5)]
)
def test_close_drains_or_discards_the_queue_then_refuses_new_items(policy, handled, discarded):
    inbox, gate = Inbox("t", on_close=policy, drain_timeout_s=T, join_timeout_s=T), Gate()
    lane = _blocked(inbox, gate, 100, "drop_oldest", queued=5)
    closer, result = _closing(inbox)
    # Release the handler only once close has begun (a discard has then already happened).
    wait_for(lambda: inbox.closed, T, "close to begin")
    gate.release.set()
    closer.join(T)
    assert result == [True]
    assert gate.seen == handled
    assert inbox.discarded() == {"l": discarded}
    assert lane.put(6) is False and lane.refused == 1
    assert gate.seen == handled


def test_drain_close_gives_up_after_its_timeout_and_discards_the_rest():
    inbox, gate = Inbox("t", on_close="drain", drain_timeout_s=0.2, join_timeout_s=T), Gate()
    _blocked(inbox, gate, 100, "drop_oldest", queued=3)
    closer, result = _closing(inbox)
    # The handler stays blocked past the drain timeout: close discards the queue, then waits
    # for the item in hand.
    wait_for(lambda: inbox.discarded() == {"l": 3}, T, "the drain to time out")
    assert closer.is_alive()  # still waiting for the handler in hand
    gate.release.set()
    closer.join(T)
    assert result == [True]
    assert gate.seen == [0]


def test_a_failing_handler_is_counted_and_logged_and_the_worker_goes_on(caplog):
    seen: list[int] = []
    done = threading.Event()

    def handler(i: int) -> None:
        if i % 2:
            raise RuntimeError(f"bad item {i}")
        seen.append(i)
        if i == 4:
            done.set()

    inbox = Inbox("t", on_close="discard")
    lane = inbox.lane("l", handler, 10)
    with caplog.at_level(logging.WARNING, logger="mfrpinp.bus.inbox"):
        for i in range(5):
            lane.put(i)
        assert done.wait(T)
        assert inbox.wait_idle(T)
    assert seen == [0, 2, 4]
    assert inbox.errors() == {"l": 2}
    assert any("bad item 1" in r.getMessage() for r in caplog.records)
    assert inbox.close()


def test_close_is_idempotent_and_works_before_any_lane_and_from_a_handler():
    assert Inbox("empty", on_close="drain").close() is True

    inbox = Inbox("t", on_close="drain")
    closed_inside: list[bool] = []
    done = threading.Event()

    def handler(_: object) -> None:
        closed_inside.append(inbox.close())  # must not deadlock on its own worker
        done.set()

    lane = inbox.lane("l", handler, 4)
    lane.put("x")
    assert done.wait(T)
    assert closed_inside == [True]
    assert inbox.close() is True and inbox.close() is True
    assert inbox.closed
    with pytest.raises(RuntimeError):
        inbox.lane("late", handler, 4)


def test_priority_first_then_arrival_order_across_lanes():
    inbox, gate = Inbox("t", on_close="discard"), Gate()
    a = _blocked(inbox, gate, 10, "drop_oldest")
    b = inbox.lane("b", gate, 10)
    urgent = inbox.lane("q", gate, 10, priority=-1)
    a.put("a1")
    b.put("b1")
    a.put("a2")
    urgent.put("q1")
    gate.release.set()
    assert gate.wait_seen(5) == [0, "q1", "a1", "b1", "a2"]
    assert inbox.close()


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="close policy"):
        Inbox("t", on_close="keep")  # type: ignore[arg-type]
    inbox = Inbox("t", on_close="discard")
    with pytest.raises(ValueError, match="overflow"):
        inbox.lane("l", print, 4, "drop_middle")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="maxlen"):
        inbox.lane("l", print, 0)
    inbox.close()
