"""The one atomic-write helper, and the writers built on it: a failure mid-write leaves the old
file exactly as it was and no temporary file behind."""

from __future__ import annotations

import stat

import numpy as np
import pytest

from mfrpinp.core.streams import FusedStream
from mfrpinp.io.atomic import atomic_write, atomic_write_bytes
from mfrpinp.io.fused import load_fused, save_fused
from mfrpinp.io.keys import generate_keypair


def _mode(p) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def test_a_writer_that_raises_mid_write_leaves_the_old_file_intact(tmp_path):
    target = tmp_path / "data.bin"
    atomic_write_bytes(target, b"old contents")
    with pytest.raises(RuntimeError, match="disk on fire"), atomic_write(target) as fh:
        fh.write(b"new contents, half of them")
        raise RuntimeError("disk on fire")
    assert target.read_bytes() == b"old contents"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data.bin"]  # no temp file left


def test_a_clean_write_replaces_the_file_with_the_mode_asked_for(tmp_path):
    target = tmp_path / "data.bin"
    target.write_bytes(b"old")
    atomic_write_bytes(target, b"new")
    assert target.read_bytes() == b"new"
    assert _mode(target) == 0o600  # default: owner only, from the first byte
    atomic_write_bytes(target, b"shared", mode=0o644)
    assert target.read_bytes() == b"shared" and _mode(target) == 0o644
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data.bin"]


def test_a_missing_directory_is_an_error_and_creates_nothing(tmp_path):
    with pytest.raises(FileNotFoundError):
        atomic_write_bytes(tmp_path / "no" / "such" / "file", b"x")
    assert list(tmp_path.iterdir()) == []


def test_save_fused_failing_half_way_keeps_the_previous_trajectory(tmp_path):
    """A real writer on the helper: the CSV rows are written one by one, and a mismatch in the
    last one raises after most of the file went out."""
    n = 5
    good = FusedStream(
        stamp_ns=np.arange(n, dtype=np.int64) * 20_000_000,
        state=np.arange(n * 6, dtype=float).reshape(n, 6),
        cov=np.tile(np.eye(6) * 0.01, (n, 1, 1)),
    )
    out = tmp_path / "fused.csv"
    save_fused(good, out)
    before = out.read_bytes()
    bad = FusedStream(stamp_ns=good.stamp_ns, state=good.state[:-1], cov=good.cov)
    with pytest.raises(ValueError, match="zip"):  # row 5 of 5 has no state
        save_fused(bad, out)
    assert out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fused.csv"]
    save_fused(good, tmp_path / "fused.npz")  # and the npz path still round-trips
    np.testing.assert_array_equal(load_fused(tmp_path / "fused.npz").state, good.state)


def test_key_pair_modes(tmp_path):
    priv, pub = generate_keypair(tmp_path, "model", force=False)
    assert _mode(priv) == 0o600 and _mode(pub) == 0o644
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.key", "model.pub"]
