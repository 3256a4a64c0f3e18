"""A service's stop is bounded: a bus whose close hangs cannot keep the process alive.

The compose test saw the groundtruth container outlive docker's 10 s grace period once (SIGKILL,
exit 137) while the other five exited 0; ``ServiceRuntime.close`` now bounds the bus's close by
``zenoh.close_timeout_s`` and says where it hung, and the service command then exits without
the interpreter's teardown.
"""

from __future__ import annotations

import signal
import threading
import time

from mfrpinp.bus.service import ServiceRuntime
from mfrpinp.schemas import Health, Keys
from tests.conftest import wait_for


def test_a_closing_runtime_closes_its_bus(router) -> None:
    rt = ServiceRuntime(router.config(), "shutdown-test", install_signals=False)
    t0 = time.monotonic()
    assert rt.close() is True
    assert time.monotonic() - t0 < 2.5
    assert rt.bus._inbox.closed  # noqa: SLF001 - the bus's own lifecycle flag


def test_a_hung_bus_close_is_cut_off_at_the_close_timeout(router, capfd) -> None:
    rt = ServiceRuntime(
        router.config("zenoh.close_timeout_s=0.5"), "shutdown-test", install_signals=False
    )
    real_close, release = rt.bus.close, threading.Event()

    def hung_close() -> None:  # the fault: a transport whose close does not return
        release.wait(30)
        real_close()

    rt.bus.close = hung_close  # type: ignore[method-assign]
    t0 = time.monotonic()
    assert rt.close() is False
    took = time.monotonic() - t0
    assert 0.5 <= took < 2.5, took
    err = capfd.readouterr().err
    assert "hung_close" in err and "Thread 0x" in err  # every thread's stack, where it hangs
    release.set()
    wait_for(lambda: rt.bus._inbox.closed, 10, "the real close once released")  # noqa: SLF001


def test_a_service_process_exits_0_soon_after_sigterm(router, spawn, collector) -> None:
    cfg = router.config()
    key = Keys(cfg.key_prefix, cfg.robot_id).health("groundtruth")
    got = collector([key], Health)
    p = spawn("service", "groundtruth", *router.overrides())
    wait_for(lambda: any(m.status == "ok" for m in got.msgs.get(key, [])), 30, "groundtruth ok")
    t0 = time.monotonic()
    p.send_signal(signal.SIGTERM)
    assert p.wait(10) == 0
    # Bounded by the health thread's join (1 s) + zenoh.close_timeout_s (3 s) and the exit;
    # docker's grace period is 10 s.
    assert time.monotonic() - t0 < 7.0
