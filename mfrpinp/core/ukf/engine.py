"""Generic unscented Kalman filter engine (pure numpy, no I/O).

Conventions (compatible with FilterPy's ``UnscentedKalmanFilter`` so it can serve as an oracle):

* Merwe scaled sigma points: ``λ = α²(n+κ) − n``, ``χ₀ = x``, ``χ_i = x ± col_i(√((n+λ)P))``
  (Cholesky), ``Wm₀ = λ/(n+λ)``, ``Wc₀ = Wm₀ + 1 − α² + β``, ``W_i = 1/(2(n+λ))``.
* Process noise is a **rate**: ``predict(dt)`` adds ``Q_rate · dt`` (pass ``Q=`` for an absolute
  matrix instead).
* The sigma points for an update are drawn from the current ``(x, P)`` (after ``predict`` that is
  the prior, exactly as FilterPy re-draws them).
* Covariance update ``P ← P − K S Kᵀ`` with ``S = Pzz + R`` (robot_localization issue #711 drops
  ``R`` here; we do not).
* ``P`` is symmetrised after every step and checked with a Cholesky factorisation. If it is not
  positive definite it is repaired by clipping its eigenvalues to ``eig_floor`` (and
  ``pd_repairs`` is incremented), or :class:`CovarianceError` is raised with
  ``pd_policy="raise"``. Non-finite results always raise :class:`CovarianceError`; the engine
  never leaves NaN in ``x`` or ``P`` (the state is rolled back before raising).

Angles. ``mean_fn(sigmas [N, d], Wm [N]) -> [d]``, ``residual_fn(a [..., d], b [d]) -> [..., d]``
and ``add_fn(x [..., d], dx [..., d]) -> [..., d]`` are pluggable for the state and per update
for the measurement. :func:`angle_mean_fn` computes the mean of angle components *relative to a
reference sigma point with wrapped deviations* (``θ̄ = wrap(θ_ref + Σ W_i wrap(θ_i − θ_ref))``).
Because ``Σ W_i = 1`` this equals the ordinary weighted mean whenever nothing wraps, it is exact
(no shrinkage), and it stays correct for *any* weights, including the large negative central
weight of α = 1e-3 — where the popular ``atan2(Σ W sin θ, Σ W cos θ)`` can point the opposite way
once the resultant ``Σ W e^{iθ}`` turns negative. The reference is the transformed *central*
sigma point, so it is valid while every sigma point lies within π of it, i.e. while
``√((n+λ) P_θθ) < π``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from mfrpinp.core.geometry import wrap_angle

MeanFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
ResidualFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
AddFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


class CovarianceError(FloatingPointError):
    """A covariance (or the state) became non-finite, or not positive definite under 'raise'."""


# --------------------------------------------------------------------------- angle helpers


def _linear_mean(sigmas: np.ndarray, Wm: np.ndarray) -> np.ndarray:
    ref = sigmas[0]
    return ref + Wm @ (sigmas - ref)


def angle_mean_fn(angle_idx: Sequence[int], ref: int = 0) -> MeanFn:
    """Weighted mean that treats components ``angle_idx`` as angles [rad], wrapped to (−π, π].

    Angles are averaged as ``wrap(θ_ref + Σ_i W_i · wrap(θ_i − θ_ref))`` with ``θ_ref`` taken
    from sigma point ``ref`` (the central one, index 0); other components are ``Σ W_i s_i``.
    Correct across ±π for any sign of the weights (see the module docstring).
    """
    idx = np.asarray(list(angle_idx), dtype=int)

    def mean_fn(sigmas: np.ndarray, Wm: np.ndarray) -> np.ndarray:
        r = sigmas[ref]
        m = r + Wm @ (sigmas - r)  # = Σ W_i χ_i, with less cancellation error
        if idx.size:
            m[idx] = wrap_angle(r[idx] + Wm @ wrap_angle(sigmas[:, idx] - r[idx]))
        return m

    return mean_fn


def angle_residual_fn(angle_idx: Sequence[int]) -> ResidualFn:
    """``a − b`` with components ``angle_idx`` wrapped to (−π, π]; broadcasts over rows of a."""
    idx = np.asarray(list(angle_idx), dtype=int)

    def residual_fn(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        d = np.subtract(a, b)
        if idx.size:
            d[..., idx] = wrap_angle(d[..., idx])
        return d

    return residual_fn


def angle_add_fn(angle_idx: Sequence[int]) -> AddFn:
    """``x + dx`` with components ``angle_idx`` wrapped to (−π, π]."""
    idx = np.asarray(list(angle_idx), dtype=int)

    def add_fn(x: np.ndarray, dx: np.ndarray) -> np.ndarray:
        s = np.add(x, dx)
        if idx.size:
            s[..., idx] = wrap_angle(s[..., idx])
        return s

    return add_fn


# --------------------------------------------------------------------------- covariance hygiene


def ensure_pd(
    P: np.ndarray, eig_floor: float = 1e-12, policy: Literal["repair", "raise"] = "repair"
) -> tuple[np.ndarray, bool]:
    """Symmetrise ``P`` [n, n] and make sure it is positive definite.

    Returns ``(P, repaired)``. A non-PD matrix is rebuilt from its eigen-decomposition with the
    eigenvalues clipped to ``max(eig_floor, 1e-15·λ_max)`` (``policy="repair"``) or
    :class:`CovarianceError` is raised (``policy="raise"``). Non-finite input always raises.
    """
    if not np.all(np.isfinite(P)):
        raise CovarianceError("covariance contains NaN or Inf")
    P = 0.5 * (P + P.T)
    try:
        np.linalg.cholesky(P)
        return P, False
    except np.linalg.LinAlgError:
        if policy == "raise":
            w = np.linalg.eigvalsh(P)
            raise CovarianceError(
                f"covariance is not positive definite (min eigenvalue {w.min():.3e})"
            ) from None
    w, V = np.linalg.eigh(P)
    floor = max(eig_floor, 1e-15 * float(np.max(np.abs(w))))
    P = (V * np.maximum(w, floor)) @ V.T
    return 0.5 * (P + P.T), True


# --------------------------------------------------------------------------- sigma points


class MerweScaledSigmaPoints:
    """Van der Merwe's scaled sigma points for an ``n``-dimensional state.

    Attributes:
        Wm, Wc: weights ``[2n+1]`` for the mean and the covariance (``Wm`` sums to 1).
        lambda_: ``α²(n+κ) − n``.
    """

    def __init__(self, n: int, alpha: float = 1e-3, beta: float = 2.0, kappa: float = 0.0):
        if n < 1:
            raise ValueError("n must be >= 1")
        self.n, self.alpha, self.beta, self.kappa = int(n), float(alpha), float(beta), float(kappa)
        self.lambda_ = self.alpha**2 * (self.n + self.kappa) - self.n
        c = self.n + self.lambda_
        if not c > 0:
            raise ValueError(f"alpha^2 (n + kappa) = {c} must be > 0")
        self.Wm = np.full(2 * self.n + 1, 0.5 / c)
        self.Wc = self.Wm.copy()
        self.Wm[0] = self.lambda_ / c
        self.Wc[0] = self.lambda_ / c + (1.0 - self.alpha**2 + self.beta)

    @property
    def num_sigmas(self) -> int:
        return 2 * self.n + 1

    def sigma_points(self, x: np.ndarray, P: np.ndarray, add_fn: AddFn | None = None) -> np.ndarray:
        """Sigma points ``[2n+1, n]`` of mean ``x`` [n] and covariance ``P`` [n, n] (must be PD)."""
        add = np.add if add_fn is None else add_fn
        try:
            L = np.linalg.cholesky((self.n + self.lambda_) * P)
        except np.linalg.LinAlgError:
            raise CovarianceError("sigma points need a positive definite covariance") from None
        offsets = np.concatenate([L.T, -L.T])  # row k: +col k of L, then −col k
        sig = np.empty((self.num_sigmas, self.n))
        sig[0] = x
        sig[1:] = add(np.broadcast_to(x, offsets.shape).copy(), offsets)
        return sig


def unscented_transform(
    sigmas: np.ndarray,
    Wm: np.ndarray,
    Wc: np.ndarray,
    noise_cov: np.ndarray | None = None,
    mean_fn: MeanFn | None = None,
    residual_fn: ResidualFn | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Mean ``[d]`` and covariance ``[d, d]`` of transformed sigma points ``[N, d]``.

    The default mean is ``χ₀ + Σ W_i (χ_i − χ₀)`` — equal to ``Σ W_i χ_i`` since ``Σ W_i = 1``,
    but without the cancellation error of huge ± weights (α = 1e-3) times large values.
    """
    m = _linear_mean(sigmas, Wm) if mean_fn is None else mean_fn(sigmas, Wm)
    r = sigmas - m if residual_fn is None else residual_fn(sigmas, m)
    C = (r.T * Wc) @ r
    if noise_cov is not None:
        C = C + noise_cov
    return m, 0.5 * (C + C.T)


# --------------------------------------------------------------------------- the filter


@dataclass(frozen=True)
class UpdateResult:
    """Outcome of :meth:`UnscentedKalmanFilter.update`.

    Attributes:
        accepted: False when the gate rejected it (``x`` and ``P`` unchanged).
        mahalanobis_sq: ``yᵀ S⁻¹ y`` (dimensionless).
        innovation: ``y = residual_z(z, ẑ)`` [m].
        S: innovation covariance ``Pzz + R`` [m, m].
        K: Kalman gain [n, m] (None when rejected).
    """

    accepted: bool
    mahalanobis_sq: float
    innovation: np.ndarray
    S: np.ndarray
    K: np.ndarray | None


class UnscentedKalmanFilter:
    """Unscented Kalman filter with pluggable manifold operations (see module docstring).

    Args:
        dim_x: state dimension n.
        fx: process model ``fx(x [n], dt, **kw) -> [n]``, or with ``vectorized=True``
            ``fx(sigmas [N, n], dt, **kw) -> [N, n]``. ``dt`` in seconds.
        alpha, beta, kappa: Merwe scaled sigma-point parameters.
        Q_rate: process noise rate ``[n, n]`` (per second); ``predict(dt)`` adds ``Q_rate·dt``.
        x_mean_fn, x_residual_fn, x_add_fn: state manifold operations (default: Euclidean).
        vectorized: ``fx`` and measurement functions take and return whole sigma arrays.
        pd_policy: ``"repair"`` (eigenvalue clipping, counted in ``pd_repairs``) or ``"raise"``.
        eig_floor: smallest eigenvalue a repaired covariance gets.

    Attributes:
        x: mean ``[n]``; P: covariance ``[n, n]`` (symmetric PD). Set them directly to initialise.
        sigmas_f: the propagated sigma points ``[2n+1, n]`` of the last predict.
    """

    def __init__(
        self,
        dim_x: int,
        fx: Callable[..., np.ndarray],
        *,
        alpha: float = 1e-3,
        beta: float = 2.0,
        kappa: float = 0.0,
        Q_rate: np.ndarray | None = None,
        x_mean_fn: MeanFn | None = None,
        x_residual_fn: ResidualFn | None = None,
        x_add_fn: AddFn | None = None,
        vectorized: bool = False,
        pd_policy: Literal["repair", "raise"] = "repair",
        eig_floor: float = 1e-12,
    ) -> None:
        if pd_policy not in ("repair", "raise"):
            raise ValueError("pd_policy must be 'repair' or 'raise'")
        self.n = int(dim_x)
        self.points = MerweScaledSigmaPoints(self.n, alpha, beta, kappa)
        self.fx = fx
        self.Q_rate = np.zeros((self.n, self.n)) if Q_rate is None else np.asarray(Q_rate, float)
        self.x_mean_fn = x_mean_fn
        self.x_residual_fn = x_residual_fn or np.subtract
        self.x_add_fn = x_add_fn or np.add
        self.vectorized = vectorized
        self.pd_policy: Literal["repair", "raise"] = pd_policy
        self.eig_floor = eig_floor
        self.x = np.zeros(self.n)
        self.P = np.eye(self.n)
        self.sigmas_f = np.zeros((self.points.num_sigmas, self.n))
        self.pd_repairs = 0

    @property
    def Wm(self) -> np.ndarray:
        return self.points.Wm

    @property
    def Wc(self) -> np.ndarray:
        return self.points.Wc

    def _apply(self, fn: Callable[..., np.ndarray], sigmas: np.ndarray, *a: Any, **kw: Any):
        if self.vectorized:
            return np.asarray(fn(sigmas, *a, **kw), dtype=float)
        return np.atleast_2d(np.array([np.asarray(fn(s, *a, **kw), float) for s in sigmas]))

    def _commit(self, x: np.ndarray, P: np.ndarray) -> None:
        if not np.all(np.isfinite(x)):
            raise CovarianceError("state became non-finite; step discarded")
        P, repaired = ensure_pd(P, self.eig_floor, self.pd_policy)
        self.pd_repairs += int(repaired)
        self.x, self.P = x, P

    def sigma_points(self) -> np.ndarray:
        """Sigma points ``[2n+1, n]`` of the current ``(x, P)``.

        A ``P`` that was set from outside and is not PD is repaired first (or raises, per
        ``pd_policy``).
        """
        try:
            return self.points.sigma_points(self.x, self.P, self.x_add_fn)
        except CovarianceError:
            P, repaired = ensure_pd(self.P, self.eig_floor, self.pd_policy)
            self.pd_repairs += int(repaired)
            self.P = P
            return self.points.sigma_points(self.x, self.P, self.x_add_fn)

    def predict(
        self,
        dt: float,
        *,
        Q: np.ndarray | None = None,
        fx: Callable[..., np.ndarray] | None = None,
        **fx_args: Any,
    ) -> None:
        """Propagate ``(x, P)`` by ``dt`` seconds; adds ``Q`` if given, else ``Q_rate · dt``."""
        fx = fx or self.fx
        sig = self._apply(fx, self.sigma_points(), dt, **fx_args)
        noise = self.Q_rate * dt if Q is None else np.asarray(Q, float)
        x, P = unscented_transform(sig, self.Wm, self.Wc, noise, self.x_mean_fn, self.x_residual_fn)
        self._commit(x, P)
        self.sigmas_f = sig

    def update(
        self,
        z: np.ndarray,
        R: np.ndarray,
        hx: Callable[..., np.ndarray],
        *,
        z_mean_fn: MeanFn | None = None,
        z_residual_fn: ResidualFn | None = None,
        gate: float | None = None,
        **hx_args: Any,
    ) -> UpdateResult:
        """Fuse measurement ``z`` [m] with noise ``R`` [m, m] through ``hx(x [n]) -> [m]``.

        ``gate``: maximum Mahalanobis distance ``sqrt(yᵀ S⁻¹ y)`` (in sigmas); beyond it the
        measurement is rejected and ``(x, P)`` are left unchanged. ``None`` disables gating.
        """
        z = np.atleast_1d(np.asarray(z, float))
        R = np.atleast_2d(np.asarray(R, float))
        res_z = z_residual_fn or np.subtract
        sig_x = self.sigma_points()
        sig_z = self._apply(hx, sig_x, **hx_args)
        zp, S = unscented_transform(sig_z, self.Wm, self.Wc, R, z_mean_fn, res_z)
        dx = self.x_residual_fn(sig_x, self.x)
        dz = res_z(sig_z, zp)
        Pxz = (dx.T * self.Wc) @ dz
        y = res_z(z, zp)
        # S = Pzz + R ⪰ R in exact arithmetic; a negative central weight can still leave Pzz
        # indefinite enough to break that, so S gets the same PD hygiene as P.
        S, repaired = ensure_pd(S, self.eig_floor, self.pd_policy)
        self.pd_repairs += int(repaired)
        try:
            Sinv_y = np.linalg.solve(S, y)
            K = np.linalg.solve(S, Pxz.T).T  # S is symmetric
        except np.linalg.LinAlgError:
            raise CovarianceError("innovation covariance S is singular") from None
        d2 = float(y @ Sinv_y)
        if not np.isfinite(d2):
            raise CovarianceError("non-finite Mahalanobis distance")
        if gate is not None and d2 > gate * gate:
            return UpdateResult(False, d2, y, S, None)
        self._commit(self.x_add_fn(self.x, K @ y), self.P - K @ S @ K.T)
        return UpdateResult(True, d2, y, S, K)
