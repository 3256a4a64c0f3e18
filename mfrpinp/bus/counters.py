"""Thread-safe counters and a rate-limited log: what every service thread reports through."""

from __future__ import annotations

import collections
import logging
import threading
import time
from typing import Any


class Counters:
    """Thread-safe named integer counters (exported in health messages)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._values: dict[str, int] = collections.defaultdict(int)

    def inc(self, name: str, by: int = 1) -> None:
        with self._lock:
            self._values[name] += by

    def get(self, name: str) -> int:
        with self._lock:
            return self._values.get(name, 0)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._values)


class RateLimitedLog:
    """Logs at most one message per ``period_s`` per key, reporting how many were suppressed."""

    def __init__(self, logger: logging.Logger, period_s: float = 5.0) -> None:
        self._logger, self._period = logger, period_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = collections.defaultdict(int)
        self._lock = threading.Lock()

    def warning(self, key: str, msg: str, *args: Any, exc_info: bool = False) -> None:
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(key, -1e18) < self._period:
                self._suppressed[key] += 1
                return
            self._last[key] = now
            n = self._suppressed.pop(key, 0)
        suffix = f" ({n} similar suppressed)" if n else ""
        self._logger.warning(msg + suffix, *args, exc_info=exc_info)


__all__ = ["Counters", "RateLimitedLog"]
