"""Open any supported log by looking at the file itself, not only its name."""

from __future__ import annotations

from pathlib import Path

from mfrpinp.config import ReplayConfig
from mfrpinp.core.streams import SensorLog
from mfrpinp.io.simlog import load_log
from mfrpinp.io.warthog import LogFormatError, is_warthog_csv, read_warthog_csv


def open_log(path: str | Path, replay: ReplayConfig | None = None) -> SensorLog:
    """Load a sim ``.npz`` log or a Warthog CSV.

    Raises:
        LogFormatError: the file is missing, of an unknown kind, or malformed.
    """
    replay = replay or ReplayConfig()
    p = Path(path)
    if not p.is_file():
        raise LogFormatError(f"{p}: no such file")
    with p.open("rb") as fh:
        magic = fh.read(4)
    if magic.startswith(b"PK"):
        return load_log(p, replay.max_file_bytes)
    if is_warthog_csv(p):
        return read_warthog_csv(p, replay)
    raise LogFormatError(f"{p}: neither a sim .npz log nor a Warthog CSV (see docs/log-formats.md)")
