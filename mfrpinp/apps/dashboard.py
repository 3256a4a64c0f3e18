"""The `up` dashboard and run folder: what the system is doing, and how well.

Subscribes (as a plain client) to the estimate, the simulator's truth, the quantile and every
health message; keeps rolling figures and records each estimate with its truth for the run
folder (``estimates.csv``, ``metrics.json``, ``trajectory.png``).
"""

from __future__ import annotations

import collections
import json
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from mfrpinp.apps.monitor import TopicMonitor, render_table
from mfrpinp.bus.bus import Bus
from mfrpinp.config import Config
from mfrpinp.core.conformal import residuals, sidak_z
from mfrpinp.core.hf_drift import world_std
from mfrpinp.core.signing import TrustedKeys, Verdict
from mfrpinp.core.stats import box_coverage, latency_percentiles, paper_rmse
from mfrpinp.schemas import Estimate, FusedState, Health, Keys, Quantile

WINDOW = 500  # estimates in the rolling figures


class SystemMonitor:
    def __init__(
        self, cfg: Config, run_dir: Path | None = None, trusted: TrustedKeys | None = None
    ) -> None:
        self.cfg = cfg
        self._z = sidak_z(cfg.calibrator.alpha)
        # The run's trusted keys: a forged quantile (refused by inference) must not show up
        # on the dashboard or in metrics.json either. None: show every quantile.
        self._trusted = trusted
        self.quantiles_refused = 0
        self.keys = Keys(cfg.key_prefix, cfg.robot_id)
        self.topics = TopicMonitor(cfg.zenoh, cfg.key_prefix)
        self._lock = threading.Lock()
        self._truth: dict[int, np.ndarray] = {}
        self._truth_order: collections.deque[int] = collections.deque()
        self._waiting: collections.deque[Estimate] = collections.deque(maxlen=5000)
        # (t, mode, model_v, mean6, std6, prior6, truth6, hf_age_s or None)
        self._rows: list[tuple] = []
        # The ground-truth filter's encoders+IMU-only states (HF denied): the LF-only UKF.
        self._lf: collections.deque[tuple[int, np.ndarray]] = collections.deque(maxlen=100_000)
        self._lat: collections.deque[float] = collections.deque(maxlen=WINDOW)
        self.quantile: Quantile | None = None
        self.health: dict[str, Health] = {}
        self.model_version = 0
        self.first_learned_s: float | None = None
        self._t0 = time.monotonic()
        self.run_dir = run_dir
        self._bus = Bus(cfg.zenoh, "dashboard")
        self._bus.subscribe(self.keys.estimate, Estimate, self._on_estimate, queue_depth=10_000)
        self._bus.subscribe(self.keys.sim_truth, FusedState, self._on_truth, queue_depth=10_000)
        self._bus.subscribe(self.keys.quantile, Quantile, self._on_quantile)
        self._bus.subscribe(self.keys.groundtruth, FusedState, self._on_fused, queue_depth=10_000)
        self._bus.subscribe(self.keys.health_all(), Health, self._on_health)

    # -- bus handlers (dispatcher thread) ------------------------------------------------
    def _on_estimate(self, m: Estimate, _k: str) -> None:
        with self._lock:
            self._lat.append(m.latency_us)
            if m.mode == "learned":
                self.model_version = max(self.model_version, m.model_version)
                if self.first_learned_s is None:
                    self.first_learned_s = time.monotonic() - self._t0
            self._waiting.append(m)
            self._match()

    def _on_fused(self, m: FusedState, _k: str) -> None:
        if not m.high_fidelity:
            with self._lock:
                self._lf.append((m.stamp_ns, np.asarray(m.mean)))

    def _on_truth(self, m: FusedState, _k: str) -> None:
        with self._lock:
            self._truth[m.stamp_ns] = np.asarray(m.mean)
            self._truth_order.append(m.stamp_ns)
            while len(self._truth_order) > 2000:
                self._truth.pop(self._truth_order.popleft(), None)
            self._match()

    def _match(self) -> None:
        while self._waiting:
            m = self._waiting[0]
            y = self._truth.get(m.target_stamp_ns)
            if y is None:
                if self._truth_order and self._truth_order[-1] > m.target_stamp_ns:
                    self._waiting.popleft()  # its truth is gone or never came
                    continue
                return
            self._waiting.popleft()
            prior = np.asarray(m.prior_mean) if m.prior_mean is not None else np.asarray(m.mean)
            # The band around the world-frame truth: the published box with the HF odometry's
            # drift (a 1-σ figure, so at the joint box's Gaussian z) added in quadrature.
            drift = None if m.drift_std is None else self._z * np.asarray(m.drift_std)
            self._rows.append(
                (
                    m.target_stamp_ns,
                    m.mode,
                    m.model_version,
                    np.asarray(m.mean),
                    world_std(np.asarray(m.std), drift),
                    prior,
                    y,
                    m.hf_age_s,
                )
            )

    def _on_quantile(self, m: Quantile, _k: str) -> None:
        if self._trusted is not None and self._trusted.verify(m) is not Verdict.OK:
            self.quantiles_refused += 1
            return
        self.quantile = m

    def _on_health(self, m: Health, _k: str) -> None:
        self.health[m.service] = m

    # -- figures -------------------------------------------------------------------------
    def figures(self) -> dict[str, Any]:
        with self._lock:
            rows = self._rows[-WINDOW:]
            lat_us = list(self._lat)
            learned = [r for r in rows if r[1] == "learned"]
            physics = [r for r in self._rows if r[1] == "physics"][-WINDOW:]
        lat = latency_percentiles(lat_us)  # [µs]
        out: dict[str, Any] = {
            "elapsed_s": time.monotonic() - self._t0,
            "estimates_matched": len(self._rows),
            "latency_p50_ms": None if lat["p50"] is None else lat["p50"] / 1e3,
            "latency_p99_ms": None if lat["p99"] is None else lat["p99"] / 1e3,
            "weights_version": self.model_version,
            "first_learned_estimate_s": self.first_learned_s,
            "q_hat": self.quantile.q_hat if self.quantile else None,
            "quantile_version": self.quantile.version if self.quantile else 0,
            "calibrator_coverage": self.quantile.coverage_joint if self.quantile else None,
            "quantiles_refused": self.quantiles_refused,  # not signed by a trusted key
        }

        def pos_rmse(rs, idx) -> float | None:
            if not rs:
                return None
            return paper_rmse(np.array([r[idx][:2] - r[6][:2] for r in rs]))

        out["rmse_pos_learned_m"] = pos_rmse(learned, 3)
        out["rmse_pos_g2_same_steps_m"] = pos_rmse(learned, 5)
        out["rmse_pos_physics_mode_m"] = pos_rmse(physics, 3)
        if learned:
            out["coverage_vs_truth"] = truth_coverage(learned)
        with self._lock:
            all_rows = list(self._rows)
            lf = list(self._lf)
        out.update(denial_figures(all_rows, lf, self.cfg.groundtruth.hf_fresh_s))
        return out

    def render(self, procs: dict[str, Any] | None = None):
        from rich.console import Group
        from rich.table import Table
        from rich.text import Text

        f = self.figures()
        t = Table(title="estimator", show_header=False)

        def fmt(v: Any, spec: str = ".3f") -> str:
            return "—" if v is None else format(v, spec)

        t.add_row(
            "inference latency p50 / p99",
            f"{fmt(f['latency_p50_ms'], '.2f')} / {fmt(f['latency_p99_ms'], '.2f')} ms",
        )
        t.add_row("weights version", str(f["weights_version"]))
        t.add_row("q̂ (version)", f"{fmt(f['q_hat'])} ({f['quantile_version']})")
        t.add_row(
            "coverage: calibrator / vs truth",
            f"{fmt(f['calibrator_coverage'])} / {fmt(f.get('coverage_vs_truth'))}",
        )
        t.add_row("position RMSE vs truth, learned", f"{fmt(f['rmse_pos_learned_m'])} m")
        t.add_row("  g2 physics, same steps", f"{fmt(f['rmse_pos_g2_same_steps_m'])} m")
        t.add_row("  physics fallback (before weights)", f"{fmt(f['rmse_pos_physics_mode_m'])} m")
        if f.get("denials"):
            t.add_row(
                f"last HF denial ({fmt(f['last_denial_s'], '.0f')} s): position RMSE",
                f"learned {fmt(f['last_denial_rmse_learned_m'])} m, LF-only UKF "
                f"{fmt(f['last_denial_rmse_lf_ukf_m'])} m, physics "
                f"{fmt(f['last_denial_rmse_physics_m'])} m",
            )
            t.add_row(
                f"  coverage of the truth over {f['denials']} denials",
                f"{fmt(f['denial_coverage'])} (target {1 - self.cfg.calibrator.alpha:.2f})",
            )
        parts = [
            render_table(
                self.topics.rows(), self.topics.alive(), f["elapsed_s"], self.cfg.key_prefix
            ),
            t,
        ]
        if procs:
            parts.append(
                Text(
                    "  ".join(
                        f"{n}: {'running' if p.poll() is None else f'exited {p.returncode}'}"
                        for n, p in procs.items()
                    )
                )
            )
        return Group(*parts)

    # -- run folder ----------------------------------------------------------------------
    def save(self, run_dir: Path) -> dict[str, Any]:
        run_dir.mkdir(parents=True, exist_ok=True)
        with self._lock:
            rows = list(self._rows)
        names = ("x", "y", "theta", "xdot", "ydot", "thetadot")
        with (run_dir / "estimates.csv").open("w") as fh:
            fh.write(
                ",".join(
                    [
                        "stamp_ns",
                        "mode",
                        "model_version",
                        *names,
                        *(f"std_{n}" for n in names),
                        *(f"g2_{n}" for n in names),
                        *(f"truth_{n}" for n in names),
                    ]
                )
                + "\n"
            )
            for t, mode, v, mu, sd, pr, y, *_ in rows:
                vals = [*mu, *sd, *pr, *y]
                fh.write(f"{t},{mode},{v}," + ",".join(f"{x:.6g}" for x in vals) + "\n")
        figs = self.figures()
        (run_dir / "metrics.json").write_text(json.dumps(figs, indent=2))
        if rows:
            _plot_trajectory(rows, run_dir / "trajectory.png")
        return figs

    def close(self) -> None:
        self._bus.close()
        self.topics.close()


def truth_coverage(rows: list[tuple]) -> float:
    """Share of the matched rows ``(t, mode, model_v, mean, std, prior, truth, ...)`` whose
    truth lies in the published box mean ± std on all six states (``rows``: at least one)."""
    err = residuals(np.array([r[6] for r in rows]), np.array([r[3] for r in rows]))
    return box_coverage(err, np.array([r[4] for r in rows]))


def denial_figures(
    rows: list[tuple], lf: list[tuple[int, np.ndarray]], fresh_s: float
) -> dict[str, Any]:
    """Figures of the HF denials seen so far, from the dashboard's matched rows
    ``(t, mode, model_v, mean, std, prior, truth, hf_age_s)`` and the LF-only UKF states
    ``(stamp, mean)``: a step is *denied* when its estimate's ``hf_age_s`` exceeds
    ``fresh_s``; denials are runs of denied steps (a gap of > 1 s between two splits them).

    Returns ``denials`` (count), ``denial_coverage`` (share of denied steps whose truth lies in
    the published box μ ± std, all six states), and for the last denial its length and the
    position RMSE of the estimate (``learned``), of the physics shadow and of the LF-only UKF
    (its latest state ≤ each step, moved by its velocity: the training label operator).
    """
    from mfrpinp.core.features import align_states

    den = [r for r in rows if len(r) > 7 and r[7] is not None and r[7] > fresh_s]
    out: dict[str, Any] = {"denials": 0}
    if not den:
        return out
    t = np.array([r[0] for r in den], dtype=np.int64)
    starts = np.concatenate([[0], np.nonzero(np.diff(t) > 10**9)[0] + 1])
    last = den[starts[-1] :]

    def rmse(est: np.ndarray, truth: np.ndarray) -> float | None:
        ok = np.all(np.isfinite(est[:, :2]), axis=1)
        return paper_rmse(est[ok, :2] - truth[ok, :2]) if ok.any() else None

    y = np.array([r[6] for r in last])
    lf_est = np.full((len(last), 6), np.nan)
    if lf:
        lt = np.array([s for s, _ in lf], dtype=np.int64)
        order = np.argsort(lt)
        lf_est, _ = align_states(
            np.array([r[0] for r in last], dtype=np.int64),
            lt[order],
            np.stack([x for _, x in lf])[order],
            0.05,
        )
    out.update(
        denials=int(starts.size),
        denial_coverage=truth_coverage(den),
        last_denial_s=(last[-1][0] - last[0][0]) * 1e-9,
        last_denial_rmse_learned_m=rmse(np.array([r[3] for r in last]), y),
        last_denial_rmse_physics_m=rmse(np.array([r[5] for r in last]), y),
        last_denial_rmse_lf_ukf_m=rmse(lf_est, y),
    )
    return out


def _plot_trajectory(rows: list[tuple], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mu = np.array([r[3] for r in rows])
    sd = np.array([r[4] for r in rows])
    y = np.array([r[6] for r in rows])
    learned = np.array([r[1] == "learned" for r in rows])
    t = (np.array([r[0] for r in rows]) - rows[0][0]) * 1e-9
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 5))
    ax.plot(y[:, 0], y[:, 1], "k-", lw=1, label="simulator truth")
    ax.plot(mu[~learned, 0], mu[~learned, 1], ".", ms=1, color="tab:orange", label="physics")
    ax.plot(mu[learned, 0], mu[learned, 1], ".", ms=1, color="tab:blue", label="MFR-PINP")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend()
    err = np.hypot(*(mu[:, :2] - y[:, :2]).T)
    band = np.hypot(sd[:, 0], sd[:, 1])
    ax2.fill_between(t, 0, band, color="tab:blue", alpha=0.2, label="calibrated σ (x,y)")
    ax2.plot(t, err, lw=0.8, label="position error")
    ax2.set_xlabel("t [s]")
    ax2.set_ylabel("[m]")
    ax2.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
