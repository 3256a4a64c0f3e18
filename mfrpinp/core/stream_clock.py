"""Stream time: what a new stamp of one stream means against the newest one seen.

Every consumer of a stamped stream meets the same three cases, and handles them the same way:

* **new** — later than the newest stamp (or the first one): in order, take it.
* **stale** — at or a little behind the newest (a duplicated or late sample, reordered on the
  way): drop it, and count it; the stream has already moved past it.
* **restart** — more than ``rates.clock_reset_s`` behind the newest: the source restarted its
  clock (a log replayed from the start, a driver's clock reset). Nothing kept belongs to the
  new time line, and waiting for the old clock to be caught up would drop everything as stale
  for as long as the jump: the consumer clears its own state and starts fresh from this stamp.

``clock_reset_s`` is the one config value (:class:`mfrpinp.config.RatesConfig`); a consumer that
tolerates a little lateness of its own (the reorder buffer, the UKF's late tolerance) still
takes its restart verdict from here. Pure: no clock, no I/O. Stamps are int64 ns.
"""

from __future__ import annotations

import enum

from mfrpinp.config import Config
from mfrpinp.core.units import NS


class Tick(enum.Enum):
    """What a stamp is relative to the newest of its stream."""

    NEW = "new"
    STALE = "stale"
    RESTART = "restart"


def reset_ns(cfg: Config) -> int:
    """``rates.clock_reset_s`` in ns: a stamp further than this behind the newest is a restart."""
    return int(cfg.rates.clock_reset_s * NS)


def classify(t_ns: int, newest_ns: int | None, back_ns: int, equal_is_new: bool = False) -> Tick:
    """The :class:`Tick` of stamp ``t_ns`` against ``newest_ns`` (None: nothing seen yet, so
    new). ``back_ns``: how far back a stamp may lie before it means a restarted clock.
    ``equal_is_new``: a stamp equal to the newest is in order (several streams merged, which
    legitimately share stamps) rather than a duplicate."""
    if newest_ns is None:
        return Tick.NEW
    t_ns = int(t_ns)
    if t_ns < newest_ns - back_ns:
        return Tick.RESTART
    if t_ns > newest_ns or (equal_is_new and t_ns == newest_ns):
        return Tick.NEW
    return Tick.STALE


class StreamClock:
    """The newest stamp of one stream, with the count of stale stamps and restarts seen.

    :meth:`observe` classifies a stamp and moves the clock: to it when new, to it when the
    source restarted (the new time line starts there), not at all when stale.
    """

    def __init__(self, back_ns: int, equal_is_new: bool = False) -> None:
        if back_ns <= 0:
            raise ValueError(f"the clock-reset distance must be > 0 ns, got {back_ns}")
        self.back_ns = int(back_ns)
        self.equal_is_new = equal_is_new
        self.newest_ns: int | None = None
        self.stale = 0
        self.restarts = 0

    @classmethod
    def from_config(cls, cfg: Config, equal_is_new: bool = False) -> StreamClock:
        return cls(reset_ns(cfg), equal_is_new)

    def peek(self, t_ns: int) -> Tick:
        """The verdict on ``t_ns`` without moving the clock or counting."""
        return classify(t_ns, self.newest_ns, self.back_ns, self.equal_is_new)

    def observe(self, t_ns: int) -> Tick:
        """Classify ``t_ns``, count it when stale or a restart, and move the clock."""
        tick = self.peek(t_ns)
        if tick is Tick.STALE:
            self.stale += 1
        else:
            if tick is Tick.RESTART:
                self.restarts += 1
            self.newest_ns = int(t_ns)
        return tick

    def forget(self) -> None:
        """Nothing seen (the consumer cleared its state for another stream's restart): the next
        stamp is new whatever it is."""
        self.newest_ns = None
