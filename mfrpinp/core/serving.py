"""MFR-PINP's inference forward in numpy: the serving path, built from the named weight arrays.

The torch model (:class:`mfrpinp.core.model.networks.MFRPINP`) is the training path; this is
the same computation as :meth:`MFRPINP.predict` (latent means, no sampling) written with numpy
float32 arrays, so the robot needs no torch and a one-row step is not dominated by torch's
per-module dispatch (issue 14 measured ~1.0 ms eager vs ~0.36 ms for a numpy forward of the
same network). A parity test holds the two to each other on trained weights
(``tests/test_serving.py``); every operation here mirrors one in ``networks.py`` (and
``layers.py``) in the same order and dtype (float32), so they differ only in the summation order
of matrix products.

Notation as in ``networks.py``: ``B`` batch, ``N`` context points, ``W`` width, ``Z`` latent
size, ``H`` heads, ``X = 8``, ``F = 3``, ``S = 6``. Inputs are :class:`Samples` (raw, physical,
float64; cast to float32 like :func:`~mfrpinp.core.model.batch.to_tensors`); outputs are
increments in the anchor's body frame in physical units, ``[B, 6]`` float32.

Pure: no I/O, no torch. Weights arrive as the names and shapes of the torch model's state dict
(:func:`architecture`), which is what a ``Weights`` message carries.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from mfrpinp.config import ModelConfig
from mfrpinp.core.feature_stats import FeatureStats
from mfrpinp.core.features import F_DIM, RES_DIM, STATE_DIM, X_DIM, Samples
from mfrpinp.core.increments import from_increment_one
from mfrpinp.core.serving_fused import FusedOneRow

# torch.nn.LayerNorm's default eps (the model's LayerNorm uses it) and torch's softplus
# threshold (above it softplus(x) = x exactly): both must match for parity.
LAYER_NORM_EPS = 1e-5
SOFTPLUS_THRESHOLD = 20.0

Shapes = dict[str, tuple[int, ...]]


# -- architecture: the state dict's names and shapes -------------------------------------------


def _mlp_shapes(prefix: str, n_in: int, width: int, n_hidden: int, n_out: int) -> Shapes:
    """Names/shapes of ``layers.mlp``: Linear layers at even indices of an ``nn.Sequential``
    (ReLUs at the odd ones hold no weights)."""
    out: Shapes = {}
    d = n_in
    for i in range(n_hidden):
        out[f"{prefix}.{2 * i}.weight"] = (width, d)
        out[f"{prefix}.{2 * i}.bias"] = (width,)
        d = width
    out[f"{prefix}.{2 * n_hidden}.weight"] = (n_out, d)
    out[f"{prefix}.{2 * n_hidden}.bias"] = (n_out,)
    return out


def _mha_shapes(prefix: str, width: int) -> Shapes:
    """``nn.MultiheadAttention(W, H)`` with equal q/k/v sizes: one packed in-projection."""
    return {
        f"{prefix}.in_proj_weight": (3 * width, width),
        f"{prefix}.in_proj_bias": (3 * width,),
        f"{prefix}.out_proj.weight": (width, width),
        f"{prefix}.out_proj.bias": (width,),
    }


def architecture(cfg: ModelConfig) -> Shapes:
    """Name → shape of every array in ``MFRPINP(cfg, ·).state_dict()`` (parameters, the frozen
    LF decoder copy and the :class:`FeatureStats` buffers). A test checks it against the torch
    model for several configs, so the two definitions cannot drift apart."""
    W, Z, S = cfg.hidden, cfg.latent_dim, STATE_DIM
    a: Shapes = {}
    a |= _mlp_shapes("low.embed", X_DIM + S, W, cfg.embed_layers, W)
    a |= _mha_shapes("low.self_attn", W)
    a |= {"low.norm.weight": (W,), "low.norm.bias": (W,)}
    a |= _mlp_shapes("low.key", X_DIM, W, 1, W)
    a |= _mha_shapes("low.cross_attn", W)
    a |= _mlp_shapes("low.latent.net", W, W, 1, 2 * Z)
    a |= _mlp_shapes("low.decoder", X_DIM + Z + W + S, W, cfg.decoder_layers, 2 * S)
    a |= _mlp_shapes("res.embed", X_DIM + F_DIM + RES_DIM, W, cfg.embed_layers, W)
    a |= _mlp_shapes("res.latent.net", W + Z, W, 1, 2 * Z)
    A = W if cfg.residual_attention else 0
    if cfg.residual_attention:
        a |= _mlp_shapes("res.key", X_DIM + F_DIM, W, 1, W)
        a |= _mha_shapes("res.cross_attn", W)
    a |= _mlp_shapes("res.decoder", X_DIM + F_DIM + Z + A + S, W, cfg.decoder_layers, 2 * S)
    if cfg.residual_skip:
        a["res.gain"] = (S,)
    if cfg.residual_persistence:
        a["res.persist"] = (S,)
    if cfg.imu_features and cfg.imu_skip:
        a["res.imu_gain"] = (2,)
    a |= _mlp_shapes("frozen_decoder", X_DIM + Z + W + S, W, cfg.decoder_layers, 2 * S)
    sizes = {"x": X_DIM, "f": F_DIM, "lf": S, "res": RES_DIM, "rhat": S}
    for name in FeatureStats.__dataclass_fields__:
        a[name] = (S,) if name == "out_scale" else (sizes[name.rsplit("_", 1)[0]],)
    return a


# -- layers ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Linear:
    """``y = x Wᵀ + b``; ``wt`` ``[in, out]`` is Wᵀ stored contiguous (one BLAS call, no
    transpose per step), ``b`` ``[out]``."""

    wt: np.ndarray
    b: np.ndarray

    def __call__(self, x: np.ndarray) -> np.ndarray:
        y = x @ self.wt
        y += self.b
        return y


@dataclass(frozen=True)
class _MLP:
    """``layers.mlp``: ReLU after every layer but the last."""

    layers: tuple[_Linear, ...]

    def __call__(self, x: np.ndarray) -> np.ndarray:
        for layer in self.layers[:-1]:
            x = layer(x)
            np.maximum(x, 0.0, out=x)
        return self.layers[-1](x)


@dataclass(frozen=True)
class _Attention:
    """``nn.MultiheadAttention`` (batch_first, no dropout at inference, no mask): packed
    in-projection split into q/k/v, per-head softmax(q kᵀ/√d) v, out-projection."""

    q: _Linear
    k: _Linear
    v: _Linear
    qkv: _Linear  # the packed projection, for self-attention (one product instead of three)
    out: _Linear
    heads: int

    def _split(self, x: np.ndarray) -> np.ndarray:
        """``[B, L, W]`` → ``[B, H, L, W/H]``."""
        B, L, W = x.shape
        return x.reshape(B, L, self.heads, W // self.heads).transpose(0, 2, 1, 3)

    def _attend(self, q: np.ndarray, k: np.ndarray, v: np.ndarray) -> np.ndarray:
        B, Lq, W = q.shape
        qh, kh, vh = self._split(q), self._split(k), self._split(v)
        s = qh @ kh.transpose(0, 1, 3, 2)  # [B, H, Lq, Lk]
        s *= np.float32(1.0 / math.sqrt(W // self.heads))
        s -= s.max(axis=-1, keepdims=True)  # softmax, shifted for overflow
        np.exp(s, out=s)
        s /= s.sum(axis=-1, keepdims=True)
        o = (s @ vh).transpose(0, 2, 1, 3).reshape(B, Lq, W)
        return self.out(o)

    def self_attend(self, h: np.ndarray) -> np.ndarray:
        """Queries, keys and values all ``h`` ``[B, N, W]`` → ``[B, N, W]``."""
        W = h.shape[-1]
        qkv = self.qkv(h)
        return self._attend(qkv[..., :W], qkv[..., W : 2 * W], qkv[..., 2 * W :])

    def cross(self, query: np.ndarray, key: np.ndarray, value: np.ndarray) -> np.ndarray:
        """``query [B, Lq, W]``, ``key``/``value`` ``[B, Lk, W]`` → ``[B, Lq, W]``."""
        return self._attend(self.q(query), self.k(key), self.v(value))


def _layer_norm(x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``nn.LayerNorm`` over the last axis (biased variance, eps inside the square root)."""
    m = x.mean(axis=-1, keepdims=True)
    d = x - m
    var = (d * d).mean(axis=-1, keepdims=True)
    return d / np.sqrt(var + np.float32(LAYER_NORM_EPS)) * w + b


def _softplus(x: np.ndarray) -> np.ndarray:
    """torch's ``softplus`` (β = 1): ``log1p(exp(x))``, exactly ``x`` above the threshold."""
    return np.where(x > SOFTPLUS_THRESHOLD, x, np.log1p(np.exp(np.minimum(x, SOFTPLUS_THRESHOLD))))


# -- the model ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class NumpyPrediction:
    """:class:`~mfrpinp.core.model.networks.Prediction` in numpy: every field ``[B, 6]``
    float32, increments in the anchor's body frame, physical units."""

    mu_low: np.ndarray
    sigma_low: np.ndarray
    mu_res: np.ndarray
    sigma_res: np.ndarray
    mu: np.ndarray
    var: np.ndarray
    sigma: np.ndarray


class NumpyMFRPINP:
    """MFR-PINP's inference forward (:meth:`MFRPINP.predict` with latent means) in numpy.

    Built once per weights set (a swap, off the step path); :meth:`predict` allocates only
    its activations. ``out_scale`` ``[6]`` float32 is the model's correction unit (the guard
    rails read it, as from the torch model).
    """

    def __init__(self, cfg: ModelConfig, arrays: Mapping[str, np.ndarray]) -> None:
        """Args:
            cfg: the model config the weights were trained with.
            arrays: name → array for every name of :func:`architecture` (``cfg``), any
                floating dtype (used as float32, as the torch model computes).

        Raises:
            ValueError: a name missing or unexpected, a shape that does not fit, a non-float
                or non-finite array, heads that do not divide the width, or feature
                statistics that are not positive.
        """
        if cfg.hidden % cfg.heads:
            raise ValueError(f"model.heads {cfg.heads} must divide model.hidden {cfg.hidden}")
        want = architecture(cfg)
        missing, unexpected = want.keys() - arrays.keys(), arrays.keys() - want.keys()
        if missing or unexpected:
            raise ValueError(
                "weights do not match the architecture "
                f"(missing {sorted(missing)[:5]}, unexpected {sorted(unexpected)[:5]})"
            )
        a: dict[str, np.ndarray] = {}
        for name, shape in want.items():
            v = np.asarray(arrays[name])
            if v.shape != shape:
                raise ValueError(f"weight {name!r} is {v.shape}, the architecture needs {shape}")
            if not np.issubdtype(v.dtype, np.floating):
                raise ValueError(f"weight {name!r} is {v.dtype}, not a floating-point array")
            if not np.all(np.isfinite(v)):
                raise ValueError(f"weight {name!r} holds non-finite values")
            a[name] = np.ascontiguousarray(v, dtype=np.float32)
        # Validates the statistics (positive stds, finite) as a checkpoint load does.
        FeatureStats.from_dict(
            {n: a[n].astype(np.float64) for n in FeatureStats.__dataclass_fields__}
        )
        self.cfg = cfg
        self._a = a
        self.out_scale = a["out_scale"]
        self._f = float(cfg.sigma_floor)

        def lin(p: str) -> _Linear:
            return _Linear(np.ascontiguousarray(a[f"{p}.weight"].T), a[f"{p}.bias"])

        def mlp(p: str, n_hidden: int) -> _MLP:
            return _MLP(tuple(lin(f"{p}.{2 * i}") for i in range(n_hidden + 1)))

        def mha(p: str) -> _Attention:
            w, b, W = a[f"{p}.in_proj_weight"], a[f"{p}.in_proj_bias"], cfg.hidden
            part = [
                _Linear(np.ascontiguousarray(w[i * W : (i + 1) * W].T), b[i * W : (i + 1) * W])
                for i in range(3)
            ]
            packed = _Linear(np.ascontiguousarray(w.T), b)
            return _Attention(*part, packed, lin(f"{p}.out_proj"), cfg.heads)

        self._low_embed = mlp("low.embed", cfg.embed_layers)
        self._low_self = mha("low.self_attn")
        self._low_key = mlp("low.key", 1)
        self._low_cross = mha("low.cross_attn")
        self._low_latent = mlp("low.latent.net", 1)
        self._low_decoder = mlp("low.decoder", cfg.decoder_layers)
        self._res_embed = mlp("res.embed", cfg.embed_layers)
        self._res_latent = mlp("res.latent.net", 1)
        self._res_key = mlp("res.key", 1) if cfg.residual_attention else None
        self._res_cross = mha("res.cross_attn") if cfg.residual_attention else None
        self._res_decoder = mlp("res.decoder", cfg.decoder_layers)
        self._gain = a.get("res.gain")
        self._persist = a.get("res.persist")
        self._imu_gain = a.get("res.imu_gain")
        self._one_row = FusedOneRow(cfg, a)

    def predict_one(self, s: Samples, observed: bool) -> tuple[np.ndarray, np.ndarray]:
        """The one-row step the estimator runs: ``(μ, σ)`` ``[6]`` float32 (body increment,
        physical units) of the one-row sample ``s``, by the fused plan
        (:mod:`mfrpinp.core.serving_fused`: the same function as :meth:`predict` with a third
        of its numpy calls; they differ by float32 rounding only)."""
        return self._one_row.predict(s, observed)

    def arrays(self) -> dict[str, np.ndarray]:
        """The float32 arrays it was built from (copies), by name."""
        return {k: v.copy() for k, v in self._a.items()}

    def _sigma(self, raw: np.ndarray) -> np.ndarray:
        f = self._f
        return self.out_scale * (f + (1 - f) * _softplus(raw))

    def predict(self, s: Samples, residual_observed: np.ndarray | None = None) -> NumpyPrediction:
        """The one-step prediction of ``s`` (B rows, ``N ≥ 1`` context points).

        ``residual_observed`` ``[B]`` bool overrides ``s.residual_observed`` (where False the
        persistence term ``β·ρ_k`` is off, as in :func:`~mfrpinp.core.model.predict_states`).
        """
        a, Z = self._a, self.cfg.latent_dim
        f32 = np.float32
        ctx_x, ctx_res = s.ctx_x.astype(f32), s.ctx_res.astype(f32)
        tgt_x, prior_g1, prior_g2 = (
            s.tgt_x.astype(f32),
            s.prior_g1.astype(f32),
            s.prior_g2.astype(f32),
        )
        obs = s.residual_observed if residual_observed is None else residual_observed
        obs = np.asarray(obs, dtype=f32).reshape(-1)
        if self.cfg.hide_own_residuals:  # as MFRPINP._inputs: no own corrections as context
            ctx_res = ctx_res * obs[:, None, None]
        # Standardised inputs (MFRPINP._inputs).
        xc = (ctx_x - a["x_mean"]) / a["x_std"]
        xt = (tgt_x - a["x_mean"]) / a["x_std"]
        fc = (s.ctx_f.astype(f32) - a["f_mean"]) / a["f_std"]
        ft = (s.tgt_f.astype(f32) - a["f_mean"]) / a["f_std"]
        lc = (s.ctx_lf.astype(f32) - a["lf_mean"]) / a["lf_std"]
        prior = (prior_g1 - a["lf_mean"]) / a["lf_std"]
        hc = np.concatenate([xc, fc, (ctx_res - a["res_mean"]) / a["res_std"]], axis=-1)
        ht = np.concatenate([xt, ft], axis=-1)
        # LF NP: embedding → self-attention + LayerNorm → mean-pooled latent, cross-attention.
        h = self._low_embed(np.concatenate([xc, lc], axis=-1))
        rep = _layer_norm(
            h + self._low_self.self_attend(h), a["low.norm.weight"], a["low.norm.bias"]
        )
        z_low = self._low_latent(rep.mean(axis=1))[:, :Z]
        # The key MLP maps x_T and x_C alike (shared); one call on both.
        keys = self._low_key(np.concatenate([xt[:, None], xc], axis=1))
        attn = self._low_cross.cross(keys[:, :1], keys[:, 1:], rep)[:, 0]
        out = self._low_decoder(np.concatenate([xt, z_low, attn, prior], axis=-1))
        mu_low = prior_g1 + self.out_scale * out[:, :STATE_DIM]
        sig_low = self._sigma(out[:, STATE_DIM:])
        # Residual NP (MFRPINP._residual) with r̂ = g2 − μ_low.
        e_c = self._res_embed(hc)
        z_high = self._res_latent(np.concatenate([e_c.mean(axis=1), z_low], axis=-1))[:, :Z]
        if self._res_key is not None and self._res_cross is not None:
            rk = self._res_key(np.concatenate([ht[:, None], hc[..., : X_DIM + F_DIM]], axis=1))
            attn_r = self._res_cross.cross(rk[:, :1], rk[:, 1:], e_c)[:, 0]
        else:
            attn_r = np.zeros((e_c.shape[0], 0), dtype=f32)
        r_hat = prior_g2 - mu_low
        r_hat_n = (r_hat - a["rhat_mean"]) / a["rhat_std"]
        out = self._res_decoder(np.concatenate([ht, z_high, attn_r, r_hat_n], axis=-1))
        mu_r = self.out_scale * out[:, :STATE_DIM]
        if self._gain is not None:
            mu_r = mu_r + self._gain * r_hat
        if self._persist is not None:
            # Newest observed g2 residual, rescaled to this step's Δk; off inside a recursion.
            last = ctx_res[:, -1, STATE_DIM:]
            ratio = tgt_x[:, 2:3] / ctx_x[:, -1, 2:3]
            ratio = ratio * obs[:, None]
            mu_r = mu_r + self._persist * ratio * last
        if self._imu_gain is not None:
            # The gyro's yaw step and rate vs g2's where the IMU sample is fresh (flag).
            dk, gz, ok = tgt_x[:, 2], tgt_x[:, 4], tgt_x[:, X_DIM - 1]
            g = self._imu_gain
            mu_r = mu_r.copy()
            mu_r[:, 2] += g[0] * (ok * (gz * dk - prior_g2[:, 2]))
            mu_r[:, 5] += g[1] * (ok * (gz - prior_g2[:, 5]))
        sig_r = self._sigma(out[:, STATE_DIM:])
        var = sig_low**2 + sig_r**2
        return NumpyPrediction(mu_low, sig_low, mu_r, sig_r, mu_low + mu_r, var, np.sqrt(var))


def numpy_predictor(
    fwd: NumpyMFRPINP,
) -> Callable[[Samples, bool], tuple[np.ndarray, np.ndarray]]:
    """The estimator's ``Predict`` over the numpy forward: ``(μ [6] inertial float64, σ_inc
    [6] body-increment float64)`` of a one-row sample, as ``mfrpinp.core.model.predict_states``
    turns the torch prediction into them (``mu`` via :func:`from_increment`, ``sigma_inc`` =
    the fused σ)."""

    def predict(sample: Samples, observed: bool) -> tuple[np.ndarray, np.ndarray]:
        mu_inc, sigma = fwd.predict_one(sample, observed)
        # One row: the float version of from_increment (the same operations, no arrays).
        mu = from_increment_one(mu_inc.astype(np.float64).tolist(), sample.anchor[0].tolist())
        return np.array(mu), sigma.astype(np.float64)

    return predict
