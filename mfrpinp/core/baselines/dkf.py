"""The paper's comparator: a transformer-based deep Kalman filter (DKF, paper §IV, Goel 2024).

Two decoder-only (causally masked) transformers model the two halves of a linear Kalman filter,
and a Kalman update sits on top; everything is differentiable and trained end to end.

Notation: ``B`` batch, ``N`` context transitions (``ModelConfig.context_len``), ``T = N + 1``
tokens, ``S = 6`` state, ``M = 3`` measurement, ``D = DkfConfig.d_model``.

Inputs are the project's one feature builder's :class:`~mfrpinp.core.features.Samples` (the
same samples, anchors and labels MFR-PINP trains on), so the comparison is on equal data. The
state is the body-frame *increment* from the anchor ``x̂_k`` (:func:`~mfrpinp.core.increments.
to_increment`); inside the filter it is divided by ``s = FeatureStats.out_scale`` (the g2 prior's
RMS one-step error per state) so that all six components are O(1).

Tokens (one per time step, oldest first, all standardised with the shared ``FeatureStats``):

* context transition ``j`` (``N`` tokens): ``[ctx_x (4), ctx_lf (6), observed increment −
  g1 increment (6), 1]`` — the wheel input and its timing, the kinematic step and what the
  robot actually did (the first half of ``ctx_res``);
* the target step (last token): ``[tgt_x (4), prior_g1 (6), 0 (6), 0]`` — the input ``u_k`` and
  query ``Δk``, the kinematic step, and no outcome (it is what is being predicted).

The DKF sees no g2 quantity (forces, g2 prior or g2 residuals): it is the purely data-driven
comparator of the paper; its only physics is the g1 kinematic step that is also one of its
input features (and the base its process model corrects, as MFR-PINP's LF NP does).

Filter, for each sample (``P_k = 0``: the anchor is taken as known, as MFR-PINP does):

* **process model** (transformer 1, last position): ``x⁻ = g1/s + δ`` and ``Q = L_Q L_Qᵀ``
  with ``L_Q`` lower triangular, diagonal ``f + softplus(·)`` (``f = DkfConfig.cov_floor``);
  ``P⁻ = Q``;
* **measurement model** (transformer 2, last position): ``H [M, S]``, offset ``b [M]`` and
  ``R = L_R L_Rᵀ`` for the measurement ``z = [vx_b, vy_b, θ̇]`` of the wheel kinematics at the
  newest encoder sample ``u_k`` (the low-fidelity measurement the LF-only UKF fuses too; the
  encoder sample stamped ``t_{k+1}`` is future data and is never used);
* **update**: ``S = H P⁻ Hᵀ + R``, ``K = P⁻ Hᵀ S⁻¹``, ``x⁺ = x⁻ + K (z − H x⁻ − b)``, and the
  Joseph form ``P⁺ = (I − K H) P⁻ (I − K H)ᵀ + K R Kᵀ``, PSD by construction (a sum of two
  congruences of PSD matrices; ``(I − KH)P⁻`` would not be, in float32).

Loss: the full-covariance Gaussian NLL of the label under ``N(x⁺, P⁺)`` in scaled units,
averaged over the batch (the likelihood a Kalman filter assigns to the truth). Reported metrics
use the diagonal of ``P⁺`` (the paper's per-state NLL, as for MFR-PINP).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional

from mfrpinp.config import DkfConfig, ModelConfig, TrainConfig
from mfrpinp.core.feature_stats import FeatureStats
from mfrpinp.core.features import STATE_DIM, X_DIM, Samples
from mfrpinp.core.model.batch import Batch
from mfrpinp.core.model.inference import predictor
from mfrpinp.core.model.loop import TrainingLoop, seeded_model

MEAS_DIM = 3  # z = g1's [vx_b, vy_b, θ̇] at u_k
MEAS_IDX = (3, 4, 5)  # the increment components z measures (for H's initialisation)
TOKEN_DIM = X_DIM + 2 * STATE_DIM + 1
LOG_2PI = math.log(2 * math.pi)


def _n_tril(n: int) -> int:
    return n * (n + 1) // 2


class CausalTransformer(nn.Module):
    """Decoder-only transformer: token embedding + learned positions + causally masked blocks.

    ``forward(tokens [B, T, TOKEN_DIM]) -> [B, T, D]``; position ``t`` attends to ``≤ t`` only.
    """

    def __init__(self, cfg: DkfConfig, max_len: int) -> None:
        super().__init__()
        self.embed = nn.Linear(TOKEN_DIM, cfg.d_model)
        self.pos = nn.Parameter(torch.zeros(max_len, cfg.d_model))
        nn.init.normal_(self.pos, std=0.02)
        block = nn.TransformerEncoderLayer(
            cfg.d_model,
            cfg.heads,
            cfg.ff,
            dropout=0.0,  # deterministic for a given seed; the budget is too short to overfit
            batch_first=True,
            norm_first=True,
        )
        self.blocks = nn.TransformerEncoder(block, cfg.layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(cfg.d_model)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        T = tokens.shape[1]
        h = self.embed(tokens) + self.pos[:T]
        mask = nn.Transformer.generate_square_subsequent_mask(T, dtype=h.dtype)
        return self.norm(self.blocks(h, mask=mask, is_causal=True))


def _tril(raw: torch.Tensor, n: int, floor: float) -> torch.Tensor:
    """Lower-triangular ``[B, n, n]`` from ``raw [B, n(n+1)/2]``; diagonal ``floor+softplus``."""
    B = raw.shape[0]
    L = raw.new_zeros(B, n, n)
    r, c = torch.tril_indices(n, n)
    L[:, r, c] = raw
    d = torch.arange(n)
    L[:, d, d] = floor + functional.softplus(L[:, d, d])
    return L


@dataclass
class DkfOutput:
    """One filter step in increment space, physical units (body frame of the anchor).

    ``prior_mean [B, 6]`` / ``prior_cov [B, 6, 6]`` (process model: x⁻, P⁻), ``mean`` /
    ``cov`` (after the Kalman update: x⁺, P⁺), ``gain [B, 6, 3]`` (K), ``H [B, 3, 6]`` and
    ``R [B, 3, 3]`` in scaled units.
    """

    prior_mean: torch.Tensor
    prior_cov: torch.Tensor
    mean: torch.Tensor
    cov: torch.Tensor
    gain: torch.Tensor
    H: torch.Tensor
    R: torch.Tensor

    @property
    def mu(self) -> torch.Tensor:
        """``[B, 6]`` the filter's estimate x⁺ (:class:`~mfrpinp.core.model.interface.OneStep`)."""
        return self.mean

    @property
    def sigma(self) -> torch.Tensor:
        """``[B, 6]`` √diag P⁺ (the per-state σ of the filter's covariance)."""
        return torch.sqrt(torch.diagonal(self.cov, dim1=-2, dim2=-1).clamp_min(0))

    def heads(self) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """The process model alone, before the Kalman update: ``"prior"`` (x⁻, √diag P⁻)."""
        sd = torch.sqrt(torch.diagonal(self.prior_cov, dim1=-2, dim2=-1).clamp_min(0))
        return {"prior": (self.prior_mean, sd)}


@dataclass
class DkfLoss:
    """One evaluation of the DKF's loss (:class:`~mfrpinp.core.model.interface.LossTerms`):
    ``loss`` the mean NLL; ``mahalanobis`` and ``logdet`` its two data terms (batch means)."""

    loss: torch.Tensor
    mahalanobis: torch.Tensor
    logdet: torch.Tensor

    def terms(self) -> dict[str, torch.Tensor]:
        return {"mahalanobis": self.mahalanobis, "logdet": self.logdet}


class DeepKalmanFilter(nn.Module):
    """Process transformer + measurement transformer + Kalman update (module docstring).

    Args:
        cfg: the ``dkf`` config section (sizes).
        context_len: ``N`` (``ModelConfig.context_len``: the same window as MFR-PINP).
        stats: the shared :class:`FeatureStats` of the training split (saved as buffers).
    """

    def __init__(self, cfg: DkfConfig, context_len: int, stats: FeatureStats) -> None:
        super().__init__()
        self.cfg, self.context_len = cfg, int(context_len)
        T = self.context_len + 1
        self.process = CausalTransformer(cfg, T)
        self.measure = CausalTransformer(cfg, T)
        self.process_head = nn.Linear(cfg.d_model, STATE_DIM + _n_tril(STATE_DIM))
        self.measure_head = nn.Linear(
            cfg.d_model, MEAS_DIM * STATE_DIM + MEAS_DIM + _n_tril(MEAS_DIM)
        )
        # Start H at the selection of the velocity components z measures, δ and b at 0: the
        # untrained filter is g1 corrected towards g1's own velocities (a sane starting point).
        with torch.no_grad():
            self.process_head.weight.mul_(0.1)
            self.process_head.bias.zero_()
            self.measure_head.weight.mul_(0.1)
            self.measure_head.bias.zero_()
        H0 = torch.zeros(MEAS_DIM, STATE_DIM)
        for i, j in enumerate(MEAS_IDX):
            H0[i, j] = 1.0
        self.register_buffer("H0", H0)
        for name, value in stats.to_dict().items():
            self.register_buffer(name, torch.tensor(value, dtype=torch.float32))

    def stats(self) -> FeatureStats:
        return FeatureStats.from_dict(
            {n: self._buffers[n].double().tolist() for n in FeatureStats.__dataclass_fields__}
        )

    def trainable(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def tokens(self, b: Batch | Mapping[str, torch.Tensor]) -> torch.Tensor:
        """``[B, N+1, TOKEN_DIM]`` standardised tokens (module docstring)."""
        b = Batch.of(b)
        xc = (b.ctx_x - self.x_mean) / self.x_std
        lc = (b.ctx_lf - self.lf_mean) / self.lf_std
        rc = (b.ctx_res[..., :STATE_DIM] - self.res_mean[:STATE_DIM]) / self.res_std[:STATE_DIM]
        ones = torch.ones_like(xc[..., :1])
        ctx = torch.cat([xc, lc, rc, ones], dim=-1)
        xt = (b.tgt_x - self.x_mean) / self.x_std
        lt = (b.prior_g1 - self.lf_mean) / self.lf_std
        tgt = torch.cat([xt, lt, torch.zeros_like(lt), torch.zeros_like(xt[..., :1])], dim=-1)
        return torch.cat([ctx, tgt.unsqueeze(1)], dim=1)

    def forward(self, b: Batch | Mapping[str, torch.Tensor]) -> DkfOutput:
        """One DKF step for every sample of ``b`` (never reads label)."""
        b = Batch.of(b)
        tok = self.tokens(b)
        B, f = tok.shape[0], self.cfg.cov_floor
        s = self.out_scale  # [6]
        hp = self.process_head(self.process(tok)[:, -1])
        x_prior = b.prior_g1 / s + hp[:, :STATE_DIM]  # scaled units
        Lq = _tril(hp[:, STATE_DIM:], STATE_DIM, f)
        P = Lq @ Lq.transpose(1, 2)
        hm = self.measure_head(self.measure(tok)[:, -1])
        n_h = MEAS_DIM * STATE_DIM
        H = self.H0 + hm[:, :n_h].reshape(B, MEAS_DIM, STATE_DIM)
        off = hm[:, n_h : n_h + MEAS_DIM]
        Lr = _tril(hm[:, n_h + MEAS_DIM :], MEAS_DIM, f)
        R = Lr @ Lr.transpose(1, 2)
        idx = list(MEAS_IDX)
        z = b.prior_g1[:, idx] / s[idx]
        S = H @ P @ H.transpose(1, 2) + R
        # K = P Hᵀ S⁻¹, via a solve with the symmetric S (Sᵀ = S): K = (S⁻¹ H P)ᵀ.
        K = torch.linalg.solve(S, H @ P).transpose(1, 2)
        innov = z - (H @ x_prior.unsqueeze(-1)).squeeze(-1) - off
        x_post = x_prior + (K @ innov.unsqueeze(-1)).squeeze(-1)
        I_KH = torch.eye(STATE_DIM, dtype=P.dtype) - K @ H
        P_post = I_KH @ P @ I_KH.transpose(1, 2) + K @ R @ K.transpose(1, 2)
        P_post = 0.5 * (P_post + P_post.transpose(1, 2))
        D = torch.diag_embed(s.expand(B, STATE_DIM))
        return DkfOutput(
            prior_mean=x_prior * s,
            prior_cov=D @ P @ D,
            mean=x_post * s,
            cov=D @ P_post @ D,
            gain=K,
            H=H,
            R=R,
        )

    def predict(self, b: Batch | Mapping[str, torch.Tensor]) -> DkfOutput:
        """The served one-step prediction (:class:`~mfrpinp.core.model.interface.StateModel`):
        the filter step, :meth:`forward`."""
        return self.forward(b)

    def loss(
        self,
        b: Batch | Mapping[str, torch.Tensor],
        generator: torch.Generator | None = None,
        b_low: Batch | Mapping[str, torch.Tensor] | None = None,
    ) -> DkfLoss:
        """Mean full-covariance Gaussian NLL of ``label`` under ``N(x⁺, P⁺)``, scaled units.

        ``generator`` is unused (the DKF draws no noise); an LF batch is refused (the DKF has
        no LF path)."""
        if b_low is not None:
            raise ValueError("the DKF takes no LF batch")
        b = Batch.of(b)
        out = self.forward(b)
        s = self.out_scale
        e = (b.label - out.mean) / s
        P = out.cov / (s[:, None] * s[None, :])
        jitter = 1e-6 * torch.eye(STATE_DIM, dtype=P.dtype)
        L, _ = torch.linalg.cholesky_ex(P + jitter)
        sol = torch.linalg.solve_triangular(L, e.unsqueeze(-1), upper=False).squeeze(-1)
        logdet = 2 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
        maha = sol.pow(2).sum(-1)
        loss = 0.5 * (maha + logdet + STATE_DIM * LOG_2PI).mean()
        return DkfLoss(loss, maha.detach().mean(), logdet.detach().mean())


class DkfTrainer(TrainingLoop):
    """Trains a :class:`DeepKalmanFilter` in the one training loop MFR-PINP's
    :class:`~mfrpinp.core.model.Trainer` runs (:class:`~mfrpinp.core.model.loop.TrainingLoop`):
    the same replay buffer, batch size, Adam learning rate and weight decay, IMU dropout
    (at its own rate, ``dkf.imu_dropout``, 0 by default — see that field — when
    ``model.imu_features``: its tokens carry the IMU features), gradient clipping,
    non-finite skip and restore, multi-step term, iteration budget and seed handling
    (``train`` config section). Persistence dropout does not apply: the DKF never
    reads ``residual_observed``. Only labelled samples are kept (the DKF has no LF path).

    Args:
        dkf_cfg / model_cfg / train_cfg: the ``dkf``, ``model`` and ``train`` config sections.
        stats: feature statistics (from the training split); ignored when ``model`` is given.
        seed: overrides ``train_cfg.seed``; it fixes the initial weights and the batches.
        model: an existing filter to continue training.
    """

    model: DeepKalmanFilter

    def __init__(
        self,
        dkf_cfg: DkfConfig,
        model_cfg: ModelConfig,
        train_cfg: TrainConfig,
        stats: FeatureStats | None = None,
        seed: int | None = None,
        model: DeepKalmanFilter | None = None,
    ) -> None:
        seed = train_cfg.seed if seed is None else int(seed)
        model = seeded_model(
            model, stats, seed, lambda st: DeepKalmanFilter(dkf_cfg, model_cfg.context_len, st)
        )
        super().__init__(
            model,
            train_cfg,
            seed,
            [{"params": list(model.parameters())}],
            context_len=model.context_len,
            imu_inputs=model_cfg.imu_features,
            persistence_inputs=False,
            imu_dropout=dkf_cfg.imu_dropout,
        )

    def add(self, samples: Samples) -> None:
        """Put the labelled samples into the replay buffer (ValueError: other context length,
        non-finite inputs)."""
        super().add(samples.select(samples.has_label))


# The online estimator's ``predict`` for the DKF: the one for any model (its mean and the σ of
# its own covariance in increment space), so the DKF runs inside the same OnlineEstimator.
dkf_predictor = predictor
