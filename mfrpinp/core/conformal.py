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
One fixed γ cannot both track a change and hold a 200-step rolling coverage: Gibbs & Candès
bound the long-run miscoverage error by ``(max(α₁, 1−α₁) + γ)/(γT)``, which for T = 200 and
a 0.05 tolerance needs γ ≥ 0.1 — so large a step that q̂ jumps at every miss (the default
0.005 gives a vacuous bound of ~1 over 200 steps).

DtACI (Gibbs & Candès 2022, "Conformal inference for online prediction with arbitrary
distribution shifts", Alg. 1) runs one ACI expert per γ in a grid and mixes their levels with
exponential weights on the pinball loss of each expert's level against ``β_t``, the level at
which the new score sits in the window: the mixture follows the best step size for the shift
at hand. We use the deterministic mixture ``α_t = Σ p_i α_t^i``, η and σ from the paper's
choice for an interval of ``window`` steps. That is mode ``"dtaci"``, the eval's ACI comparator.

Pure numpy, no I/O.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from mfrpinp.core.geometry import wrap_angle

THETA = 2  # index of θ in the 6-state
# DtACI's grid of ACI step sizes: from the slow default to one that can hold a 200-step target.
DTACI_GAMMAS = (0.001, 0.002, 0.004, 0.008, 0.016, 0.032, 0.064, 0.128)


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
        gammas: tuple[float, ...] = DTACI_GAMMAS,
    ) -> None:
        if not 0.0 < alpha < 1.0:
            raise ValueError("alpha must be in (0, 1)")
        if mode not in ("split", "aci", "dtaci"):
            raise ValueError("mode must be 'split', 'aci' or 'dtaci'")
        if mode == "dtaci" and (not gammas or min(gammas) <= 0):
            raise ValueError("dtaci needs at least one step size, all > 0")
        self.alpha, self.mode, self.gamma = alpha, mode, gamma
        self.alpha_t = alpha
        # DtACI experts: one level per step size, with weights (Gibbs & Candès 2022).
        self._gammas = np.asarray(gammas, dtype=float)
        self._alphas = np.full(self._gammas.size, alpha)
        self._w = np.ones(self._gammas.size)
        k, interval = self._gammas.size, float(window)
        self._sigma = 1.0 / (2.0 * interval)
        self._eta = math.sqrt(3.0 / interval) * math.sqrt(
            (math.log(k * interval) + 2.0)
            / ((1 - alpha) ** 2 * alpha**3 + alpha**2 * (1 - alpha) ** 3)
        )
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

    def seed(self, scores: np.ndarray) -> None:
        """Fill the window with earlier out-of-sample scores (e.g. a calibration split's),
        without counting them as coverage or moving the adaptive level."""
        for s in np.asarray(scores, dtype=float).ravel():
            if not math.isfinite(s) or s < 0:
                raise ValueError("scores must be finite and >= 0")
            self._scores.append(float(s))
        self._q = self._quantile()

    def add(self, y: np.ndarray, mu: np.ndarray, sigma: np.ndarray) -> None:
        """One out-of-sample pair: ``y, μ, σ`` are ``[6]`` (σ the raw std, > 0)."""
        r = np.abs(residuals(y, mu))
        sigma = np.asarray(sigma, dtype=float)
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(sigma)) and np.all(sigma > 0)):
            raise ValueError("pair must be finite with sigma > 0")
        score = float(np.max(r / sigma))
        if self._q is not None:
            # Not stats.covered_rows: pairs come one at a time, each judged against the q̂ in
            # force when it arrived and by its score, the same test ACI's update makes.
            covered = score <= self._q
            self._covered.append(covered)
            self._covered_dims.append(r <= self._q * sigma)
            if self.mode == "aci":
                self.alpha_t += self.gamma * (self.alpha - (0.0 if covered else 1.0))
            elif self.mode == "dtaci":
                self._dtaci(score)
        self._scores.append(score)
        self._q = self._quantile()

    def _dtaci(self, score: float) -> None:
        """One DtACI round for the new ``score`` (before it joins the window)."""
        s = np.sort(np.fromiter(self._scores, dtype=float, count=len(self._scores)))
        n = s.size
        # β_t: the largest level whose interval still covers the score.
        beta = float(np.count_nonzero(s >= score)) / (n + 1)
        d = beta - self._alphas
        loss = self.alpha * d - np.minimum(0.0, d)  # pinball loss of each expert's level
        w = self._w * np.exp(-self._eta * (loss - loss.min()))  # shifted: no underflow
        w = w / w.sum()
        self._w = (1.0 - self._sigma) * w + self._sigma / w.size
        missed = np.array([score > self._rank_score(s, a) for a in self._alphas], dtype=float)
        self._alphas = self._alphas + self._gammas * (self.alpha - missed)
        self.alpha_t = float(np.dot(self._w / self._w.sum(), self._alphas))

    @staticmethod
    def _rank_score(s: np.ndarray, a: float) -> float:
        """The window's conformal quantile at level ``a`` (sorted scores ``s``)."""
        a = min(max(a, 1e-6), 1.0 - 1e-6)
        return float(s[min(conformal_rank(s.size, a), s.size) - 1])

    def _quantile(self) -> float | None:
        n = len(self._scores)
        if n < self.min_scores:
            return None
        s = np.sort(np.fromiter(self._scores, dtype=float, count=n))
        return self._rank_score(s, self.alpha_t)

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


# -- by horizon into a recursion ----------------------------------------------------------------
#
# Inside an HF denial the band is the filter's propagated σ times q̂. One q̂ for every horizon
# assumes the propagated P has the right *growth*; where it has not (a velocity error that
# grows faster than the random walk in Q, a slip that the filter takes for noise), a q̂ fitted
# on all steps at once over-covers one horizon and under-covers another. So q̂ is fitted per
# horizon bin — the time since the last HF state (``hf_age_s``, what the robot knows when it
# publishes) — on the scores of denials the calibrator ran itself, with HF withheld.


def horizon_bins(horizon_s: np.ndarray, edges: tuple[float, ...]) -> np.ndarray:
    """``[K]`` bin index of each horizon [s]: bin ``b`` holds ``edges[b] ≤ h < edges[b+1]``
    (the last bin is open). ``edges`` start at 0 and increase; a negative horizon is bin 0."""
    b = np.searchsorted(np.asarray(edges, dtype=float), np.asarray(horizon_s, float), "right") - 1
    return np.clip(b, 0, len(edges) - 1)


def fill_bins(q: list[float | None]) -> tuple[float, ...] | None:
    """Per-bin q̂s with the empty bins filled: from the nearest calibrated shorter horizon (the
    propagated P carries the growth beyond it), before the first calibrated bin from that one.
    None when no bin is calibrated."""
    known = [v for v in q if v is not None]
    if not known:
        return None
    out, last = [], known[0]
    for v in q:
        last = v if v is not None else last
        out.append(float(last))
    return tuple(out)


def horizon_quantiles(
    scores: np.ndarray, horizon_s: np.ndarray, edges: tuple[float, ...], alpha: float
) -> tuple[float, ...] | None:
    """Split-conformal q̂ per horizon bin (:func:`fill_bins` for bins with too few scores).

    ``scores`` / ``horizon_s``: ``[K]`` joint-box scores on the propagated σ and their
    horizons [s]. None when no bin has enough scores for level α."""
    scores, b = np.asarray(scores, float), horizon_bins(horizon_s, edges)
    q: list[float | None] = []
    for k in range(len(edges)):
        s = scores[b == k]
        q.append(split_conformal_quantile(s, alpha) if conformal_rank(s.size, alpha) <= s.size
                 else None)  # fmt: skip
    return fill_bins(q)


class HorizonCalibrator:
    """Sliding-window split conformal per horizon bin, fed with whole denials' scores.

    Each bin keeps its newest ``window`` scores, so a long denial does not push the short
    horizons' scores out. :meth:`q_hats` returns the per-bin q̂s (:func:`fill_bins`)."""

    def __init__(self, alpha: float, edges: tuple[float, ...], window: int = 500) -> None:
        if not 0.0 < alpha < 1.0:
            raise ValueError("alpha must be in (0, 1)")
        e = tuple(float(v) for v in edges)
        if not e or e[0] != 0.0 or any(b <= a for a, b in zip(e, e[1:], strict=False)):
            raise ValueError("horizon edges must start at 0 and increase")
        self.alpha, self.edges = alpha, e
        self._w: list[deque[float]] = [deque(maxlen=window) for _ in e]

    def add(self, horizon_s: np.ndarray, scores: np.ndarray) -> int:
        """Add ``[K]`` scores at their horizons [s]; non-finite or negative ones are skipped.
        Returns how many were added."""
        h, s = np.asarray(horizon_s, float).ravel(), np.asarray(scores, float).ravel()
        if h.shape != s.shape:
            raise ValueError("horizons and scores must have the same length")
        ok = np.isfinite(h) & np.isfinite(s) & (s >= 0)
        for b, v in zip(horizon_bins(h[ok], self.edges), s[ok], strict=True):
            self._w[int(b)].append(float(v))
        return int(ok.sum())

    def counts(self) -> tuple[int, ...]:
        return tuple(len(w) for w in self._w)

    def q_hats(self) -> tuple[float, ...] | None:
        q: list[float | None] = []
        for w in self._w:
            n = len(w)
            q.append(split_conformal_quantile(np.fromiter(w, float, n), self.alpha)
                     if n and conformal_rank(n, self.alpha) <= n else None)  # fmt: skip
        return fill_bins(q)
