"""The planar UKF's measurement side: what a measurement's outcome is and how one is read.

:class:`FusionOutcome` (and :data:`REJECT_REASONS`, the input policy's rejection reasons),
:class:`SensorState` (one sensor's stamps, liveness, gating streak, counters; its health and
counter reports), the measurement covariance (:func:`cov_block`, :func:`imu_measurement`), its
checks (:func:`validate`, :func:`floor_variance`), and the two measurement transforms
robot_localization offers: ``relative`` (a pose in the sensor's own frame, moved to the filter
frame by an SE(2) anchor fixed at its first measurement) and ``differential`` (consecutive poses
→ a body twist). Poses are ``[x, y, θ]`` (m, m, rad); the policy that uses these is
:class:`~mfrpinp.core.ukf.planar.PlanarUkf`'s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from mfrpinp.core.geometry import wrap_angle
from mfrpinp.core.ukf.settings import RL_COMPONENTS, SensorFusionConfig
from mfrpinp.core.units import NS as _NS

REJECT_REASONS: tuple[str, ...] = (
    "nonfinite_value",
    "nonfinite_variance",
    "negative_variance",
    "not_psd",
    "duplicate_stamp",
    "out_of_order",
    "too_old",
    "numerical",
)
POSE = ("x", "y", "yaw")
DIFF_MAP = {"x": "vx", "y": "vy", "yaw": "vyaw"}

Status = Literal["fused", "initialised", "reset", "seeded", "gated", "rejected", "ignored"]


@dataclass(frozen=True)
class FusionOutcome:
    """What happened to one measurement.

    ``status``: ``fused`` (Kalman update), ``initialised`` (first measurement of some component
    set it, possibly together with an update of the others), ``reset`` (re-initialised after
    ``reset_after_gated`` consecutive gated ones), ``seeded`` (a relative sensor's anchor or a
    differential sensor's first pose: nothing to fuse yet), ``gated`` (Mahalanobis test failed),
    ``rejected`` (input policy, see ``reason``), ``ignored`` (no configured component present).
    """

    status: Status
    reason: str | None = None
    mahalanobis: float | None = None

    @property
    def used(self) -> bool:
        """True if the measurement changed the state."""
        return self.status in ("fused", "initialised", "reset")


@dataclass
class SensorState:
    """One configured sensor's fusion state: stamps, liveness, gating streak, the relative
    anchor or differential previous pose, and its counters."""

    cfg: SensorFusionConfig
    last_stamp_ns: int | None = None  # last measurement that passed validation
    last_ok_ns: int | None = None  # last one fused, initialised or seeded (liveness)
    stale: bool = False
    consecutive_gated: int = 0
    anchor: np.ndarray | None = None  # relative mode: SE(2) sensor frame -> filter frame
    prev_pose: tuple[int, np.ndarray, np.ndarray] | None = None  # differential: (t, pose, cov)
    counts: dict[str, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=lambda: dict.fromkeys(REJECT_REASONS, 0))

    def bump(self, key: str, n: int = 1) -> None:
        self.counts[key] = self.counts.get(key, 0) + n


def se2_compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """SE(2) composition ``a ∘ b`` of poses ``[x, y, θ]`` (θ wrapped)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array(
        [a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], float(wrap_angle(a[2] + b[2]))]
    )


def se2_inverse(a: np.ndarray) -> np.ndarray:
    """Inverse of the SE(2) pose ``a`` ``[x, y, θ]``."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([-c * a[0] - s * a[1], s * a[0] - c * a[1], -a[2]])


def rot_block(theta: float, comps: Sequence[str]) -> np.ndarray:
    """Jacobian [k, k] rotating the (x, y) pair of ``comps`` by ``theta`` (identity elsewhere)."""
    J = np.eye(len(comps))
    if "x" in comps and "y" in comps:
        i, j = comps.index("x"), comps.index("y")
        c, s = math.cos(theta), math.sin(theta)
        J[i, i], J[i, j], J[j, i], J[j, j] = c, -s, s, c
    return J


def cov_block(names: Sequence[str], cov: Any, std: Sequence[float]) -> np.ndarray:
    """Measurement covariance ``[k, k]`` of ``names`` from ``cov`` (``[k, k]``, variances ``[k]``
    or None: the sensor's ``noise_std``, ``std`` in :data:`RL_COMPONENTS` order)."""
    k = len(names)
    if cov is None:
        return np.diag([std[RL_COMPONENTS.index(c)] ** 2 for c in names])
    a = np.asarray(cov, dtype=float)
    if a.shape == (k,):
        return np.diag(a)
    if a.shape == (k, k):
        return a
    raise ValueError(f"covariance for {tuple(names)} must be [{k}] or [{k}, {k}], got {a.shape}")


def check_stamp(t_ns: Any) -> int:
    """A stamp as int nanoseconds; anything else (a bool, a float) is a programming error."""
    if isinstance(t_ns, bool) or not isinstance(t_ns, int | np.integer):
        raise TypeError(f"stamps are integer nanoseconds, got {type(t_ns).__name__}")
    return int(t_ns)


def validate(v: np.ndarray, C: np.ndarray, scale: float) -> tuple[str | None, np.ndarray]:
    """Check values ``v`` ``[k]`` and covariance ``C`` ``[k, k]`` of the components to fuse.

    Returns ``(reason, C)``: the first :data:`REJECT_REASONS` entry that applies
    (``nonfinite_value``, ``nonfinite_variance``, ``negative_variance``, ``not_psd``: an
    eigenvalue below −1e-6·largest) or None, and ``C`` symmetrised and times ``scale`` (the
    sensor's ``covariance_scale``) once the earlier checks pass.
    """
    if not np.all(np.isfinite(v)):
        return "nonfinite_value", C
    if not np.all(np.isfinite(C)):
        return "nonfinite_variance", C
    if np.any(np.diag(C) < 0):
        return "negative_variance", C
    C = 0.5 * (C + C.T) * scale
    w = np.linalg.eigvalsh(C)
    if w[0] < -1e-6 * max(float(np.max(np.abs(w))), 1e-300):
        return "not_psd", C
    return None, C


def floor_variance(R: np.ndarray, min_variance: float) -> tuple[np.ndarray, bool]:
    """``R`` ``[k, k]`` with eigenvalues below ``min_variance`` raised to it (for a diagonal
    ``R`` a plain clamp); True when any was."""
    w, V = np.linalg.eigh(R)
    if w[0] < min_variance:
        R = (V * np.maximum(w, min_variance)) @ V.T
        return 0.5 * (R + R.T), True
    return R, False


def relative_measurement(
    st: SensorState, filter_pose: np.ndarray, comps: list[str], v: np.ndarray, C: np.ndarray
) -> tuple[np.ndarray, np.ndarray, bool]:
    """A relative sensor's pose components (of ``comps``: values ``v`` ``[k]``, covariance
    ``C`` ``[k, k]``) in the filter frame, through the sensor's SE(2) anchor; the first
    measurement sets the anchor from ``filter_pose`` ``[x, y, θ]``. Returns ``(v, C, first)``."""
    has_pos, has_yaw = "x" in comps, "yaw" in comps
    m = np.array(
        [
            v[comps.index("x")] if has_pos else 0.0,
            v[comps.index("y")] if has_pos else 0.0,
            v[comps.index("yaw")] if has_yaw else 0.0,
        ]
    )
    first = st.anchor is None
    if first:
        f = np.array(filter_pose[:3], dtype=float)
        if not has_yaw:
            f[2] = 0.0
        st.anchor = se2_compose(f, se2_inverse(m))
    mt = se2_compose(st.anchor, m)
    v = v.copy()
    for i, c in enumerate(POSE):
        if c in comps:
            v[comps.index(c)] = mt[i]
    J = rot_block(float(st.anchor[2]), comps)
    return v, J @ C @ J.T, first


def differential_measurement(
    st: SensorState, t: int, comps: list[str], v: np.ndarray, C: np.ndarray
) -> tuple[list[str], np.ndarray, np.ndarray, bool]:
    """A differential sensor's pose at ``t`` [ns] → the twist since its previous pose (pose
    names mapped to vx/vy/vyaw, covariance propagated). Returns ``(comps, v, C, seeded)``;
    ``seeded``: no previous pose within the timeout, nothing to fuse yet."""
    pi = [comps.index(c) for c in POSE]
    pose, pcov = v[pi].copy(), C[np.ix_(pi, pi)].copy()
    prev, st.prev_pose = st.prev_pose, (t, pose, pcov)
    out = [DIFF_MAP.get(c, c) for c in comps]
    if prev is None or (t - prev[0]) > st.cfg.timeout_s * _NS or t <= prev[0]:
        return out, v, C, True
    dt = (t - prev[0]) / _NS
    delta = se2_compose(se2_inverse(prev[1]), pose)
    J = rot_block(-float(prev[1][2]), list(POSE))
    # Consecutive poses' errors are treated as independent: conservative for odometry.
    tw_cov = J @ (prev[2] + pcov) @ J.T / dt**2
    v, C = v.copy(), C.copy()
    v[pi] = delta / dt
    C[np.ix_(pi, pi)] = tw_cov
    others = [i for i in range(len(comps)) if i not in pi]
    C[np.ix_(pi, others)] = 0.0
    C[np.ix_(others, pi)] = 0.0
    return out, v, C, False


def imu_measurement(
    std: Sequence[float],
    gyro: Sequence[float] | None,
    accel: Sequence[float] | None,
    yaw: float | None,
    gyro_cov: Any,
    accel_cov: Any,
    yaw_var: float | None,
) -> tuple[list[str], list[float], np.ndarray]:
    """An IMU sample as components, values and a block-diagonal covariance ``[k, k]``:
    ``gyro`` [3] rad/s → (vroll, vpitch, vyaw), ``accel`` [3] m/s² → (ax, ay, az), ``yaw`` [rad];
    each covariance ``[3, 3]`` / ``[3]`` / None (→ ``std``, the sensor's ``noise_std``)."""
    comps: list[str] = []
    vals: list[float] = []
    blocks: list[np.ndarray] = []
    for names, v, c in (
        (("vroll", "vpitch", "vyaw"), gyro, gyro_cov),
        (("ax", "ay", "az"), accel, accel_cov),
        (("yaw",), None if yaw is None else [yaw], None if yaw_var is None else [yaw_var]),
    ):
        if v is None:
            continue
        arr = np.asarray(v, dtype=float).reshape(-1)
        if arr.shape != (len(names),):
            raise ValueError(f"IMU block {names} needs {len(names)} values, got {arr.shape}")
        comps += names
        vals += list(arr)
        blocks.append(cov_block(names, c, std))
    if not comps:
        raise ValueError("update_imu needs at least one of gyro, accel, yaw")
    k = len(comps)
    C = np.zeros((k, k))
    i = 0
    for b in blocks:
        C[i : i + len(b), i : i + len(b)] = b
        i += len(b)
    return comps, vals, C


def refresh_health(sensors: dict[str, SensorState], now_ns: int) -> None:
    """Mark stale each live sensor whose last used measurement is older than its timeout."""
    for st in sensors.values():
        if st.last_ok_ns is None or st.stale:
            continue
        if now_ns - st.last_ok_ns > st.cfg.timeout_s * _NS:
            st.stale = True
            st.bump("stale_events")


def health_report(sensors: dict[str, SensorState], now: int | None) -> dict[str, dict[str, Any]]:
    """Per sensor: ``state`` ('never' | 'ok' | 'stale'), ``last_ok_ns``, ``age_s`` at ``now``."""
    out: dict[str, dict[str, Any]] = {}
    for name, st in sensors.items():
        if st.last_ok_ns is None:
            out[name] = {"state": "never", "last_ok_ns": None, "age_s": None}
        else:
            age = (now - st.last_ok_ns) / _NS if now is not None else 0.0
            out[name] = {
                "state": "stale" if st.stale else "ok",
                "last_ok_ns": st.last_ok_ns,
                "age_s": age,
            }
    return out


def counter_report(sensors: dict[str, SensorState]) -> dict[str, Any]:
    """Per sensor counters (see :meth:`~mfrpinp.core.ukf.planar.PlanarUkf.counters`)."""
    keys = (
        "received",
        "accepted",
        "fused",
        "initialised",
        "seeded",
        "gated",
        "gate_resets",
        "clamped",
        "late_fused",
        "ignored",
        "stale_events",
        "recoveries",
    )
    out: dict[str, Any] = {}
    for name, st in sensors.items():
        d: dict[str, Any] = {k: st.counts.get(k, 0) for k in keys}
        d["out_of_order"] = st.rejected["out_of_order"] + st.rejected["too_old"]
        d["rejected"] = dict(st.rejected)
        d["rejected_total"] = sum(st.rejected.values())
        out[name] = d
    return out
