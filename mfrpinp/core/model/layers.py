"""The building blocks of the MFR-PINP networks (torch): MLPs, attention, diagonal Gaussians.

Shapes: ``B`` batch, ``L`` sequence (context points), ``W`` width, ``D`` a Gaussian's
dimension. Used by :mod:`mfrpinp.core.model.networks` (and mirrored in numpy by
:mod:`mfrpinp.core.serving`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional

LOG_2PI = math.log(2 * math.pi)


def mlp(n_in: int, width: int, n_hidden: int, n_out: int) -> nn.Sequential:
    """``n_hidden`` ReLU layers of ``width`` then a linear layer to ``n_out``."""
    layers: list[nn.Module] = []
    d = n_in
    for _ in range(n_hidden):
        layers += [nn.Linear(d, width), nn.ReLU()]
        d = width
    layers.append(nn.Linear(d, n_out))
    return nn.Sequential(*layers)


class Attention(nn.MultiheadAttention):
    """``nn.MultiheadAttention(W, heads, batch_first=True)`` — same parameters, same state-dict
    names (``in_proj_weight``, ``in_proj_bias``, ``out_proj``), same outputs bit for bit — with
    a forward that stays batch-first: torch's own forward transposes every input to
    sequence-first and back (a copy each way and in the backward), ~10 % of a training
    iteration at batch 2000. No masks, no dropout, no attention weights.

    ``query [B, Lq, W]``, ``key``/``value [B, Lk, W]`` → ``([B, Lq, W], None)``."""

    def __init__(self, width: int, heads: int) -> None:
        super().__init__(width, heads, batch_first=True)

    def forward(  # type: ignore[override]
        self, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor,
        need_weights: bool = False,
    ) -> tuple[torch.Tensor, None]:  # fmt: skip
        if need_weights:
            raise ValueError("Attention returns no attention weights")
        B, Lq, W = query.shape
        H = self.num_heads
        D = W // H
        if query is key and key is value:  # self-attention: one packed projection
            qkv = functional.linear(query, self.in_proj_weight, self.in_proj_bias)
            q, k, v = qkv.view(B, Lq, 3, H, D).permute(2, 0, 3, 1, 4).unbind(0)
        else:
            wq, wk, wv = self.in_proj_weight.chunk(3)
            bq, bk, bv = self.in_proj_bias.chunk(3)
            Lk = key.shape[1]
            q = functional.linear(query, wq, bq).view(B, Lq, H, D).transpose(1, 2)
            k = functional.linear(key, wk, bk).view(B, Lk, H, D).transpose(1, 2)
            v = functional.linear(value, wv, bv).view(B, Lk, H, D).transpose(1, 2)
        o = functional.scaled_dot_product_attention(q, k, v)  # [B, H, Lq, D]
        return self.out_proj(o.transpose(1, 2).reshape(B, Lq, W)), None


@dataclass
class Gaussian:
    """Diagonal Gaussian; ``mean``/``std`` ``[B, D]``."""

    mean: torch.Tensor
    std: torch.Tensor

    def rsample(self, generator: torch.Generator | None) -> torch.Tensor:
        eps = torch.randn(
            self.mean.shape, generator=generator, dtype=self.mean.dtype, device=self.mean.device
        )
        return self.mean + self.std * eps

    def kl(self, other: Gaussian) -> torch.Tensor:
        """``KL(self ‖ other)`` summed over the last axis: ``[B]``."""
        v1, v2 = self.std**2, other.std**2
        return 0.5 * torch.sum(
            v1 / v2 + (other.mean - self.mean) ** 2 / v2 - 1.0 + torch.log(v2) - torch.log(v1),
            dim=-1,
        )


def gaussian_loglik(y: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """``log N(y | mean, std²)`` summed over the last axis: ``[B]``."""
    return -0.5 * torch.sum(((y - mean) / std) ** 2 + 2 * torch.log(std) + LOG_2PI, dim=-1)


class LatentHead(nn.Module):
    """``h [B, n_in]`` → diagonal Gaussian over ``z`` latents: mean and std
    ``floor + (1 − floor)·sigmoid(raw)``, each ``[B, z]``."""

    def __init__(self, n_in: int, width: int, z: int, floor: float) -> None:
        super().__init__()
        self.net = mlp(n_in, width, 1, 2 * z)
        self.floor = floor

    def forward(self, h: torch.Tensor) -> Gaussian:
        out = self.net(h)
        mean, raw = out.chunk(2, dim=-1)
        return Gaussian(mean, self.floor + (1 - self.floor) * torch.sigmoid(raw))
