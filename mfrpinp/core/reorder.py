"""Stamp-ordered release of samples that may arrive slightly out of order across streams.

Samples of different keys can overtake each other on the way (different publishers, a busy
router). The UKF does not rewind, so the groundtruth service holds samples for ``delay_ns`` of
*stamp* time and releases them in stamp order once a sample at least ``delay_ns`` newer has
arrived. A sample older than one already released is too late: it is dropped and counted (the
filter would reject it anyway). A sample further than the clock-reset distance behind the newest
(:mod:`mfrpinp.core.stream_clock`) is no late sample but a restarted source: what is held from
the old time line is released first, in order, then the buffer starts afresh from it — so the
consumer sees the jump back once, and can restart too. Pure; no clock.
"""

from __future__ import annotations

import heapq
import itertools
from typing import Any

from mfrpinp.core.stream_clock import StreamClock, Tick


class ReorderBuffer:
    def __init__(self, delay_ns: int, reset_ns: int) -> None:
        """``delay_ns``: how long (stamp time) samples are held; ``reset_ns``: a stamp this far
        behind the newest is a restarted clock (``rates.clock_reset_s``)."""
        self.delay_ns = int(delay_ns)
        self._heap: list[tuple[int, int, Any]] = []
        self._tie = itertools.count()
        # The newest stamp pushed; streams merged here share stamps, so equal ones are in order.
        self._clock = StreamClock(reset_ns, equal_is_new=True)
        self._released: int | None = None
        self.too_late = 0

    @property
    def restarts(self) -> int:
        """How many times the source restarted its clock."""
        return self._clock.restarts

    def push(self, stamp_ns: int, item: Any) -> list[tuple[int, Any]]:
        """Add one sample; return ``(stamp, item)`` pairs now due, oldest first."""
        stamp_ns = int(stamp_ns)
        out: list[tuple[int, Any]] = []
        tick = self._clock.observe(stamp_ns)
        if tick is Tick.RESTART:
            out = self.flush()  # the old time line, then the new one from this stamp
            self._released = None
        elif self._released is not None and stamp_ns < self._released:
            self.too_late += 1
            return []
        heapq.heappush(self._heap, (stamp_ns, next(self._tie), item))
        newest = self._clock.newest_ns
        while self._heap and self._heap[0][0] <= newest - self.delay_ns:
            t, _, it = heapq.heappop(self._heap)
            self._released = t
            out.append((t, it))
        return out

    def flush(self) -> list[tuple[int, Any]]:
        out = []
        while self._heap:
            t, _, it = heapq.heappop(self._heap)
            self._released = t
            out.append((t, it))
        return out

    def __len__(self) -> int:
        return len(self._heap)
