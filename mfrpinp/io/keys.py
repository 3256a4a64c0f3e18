"""Ed25519 key files for signed model messages (``mfrpinp keys``; ``security`` config section).

A key pair is two PEM files: ``NAME.key`` (PKCS#8 private key, unencrypted, mode 0600: the
trainer and calibrator sign with it) and ``NAME.pub`` (SubjectPublicKeyInfo public key: any
inference that lists it in ``security.trusted_keys`` accepts what the pair signed). Every fault
raises :class:`KeyFileError` with the path and what to do.
"""

from __future__ import annotations

import stat
from collections.abc import Sequence
from pathlib import Path

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from cryptography.hazmat.primitives.serialization import (
    Encoding,
    NoEncryption,
    PrivateFormat,
    PublicFormat,
    load_pem_private_key,
    load_pem_public_key,
)

from mfrpinp.config import SecurityConfig
from mfrpinp.core.signing import Signer, TrustedKeys, public_key_id
from mfrpinp.errors import MfrpinpError
from mfrpinp.io.atomic import atomic_write_bytes

MAX_KEY_FILE_BYTES = 16 * 1024  # a PEM Ed25519 key is ~120 bytes; refuse reading anything huge


class KeyFileError(MfrpinpError):
    """A key file is missing, unreadable, of the wrong kind, or too open."""


def generate_keypair(out_dir: Path, name: str = "model", force: bool = False) -> tuple[Path, Path]:
    """Write a new pair ``out_dir/NAME.key`` (0600) and ``out_dir/NAME.pub``; return the paths.

    Refuses to replace existing files unless ``force``: overwriting a signing key by accident
    would lock every inference that trusts the old one out of new models.
    """
    if not name or "/" in name or name.startswith("."):
        raise KeyFileError(f"key name {name!r} must be a plain file name (e.g. 'model')")
    out_dir.mkdir(parents=True, exist_ok=True)
    priv_path, pub_path = out_dir / f"{name}.key", out_dir / f"{name}.pub"
    if not force:
        for p in (priv_path, pub_path):
            if p.exists():
                raise KeyFileError(f"{p} exists; pass --force to replace the key pair")
    key = Ed25519PrivateKey.generate()
    pem = key.private_bytes(Encoding.PEM, PrivateFormat.PKCS8, NoEncryption())
    pub = key.public_key().public_bytes(Encoding.PEM, PublicFormat.SubjectPublicKeyInfo)
    # The private key is 0600 from the first byte (the helper's temporary file is created so:
    # no window where it is readable); the public key is meant to be handed out.
    atomic_write_bytes(priv_path, pem)
    atomic_write_bytes(pub_path, pub, mode=0o644)
    return priv_path, pub_path


def _read(path: Path, what: str) -> bytes:
    try:
        st = path.stat()
    except FileNotFoundError:
        raise KeyFileError(f"{what} {path} does not exist (make one with `mfrpinp keys`)") from None
    except OSError as exc:
        raise KeyFileError(f"{what} {path}: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"{what} {path} is not a regular file")
    if st.st_size > MAX_KEY_FILE_BYTES:
        raise KeyFileError(f"{what} {path} is {st.st_size} bytes: not a PEM Ed25519 key")
    try:
        return path.read_bytes()
    except OSError as exc:
        raise KeyFileError(f"{what} {path}: {exc.strerror}") from None


def load_private_key(path: str | Path) -> Ed25519PrivateKey:
    """The Ed25519 private key in a PEM file that only its owner may read (like ssh does)."""
    path = Path(path)
    data = _read(path, "signing key")
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        raise KeyFileError(
            f"signing key {path} is readable by others (mode {mode:o}); chmod 600 {path}"
        )
    try:
        key = load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as exc:
        raise KeyFileError(
            f"signing key {path} is not an unencrypted PEM private key ({exc})"
        ) from None
    if not isinstance(key, Ed25519PrivateKey):
        raise KeyFileError(f"signing key {path} is a {type(key).__name__}, not Ed25519")
    return key


def load_public_key(path: str | Path) -> Ed25519PublicKey:
    """The Ed25519 public key in a PEM file (``NAME.pub`` of :func:`generate_keypair`)."""
    path = Path(path)
    data = _read(path, "trusted key")
    if b"PRIVATE KEY" in data:
        raise KeyFileError(
            f"trusted key {path} holds a private key; list the .pub file in security.trusted_keys"
        )
    try:
        key = load_pem_public_key(data)
    except (ValueError, TypeError) as exc:
        raise KeyFileError(f"trusted key {path} is not a PEM public key ({exc})") from None
    if not isinstance(key, Ed25519PublicKey):
        raise KeyFileError(f"trusted key {path} is a {type(key).__name__}, not Ed25519")
    return key


def load_trusted_keys(paths: Sequence[str | Path]) -> TrustedKeys:
    """Every public key of ``security.trusted_keys``."""
    return TrustedKeys(load_public_key(p) for p in paths)


def signer_from_config(sec: SecurityConfig, service: str) -> Signer | None:
    """The signer of a publishing service (trainer, calibrator), or None if unsigned is allowed.

    Raises :class:`KeyFileError` when signatures are required and no key is configured, or the
    key file is bad: a trainer whose weights every inference refuses must not start silently.
    """
    if sec.signing_key is None:
        if sec.require_signatures:
            raise KeyFileError(
                f"{service}: security.require_signatures is true but security.signing_key is "
                "not set; make a pair with `mfrpinp keys --out keys` and set "
                "security.signing_key=keys/model.key (`mfrpinp up` does this by itself)"
            )
        return None
    return Signer(load_private_key(sec.signing_key))


def key_id_of_file(path: str | Path) -> str:
    """The key id of a public key file (printed by ``mfrpinp keys``)."""
    return public_key_id(load_public_key(path))


__all__ = [
    "KeyFileError",
    "generate_keypair",
    "key_id_of_file",
    "load_private_key",
    "load_public_key",
    "load_trusted_keys",
    "signer_from_config",
]
