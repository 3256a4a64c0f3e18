"""A process's share of a shared machine: its niceness and the CPUs it may run on.

The trainer applies ``trainer.nice`` / ``trainer.cpus`` to itself at start
(:func:`lower_priority`), so ``mfrpinp up``, compose and a hand-started service all get the
same: the robot's path (sensors, inference) keeps its latency while training runs beside it.
On Linux the niceness and the affinity belong to each *thread*, and a new thread inherits its
creator's: they are set on every thread that exists (numpy's BLAS starts its pool at import),
before torch is imported, so every later thread inherits them.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

log = logging.getLogger(__name__)


def _threads() -> list[int]:
    """This process's thread ids (Linux), or ``[0]`` (this thread) where /proc is absent."""
    task = Path("/proc/self/task")
    return [int(t.name) for t in task.iterdir()] if task.is_dir() else [0]


def lower_priority(nice: int, cpus: Sequence[int] | None) -> dict[str, object]:
    """Raise this process's niceness to ``nice`` (never lower it: that needs privileges) and,
    with ``cpus``, pin it to those CPUs where it may use at least two and one of them is
    available to it. Returns what was applied: ``{"nice": n, "cpus": [...] | None}``."""
    for tid in _threads():
        try:
            if nice > os.getpriority(os.PRIO_PROCESS, tid):
                os.setpriority(os.PRIO_PROCESS, tid, nice)
        except ProcessLookupError:  # a thread that has just ended
            continue
    applied: dict[str, object] = {"nice": os.getpriority(os.PRIO_PROCESS, 0), "cpus": None}
    if cpus is not None:
        applied["cpus"] = _pin(cpus)
    log.info("priority: nice %s, cpus %s", applied["nice"], applied["cpus"] or "all")
    return applied


def _pin(cpus: Sequence[int]) -> list[int] | None:
    if not hasattr(os, "sched_setaffinity"):
        log.warning("trainer.cpus: this platform cannot pin a process; not pinned")
        return None
    avail = os.sched_getaffinity(0)
    want = set(cpus) & avail
    if len(avail) < 2:
        log.warning("trainer.cpus: this process may use only one CPU; not pinned")
        return None
    if not want:
        log.warning("trainer.cpus %s: none available (%s); not pinned", list(cpus), sorted(avail))
        return None
    if want != set(cpus):
        log.warning("trainer.cpus: %s not available", sorted(set(cpus) - avail))
    for tid in _threads():
        try:
            os.sched_setaffinity(tid, want)
        except ProcessLookupError:
            continue
    return sorted(want)
