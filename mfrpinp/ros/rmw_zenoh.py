"""The rmw_zenoh wire format, and the plain keys of zenoh-bridge-ros2dds (pure, no session).

From rmw_zenoh's ``docs/design.md`` (ros2/rmw_zenoh, Jazzy and later):

- Topic key expression: ``<domain_id>/<fully qualified name without the leading />/<DDS type
  name>/<type hash>``, e.g. ``0/robot1/chatter/std_msgs::msg::dds_::String_/RIHS01_df66…``.
  The DDS type name of ``pkg/msg/Name`` is ``pkg::msg::dds_::Name_``; the hash is REP-2016's
  ``RIHS01_<sha256 hex>`` of the type description (rosbags computes it).
- Payload: the CDR-serialised message (with its 4-byte encapsulation header).
- Attachment of every ``put``: 33 bytes — the sequence number (int64 little-endian), the source
  timestamp (ns since the UNIX epoch, int64 little-endian), one byte with the GID length
  (always 16) and the 16-byte publisher GID.
- Liveliness tokens, so ROS 2 tools see the entities (``@ros2_lv`` is a hermetic chunk that
  ``*``/``**`` never match)::

    @ros2_lv/<domain>/<session id>/<node id>/<node id>/NN/<enclave>/<namespace>/<node name>
    @ros2_lv/<domain>/<session id>/<node id>/<entity id>/<MP|MS>/<enclave>/<namespace>/
        <node name>/<topic>/<DDS type name>/<type hash>/<qos>

  with names *mangled* (every ``/`` replaced by ``%``; an empty enclave or namespace is ``%``)
  and the QoS in rmw_zenoh's compact form, each component left empty when it is the default:
  ``<reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:
  <liveliness>,<lease s>,<ns>`` (e.g. ``::,10:,:,:,,`` for reliable, volatile, keep-last 10).

Distributions (``ros.distro``): Jazzy, Kilted, Lyrical and Rolling put the RIHS01 hash in keys
and tokens (Lyrical's rmw_zenoh_cpp 0.10.x has Rolling 0.10.x's layout, as the fixture's notes
say; no Lyrical release was read for the fixture itself); Humble's rmw_zenoh puts the literal
``TypeHashNotSupported`` there (Humble has no type hashes), so a Humble node matches only that
key.

Publisher GID (as rmw_zenoh's ``liveliness_utils.cpp``): the XXH3-128 hash of the entity's
whole liveliness key expression, its low 64 bits then its high 64 bits, each little-endian, so
the GID in attachments is the one ``ros2 topic info -v`` shows.

Attachments on input: the 33-byte layout above, or the legacy one (77 bytes, zenoh's serializer:
``"sequence_number"`` + int64, ``"source_timestamp"`` + int64, ``"source_gid"`` + 16 bytes, each
string and buffer prefixed by its LEB128 length) that rmw_zenoh_cpp Humble 0.1.0-0.1.1, Jazzy
0.2.0-0.2.3 and Rolling 0.3.0-0.5.0 write (Kilted never did). On output we write the 33-byte
layout, which those early releases do not read. Release by release, as read in their sources:
tests/fixtures/rmw_zenoh_distros.json.

zenoh-bridge-ros2dds instead routes each topic on the plain key ``<topic without the leading
/>`` (its own ``namespace`` option prefixes it) with a CDR payload and no attachment.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass

from mfrpinp.errors import MfrpinpError

ADMIN_SPACE = "@ros2_lv"
GID_SIZE = 16
ATTACHMENT_SIZE = 8 + 8 + 1 + GID_SIZE  # = 33
_ATTACHMENT = struct.Struct(f"<qqB{GID_SIZE}s")
_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_TYPE = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)/(msg|srv|action)/([A-Za-z_][A-Za-z0-9_]*)")
DISTROS = ("humble", "jazzy", "kilted", "lyrical", "rolling")
HUMBLE_TYPE_HASH = "TypeHashNotSupported"
LEGACY_ATTACHMENT_SIZE = 77
_LEGACY_KEYS = (b"sequence_number", b"source_timestamp", b"source_gid")


class AttachmentError(MfrpinpError):
    """Bytes that are not an rmw_zenoh attachment."""


def normalize_topic(topic: str, namespace: str = "") -> str:
    """The fully qualified name of ``topic`` (``/ns/topic``); relative names join ``namespace``.

    Raises :class:`ValueError` for names that are not valid ROS 2 names.
    """
    for what, name in (("topic", topic), ("namespace", namespace)):
        tokens = name.strip("/").split("/") if name.strip("/") else []
        if (what == "topic" and not tokens) or any(_TOKEN.fullmatch(t) is None for t in tokens):
            raise ValueError(f"{what} {name!r} is not a valid ROS 2 name")
        if "//" in name or (name.endswith("/") and name != "/"):
            raise ValueError(f"{what} {name!r} has an empty token")
    if topic.startswith("/"):
        return topic
    ns = namespace.strip("/")
    return f"/{ns}/{topic}" if ns else f"/{topic}"


def dds_type_name(ros_type: str) -> str:
    """``nav_msgs/msg/Odometry`` -> ``nav_msgs::msg::dds_::Odometry_``."""
    m = _TYPE.fullmatch(ros_type)
    if m is None:
        raise ValueError(f"{ros_type!r} is not a ROS 2 type name like pkg/msg/Name")
    pkg, kind, name = m.groups()
    return f"{pkg}::{kind}::dds_::{name}_"


def type_hash(ros_type: str, distro: str = "jazzy") -> str:
    """REP-2016 ``RIHS01_<hex>`` hash of ``ros_type`` (from rosbags' typestore), or Humble's
    ``TypeHashNotSupported``."""
    if distro not in DISTROS:
        raise ValueError(f"ROS distro {distro!r} is not one of {', '.join(DISTROS)}")
    if distro == "humble":
        return HUMBLE_TYPE_HASH
    from mfrpinp.ros.cdr import typestore

    return str(typestore().hash_rihs01(ros_type))


def normalize_namespace(namespace: str) -> str:
    """A node namespace as rcl holds it: absolute (``robot1`` -> ``/robot1``), ``""`` for the
    root (``/`` too). Raises :class:`ValueError` for an invalid name."""
    if namespace in ("", "/"):
        return ""
    ns = namespace if namespace.startswith("/") else "/" + namespace
    tokens = ns[1:].split("/")
    if any(_TOKEN.fullmatch(t) is None for t in tokens):
        raise ValueError(
            f"namespace {namespace!r} is not a valid ROS 2 namespace (tokens of [A-Za-z0-9_] "
            "not starting with a digit, separated by single /)"
        )
    return ns


def topic_key(domain_id: int, topic: str, ros_type: str, hash_: str | None = None) -> str:
    """rmw_zenoh's key expression of a topic (``topic`` fully qualified, see
    :func:`normalize_topic`)."""
    if not 0 <= domain_id <= 232:
        raise ValueError(f"ROS domain id {domain_id} not in [0, 232]")
    fq = normalize_topic(topic)
    return f"{domain_id}/{fq.lstrip('/')}/{dds_type_name(ros_type)}/{hash_ or type_hash(ros_type)}"


def ros2dds_key(topic: str) -> str:
    """zenoh-bridge-ros2dds's key of a topic: the fully qualified name without its leading /."""
    return normalize_topic(topic).lstrip("/")


def mangle(name: str) -> str:
    """rmw_zenoh's name mangling for liveliness keys: ``/`` -> ``%``; empty -> ``%``."""
    return name.replace("/", "%") if name else "%"


def qos_keyexpr(depth: int = 10, reliable: bool = True, transient_local: bool = False) -> str:
    """rmw_zenoh's compact QoS string (defaults left empty): ``::,10:,:,:,,`` for reliable,
    volatile, keep-last ``depth``. Enum values as in ``rmw_qos_*_policy_e`` (best effort = 2,
    transient local = 1)."""
    rel = "" if reliable else "2"
    dur = "1" if transient_local else ""
    return f"{rel}:{dur}:,{int(depth)}:,:,:,,"


def node_token(
    domain_id: int, session_id: str, node_id: int, node_name: str, namespace: str = ""
) -> str:
    """Liveliness key of a node (entity kind ``NN``; no SROS enclave)."""
    return (
        f"{ADMIN_SPACE}/{domain_id}/{session_id}/{node_id}/{node_id}/NN/%/"
        f"{mangle(namespace)}/{node_name}"
    )


def entity_token(
    kind: str,
    domain_id: int,
    session_id: str,
    node_id: int,
    entity_id: int,
    node_name: str,
    topic: str,
    ros_type: str,
    namespace: str = "",
    qos: str | None = None,
    hash_: str | None = None,
) -> str:
    """Liveliness key of a publisher (``MP``) or subscription (``MS``) on ``topic``."""
    if kind not in ("MP", "MS"):
        raise ValueError(f"entity kind {kind!r} is not MP or MS")
    return (
        f"{ADMIN_SPACE}/{domain_id}/{session_id}/{node_id}/{entity_id}/{kind}/%/"
        f"{mangle(namespace)}/{node_name}/{mangle(normalize_topic(topic, namespace))}/"
        f"{dds_type_name(ros_type)}/{hash_ or type_hash(ros_type)}/{qos or qos_keyexpr()}"
    )


def make_gid(liveliness_token: str) -> bytes:
    """The 16-byte GID rmw_zenoh gives the entity with this liveliness key expression: XXH3-128
    of the key's bytes, low 64 bits then high 64 bits, little-endian (``xxhash``, imported
    here: only the rmw_zenoh mode needs it)."""
    import xxhash

    return xxhash.xxh3_128(liveliness_token.encode()).intdigest().to_bytes(GID_SIZE, "little")


def _leb128(b: bytes, i: int) -> tuple[int, int]:
    n = shift = 0
    while True:
        if i >= len(b) or shift > 28:
            raise AttachmentError("truncated or overlong length in a legacy attachment")
        c = b[i]
        i += 1
        n |= (c & 0x7F) << shift
        shift += 7
        if not c & 0x80:
            return n, i


def _decode_legacy(b: bytes) -> Attachment:
    """The string-keyed attachment of rmw_zenoh before 0.2.4 (see the module docstring)."""
    i, vals = 0, []
    for key in _LEGACY_KEYS:
        n, i = _leb128(b, i)
        if b[i : i + n] != key:
            raise AttachmentError(f"legacy attachment: expected key {key.decode()!r}")
        i += n
        if key == b"source_gid":
            n, i = _leb128(b, i)
            if n != GID_SIZE:
                raise AttachmentError(f"legacy attachment GID has {n} bytes, expected 16")
            vals.append(b[i : i + n])
            i += n
        else:
            vals.append(struct.unpack_from("<q", b, i)[0] if i + 8 <= len(b) else None)
            i += 8
    if i != len(b) or any(v is None for v in vals):
        raise AttachmentError("legacy attachment has trailing or missing bytes")
    return Attachment(int(vals[0]), int(vals[1]), bytes(vals[2]))


@dataclass(frozen=True, slots=True)
class Attachment:
    """rmw_zenoh's per-sample attachment: ``sequence_number``, ``source_timestamp_ns`` (int64),
    ``gid`` (16 bytes)."""

    sequence_number: int
    source_timestamp_ns: int
    gid: bytes

    def encode(self) -> bytes:
        """The 33 bytes: int64 LE sequence, int64 LE timestamp, length byte (16), GID."""
        if len(self.gid) != GID_SIZE:
            raise ValueError(f"GID must be {GID_SIZE} bytes, got {len(self.gid)}")
        return _ATTACHMENT.pack(self.sequence_number, self.source_timestamp_ns, GID_SIZE, self.gid)

    def encode_legacy(self) -> bytes:
        """The 77-byte layout of rmw_zenoh before 0.2.4 (what such a node sends)."""
        if len(self.gid) != GID_SIZE:
            raise ValueError(f"GID must be {GID_SIZE} bytes, got {len(self.gid)}")
        k1, k2, k3 = _LEGACY_KEYS
        return (
            bytes([len(k1)]) + k1 + struct.pack("<q", self.sequence_number)
            + bytes([len(k2)]) + k2 + struct.pack("<q", self.source_timestamp_ns)
            + bytes([len(k3)]) + k3 + bytes([GID_SIZE]) + self.gid
        )  # fmt: skip

    @classmethod
    def decode(cls, data: bytes | bytearray | memoryview) -> Attachment:
        """Parse the 33-byte layout or the legacy 77-byte one; raises :class:`AttachmentError`
        for anything else."""
        b = bytes(data)
        if len(b) == LEGACY_ATTACHMENT_SIZE:
            return _decode_legacy(b)
        if len(b) != ATTACHMENT_SIZE:
            raise AttachmentError(
                f"attachment has {len(b)} bytes, expected {ATTACHMENT_SIZE} (or the legacy "
                f"{LEGACY_ATTACHMENT_SIZE})"
            )
        seq, stamp, n, gid = _ATTACHMENT.unpack(b)
        if n != GID_SIZE:
            raise AttachmentError(f"attachment GID length byte is {n}, expected {GID_SIZE}")
        return cls(seq, stamp, gid)


__all__ = [
    "ADMIN_SPACE",
    "ATTACHMENT_SIZE",
    "DISTROS",
    "HUMBLE_TYPE_HASH",
    "LEGACY_ATTACHMENT_SIZE",
    "Attachment",
    "AttachmentError",
    "dds_type_name",
    "entity_token",
    "make_gid",
    "mangle",
    "node_token",
    "normalize_namespace",
    "normalize_topic",
    "qos_keyexpr",
    "ros2dds_key",
    "topic_key",
    "type_hash",
]
