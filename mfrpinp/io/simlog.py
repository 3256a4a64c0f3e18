"""The project's own log format: one ``.npz`` file of named arrays (docs/log-formats.md).

Arrays are named ``<stream>.<field>`` (``wheels.stamp_ns``, ``icp.pose_cov``, ``truth.state``…),
metadata is UTF-8 JSON stored in the uint8 array ``meta.json``, and ``format.version`` holds
the format version. Loading uses ``allow_pickle=False``: an object array in a file someone hands
us is refused, never unpickled.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np

from mfrpinp.core.streams import ImuStream, OdomStream, SensorLog, TruthStream, WheelStream
from mfrpinp.io.atomic import atomic_write
from mfrpinp.io.warthog import LogFormatError

FORMAT_VERSION = 1
_STREAMS: dict[str, type] = {
    "wheels": WheelStream,
    "imu": ImuStream,
    "icp": OdomStream,
    "vo": OdomStream,
    "truth": TruthStream,
}


def save_log(log: SensorLog, path: str | Path) -> Path:
    """Write ``log`` atomically (temp file + rename: a crash never leaves half a log)."""
    path = Path(path)
    arrays: dict[str, np.ndarray] = {"format.version": np.asarray([FORMAT_VERSION])}
    for name in _STREAMS:
        stream = getattr(log, name)
        if stream is None:
            continue
        for f in fields(stream):
            value = getattr(stream, f.name)
            if isinstance(value, np.ndarray):
                arrays[f"{name}.{f.name}"] = value
    arrays["meta.json"] = np.frombuffer(json.dumps(log.meta, default=str).encode(), np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as fh:
        np.savez_compressed(fh, **arrays)
    return path


def load_log(path: str | Path, max_bytes: int = 2 * 1024**3) -> SensorLog:
    """Read a log written by :func:`save_log`.

    Raises:
        LogFormatError: not an npz, wrong version, missing or malformed arrays.
    """
    path = Path(path)
    if path.stat().st_size > max_bytes:
        raise LogFormatError(f"{path}: larger than {max_bytes} bytes")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, OSError) as exc:
        raise LogFormatError(f"{path}: not a readable .npz log ({exc})") from None
    version = data.get("format.version")
    if version is None or int(version[0]) != FORMAT_VERSION:
        raise LogFormatError(f"{path}: unsupported log format version {version}")
    streams: dict[str, Any] = {}
    for name, cls in _STREAMS.items():
        kw = {k.split(".", 1)[1]: v for k, v in data.items() if k.startswith(name + ".")}
        if not kw:
            continue
        if cls is OdomStream:
            kw["source"] = name
        for k, v in kw.items():
            if isinstance(v, np.ndarray) and v.dtype.kind == "f" and not np.all(np.isfinite(v)):
                raise LogFormatError(f"{path}: {name}.{k} holds non-finite values")
        try:
            streams[name] = cls(**kw)
        except (TypeError, ValueError) as exc:
            raise LogFormatError(f"{path}: stream {name}: {exc}") from None
    if "wheels" not in streams:
        raise LogFormatError(f"{path}: a log needs at least the wheels stream")
    streams.setdefault("imu", ImuStream.empty())  # a log without an IMU (see ImuStream)
    try:
        meta = json.loads(bytes(data.get("meta.json", np.zeros(0, np.uint8))).decode() or "{}")
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise LogFormatError(f"{path}: meta.json is not valid JSON ({exc})") from None
    return SensorLog(**streams, meta=meta)
