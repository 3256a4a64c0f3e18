"""``mfrpinp plot``: figures of a run people look at (PNG, matplotlib).

Input: a run folder of ``mfrpinp up`` (its ``estimates.csv``) or an MCAP recording
(``--record``). Output, in ``out_dir``:

- ``trajectory.png``: the estimated path with its calibrated uncertainty band (± the calibrated
  σ across the direction of travel, i.e. the interval the calibrator certifies) and the
  reference path.
- ``errors.png``: each state's error vs the reference over time [m, m, rad, m/s, m/s, rad/s],
  with the ± calibrated-σ band.
- ``coverage.png``: rolling coverage over time — the fraction of steps whose reference lies in
  the published interval ``μ ± σ`` — per state and jointly (all six at once, the calibrator's
  target 1 − α).

The reference is the simulator's truth when the run has it (``sim/truth``), else the ground-
truth UKF (``state/groundtruth``, nearest stamp within 30 ms; an MCAP of a real robot).

A raw sensor log (anything :func:`mfrpinp.io.logs.open_log` reads: a ROS bag, a ros2-profile
MCAP, a Warthog CSV, a sim ``.npz``) is drawn by :func:`plot_log` instead, stream by stream:

- ``wheels.png``: the wheel speeds ω_L, ω_R [rad/s] over time;
- ``imu.png``: the IMU's yaw rate (gyro z, body frame) [rad/s] over time, when it has an IMU;
- ``path.png``: the x-y paths of the ICP, VO and truth poses the log holds.

:func:`describe_log` says in one line per stream what the log holds (count, span, rate).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mfrpinp.core.geometry import wrap_angle
from mfrpinp.core.stats import box_coverage, covered_rows
from mfrpinp.core.streams import SensorLog
from mfrpinp.errors import MfrpinpError

STATES = ("x", "y", "theta", "xdot", "ydot", "thetadot")
LABELS = ("x [m]", "y [m]", "θ [rad]", "ẋ [m/s]", "ẏ [m/s]", "θ̇ [rad/s]")


class PlotInputError(MfrpinpError):
    """Nothing to plot: not a run folder / MCAP, or no estimates in it."""


@dataclass(frozen=True)
class RunData:
    """Estimates of a run with their reference. ``t_s``: [N] seconds since the first estimate;
    ``mean``, ``std``: [N, 6]; ``ref``: [N, 6] (NaN rows where none); ``ref_name``."""

    t_s: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    ref: np.ndarray
    ref_name: str
    learned: np.ndarray  # [N] bool


def is_run(path: str | Path) -> bool:
    """Whether ``path`` is a run's output (a run folder with ``estimates.csv``, or one of our
    JSON MCAP recordings), not a raw sensor log. A ros2-profile MCAP is a log (a bag)."""
    p = Path(path)
    if p.is_dir():
        return (p / "estimates.csv").is_file() or not (p / "metadata.yaml").is_file()
    return p.suffix.lower() == ".mcap" and _mcap_profile(p) != "ros2"


def _mcap_profile(p: Path) -> str | None:
    """The MCAP header's profile ("" for our JSON recordings), None when unreadable."""
    from mcap.reader import make_reader

    try:
        with p.open("rb") as fh:
            return str(make_reader(fh).get_header().profile)
    except Exception:  # noqa: BLE001 - not an MCAP: load_run says so
        return None


def load_run(path: str | Path) -> RunData:
    """Read a run folder (``estimates.csv``) or an MCAP recording."""
    p = Path(path)
    if p.is_dir():
        return _load_csv(p / "estimates.csv")
    if p.suffix.lower() == ".mcap":
        return _load_mcap(p)
    raise PlotInputError(f"{p}: neither a run folder nor an .mcap recording")


def _load_csv(path: Path) -> RunData:
    if not path.is_file():
        raise PlotInputError(f"{path}: no such file (is this a run folder of `mfrpinp up`?)")
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise PlotInputError(f"{path}: no estimates")

    def cols(prefix: str) -> np.ndarray:
        return np.array([[float(r[f"{prefix}{n}"]) for n in STATES] for r in rows])

    t = np.array([int(r["stamp_ns"]) for r in rows], dtype=np.int64)
    return RunData(
        (t - t[0]) * 1e-9,
        cols(""),
        cols("std_"),
        cols("truth_"),
        "simulator truth",
        np.array([r["mode"] == "learned" for r in rows]),
    )


def _load_mcap(path: Path) -> RunData:
    from mfrpinp.io.mcap_replay import read_recording
    from mfrpinp.schemas import Estimate, FusedState

    est: list[Estimate] = []
    truth: dict[int, np.ndarray] = {}
    gt_t: list[int] = []
    gt_x: list[tuple[float, ...]] = []
    for _t, key, msg in read_recording(path):
        if isinstance(msg, Estimate):
            est.append(msg)
        elif isinstance(msg, FusedState) and key.endswith("/sim/truth"):
            truth[msg.stamp_ns] = np.asarray(msg.mean)
        elif isinstance(msg, FusedState) and key.endswith("/state/groundtruth"):
            gt_t.append(msg.stamp_ns)
            gt_x.append(msg.mean)
    if not est:
        raise PlotInputError(f"{path}: the recording holds no estimates")
    est.sort(key=lambda m: m.target_stamp_ns)
    t = np.array([m.target_stamp_ns for m in est], dtype=np.int64)
    ref = np.full((len(est), 6), np.nan)
    if truth:
        name = "simulator truth"
        for i, ti in enumerate(t):
            if int(ti) in truth:
                ref[i] = truth[int(ti)]
    elif gt_t:
        name = "ground-truth UKF"
        order = np.argsort(gt_t)
        gt = np.asarray(gt_t, dtype=np.int64)[order]
        gx = np.asarray(gt_x)[order]
        j = np.searchsorted(gt, t).clip(1, len(gt) - 1)
        j = np.where(np.abs(gt[j - 1] - t) < np.abs(gt[j] - t), j - 1, j)
        near = np.abs(gt[j] - t) <= 30_000_000
        ref[near] = gx[j[near]]
    else:
        name = "none"
    return RunData(
        (t - t[0]) * 1e-9,
        np.array([m.mean for m in est]),
        np.array([m.std for m in est]),
        ref,
        name,
        np.array([m.mode == "learned" for m in est]),
    )


def _band(xy: np.ndarray, theta: np.ndarray, sx: np.ndarray, sy: np.ndarray) -> np.ndarray:
    """Polygon of the path ± the σ across the robot's heading [K, 2] (the heading, not the
    path's tangent: a noisy path would make the band jagged, and the robot may stand still)."""
    n = np.stack([-np.sin(theta), np.cos(theta)], axis=1)
    w = np.sqrt((n[:, 0] * sx) ** 2 + (n[:, 1] * sy) ** 2)[:, None]
    return np.concatenate([xy + w * n, (xy - w * n)[::-1]])


def plot_run(
    path: str | Path, out_dir: str | Path, alpha: float = 0.1, window: int = 250
) -> list[Path]:
    """Write the figures of a run; returns their paths (errors/coverage need a reference)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = load_run(path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    has_ref = bool(np.isfinite(d.ref).all(axis=1).any())

    fig, ax = plt.subplots(figsize=(7, 6))
    poly = _band(d.mean[:, :2], d.mean[:, 2], d.std[:, 0], d.std[:, 1])
    ax.fill(poly[:, 0], poly[:, 1], color="tab:blue", alpha=0.2, lw=0, label="± calibrated σ")
    ax.plot(d.mean[:, 0], d.mean[:, 1], color="tab:blue", lw=1, label="estimate")
    if has_ref:
        ax.plot(d.ref[:, 0], d.ref[:, 1], "k--", lw=0.8, label=d.ref_name)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("trajectory")
    ax.legend(loc="best")
    fig.tight_layout()
    written.append(out / "trajectory.png")
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)
    if not has_ref:
        return written

    err = _error(d)
    fig, axes = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
    for j, ax in enumerate(axes.T.reshape(-1)):
        ax.fill_between(d.t_s, -d.std[:, j], d.std[:, j], color="tab:blue", alpha=0.2, lw=0)
        ax.plot(d.t_s, err[:, j], lw=0.7, color="tab:red")
        ax.axhline(0, color="k", lw=0.5)
        ax.set_ylabel(f"error {LABELS[j]}")
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(f"error vs {d.ref_name} with ± calibrated σ")
    fig.tight_layout()
    written.append(out / "errors.png")
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)

    ok = np.isfinite(err).all(axis=1)  # the steps with a reference, as coverage() keeps
    e, s = err[ok], d.std[ok]
    w = max(1, min(window, int(ok.sum())))

    def rolling(x: np.ndarray) -> np.ndarray:
        """Trailing mean over ``w`` steps (over all steps so far for the first ``w``)."""
        c = np.cumsum(x.astype(float))
        out = c / np.arange(1, len(c) + 1)
        out[w:] = (c[w:] - c[:-w]) / w
        return out

    tt = d.t_s[ok]
    fig, ax = plt.subplots(figsize=(10, 4.5))
    for j in range(6):
        ax.plot(tt, rolling(covered_rows(e[:, [j]], s[:, [j]])), lw=0.8, label=STATES[j])
    joint = covered_rows(e, s)
    ax.plot(tt, rolling(joint), "k", lw=1.6, label=f"joint ({joint.mean():.2f} overall)")
    ax.axhline(1 - alpha, color="k", ls=":", lw=1, label=f"target 1−α = {1 - alpha:.2f}")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(f"coverage (rolling {w} steps)")
    ax.set_title(f"coverage of μ ± σ vs {d.ref_name}")
    ax.legend(loc="lower right", ncol=4, fontsize=8)
    fig.tight_layout()
    written.append(out / "coverage.png")
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)
    return written


def _stamps_line(name: str, stamp_ns: np.ndarray, extra: str = "") -> str:
    """``name: N samples over S s at R Hz`` (R from the median interval)."""
    n = int(stamp_ns.size)
    span = (int(stamp_ns[-1]) - int(stamp_ns[0])) * 1e-9 if n else 0.0
    rate = 1e9 / float(np.median(np.diff(stamp_ns))) if n > 1 else math.nan
    return f"{name}: {n} samples over {span:.1f} s at {rate:.3g} Hz{extra}"


def describe_log(data: SensorLog) -> list[str]:
    """One line per stream of ``data``: count, span [s], median rate [Hz]; absent ones too."""
    w = data.wheels
    lines = [_stamps_line("wheels", w.stamp_ns, " (with odometry twist)" if w.twist is not None
                          else "")]  # fmt: skip
    if data.has_imu:
        yaw = " (with orientation yaw)" if data.imu.yaw is not None else ""
        lines.append(_stamps_line("imu", data.imu.stamp_ns, yaw))
    else:
        lines.append("imu: absent")
    for name in ("icp", "vo", "truth"):
        st = getattr(data, name)
        if st is not None and len(st.stamp_ns):
            lines.append(_stamps_line(name, st.stamp_ns))
        elif name != "truth":
            lines.append(f"{name}: absent")
    return lines


def plot_log(data: SensorLog, out_dir: str | Path) -> list[Path]:
    """Draw a raw sensor log's streams (module docstring) into ``out_dir``; returns the PNGs.

    Times are seconds since the log's first wheel/IMU stamp; paths are ``[x, y]`` [m] in each
    source's own frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = data.start_ns()
    written: list[Path] = []

    def save(fig, name: str) -> None:
        fig.tight_layout()
        written.append(out / name)
        fig.savefig(written[-1], dpi=110)
        plt.close(fig)

    def secs(stamp_ns: np.ndarray) -> np.ndarray:
        return (np.asarray(stamp_ns, dtype=np.int64) - t0) * 1e-9

    w = data.wheels
    fig, ax = plt.subplots(figsize=(10, 4))
    ax.plot(secs(w.stamp_ns), w.omega[:, 0], lw=0.7, label="ω_L")
    ax.plot(secs(w.stamp_ns), w.omega[:, 1], lw=0.7, label="ω_R")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("wheel speed [rad/s]")
    ax.set_title("wheels")
    ax.legend(loc="best")
    save(fig, "wheels.png")

    if data.has_imu:
        fig, ax = plt.subplots(figsize=(10, 4))
        ax.plot(secs(data.imu.stamp_ns), data.imu.gyro[:, 2], lw=0.7, color="tab:purple")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("yaw rate (gyro z) [rad/s]")
        ax.set_title("IMU")
        save(fig, "imu.png")

    paths = [(name, st.pose[:, :2] if name != "truth" else st.state[:, :2])
             for name in ("icp", "vo", "truth")
             for st in [getattr(data, name)] if st is not None and len(st.stamp_ns)]  # fmt: skip
    if paths:
        fig, ax = plt.subplots(figsize=(7, 6))
        style = {"icp": "tab:blue", "vo": "tab:orange", "truth": "k"}
        for name, xy in paths:
            ax.plot(xy[:, 0], xy[:, 1], lw=1, color=style[name], label=f"{name} poses")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title("paths (each in its own frame)")
        ax.legend(loc="best")
        save(fig, "path.png")
    return written


def coverage(d: RunData) -> float:
    """Joint coverage of ``μ ± σ`` over the steps that have a reference (NaN if none)."""
    return box_coverage(_error(d), d.std, drop_nonfinite=True)


def _error(d: RunData) -> np.ndarray:
    """``[T, 6]`` estimate − reference, θ wrapped; NaN rows where there is no reference."""
    err = d.mean - d.ref
    err[:, 2] = wrap_angle(err[:, 2])
    return err


__all__ = [
    "PlotInputError",
    "RunData",
    "coverage",
    "describe_log",
    "is_run",
    "load_run",
    "plot_log",
    "plot_run",
]
