"""Training labels from the high-fidelity odometry, smoothed: the pose trajectory through a
fixed-interval Rauch–Tung–Striebel smoother, velocities its derivatives.

Why: a 50 Hz fused state (the ground-truth UKF) is mostly its own predictions between ICP/VO
corrections, so one-step differences of it are dominated by the correction jumps, and its
velocities carry the bias of the UKF's own wheel model (measured in sim: label minus g2 has
14 mm RMS on ICP steps against 0.02 mm of true model error; the fused body velocity is biased
by +1.5 cm/s against the truth when driving forward, which a learned model copies and a 60 s
recursion integrates into ~1 m). Position and heading, pinned by the HF sensors, are unbiased;
their smoothed derivatives are the velocities a learned process model should be taught.

Model, per axis (x, y and the unwrapped heading, independently): a white-jerk motion prior
on ``[p, ṗ, p̈]`` with the fused pose as measurement. One parameter sets the smoothing: the time
scale ``τ`` [s] (the smoother's bandwidth ``1/τ``; the jerk density follows from it, so the
result does not depend on units). Pure numpy; the whole log at once (offline training) or a
window of it (the online trainer, with a lag).
"""

from __future__ import annotations

import numpy as np

from mfrpinp.config import Config
from mfrpinp.core.geometry import wrap_angle
from mfrpinp.core.units import NS

MIN_STATES = 3


def hf_label_states(cfg: Config, stamp_ns: np.ndarray, state: np.ndarray) -> np.ndarray:
    """The states training labels and anchors are read from (``train.labels``): the fused HF
    states ``[M, 6]`` smoothed (:func:`smooth_states`), or as they are. The one label operator
    of offline training, the online trainer and the evaluation."""
    tc = cfg.train
    if tc.labels == "fused":
        return np.asarray(state, dtype=np.float64)
    return smooth_states(stamp_ns, state, tc.label_smoothing_s, tc.label_max_gap_s)


def label_lag_s(cfg: Config) -> float:
    """How far behind the newest HF state an online label is final enough [s]: five time
    scales, where the fixed-interval smoother's weight on later states has died out (measured,
    1 cm pose noise, τ 0.2 s: a window cut 1 s after a state moves its smoothed velocity by
    < 1 mm/s, against ~5 mm/s of smoothed error; cut 0.2 s after, by ~1 cm/s)."""
    return 0.0 if cfg.train.labels == "fused" else 5.0 * cfg.train.label_smoothing_s


def smooth_states(
    stamp_ns: np.ndarray, state: np.ndarray, smoothing_s: float, max_gap_s: float = 0.5
) -> np.ndarray:
    """Smoothed states ``[M, 6]`` ``[x, y, θ, ẋ, ẏ, θ̇]`` at the same stamps.

    Args:
        stamp_ns: ``[M]`` int64, strictly increasing [ns].
        state: ``[M, 6]`` fused states (inertial velocities); only x, y, θ are read.
            Non-finite rows are skipped (no measurement there) and come back NaN.
        smoothing_s: the time scale ``τ`` [s] (> 0).
        max_gap_s: a gap between stamps longer than this splits the log into runs smoothed
            apart (a lost LiDAR, a reset of the HF odometry: nothing after it reaches back).

    Returns:
        ``[M, 6]``: smoothed pose (θ wrapped) and its time derivatives.

    Raises:
        ValueError: stamps not strictly increasing, shapes wrong, or ``smoothing_s`` ≤ 0.
    """
    t_ns = np.asarray(stamp_ns, dtype=np.int64)
    x = np.asarray(state, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 6 or t_ns.shape != (x.shape[0],):
        raise ValueError(f"need stamps [M] and states [M, 6], got {t_ns.shape} and {x.shape}")
    if not smoothing_s > 0:
        raise ValueError(f"smoothing_s must be > 0, got {smoothing_s}")
    if t_ns.size > 1 and np.any(np.diff(t_ns) <= 0):
        raise ValueError("stamps must be strictly increasing")
    out = np.full_like(x, np.nan)
    cuts = np.flatnonzero(np.diff(t_ns) > int(max_gap_s * NS)) + 1
    for a, b in zip([0, *cuts.tolist()], [*cuts.tolist(), t_ns.size], strict=True):
        out[a:b] = _smooth_run(t_ns[a:b], x[a:b], smoothing_s)
    return out


def _smooth_run(t_ns: np.ndarray, x: np.ndarray, smoothing_s: float) -> np.ndarray:
    """:func:`smooth_states` over one run without gaps."""
    out = np.full_like(x, np.nan)
    ok = np.all(np.isfinite(x[:, :3]), axis=1)
    if ok.sum() < MIN_STATES:
        return out
    t = (t_ns - t_ns[0]) / NS
    z = x[:, :3].copy()
    zi = np.where(ok)[0]
    z[zi, 2] = np.unwrap(z[zi, 2])
    M = t.size
    dts = np.diff(t)
    # Measurement noise density r·dt ↔ jerk density q: the bandwidth is (q / (r·dt))^(1/6).
    dt_med = float(np.median(dts)) if dts.size else 1.0
    r = 1.0
    q = r * dt_med / smoothing_s**6
    # Forward pass, three axes at once: s [3 axes, 3], P [3 axes, 3, 3].
    s = np.zeros((3, 3))
    s[:, 0] = z[zi[0]]
    P = np.tile(np.diag([r, 1e2, 1e4]), (3, 1, 1))
    sf = np.empty((M, 3, 3))
    Pf = np.empty((M, 3, 3, 3))
    sp = np.empty((M, 3, 3))
    Pp = np.empty((M, 3, 3, 3))
    Fs = np.empty((M, 3, 3))
    for k in range(zi[0], M):
        if k > zi[0]:
            dt = dts[k - 1]
            F = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
            Q = q * np.array(
                [
                    [dt**5 / 20, dt**4 / 8, dt**3 / 6],
                    [dt**4 / 8, dt**3 / 3, dt**2 / 2],
                    [dt**3 / 6, dt**2 / 2, dt],
                ]
            )
            s = s @ F.T
            P = F @ P @ F.T + Q
        else:
            F = np.eye(3)
        Fs[k], sp[k], Pp[k] = F, s, P
        if ok[k]:
            PH = P[:, :, 0]  # P Hᵀ, [3 axes, 3]
            S = P[:, 0, 0] + r
            K = PH / S[:, None]
            s = s + K * (z[k] - s[:, 0])[:, None]
            P = P - K[:, :, None] * PH[:, None, :]
            P = 0.5 * (P + np.transpose(P, (0, 2, 1)))
        sf[k], Pf[k] = s, P
    # Backward (RTS) pass.
    ss = sf.copy()
    for k in range(M - 2, zi[0] - 1, -1):
        F = Fs[k + 1]
        G = Pf[k] @ F.T @ np.linalg.inv(Pp[k + 1])  # [3 axes, 3, 3]
        ss[k] = sf[k] + np.einsum("aij,aj->ai", G, ss[k + 1] - sp[k + 1])
    out[zi[0] :, 0] = ss[zi[0] :, 0, 0]
    out[zi[0] :, 1] = ss[zi[0] :, 1, 0]
    out[zi[0] :, 2] = wrap_angle(ss[zi[0] :, 2, 0])
    out[zi[0] :, 3] = ss[zi[0] :, 0, 1]
    out[zi[0] :, 4] = ss[zi[0] :, 1, 1]
    out[zi[0] :, 5] = ss[zi[0] :, 2, 1]
    out[~ok] = np.nan
    return out
