"""The typed batch every learned model reads: :class:`Batch`, torch tensors of :class:`Samples`.

Notation: ``B`` rows (or ``[W, K]`` chains of K steps, :meth:`ReplayBuffer.sample_windows`),
``N`` context points; feature shapes as in :class:`~mfrpinp.core.features.Samples`.

The replay buffer stores rows in the dict layout of :func:`to_tensors` (its persisted file is
that dict); a :class:`Batch` is what a model is handed. Models also accept that dict at their
boundary (:meth:`Batch.of`) so that code holding one (a traced forward, older callers) keeps
working; inside, every field is an attribute — a misspelt key is an AttributeError, not a
silently missing feature.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import torch

from mfrpinp.core.features import Samples


def to_tensors(s: Samples, device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
    """Samples → float32 tensors (anchor and label in float64 for exact state decoding), in
    the replay buffer's dict layout (:class:`Batch`'s fields by name)."""
    out = {k: torch.as_tensor(getattr(s, k), dtype=torch.float32, device=device) for k in s.INPUTS}
    out["label"] = torch.as_tensor(s.label, dtype=torch.float32, device=device)
    out["has_label"] = torch.as_tensor(s.has_label, device=device)
    out["anchor"] = torch.as_tensor(s.anchor, dtype=torch.float64, device=device)
    out["residual_observed"] = torch.as_tensor(
        s.residual_observed, dtype=torch.float32, device=device
    )
    return out


@dataclass(frozen=True)
class Batch:
    """A batch of samples as tensors (physical units, as built by the feature builder).

    Attributes (``[B, ...]``; float32 unless noted):
        ctx_x ``[B, N, 8]``, ctx_f ``[B, N, 3]``, ctx_lf ``[B, N, 6]``, ctx_res ``[B, N, 12]``:
            the context transitions.
        tgt_x ``[B, 8]``, tgt_f ``[B, 3]``, prior_g1 / prior_g2 ``[B, 6]``: the target step.
        label ``[B, 6]``: the HF increment at k+1 (0 where there is none: see has_label).
        has_label ``[B]`` bool.
        anchor ``[B, 6]`` float64: the state x̂_k the increments are relative to.
        residual_observed ``[B]`` 0/1: whether the newest context residual was observed (HF
            anchors at k−1 and k); 0 inside a recursion, where it would be the model's own
            correction.
    """

    ctx_x: torch.Tensor
    ctx_f: torch.Tensor
    ctx_lf: torch.Tensor
    ctx_res: torch.Tensor
    tgt_x: torch.Tensor
    tgt_f: torch.Tensor
    prior_g1: torch.Tensor
    prior_g2: torch.Tensor
    label: torch.Tensor
    has_label: torch.Tensor
    anchor: torch.Tensor
    residual_observed: torch.Tensor

    @classmethod
    def from_samples(cls, s: Samples, device: torch.device | str = "cpu") -> Batch:
        """The batch of ``s`` (:func:`to_tensors`' dtypes)."""
        return cls(**to_tensors(s, device))

    @classmethod
    def of(cls, b: Batch | Mapping[str, torch.Tensor]) -> Batch:
        """``b`` itself, or the batch of a :func:`to_tensors`-layout dict. A dict without
        ``residual_observed`` (a buffer saved before that field) reads as all observed —
        ``x · 1`` is ``x`` exactly, so that is what such a dict always meant."""
        if isinstance(b, Batch):
            return b
        d = dict(b)
        if "residual_observed" not in d:
            d["residual_observed"] = torch.ones(d["anchor"].shape[:-1], dtype=torch.float32)
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})

    def __len__(self) -> int:
        return int(self.anchor.shape[0])

    def replace(self, **fields: torch.Tensor) -> Batch:
        """A copy with ``fields`` replaced (the tensors of ``self`` are shared, not copied)."""
        return dataclasses.replace(self, **fields)

    def map(self, fn: Callable[[torch.Tensor], torch.Tensor]) -> Batch:
        """``fn`` applied to every field (e.g. a row selection or a reshape)."""
        return Batch(**{f.name: fn(getattr(self, f.name)) for f in dataclasses.fields(self)})

    def select(self, rows: torch.Tensor | slice) -> Batch:
        """Rows ``rows`` (an index tensor, boolean mask or slice) of every field."""
        return self.map(lambda v: v[rows])

    def as_dict(self) -> dict[str, torch.Tensor]:
        """The :func:`to_tensors` layout (the same tensors)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
