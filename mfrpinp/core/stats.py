"""Summary statistics the reports, benchmarks and dashboards share, each defined once.

Errors are ``[B, k]`` rows (one step or sample each, ``k`` states or coordinates, θ already
wrapped, e.g. by :func:`mfrpinp.core.features.state_error`); standard deviations have the same
shape. Latencies are in whatever unit the caller gives (ms in the reports). A *box* is the
interval ``±half`` ``[B, k]`` around each row's estimate, e.g. ``z·σ`` or ``q̂·σ``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def latency_percentiles(samples: Sequence[float] | np.ndarray) -> dict[str, float | None]:
    """``{"p50", "p99"}`` of latency samples [caller's unit] (numpy's linear interpolation);
    both None when there are none."""
    a = np.asarray(samples, dtype=np.float64)
    if a.size == 0:
        return {"p50": None, "p99": None}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99))}


def paper_rmse(err: np.ndarray) -> float:
    """``sqrt(mean_i Σ_j e_ij²)`` of errors ``[B, k]``: the RMS of each row's Euclidean error.

    With the six states, the paper's RMSE; with ``(x, y)``, the position RMSE [m]. NaN when
    there are no rows.
    """
    return float(math.sqrt(np.mean(np.sum(err**2, axis=1)))) if err.size else float("nan")


def rmse_by_state(err: np.ndarray) -> np.ndarray:
    """Per-column RMSE ``[k]`` of errors ``[B, k]``."""
    return np.sqrt(np.mean(err**2, axis=0))


def gaussian_nll(err: np.ndarray, std: np.ndarray) -> float:
    """The paper's NLL of errors ``[B, k]`` under independent Gaussians of std ``[B, k]``:
    ``(1/2B) Σ_i Σ_j [log(2π σ²) + e²/σ²]`` (nats per row)."""
    v = np.asarray(std, dtype=np.float64) ** 2
    return float(np.mean(np.sum(np.log(2 * math.pi * v) + err**2 / v, axis=1)) / 2)


def covered_rows(err: np.ndarray, half: np.ndarray) -> np.ndarray:
    """``[B]`` bool: row ``i``'s every column lies inside its box, ``|err_ij| ≤ half_ij``.

    ``err`` ``[B, k]``; ``half`` ``[B, k]`` (or broadcastable), in the errors' units. A NaN
    error or half is outside (see :func:`box_coverage` for leaving such rows out instead).
    Select columns to cover a subset, e.g. ``err[:, :2]`` for position, ``err[:, [j]]`` for
    state ``j`` alone.
    """
    return np.all(np.abs(err) <= half, axis=1)


def box_coverage(err: np.ndarray, half: np.ndarray, *, drop_nonfinite: bool = False) -> float:
    """Share of rows of ``err`` ``[B, k]`` whose every column lies inside ``±half``
    (:func:`covered_rows`); NaN when there are no rows.

    ``drop_nonfinite``: leave out the rows with a non-finite error (steps without a
    reference) instead of counting them as outside.
    """
    if drop_nonfinite:
        ok = np.isfinite(err).all(axis=1)
        err, half = err[ok], np.broadcast_to(half, np.shape(err))[ok]
    return float(np.mean(covered_rows(err, half))) if len(err) else float("nan")
