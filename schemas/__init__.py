"""The one wire contract: message models, the msgpack codec and the key expressions.

Import as ``from mfrpinp.schemas import Wheels, Keys, encode, decode, DecodeError``.
See :mod:`.messages` (fields, units, shapes; with :mod:`.model_messages` and :mod:`.fields`),
:mod:`.codec` (wire format, error kinds) and
:mod:`.keys` (key layout).
"""

from .codec import DEFAULT_MAX_BYTES, DecodeError, DecodeErrorKind, decode, encode
from .fields import SCHEMA_VERSION, SUPPORTED_VERSIONS, Message
from .keys import MESSAGE_FOR_KEY, Keys, message_type_for_suffix
from .messages import (
    MESSAGE_TYPES,
    ODOM_SOURCES,
    Estimate,
    FusedState,
    Health,
    Imu,
    Odometry,
    OdomSource,
    Wheels,
)
from .model_messages import (
    SIGNED_KINDS,
    DType,
    NamedArray,
    Quantile,
    Signature,
    Weights,
    key_id,
    signed_bytes,
    weights_sha256,
)

__all__ = [
    "DEFAULT_MAX_BYTES",
    "DType",
    "DecodeError",
    "DecodeErrorKind",
    "Estimate",
    "FusedState",
    "Health",
    "Imu",
    "Keys",
    "MESSAGE_FOR_KEY",
    "MESSAGE_TYPES",
    "Message",
    "NamedArray",
    "ODOM_SOURCES",
    "OdomSource",
    "Odometry",
    "Quantile",
    "SCHEMA_VERSION",
    "SIGNED_KINDS",
    "SUPPORTED_VERSIONS",
    "Signature",
    "Weights",
    "Wheels",
    "decode",
    "encode",
    "key_id",
    "message_type_for_suffix",
    "signed_bytes",
    "weights_sha256",
]
