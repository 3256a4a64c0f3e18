"""MFR-PINP's one-row forward with its linear algebra refactored: the estimator's step.

:class:`~mfrpinp.core.serving.NumpyMFRPINP` mirrors the torch model operation for operation
(the reference the parity tests hold to torch). On one row of 6-12 numbers per input that costs
~150 numpy calls a step, each 1.5-3.5 µs of dispatch on this project's machine, against a few
µs of arithmetic. This plan computes the same function with about a third of the calls, by
rewriting what is linear once per weights set (at a swap, off the step path):

- **One first layer.** Every context row and the target row are one raw row
  ``[x (8), f (3), lf (6), res (12)]``, standardised once; the first layers of the four MLPs
  that read them (LF embedding, LF key, residual embedding, residual key) are one matrix whose
  rows pick each MLP's inputs (zeros elsewhere).
- **Key MLPs folded into the attention projections.** A key MLP's last layer is linear and the
  attention's query/key projections follow it with nothing in between: their product is one
  matrix, and the ``1/√d`` score scale is folded into the query part.
- **Value and output projections folded per head.** With the attention weights ``a_h`` of head
  ``h`` (rows summing to 1), ``out = Σ_h a_h V W_v,h W_o,h + (b_v W_o + b_o)``: one matrix
  ``W_v,h W_o,h`` per head and a constant bias, so no split/concat of heads.

Everything else (LayerNorm, the latent means, the decoders, the physics skips) is as in
``networks.py``. The result differs from the reference only by float32 rounding (a different
summation order): ``tests/test_serving.py`` holds it to the torch model within 1e-6 on every
output, on trained weights, with and without the IMU features, the residual attention and the
persistence term, observed and unobserved.

Pure numpy, no torch, no I/O. Shapes: ``N`` context points, ``W`` width, ``Z`` latent size,
``H`` heads, ``d = W / H``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from mfrpinp.config import ModelConfig
from mfrpinp.core.features import F_DIM, RES_DIM, STATE_DIM, X_DIM, Samples

# torch's LayerNorm eps (as in serving.py, for parity).
LAYER_NORM_EPS = np.float32(1e-5)

# The raw row's column blocks.
_X = slice(0, X_DIM)
_F = slice(X_DIM, X_DIM + F_DIM)
_LF = slice(X_DIM + F_DIM, X_DIM + F_DIM + STATE_DIM)
_RES = slice(X_DIM + F_DIM + STATE_DIM, X_DIM + F_DIM + STATE_DIM + RES_DIM)
ROW = X_DIM + F_DIM + STATE_DIM + RES_DIM


def _t(a: np.ndarray) -> np.ndarray:
    """A torch Linear weight ``[out, in]`` as the ``[in, out]`` matrix ``x @`` multiplies."""
    return np.ascontiguousarray(a.T, dtype=np.float32)


class _Chain:
    """Linear layers with a ReLU between them (``layers.mlp`` past its first layer, which
    the plan computes itself): ``(wt [in, out], b [out])`` pairs."""

    def __init__(self, layers: list[tuple[np.ndarray, np.ndarray]]) -> None:
        self.layers = layers

    def __call__(self, h: np.ndarray) -> np.ndarray:
        """``h`` ``[..., in]`` (already through the ReLU before the first layer here)."""
        last = len(self.layers) - 1
        for i, (wt, b) in enumerate(self.layers):
            h = h @ wt
            h += b
            if i < last:
                np.maximum(h, 0.0, out=h)
        return h


class FusedOneRow:
    """The one-row plan (module docstring), built from validated float32 arrays ``a`` (the
    names of :func:`~mfrpinp.core.serving.architecture`)."""

    def __init__(self, cfg: ModelConfig, a: Mapping[str, np.ndarray]) -> None:
        f32 = np.float32
        W, Z, H = cfg.hidden, cfg.latent_dim, cfg.heads
        d = W // H
        self.cfg, self.W, self.Z, self.H = cfg, W, Z, H
        self.out_scale = a["out_scale"]
        # σ = out_scale·(floor + (1 − floor)·softplus(raw)), both heads at once (12 values).
        fl = f32(cfg.sigma_floor)
        self._sig_a = np.tile(self.out_scale * (1 - fl), 2)
        self._sig_c = np.tile(self.out_scale * fl, 2)
        self._hide = cfg.hide_own_residuals
        self._attn_r = cfg.residual_attention
        scale = f32(1.0 / math.sqrt(d))

        # Standardisation of the raw row; the target row's lf/res columns hold the means
        # (standardised to 0: the target has none, and the blocks reading it ignore them).
        self._mean = np.concatenate([a["x_mean"], a["f_mean"], a["lf_mean"], a["res_mean"]])
        self._std = np.concatenate([a["x_std"], a["f_std"], a["lf_std"], a["res_std"]])
        self._fill = self._mean.copy()

        # One first layer: [LF embed | LF key | residual embed | residual key].
        blocks = [
            ("low.embed.0", [_X, _LF]),
            ("low.key.0", [_X]),
            ("res.embed.0", [_X, _F, _RES]),
        ]
        if self._attn_r:
            blocks.append(("res.key.0", [_X, _F]))
        w1 = np.zeros((ROW, W * len(blocks)), dtype=f32)
        b1 = np.zeros(W * len(blocks), dtype=f32)
        for j, (name, cols) in enumerate(blocks):
            wt, col = _t(a[f"{name}.weight"]), 0
            for c in cols:
                n = c.stop - c.start
                w1[c, j * W : (j + 1) * W] = wt[col : col + n]
                col += n
            assert col == wt.shape[0], name
            b1[j * W : (j + 1) * W] = a[f"{name}.bias"]
        self._w1, self._b1 = w1, b1

        def chain(prefix: str, first: int, last: int) -> _Chain:
            return _Chain(
                [(_t(a[f"{prefix}.{2 * i}.weight"]), a[f"{prefix}.{2 * i}.bias"])
                 for i in range(first, last + 1)]
            )  # fmt: skip

        ne, nd = cfg.embed_layers, cfg.decoder_layers
        self._low_embed = chain("low.embed", 1, ne)
        self._res_embed = chain("res.embed", 1, ne)
        self._low_latent = chain("low.latent.net", 0, 1)
        self._res_latent = chain("res.latent.net", 0, 1)
        self._low_decoder = chain("low.decoder", 0, nd)
        self._res_decoder = chain("res.decoder", 0, nd)

        # Self-attention over the context: [q/√d | k | W_v,h W_o,h for each head].
        p = "low.self_attn"
        wq, wk, wv = (_t(m) for m in np.split(a[f"{p}.in_proj_weight"], 3))
        bq, bk, bv = np.split(a[f"{p}.in_proj_bias"], 3)
        wo, bo = _t(a[f"{p}.out_proj.weight"]), a[f"{p}.out_proj.bias"]
        heads_v = [wv[:, h * d : (h + 1) * d] @ wo[h * d : (h + 1) * d] for h in range(H)]
        self._sa_w = np.ascontiguousarray(np.concatenate([wq * scale, wk, *heads_v], axis=1))
        self._sa_b = np.concatenate([bq * scale, bk, np.zeros(H * W, dtype=f32)])
        self._sa_c = bv @ wo + bo
        self._norm_w, self._norm_b = a["low.norm.weight"], a["low.norm.bias"]

        self._low_cross = self._cross("low.key", "low.cross_attn", a, scale)
        self._res_cross = (
            self._cross("res.key", "res.cross_attn", a, scale) if self._attn_r else None
        )
        self._gain = a.get("res.gain")
        self._persist = a.get("res.persist")
        self._imu_gain = a.get("res.imu_gain")
        self._rhat_mean, self._rhat_std = a["rhat_mean"], a["rhat_std"]
        self._lf_mean, self._lf_std = a["lf_mean"], a["lf_std"]

    def _cross(
        self, key: str, attn: str, a: Mapping[str, np.ndarray], scale: np.float32
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """A key MLP's last layer folded into a cross-attention's q/k projections, and the
        value/output projections per head: ``(w_qk [W, 2W], b_qk [2W], m_v [H·W, W], c [W])``."""
        W, H = self.W, self.H
        d = W // H
        k2, b2 = _t(a[f"{key}.2.weight"]), a[f"{key}.2.bias"]
        wq, wk, wv = (_t(m) for m in np.split(a[f"{attn}.in_proj_weight"], 3))
        bq, bk, bv = np.split(a[f"{attn}.in_proj_bias"], 3)
        wo, bo = _t(a[f"{attn}.out_proj.weight"]), a[f"{attn}.out_proj.bias"]
        w_qk = np.concatenate([k2 @ wq * scale, k2 @ wk], axis=1)
        b_qk = np.concatenate([(b2 @ wq + bq) * scale, b2 @ wk + bk])
        per_head = [wv[:, h * d : (h + 1) * d] @ wo[h * d : (h + 1) * d] for h in range(H)]
        m_v = np.concatenate(per_head)
        return np.ascontiguousarray(w_qk), b_qk, np.ascontiguousarray(m_v), bv @ wo + bo

    def _attend_one(
        self, hk: np.ndarray, values: np.ndarray, plan: tuple[np.ndarray, ...]
    ) -> np.ndarray:
        """Cross-attention of the target row (row 0 of ``hk`` ``[N+1, W]``, the key MLP's hidden
        layer after its ReLU) over the context rows (rows 1..N) with ``values`` ``[N, W]`` →
        ``[W]``."""
        w_qk, b_qk, m_v, c = plan
        W, H = self.W, self.H
        qk = hk @ w_qk
        qk += b_qk
        q = qk[0, :W].reshape(H, W // H)
        k = qk[1:, W:].reshape(-1, H, W // H)
        s = (k * q).sum(axis=-1)  # [N, H]
        s -= s.max(axis=0)
        np.exp(s, out=s)
        s /= s.sum(axis=0)
        g = s.T @ values  # [H, W]: each head's weighted values, before W_v,h W_o,h
        return g.reshape(H * W) @ m_v + c

    def predict(self, s: Samples, observed: bool) -> tuple[np.ndarray, np.ndarray]:
        """The fused prediction's ``(μ, σ)`` ``[6]`` float32 (body increment from the anchor,
        physical units) for the one-row sample ``s``; ``observed``: whether its newest context
        residual was observed (else ``β·ρ_k`` is off and, with ``hide_own_residuals``, the
        residual context is zeros)."""
        W, Z, N = self.W, self.Z, s.ctx_x.shape[1]
        raw = np.empty((N + 1, ROW), dtype=np.float32)
        raw[0] = self._fill
        raw[0, _X] = s.tgt_x[0]
        raw[0, _F] = s.tgt_f[0]
        raw[1:, _X] = s.ctx_x[0]
        raw[1:, _F] = s.ctx_f[0]
        raw[1:, _LF] = s.ctx_lf[0]
        if self._hide and not observed:
            raw[1:, _RES] = 0.0
        else:
            raw[1:, _RES] = s.ctx_res[0]
        z = raw - self._mean
        z /= self._std
        h1 = z @ self._w1
        h1 += self._b1
        np.maximum(h1, 0.0, out=h1)

        # LF NP: embedding, self-attention + LayerNorm, mean-pooled latent, cross-attention.
        h = self._low_embed(h1[1:, :W])
        P = h @ self._sa_w
        P += self._sa_b
        H = self.H
        d = W // H
        q = P[:, :W].reshape(N, H, d).transpose(1, 0, 2)
        k = P[:, W : 2 * W].reshape(N, H, d).transpose(1, 2, 0)
        sc = q @ k  # [H, N, N]
        sc -= sc.max(axis=-1, keepdims=True)
        np.exp(sc, out=sc)
        sc /= sc.sum(axis=-1, keepdims=True)
        v = P[:, 2 * W :].reshape(N, H, W).transpose(1, 0, 2)
        x = (sc @ v).sum(axis=0)
        x += self._sa_c
        x += h
        x -= x.mean(axis=-1, keepdims=True)
        var = (x * x).mean(axis=-1, keepdims=True)
        var += LAYER_NORM_EPS
        rep = x / np.sqrt(var)
        rep *= self._norm_w
        rep += self._norm_b
        z_low = self._low_latent(rep.mean(axis=0))[:Z]
        attn = self._attend_one(h1[:, W : 2 * W], rep, self._low_cross)
        zt = z[0]
        prior = (s.prior_g1[0].astype(np.float32) - self._lf_mean) / self._lf_std
        out = self._low_decoder(np.concatenate([zt[_X], z_low, attn, prior]))
        g1 = s.prior_g1[0].astype(np.float32)
        mu_low = g1 + self.out_scale * out[:STATE_DIM]
        raw_sig_low = out[STATE_DIM:]

        # Residual NP, r̂ = g2 − μ_low.
        e_c = self._res_embed(h1[1:, 2 * W : 3 * W])
        z_high = self._res_latent(np.concatenate([e_c.mean(axis=0), z_low]))[:Z]
        g2 = s.prior_g2[0].astype(np.float32)
        r_hat = g2 - mu_low
        r_hat_n = (r_hat - self._rhat_mean) / self._rhat_std
        ht = zt[: X_DIM + F_DIM]
        if self._res_cross is not None:
            attn_r = self._attend_one(h1[:, 3 * W : 4 * W], e_c, self._res_cross)
            dec_in = np.concatenate([ht, z_high, attn_r, r_hat_n])
        else:
            dec_in = np.concatenate([ht, z_high, r_hat_n])
        out = self._res_decoder(dec_in)
        mu_r = self.out_scale * out[:STATE_DIM]
        if self._gain is not None:
            mu_r += self._gain * r_hat
        tx = raw[0, _X]
        if self._persist is not None and observed:
            # Newest observed g2 residual, rescaled to this step's Δk (off in a recursion).
            last = raw[N, _RES][STATE_DIM:]
            mu_r += self._persist * (tx[2] / raw[N, 2]) * last
        if self._imu_gain is not None:
            dk, gz, ok = tx[2], tx[4], tx[X_DIM - 1]
            g = self._imu_gain
            mu_r[2] += g[0] * (ok * (gz * dk - g2[2]))
            mu_r[5] += g[1] * (ok * (gz - g2[5]))
        # softplus(x) = log(1 + eˣ) as logaddexp(0, x): one call, finite for any x (torch's
        # thresholded log1p(exp(x)) agrees to an ulp); both heads' σ in one pass.
        sig = np.logaddexp(np.float32(0.0), np.concatenate([raw_sig_low, out[STATE_DIM:]]))
        sig *= self._sig_a
        sig += self._sig_c
        sig *= sig
        return mu_low + mu_r, np.sqrt(sig[:STATE_DIM] + sig[STATE_DIM:])
