"""The HF-denied trajectories: the shipped estimator
(:class:`~mfrpinp.core.estimator.OnlineEstimator`, through
:func:`~mfrpinp.core.estimator_replay.replay_estimator`) over each denial, the dead-reckoning
and LF-only UKF baselines over the same steps, and the reference they are scored against.

Arrays are per wheel row; states ``[·, 6]`` are ``(x, y, θ, ẋ, ẏ, θ̇)``; stamps int64 [ns].
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mfrpinp.apps.evaluation.prepare import EvalData
from mfrpinp.apps.evaluation.scenarios import Scenario
from mfrpinp.config import Config
from mfrpinp.core.estimator_replay import EstimatorRun, replay_estimator
from mfrpinp.core.features import align_states
from mfrpinp.core.physics import g1, g2
from mfrpinp.core.predictors import Predict
from mfrpinp.core.stats import paper_rmse
from mfrpinp.core.streams import FusedStream, OdomStream, SensorLog
from mfrpinp.core.units import NS
from mfrpinp.io.tum import write_tum

ESTIMATORS = ("mfrpinp", "dkf", "filter_g2")  # run through the shipped OnlineEstimator


@dataclass
class DenialReplay:
    """Runs the shipped estimator around one comparator over a denial of the scenario's log.

    ``estimators[name]``: ``(model, predict)`` (``(None, None)``: the physics filter around
    g2); ``served_cfg[name]``: the config each is served with once its process-noise scale is
    chosen (:func:`mfrpinp.apps.evaluation.pipeline.calibrate_band`; before that, ``data.cfg``).
    """

    sc: Scenario
    data: EvalData
    estimators: dict[str, tuple[torch.nn.Module | None, Predict | None]]
    served_cfg: dict[str, Config] = field(default_factory=dict)

    def run(self, name: str, i0: int, i1: int) -> EstimatorRun:
        """The estimator ``name`` from ``sc.warmup_s`` before wheel row ``i0`` to row ``i1``,
        the fused states withheld after row ``i0``'s stamp."""
        model, pred = self.estimators[name]
        d, w = self.data, self.sc.log.wheels
        t0, t1 = int(w.stamp_ns[i0]), int(w.stamp_ns[i1])
        return replay_estimator(
            self.served_cfg.get(name, d.cfg), d.streams, t0 - int(self.sc.warmup_s * NS), t1,
            deny_from=t0, model=model, predict=pred,
        )  # fmt: skip

    def calib_rmse(
        self, name: str, model: torch.nn.Module | None, segs: list[tuple[int, int]]
    ) -> float:
        """Position RMSE [m] of the estimator ``name`` (``model``: its learned model, put in
        eval mode for the runs and back in training mode after; None: the physics filter) over
        the calibration denials ``segs``, against the fused states: the served figure, on data
        it never trained on. NaN without denials or scored steps."""
        if not segs:
            return math.nan
        if model is not None:
            model.eval()
        d = self.data
        errs = []
        for i0, i1 in segs:
            r = self.run(name, i0, i1)
            m = (r.index >= i0) & d.cref_ok[r.index]
            errs.append(r.mean[m, :2] - d.cref[r.index[m], :2])
        if model is not None:
            model.train()
        e = np.concatenate(errs)
        return paper_rmse(e)  # the position RMSE [m] (NaN without steps)


@dataclass
class SegmentRuns:
    """Every comparator over the test segments, kept steps only (reference finite and an
    MFR-PINP estimate), one array per segment in each list.

    ``states[name]`` ``[K, 6]`` (ESTIMATORS, g1, g2, ukf_lf); for ESTIMATORS also ``std``
    ``[K, 6]`` (propagated, uncalibrated), ``drift`` ``[K, 3]`` (HF odometry drift std),
    ``age`` ``[K]`` (hf_age_s) and ``learned`` ``[K]`` bool. ``into_s [K]`` s into the denial;
    ``ref`` / ``hf`` ``[K, 6]`` the reference and the un-denied fused states. ``latency_ms``
    per comparator, ``fallbacks`` physics-fallback steps of the learned estimators, ``info``
    the report's ``segments``.
    """

    states: dict[str, list[np.ndarray]]
    std: dict[str, list[np.ndarray]]
    drift: dict[str, list[np.ndarray]]
    age: dict[str, list[np.ndarray]]
    learned: dict[str, list[np.ndarray]]
    into_s: list[np.ndarray] = field(default_factory=list)
    ref: list[np.ndarray] = field(default_factory=list)
    hf: list[np.ndarray] = field(default_factory=list)
    latency_ms: dict[str, list[float]] = field(default_factory=dict)
    fallbacks: dict[str, int] = field(default_factory=dict)
    info: list[dict[str, Any]] = field(default_factory=list)

    @classmethod
    def empty(cls) -> SegmentRuns:
        def per(names: tuple[str, ...]) -> dict[str, list[np.ndarray]]:
            return {k: [] for k in names}

        return cls(
            states=per((*ESTIMATORS, "g1", "g2", "ukf_lf")),
            std=per(ESTIMATORS),
            drift=per(ESTIMATORS),
            age=per(ESTIMATORS),
            learned=per(ESTIMATORS),
            latency_ms={k: [] for k in ("mfrpinp", "dkf", "filter_g2", "g1", "g2")},
            fallbacks={"mfrpinp": 0, "dkf": 0},
        )


def run_segments(
    sc: Scenario,
    data: EvalData,
    replay: DenialReplay,
    ref: np.ndarray,
    ref_ok: np.ndarray,
    tum_dir: Path,
    progress: bool,
) -> SegmentRuns:
    """Every comparator over each test segment (``data.segs``), scored steps kept, each
    segment's trajectories written to ``tum_dir`` as TUM files. ``ref [K, 6]`` / ``ref_ok
    [K]``: the reference at the wheel rows (:func:`trajectory_reference`)."""
    from tqdm import tqdm

    w = sc.log.wheels
    runs = SegmentRuns.empty()
    anchors, _ = align_states(w.stamp_ns, data.fused.stamp_ns, data.fused.state, 0.1)
    bar = tqdm(data.segs, desc=f"{sc.name}: segments", disable=not progress)
    for si, (i0, i1) in enumerate(bar):
        if not np.all(np.isfinite(anchors[i0])):
            data.notes.append(f"segment {si} skipped: no fused state at its start")
            continue
        idx = np.arange(i0, i1 + 1)
        seg = {name: _aligned(replay.run(name, i0, i1), i0, idx.size) for name in ESTIMATORS}
        for name, a in seg.items():
            runs.latency_ms[name].extend(a["ms"])
            if name in runs.fallbacks:
                runs.fallbacks[name] += a["fallbacks"]
        seg_states = {name: a["states"] for name, a in seg.items()}
        for name, g in (("g1", g1), ("g2", g2)):
            st, ms = dead_reckoning(g, w.stamp_ns, w.omega, anchors[i0], i0, i1, data.cfg)
            seg_states[name] = st
            runs.latency_ms[name].extend(ms)
        lfd = data.lf_fused[si]
        lfu, lfu_ok = align_states(w.stamp_ns[idx], lfd.stamp_ns, lfd.state, 0.1)
        seg_states["ukf_lf"] = np.where(lfu_ok[:, None], lfu, np.nan)
        ok = ref_ok[idx] & np.all(np.isfinite(seg_states["mfrpinp"]), axis=1)
        stamps = w.stamp_ns[idx]
        for name, st in seg_states.items():
            runs.states[name].append(st[ok])
            write_tum(tum_dir / f"seg{si:02d}_{name}.tum", stamps[ok], st[ok])
        for name in ESTIMATORS:
            runs.std[name].append(seg[name]["std"][ok])
            runs.drift[name].append(seg[name]["drift"][ok])
            runs.age[name].append(seg[name]["age"][ok])
            runs.learned[name].append(seg[name]["learned"][ok])
        runs.into_s.append((stamps[ok] - int(w.stamp_ns[i0])) / NS)
        runs.ref.append(ref[idx][ok])
        runs.hf.append(anchors[idx][ok])
        write_tum(tum_dir / f"seg{si:02d}_reference.tum", stamps[ok], ref[idx][ok])
        hf_ok = ok & np.all(np.isfinite(anchors[idx]), axis=1)
        write_tum(tum_dir / f"seg{si:02d}_hf_odometry.tum", stamps[hf_ok], anchors[idx][hf_ok])
        runs.info.append(
            {
                "index": si,
                "start_s": (int(w.stamp_ns[i0]) - int(w.stamp_ns[0])) / NS,
                "duration_s": (int(w.stamp_ns[i1]) - int(w.stamp_ns[i0])) / NS,
                "steps": int(ok.sum()),
                "withheld": list(sc.withheld),
            }
        )
    runs.latency_ms["ukf_lf"] = ukf_step_latency(sc.log, data.cfg, data.segs[0], w.stamp_ns)
    return runs


def _aligned(r: EstimatorRun, i0: int, n: int) -> dict[str, Any]:
    """An estimator run's steps from wheel row ``i0`` on, put at rows ``i0 … i0+n−1`` (NaN, or
    False for ``learned``, where it gave none): ``states``/``std`` ``[n, 6]``, ``drift``
    ``[n, 3]``, ``age`` ``[n]``, ``learned`` ``[n]``; ``ms`` its per-step compute [ms] and
    ``fallbacks`` its physics steps there."""
    m = r.index >= i0
    at = r.index[m] - i0
    st, sd = np.full((n, 6), np.nan), np.full((n, 6), np.nan)
    dr, ag = np.full((n, 3), np.nan), np.full(n, np.nan)
    ln = np.zeros(n, dtype=bool)
    st[at], sd[at], dr[at] = r.mean[m], r.std[m], r.drift_std[m]
    ag[at], ln[at] = r.hf_age_s[m], r.learned[m]
    return {
        "states": st,
        "std": sd,
        "drift": dr,
        "age": ag,
        "learned": ln,
        "ms": r.ms[m].tolist(),
        "fallbacks": int(np.sum(~r.learned[m])),
    }


def trajectory_reference(sc: Scenario, data: EvalData) -> tuple[np.ndarray, np.ndarray]:
    """The reference at the wheel rows, ``[K, 6]`` and ``ok [K]``: the simulator's truth, the
    log's raw ICP (or VO) poses (:func:`icp_reference`), else the full-sensor fused states."""
    sl, w, fused = sc.log, sc.log.wheels, data.fused
    if sl.truth is not None and sc.reference == "truth":
        return align_states(w.stamp_ns, sl.truth.stamp_ns, sl.truth.state, 1e-3)
    if sc.reference in ("icp", "vo") and getattr(sl, sc.reference) is not None:
        return icp_reference(w.stamp_ns, getattr(sl, sc.reference), fused)
    return align_states(w.stamp_ns, fused.stamp_ns, fused.state, 0.1)


def icp_reference(
    wheel_ns: np.ndarray, icp: OdomStream, fused: FusedStream
) -> tuple[np.ndarray, np.ndarray]:
    """The raw ICP poses as a trajectory reference at wheel rows: ``[K, 6]`` and ``ok [K]``.

    A real log has no truth, and the full-sensor UKF fuses the same wheels and gyro as every
    estimator it would judge; the LiDAR's own poses do not. Each ICP pose is put at the wheel
    row nearest its stamp (within half a wheel period; only those rows are scored) as
    ``[x, y, θ]``; the velocities there are the UKF's (ICP measures none), so position and
    heading figures are against ICP, velocity figures against the UKF.
    """
    wheel_ns = np.asarray(wheel_ns, dtype=np.int64)
    ref = np.full((wheel_ns.size, 6), np.nan)
    ok = np.zeros(wheel_ns.size, dtype=bool)
    if wheel_ns.size < 2 or len(icp.stamp_ns) == 0:
        return ref, ok
    half = int(np.median(np.diff(wheel_ns)) // 2)
    vel, vel_ok = align_states(wheel_ns, fused.stamp_ns, fused.state, 0.1)
    j = np.clip(np.searchsorted(wheel_ns, icp.stamp_ns), 1, wheel_ns.size - 1)
    j = np.where(
        np.abs(wheel_ns[j - 1] - icp.stamp_ns) <= np.abs(wheel_ns[j] - icp.stamp_ns), j - 1, j
    )
    near = (np.abs(wheel_ns[j] - icp.stamp_ns) <= half) & np.all(np.isfinite(icp.pose), axis=1)
    j, pose = j[near], np.asarray(icp.pose, dtype=float)[near]
    keep = vel_ok[j]
    j, pose = j[keep], pose[keep]
    ref[j, :3] = pose
    ref[j, 3:] = vel[j, 3:]
    ok[j] = True
    return ref, ok


def _physics(g: Callable, x: np.ndarray, u: np.ndarray, dt: float, cfg: Config) -> np.ndarray:
    """``g`` (g1 or g2) over ``dt`` in pieces of at most 0.05 s: a held wheel reading over a long
    gap (a logger that records only changes) would make one explicit g2 step unstable."""
    n = max(1, math.ceil(dt / 0.05))
    for _ in range(n):
        x = np.asarray(g(x, u, dt / n, cfg.robot), dtype=float)
    return x


def dead_reckoning(
    g: Callable, wheel_ns: np.ndarray, omega: np.ndarray, x0: np.ndarray, i0: int, i1: int,
    cfg: Config,
) -> tuple[np.ndarray, list[float]]:  # fmt: skip
    """g1 or g2 dead reckoning from ``x0`` at wheel row ``i0`` to ``i1``: states ``[i1−i0+1, 6]``
    and per-step ms. (A baseline, not an estimator: no filter, no IMU.)"""
    x = np.asarray(x0, dtype=float).copy()
    out, ms = [x.copy()], []
    for k in range(i0, i1):
        t0 = time.perf_counter()
        x = _physics(g, x, omega[k], (int(wheel_ns[k + 1]) - int(wheel_ns[k])) / NS, cfg)
        ms.append((time.perf_counter() - t0) * 1e3)
        out.append(x.copy())
    return np.asarray(out), ms


def ukf_step_latency(
    sensor_log: SensorLog, cfg: Config, seg: tuple[int, int], wheel_ns: np.ndarray
) -> list[float]:
    """Compute [ms] of each measurement an encoders+IMU UKF fuses over one segment (one
    ``feed_*`` call: predict to the stamp, update, and any grid outputs that became due)."""
    from mfrpinp.core.groundtruth import GroundTruthFuser
    from mfrpinp.core.streams import merged_events

    lf_cfg = cfg.model_copy(
        update={"groundtruth": cfg.groundtruth.model_copy(update={"sources": ("wheels", "imu")})}
    )
    fuser = GroundTruthFuser(lf_cfg)
    lo, hi = int(wheel_ns[seg[0]]), int(wheel_ns[seg[1]])
    ms: list[float] = []
    for ev in merged_events(sensor_log, ("wheels", "imu")):
        if ev.stamp_ns < lo or ev.stamp_ns > hi:
            continue
        t0 = time.perf_counter()
        if ev.stream == "wheels":
            fuser.feed_wheels(ev.stamp_ns, sensor_log.wheels.omega[ev.index])
        else:
            im = sensor_log.imu
            mag = None if im.mag is None else im.mag[ev.index]
            fuser.feed_imu(ev.stamp_ns, im.gyro[ev.index], im.accel[ev.index], mag)
        ms.append((time.perf_counter() - t0) * 1e3)
    return ms[2:]  # the first samples initialise the filter
