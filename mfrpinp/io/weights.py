"""``Weights`` messages without torch: what they are tied to, how they are verified, and the
numpy serving forward built from them (the robot side imports no torch).

:func:`verified_arrays` is the one acceptance check of a weights message — SHA-256 of its
arrays, config fingerprint, format and checkpoint version, model config — shared by the torch
path (:func:`mfrpinp.io.checkpoint.model_from_weights`, the trainer and tests) and the serving
path (:func:`forward_from_weights`, the inference service). Arrays arrive as named float32
numpy arrays (msgpack, never pickled).
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
from pydantic import ValidationError

from mfrpinp.config import Config, ModelConfig
from mfrpinp.core.serving import NumpyMFRPINP
from mfrpinp.errors import MfrpinpError

FORMAT = "mfrpinp-checkpoint"
CHECKPOINT_VERSION = 1
FINGERPRINT_SECTIONS = ("robot", "model")


class CheckpointError(MfrpinpError):
    """A checkpoint (file or message) is missing, corrupt, tampered with or for another config."""


def fingerprint(cfg: Config) -> str:
    """What weights are tied to: the robot and model config sections."""
    return cfg.fingerprint(*FINGERPRINT_SECTIONS)


def verified_arrays(msg: Any, cfg: Config) -> tuple[ModelConfig, dict[str, np.ndarray]]:
    """The model config and named arrays of a ``Weights`` message, after its checks.

    Raises:
        CheckpointError: hash mismatch, fingerprint for another config, unknown format or
            checkpoint version, or a model config that is invalid or differs from
            ``cfg.model``. (Names, shapes and values are checked by whoever builds a model
            from the arrays.)
    """
    if not msg.verify_hash():
        raise CheckpointError("weights message: SHA-256 does not match its arrays")
    if msg.fingerprint != fingerprint(cfg):
        raise CheckpointError(
            f"weights message: fingerprint {msg.fingerprint} does not match this "
            f"configuration's {fingerprint(cfg)}"
        )
    if msg.meta.get("format") != FORMAT or msg.meta.get("checkpoint_version") != CHECKPOINT_VERSION:
        raise CheckpointError("weights message: unknown format or checkpoint version")
    try:
        mcfg = ModelConfig.model_validate(json.loads(str(msg.meta.get("model_config"))))
    except (ValidationError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"weights message: invalid model config: {exc}") from None
    if mcfg != cfg.model:
        raise CheckpointError("weights message: model config differs from cfg.model")
    return mcfg, msg.to_arrays()


def forward_from_weights(msg: Any, cfg: Config) -> NumpyMFRPINP:
    """The numpy serving forward of a ``Weights`` message for ``cfg`` (no torch).

    Raises:
        CheckpointError: everything :func:`verified_arrays` refuses, and arrays that do not
            fit the architecture, are not floating point, hold non-finite values or carry
            invalid feature statistics.
    """
    mcfg, arrays = verified_arrays(msg, cfg)
    try:
        return NumpyMFRPINP(mcfg, arrays)
    except ValueError as exc:
        raise CheckpointError(f"weights message: {exc}") from None
