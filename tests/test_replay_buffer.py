"""The replay buffer's FIFO contents (ReplayBuffer.rows / from_rows) and their file on disk."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import save_file
from sim_data import hf_samples

from mfrpinp.core import features as F  # noqa: N812
from mfrpinp.core.model.trainer import ReplayBuffer
from mfrpinp.io.checkpoint import CheckpointError
from mfrpinp.io.replay import load_replay, save_replay

CTX = 4


@pytest.fixture(scope="module")
def samples() -> F.Samples:
    return hf_samples(6.0, seed=3, ctx=CTX)


def _anchors(s: F.Samples) -> torch.Tensor:
    return torch.as_tensor(s.anchor, dtype=torch.float64)


def test_rows_are_oldest_first_after_the_ring_wraps(samples):
    buf = ReplayBuffer(50)
    assert buf.rows() == {} and len(buf) == 0
    buf.add(samples.select(slice(0, 30)))
    assert torch.equal(buf.rows()["anchor"], _anchors(samples)[:30])  # not yet full
    buf.add(samples.select(slice(30, 70)))  # wraps: rows 0..19 are dropped
    rows = buf.rows()
    assert {v.shape[0] for v in rows.values()} == {50}
    assert torch.equal(rows["anchor"], _anchors(samples)[20:70])
    rows["anchor"][:] = 0.0  # a copy: the buffer is untouched
    assert torch.equal(buf.rows()["anchor"], _anchors(samples)[20:70])


def test_from_rows_rebuilds_the_same_buffer_and_keeps_the_newest(samples):
    buf = ReplayBuffer(50)
    buf.add(samples.select(slice(0, 70)))
    same = ReplayBuffer.from_rows(buf.rows(), 50)
    assert len(same) == 50
    for k, v in buf.rows().items():
        assert torch.equal(same.rows()[k], v), k
    # Same contents, same draws.
    a = buf.sample(16, torch.Generator().manual_seed(4))
    b = same.sample(16, torch.Generator().manual_seed(4))
    assert all(torch.equal(v, getattr(b, k)) for k, v in a.as_dict().items())
    small = ReplayBuffer.from_rows(buf.rows(), 20)
    assert torch.equal(small.rows()["anchor"], _anchors(samples)[50:70])
    # It goes on as a FIFO: the next row lands after the newest, the oldest goes.
    small.add(samples.select(slice(70, 71)))
    assert torch.equal(small.rows()["anchor"], _anchors(samples)[51:71])
    big = ReplayBuffer.from_rows(buf.rows(), 80)
    big.add(samples.select(slice(70, 75)))
    assert torch.equal(big.rows()["anchor"], _anchors(samples)[20:75])
    assert len(ReplayBuffer.from_rows({}, 10)) == 0
    rows = buf.rows()
    rows["anchor"] = rows["anchor"][:-1]
    with pytest.raises(ValueError, match="row counts"):
        ReplayBuffer.from_rows(rows, 50)


def test_replay_file_round_trip_and_refusals(samples, tmp_path):
    buf = ReplayBuffer(50)
    buf.add(samples.select(slice(0, 70)))
    path = tmp_path / "replay.safetensors"
    save_replay(buf, path)
    back = load_replay(path, 50)
    assert len(back) == 50
    for k, v in buf.rows().items():
        assert torch.equal(back.rows()[k], v), k
    assert torch.equal(load_replay(path, 10).rows()["anchor"], _anchors(samples)[60:70])
    save_replay(ReplayBuffer(5), tmp_path / "empty.safetensors")
    assert len(load_replay(tmp_path / "empty.safetensors", 5)) == 0
    rows = buf.rows()
    rows["anchor"][3, 0] = float("nan")
    save_file(rows, str(tmp_path / "nan.safetensors"))
    with pytest.raises(CheckpointError, match="non-finite"):
        load_replay(tmp_path / "nan.safetensors", 50)
    rows = buf.rows()
    rows["anchor"] = rows["anchor"][:-1].contiguous()
    save_file(rows, str(tmp_path / "ragged.safetensors"))
    with pytest.raises(CheckpointError, match="row counts"):
        load_replay(tmp_path / "ragged.safetensors", 50)
    (tmp_path / "junk.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="unreadable"):
        load_replay(tmp_path / "junk.safetensors", 50)
