"""Replay buffers on disk: safetensors (named tensors, no pickle), oldest row first."""

from __future__ import annotations

import os
from pathlib import Path

import torch
from safetensors.torch import load_file, save

from mfrpinp.core.model.buffer import ReplayBuffer
from mfrpinp.io.atomic import atomic_write_bytes
from mfrpinp.io.checkpoint import CheckpointError


def save_replay(buf: ReplayBuffer, path: str | os.PathLike[str]) -> None:
    """Write the buffer's rows in FIFO order atomically (temp file + rename)."""
    tensors = buf.rows()
    atomic_write_bytes(Path(path), save(tensors, metadata={"rows": str(len(buf))}))


def load_replay(path: str | os.PathLike[str], capacity: int) -> ReplayBuffer:
    """Rebuild a buffer (keeps the newest ``capacity`` rows). Raises CheckpointError."""
    try:
        tensors = load_file(str(path))
    except Exception as exc:  # noqa: BLE001 - safetensors raises several types
        raise CheckpointError(f"{path}: unreadable replay buffer ({exc})") from None
    if len({v.shape[0] for v in tensors.values()}) > 1:
        raise CheckpointError(f"{path}: replay tensors have different row counts")
    for k, v in tensors.items():
        if v.dtype.is_floating_point and not bool(torch.isfinite(v).all()):
            raise CheckpointError(f"{path}: replay tensor {k} holds non-finite values")
    return ReplayBuffer.from_rows(tensors, capacity)
