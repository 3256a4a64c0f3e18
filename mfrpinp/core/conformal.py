"""Split-conformal and adaptive-conformal (ACI) calibration of σ (paper §III-C, DESIGN §2).

Score of one (estimate, truth) pair — the *joint box* score

    s = max_j |y_j − μ_j| / σ_j        (θ residual wrapped to (−π, π])

with σ the model's raw (uncalibrated) standard deviation. ``q̂`` is the k-th smallest score of
the most recent window of n out-of-sample scores, ``k = ⌈(n+1)(1−α)⌉`` (the finite-sample rank
of split conformal; a plain ``quantile(1−α)`` under-covers for small n). The published interval
is ``μ ± q̂·σ`` in every dimension at once, so its joint coverage is ≥ 1−α under
exchangeability. We chose the joint box (one q̂ for all six states) because inference publishes
one q̂; per-dimension coverage is reported alongside.

ACI (Gibbs & Candès 2021) tracks coverage through non-stationarity: after each pair,
``α_{t+1} = α_t + γ (α − err_t)`` where ``err_t = 1`` when the truth fell outside the interval
made with ``α_t``; q̂ is then the rank for ``α_t``. When ``α_t ≤ 0`` the rank exceeds n and the
largest score in the window is used (an "infinite" interval would be useless to a robot).

Pure numpy, no I/O.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from mfrpinp.core.physics import wrap_angle

THETA = 2  # index of θ in the 6-state


def sidak_z(alpha: float, dims: int = 6) -> float:
    """Per-dimension Gaussian z for a joint box of coverage ``1 − α`` over ``dims`` independent
    dimensions (Šidák): ``Φ⁻¹(1 − (1 − (1 − α)^{1/d}) / 2)``."""
    from statistics import NormalDist

    per = (1 - alpha) ** (1 / dims)
    return NormalDist().inv_cdf(1 - (1 - per) / 2)


def residuals(y: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """``y − μ`` with the θ component wrapped. ``[..., 6]``."""
    r = np.asarray(y, dtype=float) - np.asarray(mu, dtype=float)
    r[..., THETA] = wrap_angle(r[..., THETA])
    return r


def joint_scores(y: np.ndarray, mu: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Joint-box scores ``[...]`` for ``y, μ, σ`` of shape ``[..., 6]`` (σ > 0)."""
    return np.max(np.abs(residuals(y, mu)) / np.asarray(sigma, dtype=float), axis=-1)


def conformal_rank(n: int, alpha: float) -> int:
    """The finite-sample rank ``k = ⌈(n+1)(1−α)⌉`` (1-based; may exceed n)."""
    # The tiny epsilon keeps exact products like (19+1)*0.95 = 19 from rounding up to 20.
    return math.ceil((n + 1) * (1.0 - alpha) - 1e-9)


def split_conformal_quantile(scores: np.ndarray, alpha: float) -> float:
    """``q̂`` = the k-th smallest score, ``k = ⌈(n+1)(1−α)⌉``.

    Raises:
        ValueError: when n is too small for level α (k > n): more scores are needed.
    """
    s = np.sort(np.asarray(scores, dtype=float))
    k = conformal_rank(len(s), alpha)
    if k > len(s) or k < 1:
        raise ValueError(f"{len(s)} scores are too few for alpha={alpha} (rank {k})")
    return float(s[k - 1])


@dataclass(frozen=True)
class CalibrationState:
    """What the calibrator publishes."""

    q_hat: float
    alpha: float  # the target miscoverage
    alpha_t: float  # the level used now (== alpha in split mode)
    n: int  # scores in the window
    coverage_joint: float | None  # over the recent pairs, with the q̂ in force at the time
    coverage_per_state: tuple[float, ...] | None


class ConformalCalibrator:
    """Sliding-window split conformal, optionally with ACI.

    Feed out-of-sample pairs with :meth:`add` (truth ``y``, mean ``μ``, raw ``σ``); read
    :meth:`state`. Coverage is measured with the q̂ in force *before* each pair was added, i.e.
    as a user of the published interval experienced it.
    """

    def __init__(
        self,
        alpha: float = 0.1,
        window: int = 500,
        mode: str = "split",
        gamma: float = 0.005,
        coverage_window: int = 500,
    ) -> None:
        if not 0.0 < alpha < 1.0:
            raise ValueError("alpha must be in (0, 1)")
        if mode not in ("split", "aci"):
            raise ValueError("mode must be 'split' or 'aci'")
        self.alpha, self.mode, self.gamma = alpha, mode, gamma
        self.alpha_t = alpha
        self._scores: deque[float] = deque(maxlen=window)
        self._covered: deque[bool] = deque(maxlen=coverage_window)
        self._covered_dims: deque[np.ndarray] = deque(maxlen=coverage_window)
        self._q: float | None = None

    @property
    def min_scores(self) -> int:
        """Smallest window for which the rank ⌈(n+1)(1−α)⌉ ≤ n."""
        return math.ceil(1.0 / self.alpha - 1e-9) - 1

    def q_hat(self) -> float | None:
        return self._q

    def add(self, y: np.ndarray, mu: np.ndarray, sigma: np.ndarray) -> None:
        """One out-of-sample pair: ``y, μ, σ`` are ``[6]`` (σ the raw std, > 0)."""
        r = np.abs(residuals(y, mu))
        sigma = np.asarray(sigma, dtype=float)
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(sigma)) and np.all(sigma > 0)):
            raise ValueError("pair must be finite with sigma > 0")
        score = float(np.max(r / sigma))
        if self._q is not None:
            covered = score <= self._q
            self._covered.append(covered)
            self._covered_dims.append(r <= self._q * sigma)
            if self.mode == "aci":
                self.alpha_t += self.gamma * (self.alpha - (0.0 if covered else 1.0))
        self._scores.append(score)
        self._q = self._quantile()

    def _quantile(self) -> float | None:
        n = len(self._scores)
        if n < self.min_scores:
            return None
        a = min(max(self.alpha_t, 1e-6), 1.0 - 1e-6)
        k = conformal_rank(n, a)
        s = np.sort(np.fromiter(self._scores, dtype=float, count=n))
        return float(s[min(k, n) - 1])

    def state(self) -> CalibrationState | None:
        if self._q is None:
            return None
        cov = float(np.mean(self._covered)) if self._covered else None
        dims = (
            tuple(float(v) for v in np.mean(np.stack(self._covered_dims), axis=0))
            if self._covered_dims
            else None
        )
        return CalibrationState(self._q, self.alpha, self.alpha_t, len(self._scores), cov, dims)
