"""Replay buffers on disk: safetensors (named tensors, no pickle), oldest row first."""

from __future__ import annotations

import os
from pathlib import Path

import torch
from safetensors.torch import load_file, save

from mfrpinp.core.model.trainer import ReplayBuffer
from mfrpinp.io.atomic import atomic_write_bytes
from mfrpinp.io.checkpoint import CheckpointError


def save_replay(buf: ReplayBuffer, path: str | os.PathLike[str]) -> None:
    """Write the buffer's rows in FIFO order atomically (temp file + rename)."""
    path = Path(path)
    data = buf._data  # noqa: SLF001 - persistence is the buffer's own concern
    tensors: dict[str, torch.Tensor] = {}
    if data is not None and len(buf):
        n = len(buf)
        order = (
            torch.arange(n)
            if n < buf.capacity
            else (buf._next + torch.arange(buf.capacity)) % buf.capacity  # noqa: SLF001
        )
        tensors = {k: v[order].contiguous() for k, v in data.items()}
    atomic_write_bytes(path, save(tensors, metadata={"rows": str(len(buf))}))


def load_replay(path: str | os.PathLike[str], capacity: int) -> ReplayBuffer:
    """Rebuild a buffer (keeps the newest ``capacity`` rows). Raises CheckpointError."""
    buf = ReplayBuffer(capacity)
    try:
        tensors = load_file(str(path))
    except Exception as exc:  # noqa: BLE001 - safetensors raises several types
        raise CheckpointError(f"{path}: unreadable replay buffer ({exc})") from None
    if not tensors:
        return buf
    sizes = {v.shape[0] for v in tensors.values()}
    if len(sizes) != 1:
        raise CheckpointError(f"{path}: replay tensors have different row counts")
    n = sizes.pop()
    keep = min(n, capacity)
    data = {}
    for k, v in tensors.items():
        if v.dtype.is_floating_point and not bool(torch.isfinite(v).all()):
            raise CheckpointError(f"{path}: replay tensor {k} holds non-finite values")
        rows = v[n - keep :]
        full = v.new_zeros((capacity, *v.shape[1:]))
        full[:keep] = rows
        data[k] = full
    buf._data = data  # noqa: SLF001
    buf._size = keep  # noqa: SLF001
    buf._next = keep % capacity  # noqa: SLF001
    return buf
