"""MFR-PINP networks: the low-fidelity NP, the residual NP and their fusion (paper §III-A).

The building blocks (MLPs, batch-first attention, diagonal Gaussians and their latent heads)
are :mod:`mfrpinp.core.model.layers`.

Notation: ``B`` batch, ``N`` context points, ``W`` width (``ModelConfig.hidden``), ``Z`` latent
size, ``X = 8`` (``[ω_L, ω_R, Δ, τ]`` and the IMU's ``[g_z, a_x, a_y, valid]``), ``F = 3`` (g2
forces), ``S = 6`` (state increments). All features come from :mod:`mfrpinp.core.features`
(raw, physical); :class:`MFRPINP` standardises them with its
:class:`~mfrpinp.core.feature_stats.FeatureStats` buffers, computes in float32, returns increments
in physical units (body frame of the anchor, see :func:`~mfrpinp.core.increments.to_increment`).

Choices the paper leaves open, made here (and why):

* **Target input.** ``x_T = [u_k, Δk, τ = 0, IMU_k]`` (the paper writes ``x_T = Δk``): queries
  and keys of the cross-attention must live in one space, so context inputs
  ``x_C = [u_{j−1}, Δ_{j−1}, τ_j, IMU_{j−1}]`` carry the same numbers, ``τ`` being the point's
  time relative to ``t_k``. One MLP maps both to keys/queries (as in the ANP). The IMU (the
  paper's LF data are encoders *and* IMU) gives the measured yaw rate and specific force at the
  step's start (``model.imu_features``).
* **LF label.** ``lf_target="g1"`` (default, the paper): the LF NP learns ``g1``'s step from LF
  data, so it needs no HF state; its σ sits at the floor. ``"hf"`` (LF NP predicts the HF state
  from wheel data) gave the same fused RMSE but a much worse fused NLL (−18 vs −52 on sim),
  because its large ``σ_low²`` is added to the fused variance.
* **Output units.** Both NPs output *corrections* in units of ``s = FeatureStats.out_scale`` (the
  training-set RMS one-step error of g2): ``μ_low = g1 prior + s ⊙ Δ_low`` and
  ``μ_R = α ⊙ r̂ + β ⊙ (Δk/Δ_{k−1}) ⊙ ρ_k + s ⊙ Δ_R`` where ``ρ_k`` is the newest observed
  g2 residual (transition ``k−1 → k``, from the context). ``α`` (init 1, ``residual_skip``) and
  ``β`` (init 0, ``residual_persistence``) are learned per state, with their own Adam learning
  rate ``TrainConfig.gain_lr`` (they are O(1) scalars; at lr 1e-3 they barely move in a few
  hundred iterations). At initialisation the fused mean is therefore the g2 prior — exactly
  with ``train.zero_init_corrections`` (the decoders' mean rows start at 0). The β term
  is the learned analogue of a Kalman filter's acceleration state — "g2's error persists over
  one step" — and, being linear, it extrapolates to disturbances larger than any in training
  (pushes), which the ReLU decoder alone did not (without it the held-out RMSE was 2.6–2.8×
  higher after 300 iterations on noise-free labels). Its best value depends on the labels:
  ≈ 1 for the simulator's truth, ≈ 0 (−0.3 for θ̇) for UKF-fused states, whose one-step
  changes are dominated by unpredictable ICP/VO corrections — hence learned, from 0.
* **IMU path** (``imu_skip``, not in the paper): ``μ_R += γ ⊙ d_imu`` where ``d_imu`` holds,
  for θ and θ̇ only, the gyro's yaw step ``g_z·Δk`` and rate ``g_z`` minus g2's (zero where no
  fresh IMU sample), ``γ`` learned per state from 0 at ``gain_lr``. Skid-steer slip makes g2's
  yaw wrong exactly when the gyro sees it; a product ``g_z·Δk`` is hard for a small ReLU MLP to
  learn from its two factors, so it gets this linear path, like ``α`` and ``β``.
* **σ floor.** ``σ = s ⊙ (f + (1 − f)·softplus(raw))`` with ``f = sigma_floor`` (default
  0.02): σ is never below 2 % of g2's typical one-step error in each state, so the NLL cannot
  collapse. (A floor of 0.1 in these units bound on simulated data — the LF NP sits at its floor
  and adds ``(f·s)²`` to the fused variance — and measured a worse held-out NLL at equal RMSE.)
  Latent std: ``f_z + (1 − f_z)·sigmoid(raw)`` (``latent_sigma_floor``), as in the ANP.
* **Latents.** Reparameterised: ``z = μ + σ ⊙ ε`` with ``ε`` from a seeded
  ``torch.Generator`` (this is exactly ``Normal.rsample`` with a generator, for determinism).
  At evaluation/inference the latent *mean* of ``q(z | context)`` is used (deterministic).
* **Target set.** ``q(z | target)`` encodes the context *plus* the target point (NP convention);
  ``q(z | context)`` the context only. ``q(z_high | z_low, ·)`` takes the pooled residual
  representation concatenated with the same ``z_low`` sample (hierarchical latent).
* **Residual deterministic path** (``residual_attention``, not in the paper): the residual NP
  gets the same cross-attention as the LF NP (queries ``x_T^high``, keys ``x_C^high``, values
  the embedded residual context), so it can read *which* recent transition says what; it cut
  the held-out RMSE by 24 % with noisy (UKF-like) HF labels and cost ~15 % speed.
* **Residual context.** ``y_C^R`` are the observed residuals of each past transition w.r.t.
  the g1 *and* g2 priors (``ctx_res``); the paper's ``μ_C^low`` would need N extra LF passes
  per sample, and ``μ_low ≈ g1`` by construction.
* **ELBO normalisation.** Per target point (one per sample): the Gaussian log-likelihood summed
  over the 6 increment dimensions in normalised units (``(y − μ)/s`` against ``σ/s``), minus
  ``kl_weight ×`` the KL summed over latent dimensions; averaged over the batch. The loss is
  ``−(L_low + L_R)``.
* **Frozen decoder.** ``Θ_low^(F)`` is a parameter copy of the LF decoder, refreshed by
  :meth:`MFRPINP.refresh_frozen`; residual labels ``r = y − μ_low^(F)`` and the training-time
  ``r̂ = g2 − μ_low^(F)`` use it (no gradient). At inference ``r̂ = g2 − μ_low`` (Algorithm 1).
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional

from mfrpinp.config import ModelConfig
from mfrpinp.core.feature_stats import FeatureStats
from mfrpinp.core.features import F_DIM, RES_DIM, STATE_DIM, X_DIM
from mfrpinp.core.model.batch import Batch
from mfrpinp.core.model.layers import Attention, Gaussian, LatentHead, gaussian_loglik, mlp

__all__ = [
    "MFRPINP",
    "LossParts",
    "LowFidelityNP",
    "Prediction",
    "ResidualNP",
]


class LowFidelityNP(nn.Module):
    """The low-fidelity attentive NP ``f_low`` (embedding → self-attention → two paths).

    Context points are ``[x_C, y_C^low]`` (``[B, N, X+S]``, standardised); the target input is
    ``x_T`` ``[B, X]``; the decoder also gets the (standardised) g1 prior ``[B, S]``.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        W, Z = cfg.hidden, cfg.latent_dim
        self.embed = mlp(X_DIM + STATE_DIM, W, cfg.embed_layers, W)
        self.self_attn = Attention(W, cfg.heads)
        self.norm = nn.LayerNorm(W)
        self.key = mlp(X_DIM, W, 1, W)  # shared by keys (x_C) and queries (x_T)
        self.cross_attn = Attention(W, cfg.heads)
        self.latent = LatentHead(W, W, Z, cfg.latent_sigma_floor)
        self.decoder = mlp(X_DIM + Z + W + STATE_DIM, W, cfg.decoder_layers, 2 * STATE_DIM)

    def represent(self, points: torch.Tensor) -> torch.Tensor:
        """``[B, M, X+S]`` points → self-attended representations ``[B, M, W]``."""
        h = self.embed(points)
        a, _ = self.self_attn(h, h, h, need_weights=False)
        return self.norm(h + a)

    def q(self, rep: torch.Tensor) -> Gaussian:
        """Latent ``q(z_low | set)`` from representations ``[B, M, W]`` (mean-pooled)."""
        return self.latent(rep.mean(dim=1))

    def attend(self, x_t: torch.Tensor, x_c: torch.Tensor, rep: torch.Tensor) -> torch.Tensor:
        """Deterministic path: cross-attention ``[B, W]`` (query x_T ``[B, X]``, keys x_C)."""
        q = self.key(x_t).unsqueeze(1)
        k = self.key(x_c)
        a, _ = self.cross_attn(q, k, rep, need_weights=False)
        return a.squeeze(1)

    @staticmethod
    def decode(
        decoder: nn.Module,
        x_t: torch.Tensor,
        z: torch.Tensor,
        attn: torch.Tensor,
        prior: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Decoder ``Θ_low`` (or its frozen copy) → raw ``(Δμ [B, S], σ_raw [B, S])``."""
        out = decoder(torch.cat([x_t, z, attn, prior], dim=-1))
        return out[..., :STATE_DIM], out[..., STATE_DIM:]


class ResidualNP(nn.Module):
    """The residual NP ``R`` with the hierarchical latent ``q(z_high | z_low, ·)``.

    Context points are ``[x_C^high, y_C^R]`` = ``[u, Δ, F_x, F_y, M_z, observed residuals]``
    (``[B, N, X+F+12]``, standardised); the target input ``x_T^high = [u_k, Δk, F(x̂_k, u_k)]``
    ``[B, X+F]``; the decoder gets ``[x_T^high, z_high, r̂]``.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        W, Z = cfg.hidden, cfg.latent_dim
        self.embed = mlp(X_DIM + F_DIM + RES_DIM, W, cfg.embed_layers, W)
        self.latent = LatentHead(W + Z, W, Z, cfg.latent_sigma_floor)
        A = W if cfg.residual_attention else 0
        if cfg.residual_attention:
            self.key = mlp(X_DIM + F_DIM, W, 1, W)
            self.cross_attn = Attention(W, cfg.heads)
        self.decoder = mlp(X_DIM + F_DIM + Z + A + STATE_DIM, W, cfg.decoder_layers, 2 * STATE_DIM)
        self.gain = nn.Parameter(torch.ones(STATE_DIM)) if cfg.residual_skip else None
        self.persist = nn.Parameter(torch.zeros(STATE_DIM)) if cfg.residual_persistence else None
        # Gains [θ, θ̇] on the gyro's correction to g2's yaw (see the module docstring).
        self.imu_gain = nn.Parameter(torch.zeros(2)) if cfg.imu_features and cfg.imu_skip else None

    def attend(self, x_t: torch.Tensor, x_c: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        """Deterministic path ``[B, W]`` (query x_T^high ``[B, X+F]``, keys x_C^high), or
        ``[B, 0]`` when ``residual_attention`` is off."""
        if not hasattr(self, "cross_attn"):
            return emb.new_zeros((emb.shape[0], 0))
        a, _ = self.cross_attn(self.key(x_t).unsqueeze(1), self.key(x_c), emb, need_weights=False)
        return a.squeeze(1)

    def q(self, pooled: torch.Tensor, z_low: torch.Tensor) -> Gaussian:
        """``q(z_high | z_low, set)`` from a pooled representation ``[B, W]`` and ``[B, Z]``."""
        return self.latent(torch.cat([pooled, z_low], dim=-1))


@dataclass
class Prediction:
    """One-step prediction in increment space (physical units, body frame of the anchor).

    Every tensor is ``[B, 6]``: ``mu_low, sigma_low`` (LF NP), ``mu_res, sigma_res`` (residual
    NP), ``mu, var, sigma`` (fused: ``mu = mu_low + mu_res``, ``var = sigma_low² + sigma_res²``,
    ``sigma = sqrt(var)``).
    """

    mu_low: torch.Tensor
    sigma_low: torch.Tensor
    mu_res: torch.Tensor
    sigma_res: torch.Tensor
    mu: torch.Tensor
    var: torch.Tensor
    sigma: torch.Tensor

    def heads(self) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """The LF NP alone, ``"low"`` (:class:`~mfrpinp.core.model.interface.OneStep`)."""
        return {"low": (self.mu_low, self.sigma_low)}


@dataclass
class LossParts:
    """Scalars of one training loss evaluation (all averaged over the batch)."""

    loss: torch.Tensor
    loglik_low: torch.Tensor
    kl_low: torch.Tensor
    loglik_res: torch.Tensor
    kl_res: torch.Tensor

    def terms(self) -> dict[str, torch.Tensor]:
        """The ELBO parts by name (:class:`~mfrpinp.core.model.interface.LossTerms`)."""
        return {
            "loglik_low": self.loglik_low,
            "kl_low": self.kl_low,
            "loglik_res": self.loglik_res,
            "kl_res": self.kl_res,
        }


class MFRPINP(nn.Module):
    """The whole model: LF NP, residual NP, frozen LF decoder copy and feature statistics.

    Inputs are :class:`~mfrpinp.core.model.batch.Batch` es (or their :func:`to_tensors` dicts:
    ``ctx_* [B, N, ·]``, ``tgt_* / prior_* [B, ·]``,
    ``label [B, 6]``). ``N ≥ 1`` may differ between calls (the NPs are set functions).
    """

    def __init__(self, cfg: ModelConfig, stats: FeatureStats) -> None:
        super().__init__()
        self.cfg = cfg
        self.low = LowFidelityNP(cfg)
        self.res = ResidualNP(cfg)
        self.frozen_decoder = copy.deepcopy(self.low.decoder)
        for p in self.frozen_decoder.parameters():
            p.requires_grad_(False)
        self.set_stats(stats)

    # -- statistics ------------------------------------------------------------------------

    def set_stats(self, stats: FeatureStats) -> None:
        """(Re)place the normalisation buffers (saved in the state dict)."""
        for name, value in stats.to_dict().items():
            t = torch.tensor(value, dtype=torch.float32)
            if name in self._buffers:
                self._buffers[name].copy_(t)
            else:
                self.register_buffer(name, t)

    def stats(self) -> FeatureStats:
        return FeatureStats.from_dict(
            {n: self._buffers[n].double().tolist() for n in FeatureStats.__dataclass_fields__}
        )

    # -- parameters ------------------------------------------------------------------------

    def zero_corrections(self) -> None:
        """Set the mean rows of both decoders' output layers to 0 (weights and biases), and
        refresh the frozen copy: the model's mean is then exactly the g2 prior (``μ_low = g1``,
        ``r̂ = g2 − g1``, ``α = 1``, ``β = γ = 0``) until training moves them. The σ rows keep
        their random start; gradients reach the zeroed rows through the hidden activations."""
        with torch.no_grad():
            for decoder in (self.low.decoder, self.res.decoder):
                out = decoder[-1]
                out.weight[:STATE_DIM].zero_()
                out.bias[:STATE_DIM].zero_()
        self.refresh_frozen()

    def refresh_frozen(self) -> None:
        """Copy the current LF decoder into ``Θ_low^(F)``."""
        self.frozen_decoder.load_state_dict(self.low.decoder.state_dict())

    def trainable(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def gain_parameters(self) -> list[nn.Parameter]:
        """The residual NP's per-state physics gains (``α``, ``β``), trained at ``gain_lr``."""
        return [p for p in (self.res.gain, self.res.persist, self.res.imu_gain) if p is not None]

    # -- building blocks -------------------------------------------------------------------

    def _sigma(self, raw: torch.Tensor) -> torch.Tensor:
        f = self.cfg.sigma_floor
        return self.out_scale * (f + (1 - f) * functional.softplus(raw))

    def standardised_inputs(self, b: Batch | Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """What the networks see of batch ``b`` (:func:`to_tensors` layout): its features
        standardised by the model's statistics — ``xc [B,N,X]``, ``xt``, ``lc [B,N,S]``,
        ``prior``, ``hc [B,N,X+F+12]``, ``ht`` (the scale each feature enters the network at)."""
        return self._inputs(Batch.of(b))

    def _inputs(self, b: Batch) -> dict[str, torch.Tensor]:
        """Standardised inputs: ``xc [B,N,X]``, ``lc [B,N,S]``, ``hc [B,N,X+F+12]``, ``xt``..."""
        xc = (b.ctx_x - self.x_mean) / self.x_std
        xt = (b.tgt_x - self.x_mean) / self.x_std
        fc = (b.ctx_f - self.f_mean) / self.f_std
        ft = (b.tgt_f - self.f_mean) / self.f_std
        ctx_res = b.ctx_res
        if self.cfg.hide_own_residuals:
            # Inside a recursion the residual context would be the model's own corrections
            # (a feedback loop): it sees zeros there, in training (rows presented as in a
            # recursion) and in serving alike.
            ctx_res = ctx_res * b.residual_observed[:, None, None]
        return {
            "xc": xc,
            "xt": xt,
            "lc": (b.ctx_lf - self.lf_mean) / self.lf_std,
            "prior": (b.prior_g1 - self.lf_mean) / self.lf_std,
            "hc": torch.cat([xc, fc, (ctx_res - self.res_mean) / self.res_std], dim=-1),
            "ht": torch.cat([xt, ft], dim=-1),
        }

    def _res_target_point(self, b: Batch, label: torch.Tensor) -> torch.Tensor:
        """Observed-residual features of the target point ``[B, 12]`` (standardised)."""
        r1, r2 = label - b.prior_g1, label - b.prior_g2
        return (torch.cat([r1, r2], dim=-1) - self.res_mean) / self.res_std

    def _residual(
        self,
        b: Batch,
        n: dict[str, torch.Tensor],
        z_high: torch.Tensor,
        attn: torch.Tensor,
        base: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``μ_R, σ_R`` ``[B, 6]`` given ``z_high``, the residual attention output and the LF
        mean ``base`` used in ``r̂``."""
        r_hat = b.prior_g2 - base
        r_hat_n = (r_hat - self.rhat_mean) / self.rhat_std
        out = self.res.decoder(torch.cat([n["ht"], z_high, attn, r_hat_n], dim=-1))
        mu = self.out_scale * out[..., :STATE_DIM]
        if self.res.gain is not None:
            mu = mu + self.res.gain * r_hat
        if self.res.persist is not None:
            # Newest observed g2 residual (transition k−1 → k), rescaled to this step's Δk.
            last = b.ctx_res[:, -1, STATE_DIM:]
            ratio = b.tgt_x[:, 2:3] / b.ctx_x[:, -1, 2:3]
            # Inside a recursion (residual_observed 0) ρ_k is our own correction, not data.
            ratio = ratio * b.residual_observed[:, None]
            mu = mu + self.res.persist * ratio * last
        if self.res.imu_gain is not None:
            # The gyro's yaw step and rate vs g2's, where the IMU sample is fresh (flag).
            dk, gz, ok = b.tgt_x[:, 2], b.tgt_x[:, 4], b.tgt_x[:, X_DIM - 1]
            g2p = b.prior_g2
            d_theta = ok * (gz * dk - g2p[:, 2])
            d_rate = ok * (gz - g2p[:, 5])
            zeros = torch.zeros_like(d_theta)
            d_imu = torch.stack([zeros, zeros, d_theta, zeros, zeros, d_rate], dim=-1)
            z2, g = self.res.imu_gain.new_zeros(2), self.res.imu_gain
            mu = mu + torch.cat([z2, g[:1], z2, g[1:]]) * d_imu
        return mu, self._sigma(out[..., STATE_DIM:])

    def _low_mean(self, delta: torch.Tensor, b: Batch) -> torch.Tensor:
        return b.prior_g1 + self.out_scale * delta

    # -- training --------------------------------------------------------------------------

    def _low_elbo(
        self, b: Batch, generator: torch.Generator | None
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """LF NP on batch ``b``: ``(inputs, z_low [B,Z], attention [B,W], loglik [B], kl [B])``."""
        n = self._inputs(b)
        # LF NP. Its label: the g1 step (paper) or the HF state.
        y_low = b.prior_g1 if self.cfg.lf_target == "g1" else b.label
        ctx_pts = torch.cat([n["xc"], n["lc"]], dim=-1)
        tgt_pt = torch.cat([n["xt"], (y_low - self.lf_mean) / self.lf_std], dim=-1)
        rep_c = self.low.represent(ctx_pts)
        q_c = self.low.q(rep_c)
        q_t = self.low.q(self.low.represent(torch.cat([ctx_pts, tgt_pt.unsqueeze(1)], dim=1)))
        z_low = q_t.rsample(generator)
        attn = self.low.attend(n["xt"], n["xc"], rep_c)
        d, raw = self.low.decode(self.low.decoder, n["xt"], z_low, attn, n["prior"])
        mu_low, sig_low = self._low_mean(d, b), self._sigma(raw)
        s = self.out_scale
        ll_low = gaussian_loglik(y_low / s, mu_low / s, sig_low / s)
        return n, z_low, attn, ll_low, q_t.kl(q_c)

    def loss(
        self,
        b: Batch | Mapping[str, torch.Tensor],
        generator: torch.Generator | None = None,
        b_low: Batch | Mapping[str, torch.Tensor] | None = None,
    ) -> LossParts:
        """Negative joint ELBO ``−(L_low + L_R)`` (see module docstring).

        Args:
            b: a labelled (HF) batch: the residual NP's ELBO, and the LF NP's when ``b_low``
                is None.
            b_low: an LF batch (Algorithm 1's ``D_j^low``: anchors need not be HF states, no
                label needed when ``lf_target == "g1"``) for the LF NP's ELBO. The HF batch
                still runs the LF NP for ``z_low``, the attention and the frozen ``μ_low^(F)``
                its residual labels need.
        """
        b = Batch.of(b)
        b_low = None if b_low is None else Batch.of(b_low)
        label = b.label
        if b_low is not None and self.cfg.lf_target != "g1":
            raise ValueError("an LF batch needs lf_target='g1' (it has no HF labels)")
        n, z_low, attn, ll_low, kl_low = self._low_elbo(b, generator)
        s = self.out_scale
        # Frozen LF decoder → residual labels (no gradient: they are labels).
        with torch.no_grad():
            d_f, _ = self.low.decode(self.frozen_decoder, n["xt"], z_low, attn, n["prior"])
            mu_low_f = self._low_mean(d_f, b)
        r = label - mu_low_f
        # Residual NP with the hierarchical latent.
        e_c = self.res.embed(n["hc"])
        e_t = self.res.embed(torch.cat([n["ht"], self._res_target_point(b, label)], dim=-1))
        N = e_c.shape[1]
        pooled_c = e_c.mean(dim=1)
        pooled_t = (pooled_c * N + e_t) / (N + 1)
        qr_c, qr_t = self.res.q(pooled_c, z_low), self.res.q(pooled_t, z_low)
        z_high = qr_t.rsample(generator)
        attn_r = self.res.attend(n["ht"], n["hc"][..., : X_DIM + F_DIM], e_c)
        mu_r, sig_r = self._residual(b, n, z_high, attn_r, mu_low_f)
        ll_res = gaussian_loglik(r / s, mu_r / s, sig_r / s)
        kl_res = qr_t.kl(qr_c)
        if b_low is not None:
            # Last, so the HF batch's latent draws do not depend on the LF batch.
            _, _, _, ll_low, kl_low = self._low_elbo(b_low, generator)
        w = self.cfg.kl_weight
        # Two means, not one: the LF and HF batches may differ in size.
        total = -((ll_low - w * kl_low).mean() + (ll_res - w * kl_res).mean())
        return LossParts(total, ll_low.mean(), kl_low.mean(), ll_res.mean(), kl_res.mean())

    # -- inference -------------------------------------------------------------------------

    def predict(
        self, b: Batch | Mapping[str, torch.Tensor], generator: torch.Generator | None = None
    ) -> Prediction:
        """The estimator's one-step prediction (Algorithm 1, inference phase).

        Uses only the inputs in ``b`` (never ``label``). Latents are the means of
        ``q(z | context)`` unless a ``generator`` is given, then they are sampled.

        The robot serves this forward in numpy (:mod:`mfrpinp.core.serving`, latent means): a
        change here must be made there too — ``tests/test_serving.py`` holds them together.
        """
        b = Batch.of(b)
        n = self._inputs(b)
        rep_c = self.low.represent(torch.cat([n["xc"], n["lc"]], dim=-1))
        q_c = self.low.q(rep_c)
        z_low = q_c.mean if generator is None else q_c.rsample(generator)
        attn = self.low.attend(n["xt"], n["xc"], rep_c)
        d, raw = self.low.decode(self.low.decoder, n["xt"], z_low, attn, n["prior"])
        mu_low, sig_low = self._low_mean(d, b), self._sigma(raw)
        e_c = self.res.embed(n["hc"])
        qr_c = self.res.q(e_c.mean(dim=1), z_low)
        z_high = qr_c.mean if generator is None else qr_c.rsample(generator)
        attn_r = self.res.attend(n["ht"], n["hc"][..., : X_DIM + F_DIM], e_c)
        mu_r, sig_r = self._residual(b, n, z_high, attn_r, mu_low)
        var = sig_low**2 + sig_r**2
        return Prediction(
            mu_low=mu_low,
            sigma_low=sig_low,
            mu_res=mu_r,
            sigma_res=sig_r,
            mu=mu_low + mu_r,
            var=var,
            sigma=torch.sqrt(var),
        )
