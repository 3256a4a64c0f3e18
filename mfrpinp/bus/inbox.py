"""Bounded inboxes drained by one worker thread: how a Zenoh callback hands work on.

Zenoh callbacks run on Zenoh's own threads; blocking there, or calling Zenoh, stalls the whole
session. So a callback only copies what it got and :meth:`Lane.put` s it (a lock, an append, a
notify); the :class:`Inbox`'s one worker thread takes items out and calls the lane's handler.

An inbox has one or more lanes (one per subscription, say), each bounded with its own
**overflow policy**:

- ``"drop_oldest"``: a full lane forgets its oldest item (latest wins: sensor streams, where a
  stale sample is worth less than a fresh one);
- ``"drop_newest"``: a full lane refuses the new item (what is queued is kept: a recording,
  where a gap at the end is better than holes everywhere).

Either way the drop is counted (:meth:`Inbox.dropped`). The worker serves lanes by ``priority``
(lower first), and within a priority in arrival order across lanes, so a handler sees samples
of different keys in the order they arrived.

The inbox's **close policy** says what happens to what is queued at :meth:`Inbox.close`:

- ``"discard"``: forget it (counted in :meth:`Inbox.discarded`) and stop after the item in
  hand;
- ``"drain"``: hand it all on first, for at most ``drain_timeout_s``; what is left then is
  discarded.

Either way new items are refused from the moment close begins, so a steady stream cannot make
a drain last for ever. A handler that raises is counted (:meth:`Inbox.errors`) and logged
(rate-limited); the worker goes on with the next item.
"""

from __future__ import annotations

import collections
import itertools
import logging
import threading
import time
from collections.abc import Callable
from typing import Generic, Literal, TypeVar

from mfrpinp.bus.counters import RateLimitedLog

log = logging.getLogger(__name__)

T = TypeVar("T")
Overflow = Literal["drop_oldest", "drop_newest"]
ClosePolicy = Literal["drain", "discard"]


class Lane(Generic[T]):
    """One bounded queue of an :class:`Inbox`, with the handler its items go to."""

    def __init__(
        self,
        inbox: Inbox,
        name: str,
        handler: Callable[[T], None],
        maxlen: int,
        overflow: Overflow,
        priority: int,
    ) -> None:
        if maxlen < 1:
            raise ValueError(f"lane {name!r}: maxlen must be >= 1, got {maxlen}")
        if overflow not in ("drop_oldest", "drop_newest"):
            raise ValueError(f"lane {name!r}: unknown overflow policy {overflow!r}")
        self.name, self.handler, self.maxlen = name, handler, maxlen
        self.overflow, self.priority = overflow, priority
        self._inbox = inbox
        # (arrival number, item); guarded by the inbox's lock.
        self.queue: collections.deque[tuple[int, T]] = collections.deque()
        self.dropped = 0  # overflow
        self.discarded = 0  # left queued at close
        self.refused = 0  # put after close began
        self.errors = 0  # handler raised

    def put(self, item: T) -> bool:
        """Queue ``item`` (safe on any thread; never blocks beyond a short lock). Returns False
        when it was not queued: the lane is full under ``drop_newest``, or the inbox closes."""
        return self._inbox._put(self, item)


class Inbox:
    """Lanes of bounded queues and the one worker thread that empties them (see the module).

    ``name`` names the thread and the log lines. The worker starts with the first lane.
    ``drain_timeout_s`` bounds a ``"drain"`` close; ``join_timeout_s`` bounds the wait for the
    item in hand once the queues are emptied (a handler stuck longer is left to its daemon
    thread and logged).
    """

    def __init__(
        self,
        name: str,
        on_close: ClosePolicy,
        drain_timeout_s: float = 2.0,
        join_timeout_s: float = 2.0,
    ) -> None:
        if on_close not in ("drain", "discard"):
            raise ValueError(f"inbox {name!r}: unknown close policy {on_close!r}")
        self.name, self.on_close = name, on_close
        self.drain_timeout_s, self.join_timeout_s = drain_timeout_s, join_timeout_s
        self._lock = threading.Lock()
        self._work = threading.Condition(self._lock)  # the worker waits here for items
        self._idle = threading.Condition(self._lock)  # close()/wait_idle() wait here
        self._lanes: list[Lane] = []
        self._arrivals = itertools.count()
        self._queued = 0
        self._busy = False  # the worker is running a handler
        self._closing = False  # refuse new items
        self._stop = False  # the worker exits once the item in hand is done
        self._stopped: bool | None = None  # close()'s result, once it has run
        self._thread: threading.Thread | None = None
        self._rlog = RateLimitedLog(log)

    def lane(
        self,
        name: str,
        handler: Callable[[T], None],
        maxlen: int,
        overflow: Overflow = "drop_oldest",
        priority: int = 0,
    ) -> Lane[T]:
        """Add a lane whose items go to ``handler`` on the worker thread."""
        lane: Lane[T] = Lane(self, name, handler, maxlen, overflow, priority)
        with self._lock:
            if self._closing:
                raise RuntimeError(f"inbox {self.name!r} is closed")
            self._lanes.append(lane)
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
                self._thread.start()
        return lane

    # -- producer side (Zenoh threads) ----------------------------------------------------
    def _put(self, lane: Lane[T], item: T) -> bool:
        with self._lock:
            if self._closing:
                lane.refused += 1
                return False
            if len(lane.queue) >= lane.maxlen:
                lane.dropped += 1
                if lane.overflow == "drop_newest":
                    return False
                lane.queue.popleft()
                self._queued -= 1
            lane.queue.append((next(self._arrivals), item))
            self._queued += 1
            self._work.notify()
            return True

    # -- worker ---------------------------------------------------------------------------
    def _next(self) -> tuple[Lane, object] | None:
        """The next item (lock held): lowest priority, then oldest arrival."""
        if self._stop or not self._queued:
            return None
        lane = min((ln for ln in self._lanes if ln.queue),
                   key=lambda ln: (ln.priority, ln.queue[0][0]))  # fmt: skip
        self._queued -= 1
        return lane, lane.queue.popleft()[1]

    def _run(self) -> None:
        while True:
            with self._lock:
                work = self._next()
                while work is None and not self._stop:
                    self._busy = False
                    self._idle.notify_all()
                    self._work.wait()
                    work = self._next()
                if work is None:
                    self._busy = False
                    self._idle.notify_all()
                    return
                self._busy = True
            lane, item = work
            try:
                lane.handler(item)
            except Exception as exc:  # noqa: BLE001 - one bad item must not stop the worker
                with self._lock:
                    lane.errors += 1
                self._rlog.warning(f"{self.name}:{lane.name}", "%s: handler of %s failed: %r",
                                   self.name, lane.name, exc, exc_info=True)  # fmt: skip

    # -- observers ------------------------------------------------------------------------
    def _per_lane(self, attr: str) -> dict[str, int]:
        with self._lock:
            out: dict[str, int] = {}
            for ln in self._lanes:
                out[ln.name] = out.get(ln.name, 0) + getattr(ln, attr)
            return out

    def dropped(self) -> dict[str, int]:
        """Items dropped per lane name because the lane was full."""
        return self._per_lane("dropped")

    def discarded(self) -> dict[str, int]:
        """Items per lane name still queued when close discarded them."""
        return self._per_lane("discarded")

    def errors(self) -> dict[str, int]:
        """Handler exceptions per lane name."""
        return self._per_lane("errors")

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has begun."""
        with self._lock:
            return self._closing

    def on_worker(self) -> bool:
        """Whether the calling thread is this inbox's worker (in one of its handlers)."""
        return self._thread is not None and threading.current_thread() is self._thread

    def pending(self) -> int:
        """Items queued and not yet taken by the worker."""
        with self._lock:
            return self._queued

    def wait_idle(self, timeout_s: float) -> bool:
        """Wait until every queued item has been handled; False on timeout."""
        with self._lock:
            return self._idle.wait_for(lambda: not self._queued and not self._busy, timeout_s)

    # -- lifecycle ------------------------------------------------------------------------
    def close(self) -> bool:
        """Refuse new items, drain or discard what is queued (the close policy), stop the
        worker. Idempotent. Returns True when the worker has stopped."""
        on_worker = threading.current_thread() is self._thread
        with self._lock:
            if self._closing:
                return bool(self._stopped)
            self._closing = True
            if self.on_close == "drain" and not on_worker:
                self._work.notify()
                self._idle.wait_for(lambda: not self._queued and not self._busy,
                                    self.drain_timeout_s)  # fmt: skip
            left = 0
            for ln in self._lanes:
                ln.discarded += len(ln.queue)
                left += len(ln.queue)
                ln.queue.clear()
            self._queued = 0
            self._stop = True
            self._work.notify_all()
        if left:
            why = "the drain timed out" if self.on_close == "drain" else "close discards"
            log.warning("%s: %d queued items discarded at close (%s)", self.name, left, why)
        stopped = True
        if self._thread is not None and not on_worker:
            t0 = time.monotonic()
            self._thread.join(self.join_timeout_s)
            stopped = not self._thread.is_alive()
            if not stopped:
                log.warning("%s: a handler still runs %.1f s after close", self.name,
                            time.monotonic() - t0)  # fmt: skip
        with self._lock:
            self._stopped = stopped
        return stopped


__all__ = ["ClosePolicy", "Inbox", "Lane", "Overflow"]
