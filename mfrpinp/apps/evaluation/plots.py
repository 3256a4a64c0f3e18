"""The PNG plots of ``eval``: convergence, the first test denial's trajectories with the
published band, and the rolling one-step coverage."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mfrpinp.apps.evaluation.report import LABELS

# One colour per comparator, the same in every plot (a reader matches the lines across PNGs).
COLOURS = {
    "mfrpinp": "tab:blue",
    "mfrpinp_sc": "tab:green",
    "mfrpinp_aci": "tab:purple",
    "dkf": "tab:red",
    "ukf_lf": "tab:orange",
    "g2": "grey",
}


def write_plots(
    out: Path,
    curves: dict[str, list],
    traj: dict[str, np.ndarray],
    ref: np.ndarray | None,
    sigma: np.ndarray | None,
    rolling: dict[str, np.ndarray],
    rolling_t: np.ndarray,
    alpha: float,
    change_s: float | None,
) -> None:
    """The PNGs of ``eval`` into ``out``: convergence of the one-step RMSE and NLL over the
    ``curves``, the first test segment's trajectories ``traj[name] [K, 6]`` against ``ref
    [K, 6]`` with MFR-PINP+SC's band ``sigma [K, 6]`` (mult · σ), and the rolling one-step
    coverage ``rolling[name]`` against ``rolling_t`` [s of log time], with the target ``1 − α``
    and the terrain change at ``change_s`` [s] (None: none)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    _plot_convergence(plt, out, curves)
    if ref is not None and "mfrpinp" in traj:
        _plot_trajectory(plt, out, traj, ref, sigma)
    _plot_rolling(plt, out, rolling, rolling_t, alpha, change_s)


def _label(ax: Any, xlabel: str, ylabel: str, legend_fontsize: int, **legend: Any) -> None:
    """Axis labels, the light grid and the legend every eval plot's axes carry."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=legend_fontsize, **legend)


def _save(plt: Any, fig: Any, path: Path) -> None:
    """Lay out, write (the same resolution for every PNG) and close ``fig``: a closed figure
    frees its memory, which matters when ``eval`` runs several scenarios in one process."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_convergence(plt: Any, out: Path, curves: dict[str, list]) -> None:
    """convergence_rmse.png and convergence_nll.png: the calibration-split curves."""
    it = curves["iteration"]
    fig, ax = plt.subplots(figsize=(7, 4.2))
    ax.plot(it, curves["mfrpinp_rmse"], "o-", ms=3, label="MFR-PINP (SC has the same mean)")
    ax.plot(it, curves["dkf_rmse"], "s-", ms=3, c=COLOURS["dkf"], label="DKF")
    ax.set_yscale("log")
    _label(ax, "iteration", "held-out one-step RMSE (6 states)", 8)
    _save(plt, fig, out / "convergence_rmse.png")

    fig, ax = plt.subplots(figsize=(7, 4.2))
    ax.plot(it, curves["mfrpinp_sc_nll"], "o-", ms=3, c=COLOURS["mfrpinp_sc"], label="MFR-PINP+SC")
    ax.plot(
        it, curves["mfrpinp_nll"], "o-", ms=3, c=COLOURS["mfrpinp"], label="MFR-PINP (uncalibrated)"
    )
    ax.plot(it, curves["dkf_nll"], "s-", ms=3, c=COLOURS["dkf"], label="DKF")
    allv = np.concatenate([curves[k] for k in ("mfrpinp_sc_nll", "mfrpinp_nll", "dkf_nll")])
    allv = allv[np.isfinite(allv)]
    if allv.size:
        lo, hi = float(allv.min()), float(np.percentile(allv, 80))
        pad = 0.1 * (hi - lo) + 1e-9
        ax.set_ylim(lo - pad, hi + pad)
    _label(ax, "iteration", "held-out Gaussian NLL", 8)
    _save(plt, fig, out / "convergence_nll.png")


def _plot_trajectory(
    plt: Any, out: Path, traj: dict[str, np.ndarray], ref: np.ndarray, sigma: np.ndarray | None
) -> None:
    """trajectory.png: the first test segment's paths, and position errors over its steps."""
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 5))
    a1.plot(ref[:, 0], ref[:, 1], c="tab:green", lw=2, label="reference")
    m = traj["mfrpinp"]
    a1.plot(m[:, 0], m[:, 1], c=COLOURS["mfrpinp"], label="MFR-PINP")
    r = None
    if sigma is not None and sigma.shape[0] == m.shape[0]:
        # The published band: q̂ × the filter's propagated σ (a radius over x and y).
        r = np.nan_to_num(np.hypot(sigma[:, 0], sigma[:, 1]))
        d = np.gradient(m[:, :2], axis=0)
        nrm = np.linalg.norm(d, axis=1, keepdims=True)
        n = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.where(nrm > 1e-12, nrm, 1.0)
        up, dn = m[:, :2] + n * r[:, None], m[:, :2] - n * r[:, None]
        poly = np.concatenate([up, dn[::-1]])
        a1.fill(
            poly[:, 0],
            poly[:, 1],
            color=COLOURS["mfrpinp"],
            alpha=0.15,
            lw=0,
            label="MFR-PINP+SC published band (q̂·σ of the filter's P)",
        )
    for k in ("dkf", "ukf_lf", "g2"):
        if k in traj:
            a1.plot(traj[k][:, 0], traj[k][:, 1], c=COLOURS[k], lw=1, label=LABELS[k])
    a1.set_aspect("equal", adjustable="datalim")
    _label(a1, "x [m]", "y [m]", 7)
    t = np.arange(ref.shape[0])
    for k in ("mfrpinp", "dkf", "ukf_lf", "g2"):
        if k in traj:
            e = np.linalg.norm(traj[k][:, :2] - ref[:, :2], axis=1)
            a2.plot(t, e, c=COLOURS[k], label=LABELS[k])
    if r is not None:
        a2.fill_between(
            t, 0, r, color=COLOURS["mfrpinp"], alpha=0.15, label="published band (radius)"
        )
    _label(a2, "step in the first test segment", "position error [m]", 7)
    _save(plt, fig, out / "trajectory.png")


def _plot_rolling(
    plt: Any,
    out: Path,
    rolling: dict[str, np.ndarray],
    rolling_t: np.ndarray,
    alpha: float,
    change_s: float | None,
) -> None:
    """rolling_coverage.png: the rolling one-step joint coverage of the learned models."""
    fig, ax = plt.subplots(figsize=(8, 4.2))
    for k in ("mfrpinp_aci", "mfrpinp_sc", "mfrpinp", "dkf"):
        v = rolling.get(k)
        if v is not None and v.size:
            tt = rolling_t[: v.size] if rolling_t.size >= v.size else np.arange(v.size)
            ax.plot(tt, v, c=COLOURS[k], lw=1, label=LABELS[k])
    ax.axhline(1 - alpha, c="k", ls="--", lw=1, label=f"target {1 - alpha:.2f}")
    ax.axhline(0.85, c="k", ls=":", lw=1, label="0.85")
    if change_s is not None:
        ax.axvline(change_s, c="brown", lw=1, label="terrain change")
    ax.set_ylim(0, 1.02)
    _label(
        ax,
        "log time [s] (end of the 200-step window)",
        "rolling joint coverage",
        7,
        loc="lower left",
    )
    _save(plt, fig, out / "rolling_coverage.png")
