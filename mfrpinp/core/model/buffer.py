"""The replay buffer (Algorithm 1's ``D_rb^low`` / ``D_rb^high``): a FIFO of samples as tensors,
with the links between consecutive wheel steps that the multi-step loss draws chains from.

Rows are stored in the :func:`~mfrpinp.core.model.batch.to_tensors` dict layout plus the
``CHAIN`` column (that dict is also what :mod:`mfrpinp.io.replay` persists); draws come out as
:class:`~mfrpinp.core.model.batch.Batch`.
"""

from __future__ import annotations

import numpy as np
import torch

from mfrpinp.core.features import Samples
from mfrpinp.core.model.batch import Batch, to_tensors
from mfrpinp.core.units import NS

# Buffer field: the next row holds this row's next wheel step (same stream, labelled, HF-anchored).
CHAIN = "chain_next"


def _chainable(s: Samples) -> np.ndarray:
    """``[B]`` bool: labelled and HF-anchored (``residual_observed``), so chainable."""
    return s.has_label & np.asarray(s.residual_observed, dtype=bool)


def _follows(prev_stamp_ns: np.ndarray, s: Samples) -> np.ndarray:
    """``[B]`` bool: sample ``i`` of ``s`` is the step right after a step whose target stamp
    is ``prev_stamp_ns[i]`` (its anchor instant ``stamp − Δ`` is that stamp, to 1 µs)."""
    start = s.stamp_ns - np.round(s.tgt_x[:, 2] * NS).astype(np.int64)
    return np.abs(start - prev_stamp_ns) <= 1000


def _chains_on(s: Samples) -> np.ndarray:
    """``[B]`` bool: sample ``i+1`` of ``s`` is the next wheel step after sample ``i``, both
    chainable (:func:`_chainable`): a pair the multi-step loss may chain."""
    out = np.zeros(len(s), dtype=bool)
    if len(s) > 1:
        ok = _chainable(s)
        nxt = s.select(slice(1, None))
        out[:-1] = _follows(s.stamp_ns[:-1], nxt) & ok[:-1] & ok[1:]
    return out


class ReplayBuffer:
    """Fixed-capacity FIFO of samples, stored as tensors (:func:`to_tensors` layout).

    Each row also records whether the next row holds its next wheel step (``CHAIN``: set
    within an :meth:`add` and from the newest row on to the next add's first sample when that
    is its next step; cleared when the successor is overwritten by another step), so that
    chains of consecutive steps can be drawn for the multi-step loss (:meth:`sample_windows`)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = int(capacity)
        self._data: dict[str, torch.Tensor] | None = None
        self._next = 0
        self._size = 0
        self._starts: tuple[int, torch.Tensor] | None = None  # window_starts' cache
        # (target stamp, chainable) of the newest row added, to chain the next add on to it.
        self._last: tuple[int, bool] | None = None

    def __len__(self) -> int:
        return self._size

    def add(self, samples: Samples) -> None:
        """Append samples (the oldest are dropped beyond capacity). Refuses non-finite inputs."""
        if len(samples) == 0:
            return
        samples.check_finite(need_label=True)
        if len(samples) > self.capacity:
            samples = samples.select(slice(len(samples) - self.capacity, None))
        t = to_tensors(samples)
        t["label"] = torch.nan_to_num(t["label"], nan=0.0)
        t[CHAIN] = torch.as_tensor(_chains_on(samples))
        if self._data is None:
            self._data = {k: v.new_zeros((self.capacity, *v.shape[1:])) for k, v in t.items()}
        elif t["ctx_x"].shape[1:] != self._data["ctx_x"].shape[1:]:
            raise ValueError("samples have a different context length than the buffer")
        for k, v in t.items():
            if k == CHAIN and k not in self._data:  # restored from before chains: none known
                self._data[k] = v.new_zeros((self.capacity, *v.shape[1:]))
            elif k not in self._data:  # a buffer restored from before this field: observed
                self._data[k] = v.new_ones((self.capacity, *v.shape[1:]))
        n = len(samples)
        idx = (self._next + torch.arange(n)) % self.capacity
        # The newest row before this batch chains on to its first sample when that is its
        # next step (online samples arrive a few steps at a time).
        before = (self._next - 1) % self.capacity
        link = False
        if self._size and self._last is not None and len(samples) <= self.capacity - 1:
            first = samples.select(slice(0, 1))
            link = bool(_follows(np.array([self._last[0]]), first)[0])
            link &= self._last[1] and bool(_chainable(first)[0])
        for k, v in t.items():
            self._data[k][idx] = v
        self._data[CHAIN][before] = link
        self._last = (int(samples.stamp_ns[-1]), bool(_chainable(samples)[-1]))
        self._next = (self._next + n) % self.capacity
        self._size = min(self.capacity, self._size + n)
        self._starts = None

    def rows(self) -> dict[str, torch.Tensor]:
        """The stored rows, oldest first: ``{field: [len(self), ...]}`` (copies, in the
        :func:`to_tensors` layout; label NaNs stored as 0). Empty dict when nothing was added.
        What persistence writes; :meth:`from_rows` rebuilds the same buffer from it."""
        if self._data is None or self._size == 0:
            return {}
        n = self._size
        # Once full, the oldest row sits where the next one will be written.
        start = self._next if n == self.capacity else 0
        order = (start + torch.arange(n)) % self.capacity
        return {k: v[order].contiguous() for k, v in self._data.items()}

    @classmethod
    def from_rows(cls, rows: dict[str, torch.Tensor], capacity: int) -> ReplayBuffer:
        """A buffer of ``capacity`` holding ``rows`` (oldest first, as :meth:`rows` gives;
        only the newest ``capacity`` are kept). Raises ValueError if the fields have
        different row counts."""
        buf = cls(capacity)
        if not rows:
            return buf
        sizes = {v.shape[0] for v in rows.values()}
        if len(sizes) != 1:
            raise ValueError("replay rows have different row counts per field")
        n = sizes.pop()
        keep = min(n, buf.capacity)
        data = {}
        for k, v in rows.items():
            full = v.new_zeros((buf.capacity, *v.shape[1:]))
            full[:keep] = v[n - keep :]
            data[k] = full
        if CHAIN in data:  # the newest kept row's successor is not in the buffer
            data[CHAIN][keep - 1 :] = False
        buf._data = data
        buf._size = keep
        buf._next = keep % buf.capacity
        return buf

    def sample(self, batch_size: int, generator: torch.Generator) -> Batch:
        """A uniformly drawn batch (with replacement) of ``min(batch_size, len)`` rows."""
        if self._data is None or self._size == 0:
            raise RuntimeError("the replay buffer is empty")
        n = min(batch_size, self._size)
        idx = torch.randint(0, self._size, (n,), generator=generator)
        return Batch.of({k: v[idx] for k, v in self._data.items() if k != CHAIN})

    def window_starts(self, k: int) -> torch.Tensor:
        """Buffer rows ``[S]`` that start a chain of ``k`` consecutive wheel steps (rows
        r … r+k−1, positions modulo the capacity, each the next step of the one before)."""
        if self._data is None or self._size == 0:
            return torch.zeros(0, dtype=torch.long)
        if self._starts is None or self._starts[0] != k:
            link = self._data[CHAIN].clone()
            link[self._size :] = False
            ok = torch.ones_like(link)
            for j in range(k - 1):
                ok &= torch.roll(link, -j)
            ok[self._size :] = False
            self._starts = (k, torch.nonzero(ok).reshape(-1))
        return self._starts[1]

    def sample_windows(self, k: int, n: int, generator: torch.Generator) -> Batch | None:
        """``n`` chains of ``k`` consecutive steps, drawn uniformly (with replacement): each
        field ``[n, k, ...]``; None when the buffer holds no such chain."""
        starts = self.window_starts(k)
        if starts.numel() == 0 or self._data is None:
            return None
        pick = starts[torch.randint(0, starts.numel(), (n,), generator=generator)]
        rows = (pick[:, None] + torch.arange(k)[None, :]) % self.capacity
        return Batch.of({key: v[rows] for key, v in self._data.items() if key != CHAIN})
