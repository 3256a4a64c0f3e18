"""Where a scenario's log is cut: the train / calibration / test parts and the denial windows.

Every cut is a wheel stamp [ns] or a wheel-row index; the parts are in time order, so nothing
of the calibration or test part is ever trained on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mfrpinp.apps.evaluation.scenarios import Scenario
from mfrpinp.core.features import Samples
from mfrpinp.core.units import NS

# Staggered calibration denials (:func:`calib_segments`): for checkpoint selection, and for the
# trajectory band. A denial's steps are one draw of its anchor's error and of the drift that
# follows, so a q̂ per horizon bin from 4 denials is set by 4 draws; 16 (measured on saved
# models, same weights, 4 → 16 starts: joint coverage of the reference 0.77 → 0.88 and
# 0.84 → 0.93 on the Warthog, 0.73 → 0.80 and 0.978 → 0.974 on sim-hf-denied, seeds 0 / 1)
# cost ~2.5× the band's replays (a scenario's ``band_starts``; quick test scenarios keep 4).
# Selection keeps 4: it replays every checkpoint.
CALIB_STARTS = 4


@dataclass
class Split:
    """The usable samples cut into parts, and the stamps [ns] of the cuts and of the log's end."""

    train: Samples
    calib: Samples
    test: Samples
    t_train_end: int
    t_calib_end: int
    t_end: int


def split_times(s: Samples, wheel_ns: np.ndarray, sc: Scenario) -> tuple[int, int]:
    """Stamps [ns] where training ends and calibration ends: after the first ``sc.train_end``
    and ``sc.calib_end`` shares of the *usable* samples (labelled, in time order), not of the
    log's time — a real log whose robot stands still (or has no HF states) over a stretch
    would otherwise leave a part empty. A log with too few samples falls back to time."""
    t0, t1 = int(wheel_ns[0]), int(wheel_ns[-1])
    ns = np.sort(np.asarray(wheel_ns)[np.asarray(s.index)]) if len(s) else np.zeros(0, np.int64)
    if ns.size < 10:
        return t0 + int((t1 - t0) * sc.train_end), t0 + int((t1 - t0) * sc.calib_end)
    a, b = (int(ns[min(int(ns.size * f), ns.size - 1)]) for f in (sc.train_end, sc.calib_end))
    return a, b


def split_samples(s: Samples, wheel_ns: np.ndarray, cuts: tuple[int, int]) -> Split:
    """Split at the stamps ``cuts`` (:func:`split_times`) by the anchor's wheel index; parts are
    separated by ``N + 1`` steps so no window or label of one part is a label of another."""
    t1 = int(wheel_ns[-1])
    a, b = cuts
    ia, ib = (int(np.searchsorted(wheel_ns, t)) for t in (a, b))
    gap = s.context_len + 1
    return Split(
        train=s.select(s.index < ia - gap),
        calib=s.select((s.index >= ia) & (s.index < ib - gap)),
        test=s.select(s.index >= ib),
        t_train_end=a,
        t_calib_end=b,
        t_end=t1,
    )


def even(s: Samples, n: int) -> Samples:
    """At most ``n`` of the samples ``s``, evenly spaced in their order (all when fewer)."""
    if len(s) <= n:
        return s
    return s.select(np.linspace(0, len(s) - 1, n).round().astype(np.int64))


def segments(
    wheel_ns: np.ndarray,
    sc: Scenario,
    start: int,
    t1: int | None = None,
    segment_s: float | None = None,
) -> list[tuple[int, int]]:
    """Wheel-index ranges ``(i0, i1)`` of consecutive ``segment_s`` windows in ``[start, t1]``
    (default ``t1``: the log's end, so from the calibration cut: the test part)."""
    t1 = int(wheel_ns[-1]) if t1 is None else t1
    seg = int((sc.segment_s if segment_s is None else segment_s) * NS)
    out = []
    while start + seg <= t1:
        i0 = int(np.searchsorted(wheel_ns, start))
        i1 = int(np.searchsorted(wheel_ns, start + seg, side="right")) - 1
        if i1 > i0 + 1:
            out.append((i0, i1))
        start += seg
    return out


def calib_segments(
    wheel_ns: np.ndarray, sc: Scenario, cuts: tuple[int, int], starts: int = 1
) -> list[tuple[int, int]]:
    """Denial windows in the calibration part: ``segment_s`` long, or the whole part when it is
    shorter (then longer horizons are calibrated by the shape of the propagated P alone).

    ``starts > 1``: also denials starting at ``k/starts`` of the part (k = 1 … starts−1), each
    to its end or ``segment_s``. One long denial is a single draw of the anchor's error and
    of the drift that follows it (seen: the trajectory q̂ 1.0 at one seed, 2.9 at the next);
    staggered starts give the band's calibration several, from the same held-out data."""
    a, b = cuts
    seg = min(sc.segment_s, (b - a) / NS)
    out = segments(wheel_ns, sc, a, b, seg)
    if not out:
        return out
    for k in range(1, starts):
        t0 = a + (b - a) * k // starts
        i0 = int(np.searchsorted(wheel_ns, t0))
        i1 = int(np.searchsorted(wheel_ns, min(t0 + int(seg * NS), b), side="right")) - 1
        if i1 > i0 + 1:
            out.append((i0, i1))
    return out
