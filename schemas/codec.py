"""The msgpack codec: :func:`encode` a message to bytes, :func:`decode` bytes to a message.

Wire format — one msgpack map, the *envelope*, with exactly three keys::

    {"t": "<type name>", "v": <schema version>, "d": {<fields without "v">}}

- ``t``: the message class name (a key of :data:`~mfrpinp.schemas.messages.MESSAGE_TYPES`).
- ``v``: the schema version (int); the message's own ``v`` field is carried here only.
- ``d``: the model's fields as a map; vectors/matrices are (nested) arrays of float64, ``bytes``
  are msgpack ``bin``. No ext types are used or accepted.

Decoding never evaluates anything from the payload (no pickle, no ext hooks) and bounds memory:
the size is checked *before* unpacking and msgpack's container/str/bin limits are set from the
payload length. Every fault raises one error type, :class:`DecodeError`, whose ``kind`` says
which class of fault it is (checked in this order):

``oversize``        payload longer than ``max_bytes`` (nothing is unpacked)
``not_msgpack``     not a single complete msgpack object (random, truncated, trailing bytes)
``bad_field``       envelope or fields wrong: missing, extra, wrong type, or a value that
                    breaks a constraint (range, literal, symmetric covariance, ...)
``unknown_version`` envelope ``v`` is not a supported schema version
``wrong_type``      envelope ``t`` is unknown, or is not the ``expected`` type
``non_finite``      a NaN or ±Inf anywhere in the payload (including Weights float arrays)
``bad_shape``       a vector/matrix/array has the wrong length or shape
``bad_hash``        a :class:`~mfrpinp.schemas.model_messages.Weights` whose ``sha256`` does not
                    match its arrays (only when ``verify=True``, the default)

When one payload has several faults, the field ones win: ``bad_field`` > ``non_finite`` >
``bad_shape``.
"""

from __future__ import annotations

import math
from enum import StrEnum
from typing import Any, TypeVar, overload

import msgpack
from pydantic import ValidationError

from mfrpinp.errors import MfrpinpError

from .fields import SUPPORTED_VERSIONS, Message
from .messages import MESSAGE_TYPES
from .model_messages import Weights

M = TypeVar("M", bound=Message)

DEFAULT_MAX_BYTES = 64 * 1024 * 1024
"""Default upper bound on a payload [bytes] (matches ``ZenohConfig.max_payload_bytes``)."""

_ENVELOPE_KEYS = frozenset({"t", "v", "d"})


class DecodeErrorKind(StrEnum):
    """Class of a decoding fault; a ``str``, so ``exc.kind == "bad_field"`` works."""

    NOT_MSGPACK = "not_msgpack"
    BAD_FIELD = "bad_field"
    BAD_SHAPE = "bad_shape"
    NON_FINITE = "non_finite"
    UNKNOWN_VERSION = "unknown_version"
    OVERSIZE = "oversize"
    WRONG_TYPE = "wrong_type"
    BAD_HASH = "bad_hash"


class DecodeError(MfrpinpError):
    """The only error :func:`decode` raises for bad bytes.

    ``kind``: a :class:`DecodeErrorKind`. ``type_name``: the envelope's message type when known.
    ``errors``: pydantic's error list (without inputs) for validation faults, else ``()``.
    """

    def __init__(
        self,
        kind: DecodeErrorKind,
        message: str,
        *,
        type_name: str | None = None,
        errors: tuple[dict[str, Any], ...] = (),
    ) -> None:
        super().__init__(f"[{kind}] {message}")
        self.kind = kind
        self.type_name = type_name
        self.errors = errors


def encode(msg: Message) -> bytes:
    """Serialise one schema message to msgpack bytes (see the module docstring for the layout)."""
    name = type(msg).__name__
    if MESSAGE_TYPES.get(name) is not type(msg):
        raise TypeError(f"{type(msg).__qualname__} is not a schema message type")
    envelope = {"t": name, "v": msg.v, "d": msg.model_dump(mode="python", exclude={"v"})}
    return msgpack.packb(envelope, use_bin_type=True, datetime=False)


def _no_ext(code: int, data: bytes) -> Any:
    raise ValueError(f"msgpack ext type {code} is not allowed")


def _has_non_finite(obj: Any) -> bool:
    """Whether a decoded payload holds a NaN/Inf float anywhere (iterative: no recursion)."""
    stack = [obj]
    while stack:
        x = stack.pop()
        if type(x) is float:
            if not math.isfinite(x):
                return True
        elif type(x) is tuple or type(x) is list:
            stack.extend(x)
        elif type(x) is dict:
            stack.extend(x.values())
    return False


def _non_finite_path(obj: Any) -> str:
    """Path of the first NaN/Inf float (only called once one is known to exist)."""
    stack: list[tuple[str, Any]] = [("", obj)]
    while stack:
        path, x = stack.pop()
        if type(x) is float:
            if not math.isfinite(x):
                return path or "<root>"
        elif type(x) is tuple or type(x) is list:
            stack.extend((f"{path}[{i}]", y) for i, y in enumerate(x))
        elif type(x) is dict:
            stack.extend((f"{path}.{k}" if path else str(k), y) for k, y in x.items())
    return "<unknown>"


_SHAPE_ERRORS = frozenset({"bad_shape", "too_short", "too_long"})
_FINITE_ERRORS = frozenset({"non_finite", "finite_number"})


def _classify(exc: ValidationError, type_name: str) -> DecodeError:
    errors = tuple(exc.errors(include_url=False, include_input=False, include_context=False))

    def kind_of(err: dict[str, Any]) -> DecodeErrorKind:
        if err["type"] in _SHAPE_ERRORS:
            return DecodeErrorKind.BAD_SHAPE
        if err["type"] in _FINITE_ERRORS:
            return DecodeErrorKind.NON_FINITE
        return DecodeErrorKind.BAD_FIELD

    order = (DecodeErrorKind.BAD_FIELD, DecodeErrorKind.NON_FINITE, DecodeErrorKind.BAD_SHAPE)
    kinds = [kind_of(e) for e in errors]
    kind = next((k for k in order if k in kinds), DecodeErrorKind.BAD_FIELD)
    first = errors[kinds.index(kind)] if errors else {"loc": (), "msg": str(exc)}
    loc = ".".join(str(p) for p in first["loc"]) or "<message>"
    more = f" (+{len(errors) - 1} more)" if len(errors) > 1 else ""
    return DecodeError(
        kind, f"{type_name}.{loc}: {first['msg']}{more}", type_name=type_name, errors=errors
    )


@overload
def decode(
    data: bytes | bytearray | memoryview,
    expected: type[M],
    max_bytes: int = ...,
    *,
    verify: bool = ...,
) -> M: ...
@overload
def decode(
    data: bytes | bytearray | memoryview,
    expected: None = ...,
    max_bytes: int = ...,
    *,
    verify: bool = ...,
) -> Message: ...
def decode(
    data: bytes | bytearray | memoryview,
    expected: type[Message] | None = None,
    max_bytes: int = DEFAULT_MAX_BYTES,
    *,
    verify: bool = True,
) -> Message:
    """Parse and validate one message.

    ``expected``: the message class wanted (``None`` accepts any schema message).
    ``max_bytes``: payloads longer than this are refused before unpacking.
    ``verify``: check a :class:`Weights` message's ``sha256`` against its arrays.

    Raises :class:`DecodeError` for any bad payload, :class:`TypeError` if ``data`` is not
    bytes-like or ``expected`` is not a message class.
    """
    if expected is not None and not (isinstance(expected, type) and issubclass(expected, Message)):
        raise TypeError(f"expected must be a schema message class, got {expected!r}")
    if not isinstance(data, bytes | bytearray | memoryview):
        raise TypeError(f"decode needs bytes, got {type(data).__name__}")
    n = data.nbytes if isinstance(data, memoryview) else len(data)
    if n > max_bytes:
        raise DecodeError(DecodeErrorKind.OVERSIZE, f"payload of {n} bytes > max_bytes={max_bytes}")

    try:
        obj = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            use_list=False,
            timestamp=0,
            ext_hook=_no_ext,
            max_str_len=n,
            max_bin_len=n,
            max_array_len=n,
            max_map_len=n,
            max_ext_len=0,
        )
    except Exception as exc:  # noqa: BLE001 - any unpacker failure is "not msgpack"
        raise DecodeError(
            DecodeErrorKind.NOT_MSGPACK, f"{type(exc).__name__}: {str(exc)[:200]}"
        ) from None

    if type(obj) is not dict or obj.keys() != _ENVELOPE_KEYS:
        got = sorted(map(str, obj)) if type(obj) is dict else type(obj).__name__
        raise DecodeError(
            DecodeErrorKind.BAD_FIELD, f"envelope must be a map with keys d, t, v; got {got}"
        )
    t, v, d = obj["t"], obj["v"], obj["d"]
    if type(v) is not int:
        raise DecodeError(
            DecodeErrorKind.BAD_FIELD, f"envelope v must be int, got {type(v).__name__}"
        )
    if v not in SUPPORTED_VERSIONS:
        raise DecodeError(
            DecodeErrorKind.UNKNOWN_VERSION,
            f"schema version {v} not supported (supported: {sorted(SUPPORTED_VERSIONS)})",
        )
    if type(t) is not str:
        raise DecodeError(
            DecodeErrorKind.BAD_FIELD, f"envelope t must be str, got {type(t).__name__}"
        )
    cls = MESSAGE_TYPES.get(t)
    if cls is None:
        raise DecodeError(DecodeErrorKind.WRONG_TYPE, f"unknown message type {t[:64]!r}")
    if expected is not None and not issubclass(cls, expected):
        raise DecodeError(
            DecodeErrorKind.WRONG_TYPE, f"expected {expected.__name__}, got {t}", type_name=t
        )
    if type(d) is not dict:
        raise DecodeError(DecodeErrorKind.BAD_FIELD, f"{t}: envelope d must be a map", type_name=t)
    if "v" in d:
        raise DecodeError(
            DecodeErrorKind.BAD_FIELD, f"{t}.v: version belongs in the envelope only", type_name=t
        )
    if _has_non_finite(d):
        path = _non_finite_path(d)
        raise DecodeError(DecodeErrorKind.NON_FINITE, f"{t}.{path}: NaN or Inf", type_name=t)

    try:
        msg = cls.model_validate({**d, "v": v}, strict=True)
    except ValidationError as exc:
        raise _classify(exc, t) from None
    except (TypeError, ValueError, OverflowError, RecursionError) as exc:  # belt and braces
        raise DecodeError(
            DecodeErrorKind.BAD_FIELD, f"{t}: {type(exc).__name__}: {str(exc)[:200]}", type_name=t
        ) from None

    if verify and isinstance(msg, Weights) and not msg.verify_hash():
        raise DecodeError(
            DecodeErrorKind.BAD_HASH, "Weights.sha256 does not match the arrays", type_name=t
        )
    return msg


__all__ = ["DEFAULT_MAX_BYTES", "DecodeError", "DecodeErrorKind", "decode", "encode"]
