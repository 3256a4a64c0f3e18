"""MFR-PINP's trainer: the one training loop (:mod:`.loop`) around an :class:`MFRPINP`.

What is MFR-PINP's own here: building the model from a seed, Adam's second parameter group
for the O(1) physics gains, the LF samples (Algorithm 1's ``D_rb^low``) and the frozen LF
decoder's refresh every ``train.freeze_every`` iterations.

Replay (Algorithm 1's ``D_rb^low`` and ``D_rb^high``): two FIFO :class:`ReplayBuffer` s of
``TrainConfig.buffer_size`` samples each. :attr:`Trainer.buffer` holds HF samples (anchor and
label are HF states; rows without a label are dropped from a batch); :attr:`Trainer.lf_buffer`
holds LF samples, whose anchors need not be HF states — online, the inference's own published
estimates, so the LF NP learns on the anchors it will see in a recursion — and which need no
label (the LF target is g1). Each iteration draws an HF batch and, when the LF buffer has
samples, an LF batch of the same size: the LF ELBO is computed on the LF batch, the residual
ELBO on the HF batch. Offline (no LF samples) both ELBOs use the HF batch.

The names that lived here before inference and the loop had their own modules are re-exported
(``predict_states``, ``evaluate``, ``Metrics``, ``ReplayBuffer``, ``multistep_nll`` …).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mfrpinp.config import ModelConfig, TrainConfig
from mfrpinp.core.feature_stats import FeatureStats
from mfrpinp.core.features import Samples
from mfrpinp.core.model.buffer import CHAIN, ReplayBuffer
from mfrpinp.core.model.inference import (
    HeadMetrics,
    Metrics,
    evaluate,
    physics_baselines,
    predict_states,
)
from mfrpinp.core.model.loop import (
    StepRecord,
    TrainingLoop,
    hide_imu,
    hide_persistence,
    multistep_nll,
    seeded_model,
)
from mfrpinp.core.model.networks import MFRPINP

__all__ = [
    "CHAIN",
    "HeadMetrics",
    "Metrics",
    "ReplayBuffer",
    "StepRecord",
    "Trainer",
    "evaluate",
    "hide_imu",
    "hide_persistence",
    "multistep_nll",
    "physics_baselines",
    "predict_states",
]


class Trainer(TrainingLoop):
    """The training loop around MFR-PINP (:class:`~mfrpinp.core.model.loop.TrainingLoop`).

    Args:
        model_cfg / train_cfg: the ``model`` and ``train`` config sections.
        stats: feature statistics (from the training split); ignored when ``model`` is given.
        model: an existing model to continue training (e.g. loaded from a checkpoint).
        seed: overrides ``train_cfg.seed``; it fixes the initial weights, batches and latent
            noise.
    """

    model: MFRPINP

    def __init__(
        self,
        model_cfg: ModelConfig,
        train_cfg: TrainConfig,
        stats: FeatureStats | None = None,
        model: MFRPINP | None = None,
        seed: int | None = None,
    ) -> None:
        self.model_cfg = model_cfg
        seed = train_cfg.seed if seed is None else int(seed)
        def build(st: FeatureStats) -> MFRPINP:
            fresh = MFRPINP(model_cfg, st)
            if train_cfg.zero_init_corrections:
                fresh.zero_corrections()
            return fresh

        model = seeded_model(model, stats, seed, build)
        gains = {id(p) for p in model.gain_parameters()}
        rest = [p for p in model.trainable() if id(p) not in gains]
        groups: list[dict[str, Any]] = [{"params": rest}]
        if gains:
            # O(1) physics gains: their own learning rate and no weight decay towards 0.
            groups.append(
                {"params": model.gain_parameters(), "lr": train_cfg.gain_lr, "weight_decay": 0.0}
            )
        super().__init__(
            model,
            train_cfg,
            seed,
            groups,
            context_len=model_cfg.context_len,
            imu_inputs=model_cfg.imu_features,
            persistence_inputs=model_cfg.residual_persistence,
        )

    def add_lf(self, samples: Samples) -> None:
        """Put LF samples (any anchors, labels ignored) into the LF buffer; ValueError as
        :meth:`add`. Only meaningful with ``lf_target == "g1"`` (else refused)."""
        if self.model_cfg.lf_target != "g1":
            raise ValueError("LF samples need model.lf_target='g1' (they carry no HF label)")
        self._check_context(samples)
        arrays = samples.arrays()
        arrays["label"] = np.full_like(samples.label, np.nan)
        arrays["has_label"] = np.zeros(len(samples), dtype=bool)
        self.lf_buffer.add(Samples(**arrays))
        self.counters["lf_samples_added"] += len(samples)

    def _refresh(self, iteration: int) -> bool:
        """Every ``train.freeze_every`` iterations the frozen LF decoder takes the live one."""
        if iteration % self.cfg.freeze_every != 0:
            return False
        self.model.refresh_frozen()
        self.counters["refreshes"] += 1
        return True
