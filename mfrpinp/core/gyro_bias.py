"""The gyro's yaw-rate bias measured over a window of high-fidelity headings (pure, no I/O).

Why a window: a robot's fused odometry (wheels + IMU + LiDAR/VO in a UKF, robot_localization
style) integrates the *raw* gyro between its pose fixes, so over a short baseline its heading
turns exactly as the biased gyro does and says nothing about the bias; fused at 50 Hz as if
each state were an independent measurement it pulls the filter's bias estimate toward "no
bias" (measured, sim-hf-denied seed 0: the bias estimate at the start of each of 7 denials
was 0.002-0.007 rad/s off, always lagging the drifting bias). Over a baseline of ``W``
seconds the pose fixes dominate, and

    b̂ = (∫ gyro_z dt − (θ_HF(t) − θ_HF(t − W))) / W

measures the bias with error ``√(σ_θ(t−W)² + σ_θ(t)²) / W`` from the HF heading (a constant
frame offset cancels) plus the bias's own wander within the window (``q_b² W / 3`` for a random
walk of ``q_b`` rad/s/√s, measured against the window's newest instant). On the same log this
estimator's error is 0.0019 rad/s RMS for W = 10-20 s.

:class:`HeadingWindowBias` keeps the two rings this needs — the running gyro integral at IMU
stamps (a short one: HF states arrive up to ``reanchor_max_age_s`` late) and the HF headings
over ``W`` — and emits one measurement ``(b̂, variance)`` every ``W / 4`` seconds of HF stream,
its variance multiplied by 4 because consecutive windows overlap (their errors are shared).
"""

from __future__ import annotations

import collections
import math

from mfrpinp.core.units import NS

# Windows overlap by 3/4: each measurement's variance is inflated by this factor.
_PER_WINDOW = 4


class HeadingWindowBias:
    """Windowed bias measurements from a raw gyro stream and a HF heading stream.

    Args:
        window_s: the baseline ``W`` [s] (> 0).
        bias_rw: the bias random walk ``q_b`` [rad/s/√s] (the filter's, for the wander term).
        gyro_std: the gyro's white noise [rad/s] per sample.
        max_gap_s: a gyro gap longer than this breaks the integral (both rings restart).
        gyro_keep_s: how far back [s] the gyro integral is kept (≥ the oldest HF state used).
    """

    def __init__(
        self,
        window_s: float,
        bias_rw: float,
        gyro_std: float,
        max_gap_s: float,
        gyro_keep_s: float,
    ) -> None:
        if not (window_s > 0 and math.isfinite(window_s)):
            raise ValueError(f"window_s must be > 0, got {window_s}")
        self.window_ns = int(window_s * NS)
        self._period_ns = self.window_ns // _PER_WINDOW
        self._wander_var = bias_rw**2 * window_s / 3.0
        self._gyro_var = gyro_std**2
        self._max_gap_ns = int(max_gap_s * NS)
        self._keep_ns = int(gyro_keep_s * NS)
        # (stamp, integral of gyro z since the ring started [rad], rate held from this stamp)
        self._g: collections.deque[tuple[int, float, float]] = collections.deque()
        self._g_var = 0.0  # white-noise variance of the integral per second of integration
        # (stamp, gyro integral at stamp, unwrapped HF heading, its variance)
        self._hf: collections.deque[tuple[int, float, float, float]] = collections.deque()
        self._last_emit: int | None = None

    def reset(self) -> None:
        """Forget both rings (a clock restart, a frame jump of the HF odometry, a gyro gap)."""
        self._g.clear()
        self._hf.clear()
        self._last_emit = None

    def add_gyro(self, t_ns: int, gz: float) -> None:
        """A raw gyro yaw-rate sample ``gz`` [rad/s] at ``t_ns`` (held until the next one)."""
        if not math.isfinite(gz):
            return
        if self._g:
            t0, g0, r0 = self._g[-1]
            if t_ns <= t0:
                return
            if t_ns - t0 > self._max_gap_ns:
                self.reset()
            else:
                dt = (t_ns - t0) / NS
                self._g.append((t_ns, g0 + r0 * dt, gz))
                # The sample period sets how much white noise one second of integral holds.
                self._g_var = self._gyro_var * dt
                while len(self._g) > 2 and self._g[1][0] < t_ns - self._keep_ns:
                    self._g.popleft()
                return
        self._g.append((t_ns, 0.0, gz))

    def _integral_at(self, t_ns: int) -> float | None:
        """The gyro integral at ``t_ns`` (None: the ring does not reach it). Past the newest
        sample its rate is held for up to ``max_gap_s`` (as the next sample's segment will)."""
        if not self._g or t_ns < self._g[0][0] or t_ns > self._g[-1][0] + self._max_gap_ns:
            return None
        for ts, g, r in reversed(self._g):
            if ts <= t_ns:
                return g + r * (t_ns - ts) / NS
        return None  # unreachable: t_ns ≥ the first stamp

    def add_hf(self, t_ns: int, theta: float, theta_var: float) -> tuple[float, float] | None:
        """A HF heading ``theta`` [rad] (variance ``theta_var`` [rad²]) at ``t_ns``. Returns a
        bias measurement ``(b̂ [rad/s], variance [rad²/s²])`` when one is due, else None."""
        if not (math.isfinite(theta) and math.isfinite(theta_var) and theta_var >= 0):
            return None
        g = self._integral_at(t_ns)
        if g is None:
            return None
        if self._hf:
            t_prev, _, th_prev, _ = self._hf[-1]
            if t_ns <= t_prev:
                return None
            if t_ns - t_prev > self.window_ns:  # a long HF gap: the ring no longer spans it
                self._hf.clear()
                self._last_emit = None
            else:  # unwrap against the previous heading
                theta = th_prev + math.remainder(theta - th_prev, math.tau)
        self._hf.append((t_ns, g, theta, theta_var))
        # The oldest kept state is the newest one stamped ≤ t − W.
        while len(self._hf) > 2 and self._hf[1][0] <= t_ns - self.window_ns:
            self._hf.popleft()
        t_a, g_a, th_a, var_a = self._hf[0]
        if t_ns - t_a < self.window_ns:
            return None
        if self._last_emit is not None and t_ns - self._last_emit < self._period_ns:
            return None
        span = (t_ns - t_a) / NS
        b = ((g - g_a) - (theta - th_a)) / span
        var = (var_a + theta_var + self._g_var * span) / span**2 + self._wander_var
        self._last_emit = t_ns
        return b, var * _PER_WINDOW
