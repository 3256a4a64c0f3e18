"""``mfrpinp bench --out FILE.json``: run the sections (:mod:`mfrpinp.apps.benchmark`) and
write the figures as one JSON document.

``goals`` compares the figures with issue 14's goals (measured / goal). The figures depend on
the machine and its load; the JSON records the CPU count and the load average at the start and
end of each section.
"""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mfrpinp.apps.benchmark.compute import bench_inference, bench_max_rate, bench_train
from mfrpinp.apps.benchmark.system import bench_system

SECTIONS = ("inference", "max_rate", "train", "system")


def run_bench(
    out: str | Path, only: tuple[str, ...] = (), seconds: float = 30.0, echo: Callable = print
) -> dict[str, Any]:
    """Run the sections (all by default), write ``out`` (JSON) after each, return the dict."""
    sections: dict[str, Callable[[], dict[str, Any]]] = {
        "inference": lambda: bench_inference(min(seconds, 20.0)),
        "max_rate": lambda: bench_max_rate(),
        "train": lambda: bench_train(min(seconds, 10.0)),
        "system": lambda: bench_system(seconds),
    }
    names = [s for s in SECTIONS if not only or s in only]
    res: dict[str, Any] = {
        "machine": {
            "cpus": os.cpu_count(),
            "load_average_at_start": list(os.getloadavg()),
            "python": platform.python_version(),
            "platform": platform.platform(),
        },
    }
    out = Path(out)
    for name in names:
        t0, load0 = time.perf_counter(), os.getloadavg()[0]
        try:
            res[name] = sections[name]()
        except Exception as exc:  # a benchmark that cannot run is reported, not fatal
            res[name] = {"error": f"{type(exc).__name__}: {exc}"}
        res[name]["seconds"] = time.perf_counter() - t0
        res[name]["load_average_1min"] = [load0, os.getloadavg()[0]]  # at start, at end
        echo(f"{name}: {json.dumps(res[name])}")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res, indent=2) + "\n")
    res["machine"]["load_average_at_end"] = list(os.getloadavg())
    res["goals"] = goals(res)
    echo(f"goals: {json.dumps(res['goals'])}")
    out.write_text(json.dumps(res, indent=2) + "\n")
    return res


def _get(res: dict[str, Any], *path: str) -> float | None:
    v: Any = res
    for p in path:
        if not isinstance(v, dict) or v.get(p) is None:
            return None
        v = v[p]
    return float(v)


# Issue 14's goals: (name, path into the results, goal, "max" | "min").
GOALS: tuple[tuple[str, tuple[str, ...], float, str], ...] = (
    ("on_wheels p50 [ms]", ("inference", "mfrpinp", "p50"), 0.3, "max"),
    ("on_wheels p99 [ms]", ("inference", "mfrpinp", "p99"), 0.6, "max"),
    ("eager / shipped on_wheels, p50", ("inference", "on_wheels_eager_over_numpy", "p50"), 4.0,
     "min"),
    ("highest sustained wheel rate [Hz]", ("max_rate", "sustained_hz"), 1500.0, "min"),
    ("sensor -> estimate while training, p50 [ms]", ("system", "sensor_to_estimate_ms", "p50"),
     2.0, "max"),
    ("sensor -> estimate while training, p99 [ms]", ("system", "sensor_to_estimate_ms", "p99"),
     5.0, "max"),
    ("inference RSS [MiB]", ("system", "rss_mib", "inference"), 100.0, "max"),
    ("inference start to first estimate [s]",
     ("system", "inference_start_to_first_estimate_s", "first_estimate"), 1.0, "max"),
    ("trainer it/s at batch 2000, one thread", ("train", "mfrpinp_iterations_per_s"), 2.0,
     "min"),
)  # fmt: skip


def goals(res: dict[str, Any]) -> list[dict[str, Any]]:
    """Each goal of issue 14 with the figure measured in ``res`` (None: section not run) and
    whether it is met; ``by``: measured / goal (above 1 for a "max" goal means missed)."""
    out = []
    for name, path, goal, kind in GOALS:
        v = _get(res, *path)
        met = None if v is None else (v <= goal if kind == "max" else v >= goal)
        by = None if v is None else v / goal
        out.append({"measure": name, "goal": f"{'<=' if kind == 'max' else '>='} {goal:g}",
                    "measured": v, "met": met, "measured_over_goal": by})  # fmt: skip
    return out
