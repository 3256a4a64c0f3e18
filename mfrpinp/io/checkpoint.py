"""Model checkpoints on disk (safetensors + JSON) and on the wire (``Weights``) — never pickle.

A checkpoint is a directory with two files:

* ``weights.safetensors`` — every tensor of :meth:`MFRPINP.state_dict` (parameters, the frozen LF
  decoder copy ``frozen_decoder.*`` and the feature-statistics buffers), plus the Adam moments
  ``optim.*`` when a trainer is saved (for resuming).
* ``meta.json`` — ``format``, ``checkpoint_version``, the package version, the config
  ``fingerprint`` (``cfg.fingerprint("robot", "model")``), the ``model`` and ``robot`` config
  sections, the feature normalisation, the architecture (tensor name → shape), the trainer
  counters and ``weights_sha256`` (SHA-256 of the weights file).

Each file is written to a temporary name and renamed into place, weights first: ``meta.json`` is
the commit record, so a crash mid-save leaves either the old checkpoint or a weights file whose
hash does not match (refused on load), never a silently mixed one.

Loading reads JSON and safetensors only (no ``torch.load``, no unpickling), verifies the hash,
the fingerprint (against the caller's config when given) and every tensor's name and shape, and
raises :class:`CheckpointError` with a clear message otherwise.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import ValidationError
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from mfrpinp import __version__
from mfrpinp.config import Config, ModelConfig, RobotParams
from mfrpinp.core.feature_stats import FeatureStats
from mfrpinp.core.model.networks import MFRPINP

# The wire's facts live in the torch-free module (the robot side reads weights without torch).
from mfrpinp.io.atomic import atomic_write_bytes
from mfrpinp.io.weights import (
    CHECKPOINT_VERSION,
    FINGERPRINT_SECTIONS,
    FORMAT,
    CheckpointError,
    fingerprint,
    verified_arrays,
)

WEIGHTS_FILE = "weights.safetensors"
META_FILE = "meta.json"
MAX_META_BYTES = 16 * 1024 * 1024

__all__ = [
    "CHECKPOINT_VERSION",
    "FINGERPRINT_SECTIONS",
    "FORMAT",
    "CheckpointError",
    "LoadedCheckpoint",
    "fingerprint",
    "load_checkpoint",
    "model_from_weights",
    "model_to_weights",
    "save_checkpoint",
]


@dataclass
class LoadedCheckpoint:
    model: MFRPINP
    meta: dict[str, Any]
    optimizer: dict[str, torch.Tensor] = field(default_factory=dict)


def _architecture(model: MFRPINP) -> dict[str, list[int]]:
    return {k: list(v.shape) for k, v in model.state_dict().items()}


def save_checkpoint(
    directory: str | os.PathLike[str],
    model: MFRPINP,
    cfg: Config,
    counters: dict[str, int] | None = None,
    optimizer: dict[str, torch.Tensor] | None = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write ``directory/weights.safetensors`` and ``directory/meta.json``; returns the dir.

    Args:
        model: the model (its ``cfg`` must equal ``cfg.model``).
        cfg: the whole configuration (fingerprint, robot and model sections are recorded).
        counters: trainer counters (iteration, skipped, refreshes …).
        optimizer: :meth:`Trainer.optimizer_arrays` for resuming (optional).
        extra: more JSON-serialisable metadata (e.g. final metrics).

    Raises:
        CheckpointError: the model does not match ``cfg.model`` or holds non-finite values.
    """
    if model.cfg != cfg.model:
        raise CheckpointError("model was built with a different model config than cfg.model")
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    for k, v in (optimizer or {}).items():
        if not k.startswith("optim."):
            raise CheckpointError(f"optimizer array {k!r} must be named optim.*")
        tensors[k] = v.detach().contiguous().clone()
    for k, v in tensors.items():
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise CheckpointError(f"refusing to save non-finite tensor {k!r}")
    blob = st_save(tensors, metadata={"format": FORMAT})
    meta = {
        "format": FORMAT,
        "checkpoint_version": CHECKPOINT_VERSION,
        "package_version": __version__,
        "fingerprint": fingerprint(cfg),
        "model_config": cfg.model.model_dump(mode="json"),
        "robot": cfg.robot.model_dump(mode="json"),
        "feature_stats": model.stats().to_dict(),
        "architecture": _architecture(model),
        "counters": dict(counters or {}),
        "weights_file": WEIGHTS_FILE,
        "weights_sha256": hashlib.sha256(blob).hexdigest(),
        "extra": dict(extra or {}),
    }
    # 0644: a checkpoint is meant to be shared (the helper's default is owner-only).
    atomic_write_bytes(d / WEIGHTS_FILE, blob, mode=0o644)
    meta_json = (json.dumps(meta, indent=2, sort_keys=True) + "\n").encode()
    atomic_write_bytes(d / META_FILE, meta_json, mode=0o644)
    return d


def _read_meta(d: Path) -> dict[str, Any]:
    p = d / META_FILE
    if not p.is_file():
        raise CheckpointError(f"{d}: not a checkpoint ({META_FILE} missing)")
    if p.stat().st_size > MAX_META_BYTES:
        raise CheckpointError(f"{p}: metadata larger than {MAX_META_BYTES} bytes")
    try:
        meta = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{p}: unreadable metadata: {exc}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{p}: not an {FORMAT} metadata file")
    if meta.get("checkpoint_version") != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{p}: checkpoint version {meta.get('checkpoint_version')!r} is not supported "
            f"(this code reads {CHECKPOINT_VERSION})"
        )
    return meta


def _model_config(meta: dict[str, Any], where: str) -> ModelConfig:
    try:
        return ModelConfig.model_validate(meta.get("model_config"))
    except ValidationError as exc:
        raise CheckpointError(f"{where}: invalid model config in the metadata: {exc}") from None


def _build(
    mcfg: ModelConfig, tensors: dict[str, torch.Tensor], stats: FeatureStats, where: str
) -> MFRPINP:
    model = MFRPINP(mcfg, stats)
    expected = model.state_dict()
    got = {k: v for k, v in tensors.items() if not k.startswith("optim.")}
    missing, unexpected = expected.keys() - got.keys(), got.keys() - expected.keys()
    if missing or unexpected:
        raise CheckpointError(
            f"{where}: tensors do not match the architecture "
            f"(missing {sorted(missing)[:5]}, unexpected {sorted(unexpected)[:5]})"
        )
    for k, v in expected.items():
        if tuple(got[k].shape) != tuple(v.shape) or got[k].dtype != v.dtype:
            raise CheckpointError(
                f"{where}: tensor {k!r} is {tuple(got[k].shape)} {got[k].dtype}, "
                f"the architecture needs {tuple(v.shape)} {v.dtype}"
            )
        if v.is_floating_point() and not bool(torch.isfinite(got[k]).all()):
            raise CheckpointError(f"{where}: tensor {k!r} holds non-finite values")
    model.load_state_dict(got, strict=True)
    model.eval()
    return model


def load_checkpoint(
    directory: str | os.PathLike[str], cfg: Config | None = None
) -> LoadedCheckpoint:
    """Load a checkpoint written by :func:`save_checkpoint` (JSON + safetensors only).

    Args:
        cfg: when given, the checkpoint's fingerprint must equal ``cfg.fingerprint("robot",
            "model")`` (weights trained for another robot or architecture are refused).

    Raises:
        CheckpointError: missing files, bad JSON, unsupported version, weights hash mismatch
            (tampering or a torn write), fingerprint mismatch, wrong tensor names/shapes.
    """
    d = Path(directory)
    meta = _read_meta(d)
    mcfg = _model_config(meta, str(d))
    try:
        robot = RobotParams.model_validate(meta.get("robot"))
    except ValidationError as exc:
        raise CheckpointError(f"{d}: invalid robot section in the metadata: {exc}") from None
    recomputed = Config(robot=robot, model=mcfg).fingerprint(*FINGERPRINT_SECTIONS)
    if meta.get("fingerprint") != recomputed:
        raise CheckpointError(
            f"{d}: the recorded fingerprint {meta.get('fingerprint')!r} does not match its own "
            f"robot/model sections ({recomputed}); the metadata was edited"
        )
    if cfg is not None and fingerprint(cfg) != recomputed:
        raise CheckpointError(
            f"{d}: checkpoint fingerprint {recomputed} does not match this configuration's "
            f"{fingerprint(cfg)} (robot or model settings differ)"
        )
    wpath = d / WEIGHTS_FILE
    try:
        blob = wpath.read_bytes()
    except OSError as exc:
        raise CheckpointError(f"{wpath}: cannot read weights: {exc.strerror}") from None
    if hashlib.sha256(blob).hexdigest() != meta.get("weights_sha256"):
        raise CheckpointError(f"{wpath}: SHA-256 does not match {META_FILE} (corrupt or tampered)")
    try:
        tensors = st_load(blob)
    except (SafetensorError, ValueError) as exc:
        raise CheckpointError(f"{wpath}: not a valid safetensors file: {exc}") from None
    try:
        stats = FeatureStats.from_dict(meta.get("feature_stats") or {})
    except ValueError as exc:
        raise CheckpointError(f"{d}: {exc}") from None
    model = _build(mcfg, tensors, stats, str(wpath))
    if not np.allclose(model.stats().out_scale, stats.out_scale, rtol=1e-6):
        raise CheckpointError(f"{d}: feature statistics in the weights and metadata differ")
    optim = {k: v for k, v in tensors.items() if k.startswith("optim.")}
    return LoadedCheckpoint(model=model, meta=meta, optimizer=optim)


# -- the wire ------------------------------------------------------------------------------


def model_to_weights(
    model: MFRPINP,
    cfg: Config,
    version: int,
    stamp_ns: int = 0,
    meta: dict[str, str | int | float] | None = None,
) -> Any:
    """The model as a ``Weights`` message: named float32 arrays + config as JSON strings."""
    from mfrpinp.schemas import Weights

    if model.cfg != cfg.model:
        raise CheckpointError("model was built with a different model config than cfg.model")
    arrays = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in model.state_dict().items()}
    m: dict[str, str | int | float] = {
        "format": FORMAT,
        "checkpoint_version": CHECKPOINT_VERSION,
        "model_config": json.dumps(cfg.model.model_dump(mode="json"), sort_keys=True),
    }
    m.update(meta or {})
    return Weights.from_arrays(version, fingerprint(cfg), arrays, m, stamp_ns=stamp_ns)


def model_from_weights(msg: Any, cfg: Config) -> MFRPINP:
    """Rebuild a model from a ``Weights`` message for ``cfg``.

    Raises:
        CheckpointError: hash mismatch, fingerprint for another config, bad metadata or
            tensors that do not fit the architecture.
    """
    mcfg, arrays = verified_arrays(msg, cfg)
    tensors = {k: torch.from_numpy(np.ascontiguousarray(a)) for k, a in arrays.items()}
    try:
        stats = FeatureStats.from_dict(
            {n: tensors[n].double().tolist() for n in FeatureStats.__dataclass_fields__}
        )
    except (KeyError, ValueError) as exc:
        raise CheckpointError(f"weights message: bad feature statistics: {exc}") from None
    return _build(mcfg, tensors, stats, "weights message")
