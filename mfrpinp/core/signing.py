"""Ed25519 signatures on model messages, and which signed message may replace the one in use.

Pure: keys come in as ``cryptography`` objects (files are read by :mod:`mfrpinp.io.keys`).
What a signature covers is the wire contract's :func:`mfrpinp.schemas.model_messages.signed_bytes`.

A SHA-256 over the weights is a checksum: anyone can recompute it. A forged or replayed
message must never replace the model or its quantile, nor lock the real trainer out by
claiming a huge version, so inference (1) verifies the signature against its trusted public
keys (several: key rotation) and (2) lets only a verified message move the version, by the
rule of :class:`ModelGate`.
"""

from __future__ import annotations

import secrets
from collections.abc import Iterable
from dataclasses import dataclass
from enum import StrEnum
from typing import TypeVar

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

from mfrpinp.schemas import Quantile, Signature, Weights, key_id, signed_bytes

M = TypeVar("M", Weights, Quantile)


def public_key_id(pub: Ed25519PublicKey) -> str:
    """The :func:`~mfrpinp.schemas.model_messages.key_id` of a public key."""
    return key_id(pub.public_bytes(Encoding.Raw, PublicFormat.Raw))


def new_run_id() -> str:
    """A fresh random run id (64 bits, hex): one per start of a signing service."""
    return secrets.token_hex(8)


class Signer:
    """Signs Weights and Quantile messages with one private key under one run id."""

    def __init__(self, private_key: Ed25519PrivateKey, run_id: str | None = None) -> None:
        self._key = private_key
        self.key_id = public_key_id(private_key.public_key())
        self.run_id = run_id or new_run_id()

    def sign(self, msg: M) -> M:
        """``msg`` with its ``sig`` set (any previous signature is replaced)."""
        data = signed_bytes(msg, self.key_id, self.run_id)
        sig = Signature(key_id=self.key_id, run_id=self.run_id, value=self._key.sign(data))
        return msg.model_copy(update={"sig": sig})


class Verdict(StrEnum):
    """Outcome of :meth:`TrustedKeys.verify`; the value is the counter suffix inference uses."""

    OK = "ok"
    UNSIGNED = "unsigned"
    UNTRUSTED_KEY = "untrusted_key"
    BAD_SIGNATURE = "bad_signature"
    BAD_HASH = "bad_hash"


class TrustedKeys:
    """The public keys whose signatures a verifier accepts (more than one: key rotation)."""

    def __init__(self, keys: Iterable[Ed25519PublicKey] = ()) -> None:
        self._keys = {public_key_id(k): k for k in keys}

    @property
    def ids(self) -> tuple[str, ...]:
        """The key ids, sorted (for health info and logs)."""
        return tuple(sorted(self._keys))

    def __len__(self) -> int:
        return len(self._keys)

    def verify(self, msg: Weights | Quantile) -> Verdict:
        """Whether ``msg`` is signed by one of these keys, over exactly its content.

        For Weights the content hash is re-checked against the arrays too: the signature covers
        the hash, and only a matching hash ties it to the arrays (the codec checks it on decode;
        this keeps the verdict right for messages that were never decoded).
        """
        s = msg.sig
        if s is None:
            return Verdict.UNSIGNED
        pub = self._keys.get(s.key_id)
        if pub is None:
            return Verdict.UNTRUSTED_KEY
        try:
            pub.verify(s.value, signed_bytes(msg, s.key_id, s.run_id))
        except InvalidSignature:
            return Verdict.BAD_SIGNATURE
        if isinstance(msg, Weights) and not msg.verify_hash():
            return Verdict.BAD_HASH
        return Verdict.OK


@dataclass
class ModelGate:
    """Which model message (weights, or quantiles) may replace the one in use.

    The rule, for messages that passed :meth:`TrustedKeys.verify`:

    - same signer run (same ``(key_id, run_id)`` as the message in use): only a higher
      ``version`` is newer; a replay of any earlier message of this run is stale;
    - another run (the trainer restarted: a new run id, perhaps resumed from an older
      checkpoint at a lower version; or a new key after a rotation): newer when its ``stamp_ns``
      is later than the stamp of the message in use, whatever its version. A replayed message of
      an earlier run carries an earlier stamp, so it is stale.

    A version or stamp far ahead can therefore only come from a trusted key, and a message only
    moves the gate when :meth:`accept` is called — after it was verified and the model built.

    Unsigned messages (only seen with ``security.require_signatures=false``) have no run: they
    are newer with a higher version or a later stamp (the rule before signatures, which one
    forged message can hijack).
    """

    key_id: str | None = None
    run_id: str | None = None
    version: int = -1
    stamp_ns: int = -1

    def is_newer(self, msg: Weights | Quantile) -> bool:
        """Whether ``msg`` would replace the message in use (nothing changes)."""
        s = msg.sig
        if s is None:
            return msg.version > self.version or msg.stamp_ns > self.stamp_ns
        if (s.key_id, s.run_id) == (self.key_id, self.run_id):
            return msg.version > self.version
        return msg.stamp_ns > self.stamp_ns

    def is_current(self, msg: Weights | Quantile) -> bool:
        """Whether ``msg`` is the message in use again (same run, version and stamp): what a
        holder answers when asked after a reconnect without having published since — not a
        replay of an older message, so it is told apart from a stale one."""
        s = msg.sig
        run = (s.key_id, s.run_id) if s is not None else (None, None)
        return run == (self.key_id, self.run_id) and (msg.version, msg.stamp_ns) == (
            self.version,
            self.stamp_ns,
        )

    def accept(self, msg: Weights | Quantile) -> None:
        """Make ``msg`` the message in use."""
        s = msg.sig
        self.key_id, self.run_id = (s.key_id, s.run_id) if s is not None else (None, None)
        self.version, self.stamp_ns = msg.version, msg.stamp_ns


__all__ = [
    "ModelGate",
    "Signer",
    "TrustedKeys",
    "Verdict",
    "new_run_id",
    "public_key_id",
]
