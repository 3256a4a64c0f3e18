"""The model messages: :class:`Weights` (named raw arrays with a content hash, never pickle)
and :class:`Quantile` (the conformal calibration), the :class:`Signature` both carry and the
exact bytes it covers (:func:`signed_bytes`)."""

from __future__ import annotations

import hashlib
import hmac
import json
import math
from collections.abc import Mapping
from typing import Annotated, Literal

import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StringConstraints,
    model_validator,
)
from pydantic_core import PydanticCustomError

from .fields import Message, Name, NonNegFloat, NonNegInt, PosFloat, UnitFloat, shaped

DType = Literal["float32", "float64", "int64"]
_NP_DTYPES: dict[str, np.dtype] = {
    "float32": np.dtype("<f4"),
    "float64": np.dtype("<f8"),
    "int64": np.dtype("<i8"),
}
MAX_NDIM = 32


class NamedArray(BaseModel):
    """One raw array: little-endian C-order bytes plus dtype and shape (never pickle).

    ``dtype``: ``"float32" | "float64" | "int64"``. ``shape``: tuple of sizes ``>= 0`` (at most
    32 axes; ``()`` is a scalar). ``data``: ``prod(shape) * itemsize`` bytes. Float data must
    be finite.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    dtype: DType
    shape: Annotated[
        tuple[NonNegInt, ...],
        BeforeValidator(lambda s: tuple(s) if isinstance(s, list) else s),
        Field(max_length=MAX_NDIM),
    ]
    data: bytes

    @model_validator(mode="after")
    def _consistent(self) -> NamedArray:
        self.to_numpy(copy=False)
        return self

    @classmethod
    def from_numpy(cls, array: np.ndarray) -> NamedArray:
        """Wrap a numpy array of dtype float32, float64 or int64 (any byte order/layout)."""
        a = np.asarray(array)
        name = next(
            (
                n
                for n, dt in _NP_DTYPES.items()
                if (a.dtype.kind, a.dtype.itemsize) == (dt.kind, dt.itemsize)
            ),
            None,
        )
        if name is None:
            raise ValueError(f"unsupported dtype {a.dtype}; cast to float32, float64 or int64")
        a = a.astype(_NP_DTYPES[name], copy=False)  # little-endian; tobytes() is C order
        return cls(dtype=name, shape=a.shape, data=a.tobytes(order="C"))

    def to_numpy(self, copy: bool = True) -> np.ndarray:
        """The array (a writable copy unless ``copy=False``, then a read-only view).

        Raises :class:`ValueError` (a ``PydanticCustomError``) if the byte length does not match
        ``shape`` and ``dtype``, or if float data is not finite.
        """
        dt = _NP_DTYPES[self.dtype]
        n = math.prod(self.shape)
        if n * dt.itemsize != len(self.data):
            raise PydanticCustomError(
                "bad_shape",
                "data has {got} bytes, shape {shape} of {dtype} needs {want}",
                {
                    "got": len(self.data),
                    "shape": self.shape,
                    "dtype": self.dtype,
                    "want": n * dt.itemsize,
                },
            )
        a = np.frombuffer(self.data, dtype=dt).reshape(self.shape)
        if dt.kind == "f" and not np.isfinite(a).all():
            raise PydanticCustomError("non_finite", "array holds NaN or Inf")
        return a.copy() if copy else a


def weights_sha256(arrays: Mapping[str, NamedArray]) -> str:
    """Content hash of a set of named arrays (hex SHA-256).

    Over the names in sorted order, for each: an 8-byte little-endian length, then the UTF-8 JSON
    header ``["<name>","<dtype>",[shape...],<nbytes>]`` (no spaces), then the raw data bytes; all
    after the domain tag ``b"mfrpinp-weights-v1\\0"``.
    """
    h = hashlib.sha256(b"mfrpinp-weights-v1\0")
    for name in sorted(arrays):
        a = arrays[name]
        header = json.dumps(
            [name, a.dtype, list(a.shape), len(a.data)], separators=(",", ":")
        ).encode()
        h.update(len(header).to_bytes(8, "little"))
        h.update(header)
        h.update(a.data)
    return h.hexdigest()


class Signature(BaseModel):
    """An Ed25519 signature over a model message (:class:`Weights`, :class:`Quantile`).

    ``key_id``: :func:`key_id` of the signer's public key (16 lowercase hex chars), so a
    verifier with several trusted keys (rotation) knows which one to try. ``run_id``: random
    per start of the signing process (16 to 64 lowercase hex chars); a verifier orders versions
    within one ``(key_id, run_id)`` and tells a restarted trainer from a replay by it.
    ``value``: the 64-byte signature of :func:`signed_bytes` of the message.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    key_id: Annotated[str, StringConstraints(pattern=r"^[0-9a-f]{16}$")]
    run_id: Annotated[str, StringConstraints(pattern=r"^[0-9a-f]{16,64}$")]
    value: Annotated[bytes, Field(min_length=64, max_length=64)]


def key_id(public_key_raw: bytes) -> str:
    """Short id of an Ed25519 public key: the first 16 hex chars of SHA-256 of its 32 raw bytes."""
    return hashlib.sha256(b"mfrpinp-key-v1\0" + public_key_raw).hexdigest()[:16]


class Weights(Message):
    """A model checkpoint published by the trainer.

    ``version``: monotonically increasing checkpoint version (``>= 0``). ``fingerprint``: what
    the weights were trained for (e.g. the config fingerprint); consumers refuse a mismatch.
    ``sha256``: :func:`weights_sha256` of ``arrays`` (64 lowercase hex chars), see
    :meth:`verify_hash`. ``arrays``: name → :class:`NamedArray`. ``meta``: free-form scalars.
    """

    version: NonNegInt
    fingerprint: Name
    sha256: Annotated[str, StringConstraints(pattern=r"^[0-9a-f]{64}$")]
    arrays: dict[Name, NamedArray]
    meta: dict[Name, str | int | float] = Field(default_factory=dict)
    sig: Signature | None = Field(None, description="the trainer's signature (see Signature)")

    @classmethod
    def from_arrays(
        cls,
        version: int,
        fingerprint: str,
        arrays: Mapping[str, np.ndarray],
        meta: Mapping[str, str | int | float] | None = None,
        *,
        stamp_ns: int = 0,
        seq: int | None = None,
    ) -> Weights:
        """Build a message from numpy arrays and compute its hash (``seq`` defaults to version)."""
        named = {name: NamedArray.from_numpy(a) for name, a in arrays.items()}
        return cls(
            stamp_ns=stamp_ns,
            seq=version if seq is None else seq,
            version=version,
            fingerprint=fingerprint,
            sha256=weights_sha256(named),
            arrays=named,
            meta=dict(meta or {}),
        )

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The arrays as writable numpy copies, by sorted name (byte lengths are re-checked)."""
        return {name: self.arrays[name].to_numpy() for name in sorted(self.arrays)}

    def verify_hash(self) -> bool:
        """True when ``sha256`` matches the content of ``arrays``."""
        return hmac.compare_digest(weights_sha256(self.arrays), self.sha256)

    @property
    def nbytes(self) -> int:
        """Total size of the array data [bytes]."""
        return sum(len(a.data) for a in self.arrays.values())


class Quantile(Message):
    """A conformal calibration result published by the calibrator.

    ``version``: increasing quantile version (``>= 0``). ``alpha``: miscoverage level in (0, 1).
    ``q_hat``: multiplier on ``std_raw`` (> 0). ``n``: calibration samples used (``>= 0``).
    ``coverage_joint``: empirical joint coverage in [0, 1], or ``None``.
    ``coverage_per_state``: shape (6,) per-state coverage, each in [0, 1], or ``None``.
    ``mode``: ``"split"`` (split conformal), ``"aci"`` (adaptive conformal inference) or
    ``"dtaci"`` (a mixture of ACI step sizes).
    ``horizon_edges_s`` / ``q_hat_by_horizon``: the q̂ for an estimate whose last HF state is
    ``h`` s old (``hf_age_s``), from the bin ``edges[b] <= h < edges[b+1]`` (the last open),
    calibrated on the calibrator's own HF-withheld denials. Both absent (until one has run):
    ``q_hat`` serves every horizon.
    """

    version: NonNegInt
    alpha: Annotated[float, Field(gt=0, lt=1)]
    q_hat: PosFloat
    n: NonNegInt
    coverage_joint: UnitFloat | None = None
    coverage_per_state: Annotated[tuple[UnitFloat, ...], shaped(6)] | None = None
    mode: Literal["split", "aci", "dtaci"]
    horizon_edges_s: tuple[NonNegFloat, ...] | None = Field(None, max_length=32)
    q_hat_by_horizon: tuple[PosFloat, ...] | None = Field(None, max_length=32)
    sig: Signature | None = Field(None, description="the calibrator's signature (see Signature)")

    @model_validator(mode="after")
    def _horizons(self) -> Quantile:
        e, q = self.horizon_edges_s, self.q_hat_by_horizon
        if (e is None) != (q is None):
            raise ValueError("horizon_edges_s and q_hat_by_horizon come together")
        if e is not None and q is not None:
            if len(e) != len(q) or not e:
                raise ValueError("one q_hat_by_horizon per horizon edge")
            steps = zip(e, e[1:], strict=False)
            if e[0] != 0.0 or any(not math.isfinite(b) or b <= a for a, b in steps):
                raise ValueError("horizon_edges_s must start at 0 and increase")
            if not all(math.isfinite(v) for v in q):
                raise ValueError("q_hat_by_horizon must be finite")
        return self

    def q_hat_at(self, horizon_s: float | None) -> float:
        """The q̂ for an estimate whose last HF state is ``horizon_s`` old (None: ``q_hat``)."""
        e, q = self.horizon_edges_s, self.q_hat_by_horizon
        if e is None or q is None or horizon_s is None or not math.isfinite(horizon_s):
            return self.q_hat
        b = 0
        while b + 1 < len(e) and horizon_s >= e[b + 1]:
            b += 1
        return q[b]


SIGNED_KINDS: dict[type[Message], str] = {Weights: "weights", Quantile: "quantile"}
"""Messages that carry a :class:`Signature`, and the kind (domain) tag each is signed under."""


def signed_bytes(msg: Weights | Quantile, key_id: str, run_id: str) -> bytes:
    """The exact bytes a model message's signature covers.

    ``b"mfrpinp-sig-v1\\0" + kind + b"\\0"`` (kind: ``weights`` or ``quantile``, so a quantile's
    signature can never pass as a weights' one), then the UTF-8 JSON of every field of the
    message except ``sig`` — for :class:`Weights` also except ``arrays``, which its ``sha256``
    covers (the verifier checks that hash against the arrays) — plus ``key_id`` and ``run_id``,
    with sorted keys, no spaces, ASCII only. So the signature covers the content hash, version,
    stamp, fingerprint, q̂, meta and the signer's identity; changing any of them breaks it.
    """
    kind = SIGNED_KINDS.get(type(msg))
    if kind is None:
        raise TypeError(f"{type(msg).__name__} messages are not signed")
    exclude = {"sig", "arrays"} if isinstance(msg, Weights) else {"sig"}
    fields = msg.model_dump(mode="json", exclude=exclude)
    fields["key_id"], fields["run_id"] = key_id, run_id
    body = json.dumps(fields, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return b"mfrpinp-sig-v1\0" + kind.encode() + b"\0" + body.encode()


__all__ = [
    "DType",
    "NamedArray",
    "Quantile",
    "SIGNED_KINDS",
    "Signature",
    "Weights",
    "key_id",
    "signed_bytes",
    "weights_sha256",
]
