"""Which array library a value belongs to: the one numpy / torch / float dispatcher of the core.

Core formulas (the physics priors, the increment transforms, angle wrapping) are written once
and run on numpy arrays, torch tensors (differentiable, for training) and plain Python floats
(one state at a time, for the online estimator). :func:`backend` picks, from the argument's
type, the handful of operations those formulas need. torch is imported on the first torch
argument only: the robot side runs the core without torch installed.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

Array = Any  # numpy.ndarray, torch.Tensor, or (kind "float") a Python float


class Backend:
    """The array operations of one backend, ``kind`` ``"numpy"``, ``"torch"`` or ``"float"``.

    ``stack(xs)`` stacks along a new last axis (``"float"``: a tuple); ``as_array(v, like)``
    makes ``v`` an array of ``like``'s backend (torch: its dtype and device; numpy: at least
    float64; ``"float"``: a float); ``where(c, a, b)`` is elementwise choice.
    """

    sin: Callable[[Array], Array]
    cos: Callable[[Array], Array]
    atan2: Callable[[Array, Array], Array]
    sqrt: Callable[[Array], Array]
    where: Callable[[Array, Array, Array], Array]
    stack: Callable[[Sequence[Array]], Array]
    as_array: Callable[[Any, Array], Array]

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self.is_torch = kind == "torch"
        if kind == "torch":
            import torch  # imported lazily: the core must not need torch for numpy users

            self.sin, self.cos, self.atan2 = torch.sin, torch.cos, torch.atan2
            self.sqrt, self.where = torch.sqrt, torch.where
            self.stack = lambda xs: torch.stack(list(xs), dim=-1)
            self.as_array = lambda v, like: torch.as_tensor(v, dtype=like.dtype, device=like.device)
        elif kind == "numpy":
            self.sin, self.cos, self.atan2 = np.sin, np.cos, np.arctan2
            self.sqrt, self.where = np.sqrt, np.where
            self.stack = lambda xs: np.stack(xs, axis=-1)
            self.as_array = lambda v, like: np.asarray(v, dtype=np.result_type(like, np.float64))
        elif kind == "float":
            self.sin, self.cos, self.atan2 = math.sin, math.cos, float_atan2
            self.sqrt, self.where = math.sqrt, lambda c, a, b: a if c else b
            self.stack = tuple
            self.as_array = lambda v, like: float(v)
        else:
            raise ValueError(f"unknown backend {kind!r}")


def float_atan2(y: float, x: float) -> float:
    """``atan2`` of two Python floats, as numpy computes it.

    numpy's, not ``math.atan2``: numpy's scalar call is bit-equal to its array loop, while
    ``math.atan2`` differs in the last bit for ~1 input in 13, and the float paths must give
    exactly what the array paths give (``tests/test_physics.py``).
    """
    return float(np.arctan2(y, x))


NUMPY, FLOAT = Backend("numpy"), Backend("float")
_TORCH: list[Backend] = []  # built on first use (imports torch)


def backend(a: Array) -> Backend:
    """The backend of ``a``: ``FLOAT`` for a Python float, torch's for a tensor, else numpy's
    (numpy arrays and scalars, lists)."""
    if type(a) is float:
        return FLOAT
    if type(a).__module__.startswith("torch"):
        if not _TORCH:
            _TORCH.append(Backend("torch"))
        return _TORCH[0]
    return NUMPY
