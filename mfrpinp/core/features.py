"""The one feature builder: raw streams → MFR-PINP samples (training now, inference later).

Both the offline trainer (:func:`build_samples`, a whole log at once) and the online estimator
(:class:`FeatureStream`, preallocated rings of recent steps, one step at a time) run the same
per-step code below — the batch on arrays, the stream on the floats of one state (the same
operations in the same order: :mod:`mfrpinp.core.physics`, :func:`to_increment_one`) — so
training and serving cannot drift apart; tests check that they agree bit for bit on simulated
logs, with and without IMU, across gaps, clock resets, late IMU samples and re-anchoring.

Time and indices
----------------
Steps ``k`` are the wheel-encoder samples, stamps ``t_k`` [ns] strictly increasing, inputs
``u_k = [ω_L, ω_R]`` (rad/s). An encoder sample stamped ``t_k`` measures the wheels over the period
*before* ``t_k``; to predict ``k → k+1`` we hold ``u_k`` (the latest measurement stamped ≤ t_k)
over the step — ``u_{k+1}`` is stamped ``t_{k+1}`` and would be future data. The step
``Δk = t_{k+1} − t_k`` [s] is the *query*: the time the estimate is asked for (at inference the
caller passes it, e.g. the nominal period). It is not sensor data.

Anchors ``x̂_k`` ([x, y, θ, ẋ, ẏ, θ̇], inertial): in training the high-fidelity (HF, fused) state
at ``t_k``; at inference the previous estimate, or an HF state when a fresh one exists.
**HF alignment rule** (:func:`align_states`): ``x̂_k`` is the HF sample with the latest stamp
``s ≤ t_k``, moved to ``t_k`` by its own velocities (constant-velocity over ``t_k − s``; exact
when the stamps coincide, as for the simulator's truth); it is missing when ``t_k − s`` exceeds
``max_age``. No HF sample stamped after ``t_k`` is ever read, so no interpolation.

The sample for k+1 (HARD RULE: inputs stamped ≤ t_k only)
--------------------------------------------------------
Everything learned is expressed as an *increment in the body frame of the anchor*
(:func:`to_increment`): for a state ``x`` and anchor ``a`` with heading ``θ_a``,
``[Rᵀ(p − p_a), wrap(θ − θ_a), Rᵀ v, θ̇]`` with ``R = R(θ_a)``. It is invariant to the absolute
position and heading; θ differences are wrapped. The context window holds the ``N`` transitions
``j−1 → j`` for ``j = k−N+1 … k`` (so ``N+1`` steps ``k−N … k`` are needed):

* ``ctx_x``   ``[N, 8]``  ``[ω_L, ω_R, Δ, τ, g_z, a_x, a_y, m]`` of transition ``j−1→j``:
  ``u_{j−1}``, ``Δ = t_j − t_{j−1}`` [s] and its start relative to the anchor,
  ``τ = t_{j−1} − t_k`` [s] (≤ 0; without it the permutation-invariant NPs could not tell the
  newest point from the oldest), and the IMU at ``t_{j−1}`` (:func:`align_imu`): body yaw rate
  ``g_z`` [rad/s], specific force ``a_x, a_y`` [m/s²], ``m = 1`` (0 and zeros when no IMU sample
  is fresh enough, or IMU features are off). The IMU measures the yaw rate and lateral
  acceleration that skid-steer slip makes the wheel kinematics get wrong.
* ``ctx_f``   ``[N, 3]``  g2 slip forces ``[F_x, F_y, M_z]`` at ``(x̂_{j−1}, u_{j−1})``
* ``ctx_lf``  ``[N, 6]``  LF state ``x^low_j = g1(x̂_{j−1}, u_{j−1}, Δ)``, increment from ``x̂_{j−1}``
* ``ctx_res`` ``[N, 12]`` observed residuals ``[inc(x̂_j) − inc(g1_j), inc(x̂_j) − inc(g2_j)]``

and the target (query) point:

* ``tgt_x`` ``[8]`` ``[ω_L, ω_R, Δk, 0, IMU at t_k]`` (``u_k``, τ = 0); ``tgt_f`` ``[3]`` forces at
  ``(x̂_k, u_k)``
* ``prior_g1`` / ``prior_g2`` ``[6]``: increments of ``g1/g2(x̂_k, u_k, Δk)`` from ``x̂_k``
  (``x^low_{k+1} = g1(x̂_k, u_k, Δk)`` is also the LF target ``y_T^low``)
* ``anchor`` ``[6]``: ``x̂_k`` itself (to turn increments back into states)

The label (not an input) is ``label = inc(x^HF_{k+1})`` from ``x̂_k`` with ``has_label``.
Features are raw physical quantities (float64); normalisation is :class:`FeatureStats`, computed
from training samples only and stored with the model's checkpoint.
"""

from __future__ import annotations

import collections
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from mfrpinp.config import RobotParams
from mfrpinp.core.backend import backend
from mfrpinp.core.geometry import wrap_angle
from mfrpinp.core.physics import g1, g1_one, g2, g2_forces, g2_forces_one, g2_one
from mfrpinp.core.stats import rmse_by_state
from mfrpinp.core.streams import ImuStream
from mfrpinp.core.units import NS

STATE_DIM = 6
IMU_DIM = 4  # [gyro_z, accel_x, accel_y, valid]
X_DIM = 4 + IMU_DIM  # [ω_L, ω_R, Δ, τ, gyro_z, accel_x, accel_y, imu_valid]
F_DIM = 3  # [F_x, F_y, M_z]
RES_DIM = 12  # residuals w.r.t. g1 and g2
INCREMENT_NAMES = ("dx_b", "dy_b", "dtheta", "vx_b", "vy_b", "theta_dot")

Array = Any  # numpy.ndarray or torch.Tensor


def _increment_parts(state: Any, anchor: Any, cos: Any, sin: Any) -> list[Any]:
    """The six increment components of ``state`` from ``anchor`` (indexable by component:
    array columns or floats); the one formula of :func:`to_increment` and
    :func:`to_increment_one`."""
    c, s = cos(anchor[2]), sin(anchor[2])
    dx, dy = state[0] - anchor[0], state[1] - anchor[1]
    vx, vy = state[3], state[4]
    return [
        c * dx + s * dy,
        -s * dx + c * dy,
        wrap_angle(state[2] - anchor[2]),
        c * vx + s * vy,
        -s * vx + c * vy,
        state[5],
    ]


class _Columns:
    """``x[..., i]`` as ``cols[i]``: lets :func:`_increment_parts` read arrays and tensors."""

    __slots__ = ("a",)

    def __init__(self, a: Array) -> None:
        self.a = a

    def __getitem__(self, i: int) -> Array:
        return self.a[..., i]


def to_increment(state: Array, anchor: Array) -> Array:
    """Body-frame increment ``[..., 6]`` of ``state`` relative to ``anchor`` (both ``[..., 6]``).

    ``[Rᵀ(p − p_a), wrap(θ − θ_a), Rᵀ[ẋ, ẏ], θ̇]`` with ``R`` the rotation by the anchor's θ.
    Works on numpy arrays and torch tensors.
    """
    b = backend(state)
    return b.stack(_increment_parts(_Columns(state), _Columns(anchor), b.cos, b.sin))


def to_increment_one(state: Sequence[float], anchor: Sequence[float]) -> list[float]:
    """:func:`to_increment` of one state from one anchor (6 Python floats each), as floats:
    the same operations, bit for bit that function's row."""
    return _increment_parts(state, anchor, math.cos, math.sin)


def _from_increment_parts(inc: Any, anchor: Any, cos: Any, sin: Any) -> list[Any]:
    c, s = cos(anchor[2]), sin(anchor[2])
    return [
        anchor[0] + c * inc[0] - s * inc[1],
        anchor[1] + s * inc[0] + c * inc[1],
        wrap_angle(anchor[2] + inc[2]),
        c * inc[3] - s * inc[4],
        s * inc[3] + c * inc[4],
        inc[5],
    ]


def from_increment(inc: Array, anchor: Array) -> Array:
    """Inverse of :func:`to_increment`: inertial state ``[..., 6]``, θ wrapped."""
    b = backend(inc)
    return b.stack(_from_increment_parts(_Columns(inc), _Columns(anchor), b.cos, b.sin))


def from_increment_one(inc: Sequence[float], anchor: Sequence[float]) -> list[float]:
    """:func:`from_increment` of one increment and anchor (6 Python floats each), as floats:
    the same operations, bit for bit that function's row."""
    return _from_increment_parts(inc, anchor, math.cos, math.sin)


def std_from_increment(std_inc: Array, anchor: Array) -> Array:
    """Per-state inertial std ``[..., 6]`` of a diagonal Gaussian given in increment space.

    The body-frame pairs (dx_b, dy_b) and (vx_b, vy_b) are rotated by θ_a, so the inertial
    marginal variances are ``c²σ_a² + s²σ_b²`` and ``s²σ_a² + c²σ_b²`` (exact marginals; the
    cross-covariance the rotation creates is not representable per state and is dropped).
    Linear in the variances, so ``σ²_high = σ²_low + σ²_R`` holds in both spaces.
    """
    b = backend(std_inc)
    c2, s2 = b.cos(anchor[..., 2]) ** 2, b.sin(anchor[..., 2]) ** 2
    v = std_inc**2
    parts = [
        c2 * v[..., 0] + s2 * v[..., 1],
        s2 * v[..., 0] + c2 * v[..., 1],
        v[..., 2],
        c2 * v[..., 3] + s2 * v[..., 4],
        s2 * v[..., 3] + c2 * v[..., 4],
        v[..., 5],
    ]
    return b.sqrt(b.stack(parts))


# -- alignment -------------------------------------------------------------------------------


def align_states(
    query_ns: np.ndarray, hf_ns: np.ndarray, hf_state: np.ndarray, max_age_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """HF states at the ``query_ns`` instants by the alignment rule (module docstring).

    Args:
        query_ns: ``[K]`` int64 instants (wheel stamps), increasing.
        hf_ns: ``[M]`` int64 HF stamps, strictly increasing.
        hf_state: ``[M, 6]`` HF states; non-finite rows count as missing.
        max_age_s: largest allowed ``t − s`` [s] between a query and the HF sample used.

    Returns:
        ``(states [K, 6], valid [K] bool)``; invalid rows are NaN.
    """
    query_ns = np.asarray(query_ns, dtype=np.int64)
    hf_ns = np.asarray(hf_ns, dtype=np.int64)
    hf_state = np.asarray(hf_state, dtype=np.float64)
    finite = np.all(np.isfinite(hf_state), axis=1)
    hf_ns, hf_state = hf_ns[finite], hf_state[finite]
    out = np.full((query_ns.shape[0], STATE_DIM), np.nan)
    if hf_ns.size == 0:
        return out, np.zeros(query_ns.shape[0], dtype=bool)
    idx = np.searchsorted(hf_ns, query_ns, side="right") - 1  # latest stamp <= query
    has = idx >= 0
    idx_c = np.clip(idx, 0, None)
    age_s = (query_ns - hf_ns[idx_c]).astype(np.float64) / NS
    valid = has & (age_s <= max_age_s)
    s = hf_state[idx_c]
    moved = s.copy()
    moved[:, 0] += s[:, 3] * age_s
    moved[:, 1] += s[:, 4] * age_s
    moved[:, 2] = wrap_angle(s[:, 2] + s[:, 5] * age_s)
    out[valid] = moved[valid]
    return out, valid


def align_imu(
    query_ns: np.ndarray, imu_ns: np.ndarray, gyro_z: np.ndarray, accel_xy: np.ndarray,
    max_age_s: float,
) -> np.ndarray:  # fmt: skip
    """IMU features ``[K, 4]`` = ``[g_z, a_x, a_y, 1]`` of the latest IMU sample stamped ≤ each
    query instant (never a later one), or zeros where none is at most ``max_age_s`` old.

    Args:
        query_ns: ``[K]`` int64 instants (wheel stamps), increasing.
        imu_ns: ``[M]`` int64 IMU stamps, strictly increasing.
        gyro_z: ``[M]`` body yaw rate [rad/s]; accel_xy: ``[M, 2]`` specific force [m/s²].
            Non-finite rows count as missing.
    """
    query_ns = np.asarray(query_ns, dtype=np.int64)
    out = np.zeros((query_ns.shape[0], IMU_DIM))
    imu_ns = np.asarray(imu_ns, dtype=np.int64)
    vals = np.concatenate(
        [np.asarray(gyro_z, dtype=np.float64)[:, None], np.asarray(accel_xy, dtype=np.float64)],
        axis=1,
    ).reshape(-1, 3)
    finite = np.all(np.isfinite(vals), axis=1)
    imu_ns, vals = imu_ns[finite], vals[finite]
    if imu_ns.size == 0:
        return out
    idx = np.searchsorted(imu_ns, query_ns, side="right") - 1
    idx_c = np.clip(idx, 0, None)
    ok = (idx >= 0) & ((query_ns - imu_ns[idx_c]).astype(np.float64) / NS <= max_age_s)
    out[ok, :3] = vals[idx_c[ok]]
    out[ok, 3] = 1.0
    return out


def log_imu_features(
    wheel_ns: np.ndarray, imu: ImuStream | None, max_age_s: float | None
) -> np.ndarray | None:
    """IMU features ``[K, 4]`` at a log's wheel stamps, or None (no IMU, or ``max_age_s`` None:
    IMU features off)."""
    if imu is None or max_age_s is None:
        return None
    return align_imu(wheel_ns, imu.stamp_ns, imu.gyro[:, 2], imu.accel[:, :2], max_age_s)


# -- per-step quantities (shared by the batch and streaming builders) -----------------------


def _transition(
    anchor: np.ndarray,
    omega: np.ndarray,
    dt_s: np.ndarray,
    robot: RobotParams,
    imu: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Inputs of the step from ``anchor`` [..., 6] under ``omega`` [..., 2] for ``dt_s`` [...],
    with the IMU features ``imu`` [..., 4] at the step's start (None: no IMU, zeros)."""
    p1 = g1(anchor, omega, dt_s, robot)
    p2 = g2(anchor, omega, dt_s, robot)
    if imu is None:
        imu = np.zeros((*dt_s.shape, IMU_DIM))
    return {
        "x": np.concatenate([omega, dt_s[..., None], np.zeros_like(dt_s)[..., None], imu], axis=-1),
        "f": g2_forces(anchor, omega, robot),
        "g1": to_increment(p1, anchor),
        "g2": to_increment(p2, anchor),
    }


def _observed(step: dict[str, np.ndarray], anchor: np.ndarray, nxt: np.ndarray) -> np.ndarray:
    """Observed residuals ``[..., 12]`` of a step whose end state is ``nxt``."""
    inc = to_increment(nxt, anchor)
    r1, r2 = inc - step["g1"], inc - step["g2"]
    r1[..., 2] = wrap_angle(r1[..., 2])
    r2[..., 2] = wrap_angle(r2[..., 2])
    return np.concatenate([r1, r2], axis=-1)


def _transition_one(
    anchor: tuple[float, ...], omega: tuple[float, float], dt_s: float, robot: RobotParams
) -> tuple[tuple[float, ...], tuple[float, ...], list[float], list[float]]:
    """:func:`_transition` of one step (Python floats): ``([ω_L, ω_R, Δ], f, g1, g2)``; the
    IMU part of ``x`` is the stream's (it is per step, not per transition)."""
    p1 = g1_one(anchor, omega, dt_s, robot)
    p2 = g2_one(anchor, omega, dt_s, robot)
    return (
        (omega[0], omega[1], dt_s),
        g2_forces_one(anchor, omega, robot),
        to_increment_one(p1, anchor),
        to_increment_one(p2, anchor),
    )


def _observed_one(
    g1_inc: list[float], g2_inc: list[float], anchor: tuple[float, ...], nxt: tuple[float, ...]
) -> list[float]:
    """:func:`_observed` of one step (floats): the 12 residuals of a step ending in ``nxt``."""
    inc = to_increment_one(nxt, anchor)
    r1 = [a - b for a, b in zip(inc, g1_inc, strict=True)]
    r2 = [a - b for a, b in zip(inc, g2_inc, strict=True)]
    r1[2], r2[2] = wrap_angle(r1[2]), wrap_angle(r2[2])
    return r1 + r2


# -- samples ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Samples:
    """A batch of B samples (float64 unless noted; shapes in the module docstring).

    Attributes:
        ctx_x: ``[B, N, 8]``; ctx_f: ``[B, N, 3]``; ctx_lf: ``[B, N, 6]``; ctx_res: ``[B, N, 12]``.
        tgt_x: ``[B, 4]``; tgt_f: ``[B, 3]``; prior_g1, prior_g2, anchor: ``[B, 6]``.
        label: ``[B, 6]`` HF increment at k+1 (NaN where ``has_label`` is false).
        has_label: ``[B]`` bool. stamp_ns: ``[B]`` int64, the target instant ``t_{k+1}``.
        index: ``[B]`` int64, ``k`` (row of the wheel stream the sample is anchored at).
        residual_observed: ``[B]`` bool, whether the newest context residual was *observed*
            (HF anchors at k−1 and k); False for samples anchored on a recursion's own states,
            where it is the estimator's own correction (the persistence term is then off).
            Default: all True.
    """

    ctx_x: np.ndarray
    ctx_f: np.ndarray
    ctx_lf: np.ndarray
    ctx_res: np.ndarray
    tgt_x: np.ndarray
    tgt_f: np.ndarray
    prior_g1: np.ndarray
    prior_g2: np.ndarray
    anchor: np.ndarray
    label: np.ndarray
    has_label: np.ndarray
    stamp_ns: np.ndarray
    index: np.ndarray
    residual_observed: np.ndarray | None = None

    INPUTS = ("ctx_x", "ctx_f", "ctx_lf", "ctx_res", "tgt_x", "tgt_f", "prior_g1", "prior_g2")

    def __post_init__(self) -> None:
        if self.residual_observed is None:
            object.__setattr__(self, "residual_observed", np.ones(len(self), dtype=bool))

    def __len__(self) -> int:
        return int(self.anchor.shape[0])

    @property
    def context_len(self) -> int:
        return int(self.ctx_x.shape[1])

    def arrays(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def select(self, idx: np.ndarray | slice) -> Samples:
        """Rows ``idx`` (an index array, boolean mask or slice)."""
        return Samples(**{k: v[idx] for k, v in self.arrays().items()})

    def label_state(self) -> np.ndarray:
        """``[B, 6]`` inertial HF state at k+1 (NaN rows where there is no label)."""
        return from_increment(self.label, self.anchor)

    def check_finite(self, need_label: bool = False) -> None:
        """Raise :class:`ValueError` naming the first non-finite input (or label) array."""
        names = (*self.INPUTS, "anchor") + (("label",) if need_label else ())
        for name in names:
            a = getattr(self, name)
            if need_label and name == "label":
                a = a[self.has_label]
            if not np.all(np.isfinite(a)):
                rows = np.nonzero((~np.isfinite(a.reshape(a.shape[0], -1))).any(axis=1))[0]
                bad = int(rows[0])
                raise ValueError(f"non-finite value in samples.{name} (row {bad}); refusing it")

    @staticmethod
    def concat(parts: list[Samples]) -> Samples:
        if not parts:
            raise ValueError("no samples to concatenate")
        keys = parts[0].arrays().keys()
        return Samples(**{k: np.concatenate([p.arrays()[k] for p in parts]) for k in keys})


def build_samples(
    wheel_ns: np.ndarray,
    omega: np.ndarray,
    anchors: np.ndarray,
    anchor_valid: np.ndarray,
    robot: RobotParams,
    context_len: int,
    labels: np.ndarray | None = None,
    label_valid: np.ndarray | None = None,
    max_step_s: float | None = None,
    imu: np.ndarray | None = None,
) -> Samples:
    """Every sample of a log at once (vectorised; identical to :class:`FeatureStream`).

    Args:
        wheel_ns: ``[K]`` int64 strictly increasing wheel stamps.
        omega: ``[K, 2]`` wheel speeds ``[ω_L, ω_R]`` [rad/s].
        anchors: ``[K, 6]`` anchor states at the wheel stamps (:func:`align_states` output).
        anchor_valid: ``[K]`` bool.
        robot: physics parameters for g1/g2.
        context_len: ``N ≥ 1`` transitions in the context.
        labels / label_valid: HF states ``[K, 6]`` / ``[K]`` at the wheel stamps used as labels
            (default: the anchors). The label for k+1 is row k+1.
        max_step_s: longest step (context or target) a sample may contain; a longer gap between
            wheel samples (a dropout, or a logger that only records changes) is not one step.
            ``None``: no limit.
        imu: ``[K, 4]`` IMU features at the wheel stamps (:func:`align_imu`), or None (zeros).

    Returns:
        One sample for every ``k`` in ``[N, K−2]`` whose steps ``k−N … k`` have valid anchors
        and finite wheel speeds and whose ``N + 1`` steps are all ``≤ max_step_s``;
        ``has_label`` tells where row k+1 has a valid label.
    """
    wheel_ns = np.asarray(wheel_ns, dtype=np.int64)
    omega = np.asarray(omega, dtype=np.float64)
    anchors = np.asarray(anchors, dtype=np.float64)
    K, N = wheel_ns.shape[0], int(context_len)
    if N < 1:
        raise ValueError(f"context_len must be >= 1, got {N}")
    if omega.shape != (K, 2) or anchors.shape != (K, STATE_DIM) or anchor_valid.shape != (K,):
        raise ValueError("wheel_ns [K], omega [K, 2], anchors [K, 6], anchor_valid [K] expected")
    if K > 1 and np.any(np.diff(wheel_ns) <= 0):
        raise ValueError("wheel stamps must be strictly increasing")
    labels = anchors if labels is None else np.asarray(labels, dtype=np.float64)
    label_valid = anchor_valid if label_valid is None else np.asarray(label_valid, dtype=bool)
    ks = np.arange(N, K - 1)
    if ks.size == 0:
        return _empty(N)
    dt = np.diff(wheel_ns).astype(np.float64) / NS  # dt[j] = t_{j+1} − t_j
    step_ok = anchor_valid & np.all(np.isfinite(omega), axis=1) & np.all(np.isfinite(anchors), 1)
    safe_a = np.where(step_ok[:, None], anchors, 0.0)
    safe_u = np.where(step_ok[:, None], omega, 0.0)
    # Transition j → j+1 for j = 0 … K−2, driven by u_j over dt_j.
    if imu is not None and np.asarray(imu).shape != (K, IMU_DIM):
        raise ValueError(f"imu features must be [K, {IMU_DIM}] at the wheel stamps")
    tr = _transition(safe_a[:-1], safe_u[:-1], dt, robot, None if imu is None else imu[:-1])
    obs = _observed(tr, safe_a[:-1], safe_a[1:])
    # Window of sample k: transitions j−1 → j for j = k−N+1 … k, i.e. rows k−N … k−1.
    win = ks[:, None] + np.arange(-N, 0)[None, :]
    ok = np.ones(ks.size, dtype=bool)
    for off in range(-N, 1):
        ok &= step_ok[ks + off]
    if max_step_s is not None:
        short = dt <= max_step_s  # transition j → j+1
        for off in range(-N, 1):
            ok &= short[ks + off]
    ks, win = ks[ok], win[ok]
    lab_ok = label_valid[ks + 1] & np.all(np.isfinite(labels[ks + 1]), axis=1)
    lab = np.full((ks.size, STATE_DIM), np.nan)
    lab[lab_ok] = to_increment(labels[ks + 1][lab_ok], anchors[ks][lab_ok])
    ctx_x = tr["x"][win]
    ctx_x[..., 3] = (wheel_ns[win] - wheel_ns[ks][:, None]).astype(np.float64) / NS
    return Samples(
        ctx_x=ctx_x,
        ctx_f=tr["f"][win],
        ctx_lf=tr["g1"][win],
        ctx_res=obs[win],
        tgt_x=tr["x"][ks],
        tgt_f=tr["f"][ks],
        prior_g1=tr["g1"][ks],
        prior_g2=tr["g2"][ks],
        anchor=anchors[ks],
        label=lab,
        has_label=lab_ok,
        stamp_ns=wheel_ns[ks + 1],
        index=ks.astype(np.int64),
    )


def _empty(N: int) -> Samples:
    z = np.zeros
    return Samples(
        ctx_x=z((0, N, X_DIM)),
        ctx_f=z((0, N, F_DIM)),
        ctx_lf=z((0, N, STATE_DIM)),
        ctx_res=z((0, N, RES_DIM)),
        tgt_x=z((0, X_DIM)),
        tgt_f=z((0, F_DIM)),
        prior_g1=z((0, STATE_DIM)),
        prior_g2=z((0, STATE_DIM)),
        anchor=z((0, STATE_DIM)),
        label=z((0, STATE_DIM)),
        has_label=z(0, dtype=bool),
        stamp_ns=z(0, dtype=np.int64),
        index=z(0, dtype=np.int64),
    )


def samples_from_hf(
    wheel_ns: np.ndarray,
    omega: np.ndarray,
    hf_ns: np.ndarray,
    hf_state: np.ndarray,
    robot: RobotParams,
    context_len: int,
    max_age_s: float,
    max_step_s: float | None = None,
    imu: np.ndarray | None = None,
) -> Samples:
    """Training samples of one log: anchors and labels are the aligned HF states.

    ``imu``: ``[K, 4]`` IMU features at the wheel stamps (:func:`align_imu`), or None."""
    anchors, valid = align_states(wheel_ns, hf_ns, hf_state, max_age_s)
    return build_samples(
        wheel_ns, omega, anchors, valid, robot, context_len, max_step_s=max_step_s, imu=imu
    )


class FeatureStream:
    """Streaming builder: a ring of the last ``N+1`` steps → the sample for the next step.

    Usage at inference: after each wheel sample ``k``, :meth:`push` ``(t_k, u_k, x̂_k)`` where
    ``x̂_k`` is the anchor (previous estimate, or a fresh HF state); then :meth:`sample` with
    the query instant ``t_{k+1}`` gives the one-row :class:`Samples` for k+1. Nothing pushed
    later can change a sample already returned (it only reads the ring). With ``max_step_s``, a
    gap longer than that between pushed steps restarts the ring, and :meth:`sample` refuses a
    query further than that ahead — the same samples :func:`build_samples` leaves out.

    Built for one step at a time (the estimator's 50+ Hz path): each transition's quantities
    (inputs, g2 forces, g1/g2 increments, observed residuals) are computed once, when the step
    that ends it is pushed, by the one-state functions (:func:`_transition_one`: the batch
    code's operations on floats, bit for bit :func:`build_samples`' values, which
    ``tests/test_features.py`` checks on simulated logs), into preallocated rings; a sample
    copies the window out of them and computes only the target step (reused as the next
    context transition when the next push continues it). A ring slot ``i`` is also written at
    ``i + N + 1``, so the window in time order is one contiguous slice. Each step's IMU
    features are those of :func:`align_imu` (the latest sample stamped ≤ the step, if at most
    ``imu_max_age_s`` old), kept up to date as IMU samples arrive.
    """

    IMU_HISTORY = 256  # IMU samples kept (seconds at IMU rates; the window needs ~N steps)

    def __init__(
        self,
        robot: RobotParams,
        context_len: int,
        max_step_s: float | None = None,
        imu_max_age_s: float | None = None,
    ) -> None:
        """``imu_max_age_s``: IMU features on (:func:`align_imu` with that age), None: off."""
        if context_len < 1:
            raise ValueError(f"context_len must be >= 1, got {context_len}")
        self.robot, self.N = robot, int(context_len)
        self.max_step_ns = None if max_step_s is None else int(round(max_step_s * NS))
        self.imu_max_age_s = imu_max_age_s
        C = self.N + 1
        # Steps in the ring, newest last: stamp, input, anchor, HF flag, IMU features.
        self._t: collections.deque[int] = collections.deque(maxlen=C)
        self._u: collections.deque[tuple[float, float]] = collections.deque(maxlen=C)
        self._a: collections.deque[tuple[float, ...]] = collections.deque(maxlen=C)
        self._hf: collections.deque[bool] = collections.deque(maxlen=C)
        self._imu_k: collections.deque[list[float]] = collections.deque(maxlen=C)
        self._count = 0  # steps pushed since the last reset (slot of step c: c % C)
        # Per transition j → j+1, at the slot of step j (doubled, see the class docstring).
        self._x3 = np.zeros((2 * C, 3))  # [ω_L, ω_R, Δ]
        self._imu = np.zeros((2 * C, IMU_DIM))  # IMU features at t_j
        self._f = np.zeros((2 * C, F_DIM))
        self._g1 = np.zeros((2 * C, STATE_DIM))
        self._res = np.zeros((2 * C, RES_DIM))
        # The newest transition's g1/g2 increments (its residuals change if its end anchor is
        # replaced), and the last target step computed: (query stamp, version, transition).
        self._newest_tr: tuple[list[float], list[float]] | None = None
        self._version = 0  # bumped by every push / re-anchor (the target's inputs changed)
        self._target: tuple[int, int, tuple] | None = None
        self._imu_t: collections.deque[int] = collections.deque(maxlen=self.IMU_HISTORY)
        self._imu_v: collections.deque[list[float]] = collections.deque(maxlen=self.IMU_HISTORY)

    def _put(self, ring: np.ndarray, slot: int, row: Any) -> None:
        ring[slot] = row
        ring[slot + self.N + 1] = row

    def _imu_row(self, stamp_ns: int, imu_t: int, v: list[float]) -> list[float] | None:
        """IMU features of a step at ``stamp_ns`` from a sample at ``imu_t`` ≤ it (None: too
        old), as :func:`align_imu` decides."""
        ok = float(stamp_ns - imu_t) / NS <= self.imu_max_age_s  # type: ignore[operator]
        return [*v, 1.0] if ok else None

    def push_imu(self, stamp_ns: int, gyro_z: float, accel_xy: np.ndarray) -> None:
        """An IMU sample (stale or non-finite ones are ignored). Used for the steps stamped at or
        after it, exactly as :func:`align_imu` does offline."""
        v = [float(gyro_z), *np.asarray(accel_xy, dtype=np.float64).reshape(2).tolist()]
        stamp_ns = int(stamp_ns)
        if (self._imu_t and stamp_ns <= self._imu_t[-1]) or not all(map(math.isfinite, v)):
            return
        self._imu_t.append(stamp_ns)
        self._imu_v.append(v)
        if self.imu_max_age_s is None:
            return
        # It is now the latest sample ≤ every ring step stamped at or after it (usually none:
        # an IMU sample mostly arrives before the wheel sample after it).
        C, n = self.N + 1, len(self._t)
        for i in range(n - 1, -1, -1):
            t = self._t[i]
            if t < stamp_ns:
                break
            row = self._imu_row(t, stamp_ns, v)
            if row is not None:
                self._imu_k[i] = row
                self._put(self._imu, (self._count - n + i) % C, row)

    def reset(self, imu: bool = False) -> None:
        """Forget all steps (e.g. after a gap or an invalid input), and with ``imu`` the IMU
        history too (a clock reset: older stamps would hide the new ones)."""
        for d in (self._t, self._u, self._a, self._hf, self._imu_k):
            d.clear()
        self._count = 0
        self._newest_tr, self._target = None, None
        self._version += 1
        if imu:
            self._imu_t.clear()
            self._imu_v.clear()

    def _step_imu(self, stamp_ns: int) -> list[float]:
        """IMU features of a step stamped ``stamp_ns``: the latest sample ≤ it, if fresh."""
        if self.imu_max_age_s is not None:
            for i in range(len(self._imu_t) - 1, -1, -1):
                if self._imu_t[i] <= stamp_ns:
                    row = self._imu_row(stamp_ns, self._imu_t[i], self._imu_v[i])
                    if row is not None:
                        return row
                    break
        return [0.0] * IMU_DIM

    def push(self, stamp_ns: int, omega: np.ndarray, anchor: np.ndarray, hf: bool = False) -> None:
        """Append step k. A non-increasing stamp or a non-finite value resets the ring first.
        ``hf``: the anchor is an HF state, not an estimate (:meth:`newest_residual_observed`)."""
        u = tuple(np.asarray(omega, dtype=np.float64).reshape(2).tolist())
        a = tuple(np.asarray(anchor, dtype=np.float64).reshape(STATE_DIM).tolist())
        stamp_ns = int(stamp_ns)
        finite = all(map(math.isfinite, u)) and all(map(math.isfinite, a))
        gap = self._t and self.max_step_ns is not None and stamp_ns - self._t[-1] > self.max_step_ns
        if (self._t and stamp_ns <= self._t[-1]) or gap or not finite:
            self.reset()
            if not finite:
                return
        C = self.N + 1
        if self._t:
            # The transition from the previous step to this one is complete: its quantities
            # (the target step of the last sample, when that asked for this stamp).
            prev = (self._count - 1) % C
            tgt = self._target
            if tgt is not None and tgt[0] == stamp_ns and tgt[1] == self._version:
                x3, f, i1, i2 = tgt[2]
            else:
                dt = float(stamp_ns - self._t[-1]) / NS
                x3, f, i1, i2 = _transition_one(self._a[-1], self._u[-1], dt, self.robot)
            self._put(self._x3, prev, x3)
            self._put(self._f, prev, f)
            self._put(self._g1, prev, i1)
            self._put(self._res, prev, _observed_one(i1, i2, self._a[-1], a))
            self._newest_tr = (i1, i2)
        imu = self._step_imu(stamp_ns)
        self._put(self._imu, self._count % C, imu)
        self._t.append(stamp_ns)
        self._u.append(u)  # type: ignore[arg-type]
        self._a.append(a)
        self._hf.append(bool(hf))
        self._imu_k.append(imu)
        self._count += 1
        self._version += 1

    def replace_anchor(self, anchor: np.ndarray) -> None:
        """Replace the newest step's anchor (e.g. re-anchor on a fresh HF state)."""
        if not self._a:
            raise RuntimeError("no step to re-anchor")
        a = tuple(np.asarray(anchor, dtype=np.float64).reshape(STATE_DIM).tolist())
        self._a[-1] = a
        self._hf[-1] = True
        self._version += 1
        if len(self._a) >= 2 and self._newest_tr is not None:
            # The residuals of the transition that ends at the newest step read its anchor.
            i1, i2 = self._newest_tr
            prev = (self._count - 2) % (self.N + 1)
            self._put(self._res, prev, _observed_one(i1, i2, self._a[-2], a))

    def newest_residual_observed(self) -> bool:
        """Whether the newest transition's anchors (steps k−1 and k) are both HF states, i.e.
        its residual in the context was *observed*; inside a recursion it is the model's own
        previous correction."""
        return len(self._hf) >= 2 and self._hf[-1] and self._hf[-2]

    @property
    def ready(self) -> bool:
        return len(self._t) == self.N + 1

    def sample(self, next_stamp_ns: int) -> Samples:
        """The one-row sample for the step ``t_k → next_stamp_ns`` (no label)."""
        if not self.ready:
            raise RuntimeError(f"need {self.N + 1} steps, have {len(self._t)}")
        next_stamp_ns = int(next_stamp_ns)
        t_k = self._t[-1]
        if next_stamp_ns <= t_k:
            raise ValueError("the query instant must be after the newest step")
        if self.max_step_ns is not None and next_stamp_ns - t_k > self.max_step_ns:
            raise ValueError("the query instant is more than max_step_s after the newest step")
        N = self.N
        dt = float(next_stamp_ns - t_k) / NS
        tr = _transition_one(self._a[-1], self._u[-1], dt, self.robot)
        self._target = (next_stamp_ns, self._version, tr)
        x3, f, i1, i2 = tr
        o = self._count % (N + 1)  # slot of the oldest step in the window
        w = slice(o, o + N)
        ctx_x = np.empty((1, N, X_DIM))
        ctx_x[0, :, :3] = self._x3[w]
        ctx_x[0, :, 3] = [float(t - t_k) / NS for t in itertools.islice(self._t, N)]
        ctx_x[0, :, 4:] = self._imu[w]
        return Samples(
            ctx_x=ctx_x,
            ctx_f=self._f[None, w].copy(),
            ctx_lf=self._g1[None, w].copy(),
            ctx_res=self._res[None, w].copy(),
            tgt_x=np.array([[*x3, 0.0, *self._imu_k[-1]]]),
            tgt_f=np.array([f]),
            prior_g1=np.array([i1]),
            prior_g2=np.array([i2]),
            anchor=np.array([self._a[-1]]),
            label=np.full((1, STATE_DIM), np.nan),
            has_label=np.zeros(1, dtype=bool),
            stamp_ns=np.array([next_stamp_ns], dtype=np.int64),
            index=np.array([-1], dtype=np.int64),
            residual_observed=np.array([self.newest_residual_observed()]),
        )


# -- normalisation ---------------------------------------------------------------------------


@dataclass(frozen=True)
class FeatureStats:
    """Normalisation statistics, from training samples only; saved with the checkpoint.

    ``*_mean``/``*_std`` standardise the model inputs. ``out_scale`` ``[6]`` is the unit in which
    both NPs express their corrections and σ: the per-increment RMS one-step error of the g2
    prior on the training data (the error scale the residual NP has to beat), floored at
    ``1e-6``. σ floors (``ModelConfig.sigma_floor``) are fractions of it.
    """

    x_mean: np.ndarray
    x_std: np.ndarray
    f_mean: np.ndarray
    f_std: np.ndarray
    lf_mean: np.ndarray
    lf_std: np.ndarray
    res_mean: np.ndarray
    res_std: np.ndarray
    rhat_mean: np.ndarray
    rhat_std: np.ndarray
    out_scale: np.ndarray

    @staticmethod
    def fit(s: Samples) -> FeatureStats:
        """Statistics of ``s`` (the training split); needs at least 2 labelled samples."""
        lab = s.has_label
        if len(s) < 2 or lab.sum() < 2:
            raise ValueError(f"need >= 2 labelled training samples, got {int(lab.sum())}")

        def ms(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            a = a.reshape(-1, a.shape[-1])
            return a.mean(0), np.maximum(a.std(0), 1e-6)

        xm, xs = ms(np.concatenate([s.ctx_x, s.tgt_x[:, None]], axis=1))
        # The IMU-fresh flag is binary and, in logs with a healthy IMU, always 1: its data std
        # would be the 1e-6 floor, and a single late IMU sample online (flag 0) would enter the
        # network as -1e6 (seen: such steps kicked HF-denied recursions into divergence).
        xm[X_DIM - 1], xs[X_DIM - 1] = 0.5, 0.5
        # Likewise a log with perfectly regular stamps (a fixed-rate logger or simulator) has a
        # step Δ of std ~0; one late or lost sample online would then blow up. Floor its std at
        # 10 % of the mean step, so a doubled step is ~10 σ, not 1e4.
        xs[2] = max(xs[2], 0.1 * abs(xm[2]))
        fm, fs = ms(np.concatenate([s.ctx_f, s.tgt_f[:, None]], axis=1))
        lm, ls = ms(s.prior_g1)
        rm, rs = ms(s.ctx_res)
        hm, hs = ms(s.prior_g2 - s.prior_g1)
        e2 = s.label[lab] - s.prior_g2[lab]
        e2[:, 2] = wrap_angle(e2[:, 2])
        scale = np.maximum(rmse_by_state(e2), 1e-6)
        return FeatureStats(xm, xs, fm, fs, lm, ls, rm, rs, hm, hs, scale)

    def to_dict(self) -> dict[str, list[float]]:
        return {f.name: [float(v) for v in getattr(self, f.name)] for f in fields(self)}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> FeatureStats:
        sizes = {"x": X_DIM, "f": F_DIM, "lf": STATE_DIM, "res": RES_DIM, "rhat": STATE_DIM}
        out = {}
        for f in fields(FeatureStats):
            if f.name not in d:
                raise ValueError(f"feature statistics lack {f.name!r}")
            a = np.asarray(d[f.name], dtype=np.float64)
            n = STATE_DIM if f.name == "out_scale" else sizes[f.name.rsplit("_", 1)[0]]
            if a.shape != (n,) or not np.all(np.isfinite(a)):
                raise ValueError(f"feature statistic {f.name!r} must be {n} finite numbers")
            if (f.name.endswith("_std") or f.name == "out_scale") and np.any(a <= 0):
                raise ValueError(f"feature statistic {f.name!r} must be positive")
            out[f.name] = a
        return FeatureStats(**out)


def state_error(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``pred − truth`` ``[B, 6]`` with the θ column wrapped."""
    e = np.asarray(pred, dtype=np.float64) - np.asarray(truth, dtype=np.float64)
    e[..., 2] = wrap_angle(e[..., 2])
    return e


def split_heldout(samples: Samples, fraction: float) -> tuple[Samples, Samples]:
    """Time split of one log's samples: the final ``fraction`` (by anchor index) is held out.

    Training samples end ``N + 1`` steps before the first held-out anchor, so no held-out
    window (steps ``k−N … k``) and no held-out label is ever a training label.
    """
    if not 0 < fraction < 1:
        raise ValueError(f"fraction must be in (0, 1), got {fraction}")
    if len(samples) == 0:
        return samples, samples
    lo, hi = int(samples.index.min()), int(samples.index.max())
    cut = hi - int(round((hi - lo + 1) * fraction)) + 1
    gap = samples.context_len + 1
    return samples.select(samples.index < cut - gap), samples.select(samples.index >= cut)
