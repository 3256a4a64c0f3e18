"""Atomic file writes: a crash or an error mid-write never leaves half a file.

The data go to a temporary file in the target's own directory (so the rename cannot cross file
systems), which is flushed and fsynced, given its mode when one is asked for, then renamed over
the target; the directory is fsynced so the rename itself survives a power cut. On any error
the temporary file is removed and the target is exactly as it was.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike[str], mode: int | None = None) -> Iterator[BinaryIO]:
    """Open a binary file to write ``path`` through; it replaces ``path`` when the block ends
    without an exception, and is thrown away otherwise.

    ``mode``: the file's permission bits (e.g. ``0o644`` for a file meant to be shared); None
    keeps the temporary file's ``0o600`` (readable by the owner only). The directory must exist.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        if mode is not None:
            os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes, mode: int | None = None) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_write`)."""
    with atomic_write(path, mode) as fh:
        fh.write(data)


def _fsync_dir(directory: Path) -> None:
    # Makes the rename durable; a platform or file system that cannot open a directory for
    # fsync (Windows, some network mounts) still has the atomic rename.
    try:
        dfd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(dfd)
    except OSError:
        pass
    finally:
        os.close(dfd)


__all__ = ["atomic_write", "atomic_write_bytes"]
