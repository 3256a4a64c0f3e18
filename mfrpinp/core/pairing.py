"""Pair estimates with the ground truth at their target stamp, out of sample only.

The estimate for wheel sample k+1 is computed from data stamped ≤ k (inference re-anchors only
on HF states stamped ≤ its newest step), so it is out of sample with respect to the truth at
its target stamp whatever order the two arrive in over the bus. Estimates wait until ground
truth brackets their target stamp; an estimate arriving after its truth is paired at once from
the truth buffer. The truth is interpolated linearly (θ along the shorter arc).

Pure numpy, no I/O.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from mfrpinp.core.physics import wrap_angle


@dataclass(frozen=True)
class Pair:
    stamp_ns: int
    truth: np.ndarray  # [6]
    mean: np.ndarray  # [6]
    std_raw: np.ndarray  # [6]


def interpolate_state(t0: int, x0: np.ndarray, t1: int, x1: np.ndarray, t: int) -> np.ndarray:
    """State ``[6]`` at ``t`` between ``(t0, x0)`` and ``(t1, x1)``; θ interpolated wrapped."""
    w = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)
    d = x1 - x0
    d[2] = wrap_angle(d[2])
    out = x0 + w * d
    out[2] = wrap_angle(out[2])
    return out


class EstimateTruthPairer:
    """Pending estimates + recent truth → out-of-sample pairs."""

    def __init__(self, truth_buffer: int = 1000, max_pending: int = 5000, max_gap_ns: int = 10**8):
        self._truth: deque[tuple[int, np.ndarray]] = deque(maxlen=truth_buffer)
        self._pending: deque[tuple[int, np.ndarray, np.ndarray]] = deque(maxlen=max_pending)
        self.max_gap_ns = max_gap_ns  # no interpolation across a truth gap longer than this
        self.counters = {"paired": 0, "late_paired": 0, "unpairable": 0, "pending_dropped": 0}

    def _from_buffer(self, target_ns: int) -> np.ndarray | None:
        """Truth at ``target_ns`` from the buffer (exact or interpolated), or None."""
        ts = [t for t, _ in self._truth]
        i = int(np.searchsorted(ts, target_ns))
        if i < len(ts) and ts[i] == target_ns:
            return self._truth[i][1].copy()
        if i == 0 or i >= len(ts) or ts[i] - ts[i - 1] > self.max_gap_ns:
            return None
        (t0, x0), (t1, x1) = self._truth[i - 1], self._truth[i]
        return interpolate_state(t0, x0, t1, x1, target_ns)

    def add_estimate(
        self, target_ns: int, mean: np.ndarray, std_raw: np.ndarray
    ) -> Pair | None | bool:
        """Queue an estimate; returns a :class:`Pair` at once when its truth is already here,
        True when queued, False when refused."""
        mean, std_raw = np.asarray(mean, float), np.asarray(std_raw, float)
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
        if self._truth and t_ns <= self._truth[-1][0]:
            return []
        prev = self._truth[-1] if self._truth else None
        self._truth.append((t_ns, np.asarray(state, float)))
        out: list[Pair] = []
        while self._pending and self._pending[0][0] <= t_ns:
            target, mean, std = self._pending.popleft()
            if target == t_ns:
                out.append(Pair(target, self._truth[-1][1].copy(), mean, std))
            elif prev is not None and prev[0] <= target and t_ns - prev[0] <= self.max_gap_ns:
                y = interpolate_state(prev[0], prev[1], t_ns, self._truth[-1][1], target)
                out.append(Pair(target, y, mean, std))
            else:
                self.counters["unpairable"] += 1
        self.counters["paired"] += len(out)
        return out
