"""Stamp-ordered release of samples that may arrive slightly out of order across streams.

Samples of different keys can overtake each other on the way (different publishers, a busy
router). The UKF does not rewind, so the groundtruth service holds samples for ``delay_ns`` of
*stamp* time and releases them in stamp order once a sample at least ``delay_ns`` newer has
arrived. A sample older than one already released is too late: it is dropped and counted (the
filter would reject it anyway). Pure; no clock.
"""

from __future__ import annotations

import heapq
import itertools
from typing import Any


class ReorderBuffer:
    def __init__(self, delay_ns: int) -> None:
        self.delay_ns = int(delay_ns)
        self._heap: list[tuple[int, int, Any]] = []
        self._tie = itertools.count()
        self._newest: int | None = None
        self._released: int | None = None
        self.too_late = 0

    def push(self, stamp_ns: int, item: Any) -> list[tuple[int, Any]]:
        """Add one sample; return ``(stamp, item)`` pairs now due, oldest first."""
        stamp_ns = int(stamp_ns)
        if self._released is not None and stamp_ns < self._released:
            self.too_late += 1
            return []
        heapq.heappush(self._heap, (stamp_ns, next(self._tie), item))
        self._newest = stamp_ns if self._newest is None else max(self._newest, stamp_ns)
        out = []
        while self._heap and self._heap[0][0] <= self._newest - self.delay_ns:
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
