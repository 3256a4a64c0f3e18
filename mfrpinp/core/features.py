"""The one feature builder: raw streams → MFR-PINP samples (training now, inference later).

Both the offline trainer (:func:`build_samples`, a whole log at once) and the online estimator
(:class:`~mfrpinp.core.feature_stream.FeatureStream`, preallocated rings of recent steps, one
step at a time) run the same per-step code of this module — the batch on arrays, the stream on
the floats of one state (:func:`transition_one`, :func:`observed_one`: the same operations in
the same order, :mod:`mfrpinp.core.physics`, :mod:`mfrpinp.core.increments`) — so training and
serving cannot drift apart; tests check that they agree bit for bit on simulated logs, with and
without IMU, across gaps, clock resets, late IMU samples and re-anchoring. Normalisation is
:mod:`mfrpinp.core.feature_stats`.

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
(:func:`~mfrpinp.core.increments.to_increment`): for a state ``x`` and anchor ``a`` with
heading ``θ_a``, ``[Rᵀ(p − p_a), wrap(θ − θ_a), Rᵀ v, θ̇]`` with ``R = R(θ_a)``. It is
invariant to the absolute position and heading; θ differences are wrapped. The context window
holds the ``N`` transitions ``j−1 → j`` for ``j = k−N+1 … k`` (so ``N+1`` steps ``k−N … k``
are needed):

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
Features are raw physical quantities (float64); normalisation is
:class:`~mfrpinp.core.feature_stats.FeatureStats`, computed from training samples only and
stored with the model's checkpoint.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from mfrpinp.config import RobotParams
from mfrpinp.core.geometry import wrap_angle
from mfrpinp.core.increments import from_increment, to_increment, to_increment_one
from mfrpinp.core.physics import g1, g1_one, g2, g2_forces, g2_forces_one, g2_one
from mfrpinp.core.streams import ImuStream
from mfrpinp.core.units import NS

STATE_DIM = 6
IMU_DIM = 4  # [gyro_z, accel_x, accel_y, valid]
X_DIM = 4 + IMU_DIM  # [ω_L, ω_R, Δ, τ, gyro_z, accel_x, accel_y, imu_valid]
F_DIM = 3  # [F_x, F_y, M_z]
RES_DIM = 12  # residuals w.r.t. g1 and g2
INCREMENT_NAMES = ("dx_b", "dy_b", "dtheta", "vx_b", "vy_b", "theta_dot")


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


def transition_one(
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


def observed_one(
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
    """Every sample of a log at once (vectorised; identical to
    :class:`~mfrpinp.core.feature_stream.FeatureStream`).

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
