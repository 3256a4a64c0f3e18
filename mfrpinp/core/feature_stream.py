"""The online half of the one feature builder: :class:`FeatureStream`, a ring of recent steps.

The online estimator pushes one wheel step at a time and asks for the one-row sample of the next
step; every per-step quantity comes from the shared one-state functions of
:mod:`mfrpinp.core.features` (:func:`~mfrpinp.core.features.transition_one`,
:func:`~mfrpinp.core.features.observed_one`), the batch builder's operations on floats, so the
stream's samples equal :func:`~mfrpinp.core.features.build_samples`' bit for bit (checked by
``tests/test_features.py``). Feature layout, shapes and units: :mod:`mfrpinp.core.features`.
"""

from __future__ import annotations

import collections
import itertools
import math
from typing import Any

import numpy as np

from mfrpinp.config import RobotParams
from mfrpinp.core.features import (
    F_DIM,
    IMU_DIM,
    RES_DIM,
    STATE_DIM,
    X_DIM,
    Samples,
    observed_one,
    transition_one,
)
from mfrpinp.core.units import NS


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
    that ends it is pushed, by the one-state functions (:func:`transition_one`: the batch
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
                x3, f, i1, i2 = transition_one(self._a[-1], self._u[-1], dt, self.robot)
            self._put(self._x3, prev, x3)
            self._put(self._f, prev, f)
            self._put(self._g1, prev, i1)
            self._put(self._res, prev, observed_one(i1, i2, self._a[-1], a))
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
            self._put(self._res, prev, observed_one(i1, i2, self._a[-2], a))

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
        tr = transition_one(self._a[-1], self._u[-1], dt, self.robot)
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
