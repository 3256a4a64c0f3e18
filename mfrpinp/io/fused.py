"""Writing and reading fused trajectories (``mfrpinp groundtruth --out``).

``.npz``: arrays ``fused.stamp_ns`` [N] int64, ``fused.state`` [N, 6], ``fused.cov`` [N, 6, 6].
``.csv``: ``stamp_ns, x, y, theta, xdot, ydot, thetadot`` then the six standard deviations
``std_x … std_thetadot`` (units m, rad, m/s, rad/s).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mfrpinp.core.streams import FusedStream
from mfrpinp.io.atomic import atomic_write
from mfrpinp.io.warthog import LogFormatError

STATE_COLUMNS = ("x", "y", "theta", "xdot", "ydot", "thetadot")


def save_fused(fused: FusedStream, path: str | Path) -> Path:
    """Write atomically; the format follows the suffix (.npz or .csv)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".npz", ".csv"):
        raise ValueError(f"{path}: output must end in .npz or .csv")
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as fh:
        if suffix == ".npz":
            np.savez_compressed(
                fh,
                **{
                    "fused.stamp_ns": fused.stamp_ns,
                    "fused.state": fused.state,
                    "fused.cov": fused.cov,
                },
            )
        else:
            std = np.sqrt(np.clip(np.diagonal(fused.cov, axis1=1, axis2=2), 0, None))
            header = ",".join(["stamp_ns", *STATE_COLUMNS, *(f"std_{c}" for c in STATE_COLUMNS)])
            fh.write((header + "\n").encode())
            for t, s, d in zip(fused.stamp_ns, fused.state, std, strict=True):
                row = [str(int(t)), *(f"{v:.9g}" for v in s), *(f"{v:.6g}" for v in d)]
                fh.write((",".join(row) + "\n").encode())
    return path


def load_fused(path: str | Path) -> FusedStream:
    """Read a ``.npz`` written by :func:`save_fused` (never unpickles)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            out = FusedStream(z["fused.stamp_ns"], z["fused.state"], z["fused.cov"])
    except (KeyError, ValueError, OSError) as exc:
        raise LogFormatError(f"{path}: not a fused-trajectory .npz ({exc})") from None
    n = len(out.stamp_ns)
    if out.state.shape != (n, 6) or out.cov.shape != (n, 6, 6):
        raise LogFormatError(f"{path}: fused arrays have inconsistent shapes")
    return out
