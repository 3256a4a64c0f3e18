"""The paper's comparator: a transformer-based deep Kalman filter (DKF, paper §IV, Goel 2024).

Two decoder-only (causally masked) transformers model the two halves of a linear Kalman filter,
and a Kalman update sits on top; everything is differentiable and trained end to end.

Notation: ``B`` batch, ``N`` context transitions (``ModelConfig.context_len``), ``T = N + 1``
tokens, ``S = 6`` state, ``M = 3`` measurement, ``D = DkfConfig.d_model``.

Inputs are the project's one feature builder's :class:`~mfrpinp.core.features.Samples` (the
same samples, anchors and labels MFR-PINP trains on), so the comparison is on equal data. The
state is the body-frame *increment* from the anchor ``x̂_k`` (:func:`~mfrpinp.core.features.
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
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional

from mfrpinp.config import DkfConfig, ModelConfig, TrainConfig
from mfrpinp.core.features import (
    STATE_DIM,
    X_DIM,
    FeatureStats,
    Samples,
    from_increment,
    gaussian_nll,
    paper_rmse,
    rmse_by_state,
    state_error,
    std_from_increment,
)
from mfrpinp.core.model.networks import to_tensors
from mfrpinp.core.model.trainer import ReplayBuffer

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

    def tokens(self, b: dict[str, torch.Tensor]) -> torch.Tensor:
        """``[B, N+1, TOKEN_DIM]`` standardised tokens (module docstring), :func:`to_tensors` in."""
        xc = (b["ctx_x"] - self.x_mean) / self.x_std
        lc = (b["ctx_lf"] - self.lf_mean) / self.lf_std
        rc = (b["ctx_res"][..., :STATE_DIM] - self.res_mean[:STATE_DIM]) / self.res_std[:STATE_DIM]
        ones = torch.ones_like(xc[..., :1])
        ctx = torch.cat([xc, lc, rc, ones], dim=-1)
        xt = (b["tgt_x"] - self.x_mean) / self.x_std
        lt = (b["prior_g1"] - self.lf_mean) / self.lf_std
        tgt = torch.cat([xt, lt, torch.zeros_like(lt), torch.zeros_like(xt[..., :1])], dim=-1)
        return torch.cat([ctx, tgt.unsqueeze(1)], dim=1)

    def forward(self, b: dict[str, torch.Tensor]) -> DkfOutput:
        """One DKF step for every sample of ``b`` (:func:`to_tensors` dict; never reads label)."""
        tok = self.tokens(b)
        B, f = tok.shape[0], self.cfg.cov_floor
        s = self.out_scale  # [6]
        hp = self.process_head(self.process(tok)[:, -1])
        x_prior = b["prior_g1"] / s + hp[:, :STATE_DIM]  # scaled units
        Lq = _tril(hp[:, STATE_DIM:], STATE_DIM, f)
        P = Lq @ Lq.transpose(1, 2)
        hm = self.measure_head(self.measure(tok)[:, -1])
        n_h = MEAS_DIM * STATE_DIM
        H = self.H0 + hm[:, :n_h].reshape(B, MEAS_DIM, STATE_DIM)
        off = hm[:, n_h : n_h + MEAS_DIM]
        Lr = _tril(hm[:, n_h + MEAS_DIM :], MEAS_DIM, f)
        R = Lr @ Lr.transpose(1, 2)
        idx = list(MEAS_IDX)
        z = b["prior_g1"][:, idx] / s[idx]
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

    def loss(self, b: dict[str, torch.Tensor]) -> torch.Tensor:
        """Mean full-covariance Gaussian NLL of ``label`` under ``N(x⁺, P⁺)``, scaled units."""
        out = self.forward(b)
        s = self.out_scale
        e = (b["label"] - out.mean) / s
        P = out.cov / (s[:, None] * s[None, :])
        jitter = 1e-6 * torch.eye(STATE_DIM, dtype=P.dtype)
        L, _ = torch.linalg.cholesky_ex(P + jitter)
        sol = torch.linalg.solve_triangular(L, e.unsqueeze(-1), upper=False).squeeze(-1)
        logdet = 2 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
        return 0.5 * (sol.pow(2).sum(-1) + logdet + STATE_DIM * LOG_2PI).mean()


@dataclass
class DkfStep:
    iteration: int
    loss: float
    skipped: bool


class DkfTrainer:
    """Trains a :class:`DeepKalmanFilter` exactly as :class:`~mfrpinp.core.model.Trainer`
    trains MFR-PINP: same replay buffer class, batch size, Adam learning rate and weight decay,
    iteration budget and seed handling (``train`` config section).

    A non-finite loss or gradient skips the step (weights untouched), as in the MFR-PINP trainer.
    """

    def __init__(
        self,
        dkf_cfg: DkfConfig,
        model_cfg: ModelConfig,
        train_cfg: TrainConfig,
        stats: FeatureStats,
        seed: int | None = None,
    ) -> None:
        self.cfg = train_cfg
        self.seed = train_cfg.seed if seed is None else int(seed)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            self.model = DeepKalmanFilter(dkf_cfg, model_cfg.context_len, stats)
        self.model.train()
        self.optimizer = torch.optim.Adam(
            self.model.parameters(), lr=train_cfg.lr, weight_decay=train_cfg.weight_decay
        )
        self.generator = torch.Generator().manual_seed(self.seed)
        self.buffer = ReplayBuffer(train_cfg.buffer_size)
        self.counters = {"iteration": 0, "skipped": 0}
        self.history: list[DkfStep] = []

    def add(self, samples: Samples) -> None:
        if samples.context_len != self.model.context_len:
            raise ValueError(
                f"samples have context {samples.context_len}, the DKF expects "
                f"{self.model.context_len}"
            )
        self.buffer.add(samples.select(samples.has_label))

    def step(self) -> DkfStep:
        """One Adam step on a uniformly drawn batch of ``train.batch_size`` labelled samples."""
        b = self.buffer.sample(self.cfg.batch_size, self.generator)
        it = self.counters["iteration"] + 1
        self.optimizer.zero_grad(set_to_none=True)
        loss = self.model.loss(b)
        skipped = not bool(torch.isfinite(loss))
        if not skipped:
            loss.backward()
            params = [p for p in self.model.parameters() if p.grad is not None]
            skipped = not all(bool(torch.isfinite(p.grad).all()) for p in params)
            if not skipped and self.cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, self.cfg.grad_clip)
        if not skipped:
            self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        self.counters["iteration"] = it
        self.counters["skipped"] += int(skipped)
        rec = DkfStep(it, float("nan") if skipped else float(loss.detach()), skipped)
        self.history.append(rec)
        return rec


@torch.no_grad()
def dkf_predict_states(
    model: DeepKalmanFilter, samples: Samples, chunk: int = 8192
) -> dict[str, np.ndarray]:
    """Inertial one-step predictions ``[B, 6]`` (float64): ``mu``, ``sigma`` (√diag P⁺, rotated
    by :func:`std_from_increment`), ``mu_prior``, ``sigma_prior`` (process model alone), and the
    increment-space ``cov [B, 6, 6]``."""
    was = model.training
    model.eval()
    keys = ("mu", "sigma", "mu_prior", "sigma_prior", "cov")
    out: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    try:
        for i in range(0, len(samples), chunk):
            part = samples.select(slice(i, i + chunk))
            o = model(to_tensors(part))
            a = part.anchor
            sd = torch.sqrt(torch.diagonal(o.cov, dim1=-2, dim2=-1).clamp_min(0)).double().numpy()
            sdp = torch.sqrt(torch.diagonal(o.prior_cov, dim1=-2, dim2=-1)).double().numpy()
            out["mu"].append(from_increment(o.mean.double().numpy(), a))
            out["sigma"].append(std_from_increment(sd, a))
            out["mu_prior"].append(from_increment(o.prior_mean.double().numpy(), a))
            out["sigma_prior"].append(std_from_increment(sdp, a))
            out["cov"].append(o.cov.double().numpy())
    finally:
        model.train(was)
    empty = {"cov": np.zeros((0, 6, 6))}
    return {k: np.concatenate(v) if v else empty.get(k, np.zeros((0, 6))) for k, v in out.items()}


def dkf_evaluate(model: DeepKalmanFilter, samples: Samples) -> dict[str, Any]:
    """Held-out one-step metrics on labelled ``samples``: paper RMSE / NLL, per state."""
    s = samples.select(samples.has_label)
    if len(s) == 0:
        raise ValueError("no labelled samples to evaluate on")
    p = dkf_predict_states(model, s)
    e = state_error(p["mu"], s.label_state())
    v = p["sigma"] ** 2
    nll_ps = np.mean(0.5 * (np.log(2 * math.pi * v) + e**2 / v), axis=0)
    return {
        "n": len(s),
        "rmse": paper_rmse(e),
        "nll": gaussian_nll(e, p["sigma"]),
        "rmse_per_state": [float(x) for x in rmse_by_state(e)],
        "nll_per_state": [float(x) for x in nll_ps],
    }


def dkf_predictor(model: DeepKalmanFilter):
    """The online estimator's ``predict`` for the DKF (one-row samples → its mean ``[6]`` and
    the σ of its own covariance in increment space ``[6]``), so the DKF runs inside the same
    :class:`~mfrpinp.core.estimator.OnlineEstimator` as MFR-PINP."""

    def predict(one: Samples, _observed: bool) -> tuple[np.ndarray, np.ndarray]:
        p = dkf_predict_states(model, one)
        return p["mu"][0], np.sqrt(np.maximum(np.diagonal(p["cov"][0]), 0.0))

    return predict
