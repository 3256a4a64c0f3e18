"""Pair estimates with the ground truth at their target stamp, out of sample only.

The estimate for wheel sample k+1 is computed from data stamped ≤ k (inference re-anchors only
on HF states stamped ≤ its newest step), so it is out of sample with respect to the truth at
its target stamp whatever order the two arrive in over the bus. Estimates wait until a truth
stamped at or after their target stamp arrives; an estimate arriving after its truth is paired
at once from the truth buffer.

**The truth is read with the training label operator** (:func:`mfrpinp.core.features.
align_states`): the latest truth stamped ≤ the target, moved to it by its own velocities, and
only when at most ``max_age_s`` older. Never an interpolation towards a later truth: that would
pull in part of the next tick's LiDAR correction, which the trainer's labels never contain
(measured: q̂ 41 with interpolation, 2.2 with the training operator, same model and samples).

**Stream time** (:mod:`mfrpinp.core.stream_clock`): estimates and truths each have their clock.
A truth at or behind the newest is stale (dropped, ``stale_truth``); an estimate behind the
pending ones is unpairable, as ever. A stamp of either stream more than ``rates.clock_reset_s``
behind its newest is a restarted source: nothing buffered belongs to the new time line (an
old truth would label a new estimate of the same stamp), so pending estimates and truths are
all dropped (``restart_dropped``: the pending estimates), counted in ``clock_resets``, and
pairing starts afresh. The other stream's clock starts afresh too; if a sample of its old time
line was still on the way, it restarts once more when its new time line arrives.

Pure numpy, no I/O.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from mfrpinp.core.features import align_states
from mfrpinp.core.stream_clock import StreamClock, Tick


@dataclass(frozen=True)
class Pair:
    stamp_ns: int
    truth: np.ndarray  # [6]
    mean: np.ndarray  # [6]
    std_raw: np.ndarray  # [6]


def label_at(target_ns: int, t_ns: int, state: np.ndarray, max_age_s: float) -> np.ndarray | None:
    """The truth ``[6]`` at ``target_ns`` from the truth ``state`` stamped ``t_ns`` ≤ it, by the
    training label operator; None when it is too old."""
    y, ok = align_states(
        np.array([target_ns], dtype=np.int64),
        np.array([t_ns], dtype=np.int64),
        np.asarray(state, dtype=float)[None],
        max_age_s,
    )
    return y[0] if ok[0] else None


class EstimateTruthPairer:
    """Pending estimates + recent truth → out-of-sample pairs."""

    def __init__(
        self,
        truth_buffer: int = 1000,
        max_pending: int = 5000,
        max_age_s: float = 0.05,
        *,
        reset_ns: int,
    ):
        """``reset_ns``: a stamp this far behind its stream's newest is a restarted clock
        (``rates.clock_reset_s``, :func:`mfrpinp.core.stream_clock.reset_ns`)."""
        self._truth: deque[tuple[int, np.ndarray]] = deque(maxlen=truth_buffer)
        self._pending: deque[tuple[int, np.ndarray, np.ndarray]] = deque(maxlen=max_pending)
        self.max_age_s = max_age_s  # oldest truth (before a target) a label is read from
        self._est_clock, self._truth_clock = StreamClock(reset_ns), StreamClock(reset_ns)
        self.counters = {
            "paired": 0, "late_paired": 0, "unpairable": 0, "pending_dropped": 0,
            "stale_truth": 0, "clock_resets": 0, "restart_dropped": 0,
        }  # fmt: skip

    def _restart(self, other: StreamClock) -> None:
        """A source restarted its clock: drop what is buffered (another time line), counted."""
        self.counters["clock_resets"] += 1
        self.counters["restart_dropped"] += len(self._pending)
        self._pending.clear()
        self._truth.clear()
        other.forget()

    def _from_buffer(self, target_ns: int) -> np.ndarray | None:
        """Truth at ``target_ns`` from the buffer (the label operator), or None."""
        ts = [t for t, _ in self._truth]
        i = int(np.searchsorted(ts, target_ns, side="right")) - 1  # latest stamp <= target
        if i < 0:
            return None
        t0, x0 = self._truth[i]
        return label_at(target_ns, t0, x0, self.max_age_s)

    def add_estimate(
        self, target_ns: int, mean: np.ndarray, std_raw: np.ndarray
    ) -> Pair | None | bool:
        """Queue an estimate; returns a :class:`Pair` at once when its truth is already here,
        True when queued, False when refused."""
        mean, std_raw = np.asarray(mean, float), np.asarray(std_raw, float)
        if self._est_clock.observe(target_ns) is Tick.RESTART:
            self._restart(self._truth_clock)
        if self._truth and target_ns <= self._truth[-1][0]:
            y = self._from_buffer(target_ns)
            if y is None:
                self.counters["unpairable"] += 1
                return False
            self.counters["late_paired"] += 1
            self.counters["paired"] += 1
            return Pair(target_ns, y, mean, std_raw)
        if self._pending and target_ns <= self._pending[-1][0]:
            self.counters["unpairable"] += 1  # out of order: pending must stay sorted
            return False
        if len(self._pending) == self._pending.maxlen:
            self.counters["pending_dropped"] += 1
        self._pending.append((target_ns, mean, std_raw))
        return True

    def add_truth(self, t_ns: int, state: np.ndarray) -> list[Pair]:
        """Add one truth state (stamps increasing); return the pairs it completes."""
        tick = self._truth_clock.observe(t_ns)
        if tick is Tick.STALE:
            self.counters["stale_truth"] += 1
            return []
        if tick is Tick.RESTART:
            self._restart(self._est_clock)
        prev = self._truth[-1] if self._truth else None
        self._truth.append((t_ns, np.asarray(state, float)))
        out: list[Pair] = []
        while self._pending and self._pending[0][0] <= t_ns:
            target, mean, std = self._pending.popleft()
            y = None
            if target == t_ns:
                y = self._truth[-1][1].copy()
            elif prev is not None and prev[0] <= target:
                y = label_at(target, prev[0], prev[1], self.max_age_s)
            if y is None:
                self.counters["unpairable"] += 1
            else:
                out.append(Pair(target, y, mean, std))
        self.counters["paired"] += len(out)
        return out
