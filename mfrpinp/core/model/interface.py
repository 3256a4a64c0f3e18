"""The one interface a learned one-step model implements (MFR-PINP and the DKF comparator).

With it, one training loop (:class:`~mfrpinp.core.model.loop.TrainingLoop`: the same IMU
dropout, non-finite skip and restore, clipping and Adam for every model), one
:func:`~mfrpinp.core.model.inference.predict_states`, one
:func:`~mfrpinp.core.model.inference.evaluate` (one :class:`Metrics` type) and the online
estimator serve any of them.

Notation: ``B`` batch; increments are the body-frame change from the anchor ``x̂_k``
(:func:`~mfrpinp.core.increments.to_increment`) in physical units (m, rad, m/s, rad/s).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Protocol, runtime_checkable

import torch

from mfrpinp.core.model.batch import Batch


@runtime_checkable
class OneStep(Protocol):
    """A one-step prediction in increment space: ``mu`` ``[B, 6]``, its per-state ``sigma``
    ``[B, 6]`` (> 0), and the model's partial predictions (:meth:`heads`)."""

    mu: torch.Tensor
    sigma: torch.Tensor

    def heads(self) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """Named partial predictions ``name → (mu [B, 6], sigma [B, 6])``, same space — what
        the model predicts before its correction (MFR-PINP: ``"low"``, the LF NP alone; the
        DKF: ``"prior"``, its process model before the Kalman update)."""
        ...


@runtime_checkable
class LossTerms(Protocol):
    """One evaluation of a training loss: the scalar ``loss`` to minimise and its named
    parts (scalars, for the training curves)."""

    loss: torch.Tensor

    def terms(self) -> dict[str, torch.Tensor]: ...


@runtime_checkable
class StateModel(Protocol):
    """A learned one-step state model (a ``torch.nn.Module``).

    ``out_scale`` ``[6]``: the model's output unit per state (the g2 prior's RMS one-step error
    on the training split, :attr:`FeatureStats.out_scale`); losses are computed in it.
    """

    out_scale: torch.Tensor
    training: bool

    def predict(self, b: Batch | Mapping[str, torch.Tensor]) -> OneStep:
        """The served one-step prediction of every row of ``b`` (never reads ``label``)."""
        ...

    def loss(
        self,
        b: Batch | Mapping[str, torch.Tensor],
        generator: torch.Generator | None = None,
        b_low: Batch | Mapping[str, torch.Tensor] | None = None,
    ) -> LossTerms:
        """The training loss on the labelled batch ``b`` (``generator``: the trainer's seeded
        noise, if the model draws any; ``b_low``: an LF batch, for models that take one)."""
        ...

    def trainable(self) -> list[torch.nn.Parameter]:
        """The parameters the optimiser updates."""
        ...

    def named_parameters(self) -> Iterator[tuple[str, torch.nn.Parameter]]: ...

    def train(self, mode: bool = True) -> StateModel: ...

    def eval(self) -> StateModel: ...
