"""Signed model messages: what a signature covers, key files, and the version rule (unit)."""

from __future__ import annotations

import os
import stat
import subprocess

import msgpack
import numpy as np
import pytest
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from cryptography.hazmat.primitives.serialization import Encoding, NoEncryption, PrivateFormat

from conftest import mfrpinp_cmd
from mfrpinp.apps.launcher import ephemeral_key_sets, remove_ephemeral_key
from mfrpinp.config import ConfigError, load_config
from mfrpinp.core.signing import ModelGate, Signer, TrustedKeys, Verdict, public_key_id
from mfrpinp.io.keys import (
    KeyFileError,
    generate_keypair,
    load_private_key,
    load_public_key,
    load_trusted_keys,
    signer_from_config,
)
from mfrpinp.schemas import DecodeError, Quantile, Weights, decode, encode, signed_bytes


def _weights(version: int = 3, stamp_ns: int = 1_000, fill: float = 0.5) -> Weights:
    arrays = {"a": np.full((2, 3), fill, np.float32), "b": np.arange(4, dtype=np.int64)}
    return Weights.from_arrays(version, "f" * 16, arrays, {"iteration": 7}, stamp_ns=stamp_ns)


def _quantile(version: int = 3, stamp_ns: int = 1_000, q_hat: float = 2.5) -> Quantile:
    return Quantile(
        stamp_ns=stamp_ns, seq=version, version=version, alpha=0.1, q_hat=q_hat, n=50,
        mode="split",
    )  # fmt: skip


@pytest.fixture
def key() -> Ed25519PrivateKey:
    return Ed25519PrivateKey.generate()


def test_signed_messages_survive_the_wire_and_verify(key):
    signer = Signer(key)
    trusted = TrustedKeys([key.public_key()])
    for msg in (_weights(), _quantile()):
        signed = signer.sign(msg)
        back = decode(encode(signed), type(msg))
        assert back == signed and back.sig.key_id == signer.key_id
        assert trusted.verify(back) is Verdict.OK
        assert trusted.verify(msg) is Verdict.UNSIGNED


@pytest.mark.parametrize(
    "change",
    [
        {"version": 1006},
        {"stamp_ns": 10**18},
        {"seq": 99},
        {"fingerprint": "0" * 16},
        {"meta": {"iteration": 8}},
        {"sha256": "0" * 64},
    ],
)
def test_any_tampered_weights_field_breaks_the_signature(key, change):
    signed = Signer(key).sign(_weights())
    forged = signed.model_copy(update=change)
    assert TrustedKeys([key.public_key()]).verify(forged) is Verdict.BAD_SIGNATURE, change


def test_forged_arrays_with_a_recomputed_hash_are_refused(key):
    """The attack of issue 18: new arrays, a correct SHA-256, the old signature."""
    signed = Signer(key).sign(_weights())
    forged = Weights.from_arrays(3, "f" * 16, {"a": np.full((2, 3), 0.37, np.float32),
                                               "b": np.arange(4, dtype=np.int64)},
                                 {"iteration": 7}, stamp_ns=1_000)  # fmt: skip
    forged = forged.model_copy(update={"sig": signed.sig})
    assert forged.verify_hash()
    assert TrustedKeys([key.public_key()]).verify(forged) is Verdict.BAD_SIGNATURE
    # Arrays changed but the signed hash kept: the hash check catches it.
    mixed = signed.model_copy(update={"arrays": forged.arrays})
    assert TrustedKeys([key.public_key()]).verify(mixed) is Verdict.BAD_HASH


@pytest.mark.parametrize("change", [{"q_hat": 500.0}, {"version": 10**6}, {"alpha": 0.2}])
def test_any_tampered_quantile_field_breaks_the_signature(key, change):
    signed = Signer(key).sign(_quantile())
    assert TrustedKeys([key.public_key()]).verify(signed.model_copy(update=change)) is (
        Verdict.BAD_SIGNATURE
    )


def test_signature_identity_fields_are_covered(key):
    signed = Signer(key).sign(_quantile())
    other_run = signed.sig.model_copy(update={"run_id": "0" * 16})
    assert TrustedKeys([key.public_key()]).verify(signed.model_copy(update={"sig": other_run})) is (
        Verdict.BAD_SIGNATURE
    )


def test_a_quantile_signature_is_not_a_weights_signature(key):
    """The kind tag: bytes signed as a quantile never verify as weights."""
    w, qm = _weights(), _quantile()
    assert signed_bytes(w, "0" * 16, "1" * 16).startswith(b"mfrpinp-sig-v1\0weights\0")
    assert signed_bytes(qm, "0" * 16, "1" * 16).startswith(b"mfrpinp-sig-v1\0quantile\0")
    signer = Signer(key)
    # A signature made over the quantile's bytes, attached to weights of the same version.
    q_sig = signer.sign(qm).sig
    assert TrustedKeys([key.public_key()]).verify(w.model_copy(update={"sig": q_sig})) is (
        Verdict.BAD_SIGNATURE
    )


def test_untrusted_keys_and_impersonated_key_ids_are_refused(key):
    attacker = Ed25519PrivateKey.generate()
    trusted = TrustedKeys([key.public_key()])
    assert trusted.verify(Signer(attacker).sign(_weights())) is Verdict.UNTRUSTED_KEY
    # The attacker claims the trusted key's id: its signature does not verify under that key.
    forged = Signer(attacker).sign(_weights())
    forged = forged.model_copy(update={"sig": forged.sig.model_copy(
        update={"key_id": public_key_id(key.public_key())})})  # fmt: skip
    assert trusted.verify(forged) is Verdict.BAD_SIGNATURE


def test_key_rotation(key):
    new = Ed25519PrivateKey.generate()
    old_msg, new_msg = Signer(key).sign(_weights()), Signer(new).sign(_weights())
    both = TrustedKeys([key.public_key(), new.public_key()])
    assert both.verify(old_msg) is Verdict.OK and both.verify(new_msg) is Verdict.OK
    only_new = TrustedKeys([new.public_key()])
    assert only_new.verify(new_msg) is Verdict.OK
    assert only_new.verify(old_msg) is Verdict.UNTRUSTED_KEY
    assert len(both) == 2 and sorted(both.ids) == list(both.ids)


def test_a_bad_signature_field_is_a_decode_error(key):
    env = msgpack.unpackb(encode(Signer(key).sign(_quantile())), raw=False)
    env["d"]["sig"]["value"] = b"short"
    with pytest.raises(DecodeError) as exc:
        decode(msgpack.packb(env, use_bin_type=True), Quantile)
    assert exc.value.kind == "bad_field"


# -- the version rule -------------------------------------------------------------------------


def test_gate_orders_versions_within_a_run_and_stamps_across_runs(key):
    first = Signer(key)
    gate = ModelGate()
    v5 = first.sign(_weights(5, stamp_ns=5_000))
    assert gate.is_newer(v5)
    gate.accept(v5)
    v4 = first.sign(_weights(4, stamp_ns=4_000))
    assert not gate.is_newer(v4)  # a replay of this run's older weights
    assert not gate.is_newer(v5)  # the same message again ...
    assert gate.is_current(v5) and not gate.is_current(v4)  # ... told apart from a replay
    assert not gate.is_current(first.sign(_weights(5, stamp_ns=5_001)))
    assert gate.is_newer(first.sign(_weights(6, stamp_ns=6_000)))
    # Same run, a later stamp but not a higher version: still stale (versions rule in a run).
    assert not gate.is_newer(first.sign(_weights(5, stamp_ns=9_000)))

    # The trainer restarts (same key, new run id) from an older checkpoint: version 2, but made
    # later. It is accepted; then a replay of the first run's v6 (earlier stamp) is not.
    restarted = Signer(key)
    assert restarted.run_id != first.run_id
    r2 = restarted.sign(_weights(2, stamp_ns=7_000))
    assert gate.is_newer(r2)
    gate.accept(r2)
    assert not gate.is_newer(first.sign(_weights(1006, stamp_ns=6_500)))
    assert gate.is_newer(restarted.sign(_weights(3, stamp_ns=7_100)))

    # A new key (rotation) is another run: a later stamp moves it.
    rotated = Signer(Ed25519PrivateKey.generate())
    assert gate.is_newer(rotated.sign(_weights(1, stamp_ns=8_000)))
    assert not gate.is_newer(rotated.sign(_weights(1, stamp_ns=6_000)))


def test_gate_without_signatures_keeps_the_old_rule():
    gate = ModelGate()
    gate.accept(_weights(5, stamp_ns=5_000))
    assert gate.is_newer(_weights(2, stamp_ns=6_000)) and gate.is_newer(_weights(6, stamp_ns=1))
    assert not gate.is_newer(_weights(5, stamp_ns=5_000))
    assert gate.is_current(_weights(5, stamp_ns=5_000))


# -- key files ------------------------------------------------------------------------------


def test_generate_keypair_files(tmp_path):
    priv, pub = generate_keypair(tmp_path / "k")
    assert stat.S_IMODE(priv.stat().st_mode) == 0o600
    signer = Signer(load_private_key(priv))
    trusted = load_trusted_keys([pub])
    assert trusted.verify(signer.sign(_quantile())) is Verdict.OK
    with pytest.raises(KeyFileError, match="--force"):
        generate_keypair(tmp_path / "k")
    generate_keypair(tmp_path / "k", force=True)
    assert load_trusted_keys([pub]).verify(signer.sign(_quantile())) is Verdict.UNTRUSTED_KEY
    with pytest.raises(KeyFileError, match="plain file name"):
        generate_keypair(tmp_path, "../x")


def test_bad_key_files_get_clear_errors(tmp_path):
    priv, pub = generate_keypair(tmp_path)
    with pytest.raises(KeyFileError, match="does not exist.*mfrpinp keys"):
        load_private_key(tmp_path / "nope.key")
    with pytest.raises(KeyFileError, match="does not exist"):
        load_public_key(tmp_path / "nope.pub")
    os.chmod(priv, 0o644)
    with pytest.raises(KeyFileError, match="readable by others.*chmod 600"):
        load_private_key(priv)
    os.chmod(priv, 0o600)
    with pytest.raises(KeyFileError, match="holds a private key"):
        load_public_key(priv)
    garbage = tmp_path / "garbage.key"
    garbage.write_bytes(b"not a key")
    garbage.chmod(0o600)
    with pytest.raises(KeyFileError, match="not an unencrypted PEM private key"):
        load_private_key(garbage)
    with pytest.raises(KeyFileError, match="not a PEM public key"):
        load_public_key(garbage)
    ec_key = tmp_path / "ec.key"
    ec_key.write_bytes(
        ec.generate_private_key(ec.SECP256R1()).private_bytes(
            Encoding.PEM, PrivateFormat.PKCS8, NoEncryption()
        )
    )
    ec_key.chmod(0o600)
    with pytest.raises(KeyFileError, match="not Ed25519"):
        load_private_key(ec_key)
    with pytest.raises(KeyFileError, match="is not a regular file"):
        load_public_key(tmp_path)
    assert load_public_key(pub) is not None


def test_security_config(tmp_path):
    cfg = load_config(env={})
    assert cfg.security.require_signatures is True
    with pytest.raises(KeyFileError, match="security.signing_key is not set"):
        signer_from_config(cfg.security, "trainer")
    off = load_config(overrides=["security.require_signatures=false"], env={})
    assert signer_from_config(off.security, "trainer") is None
    with pytest.raises(ConfigError, match="security"):
        load_config(overrides=["security.trusted_keys=[a.pub,a.pub]"], env={})
    with pytest.raises(ConfigError, match="security"):
        load_config(overrides=["security.signin_key=x"], env={})
    # `up`'s ephemeral pair: a valid config whose signer the trusted keys accept.
    sets = ephemeral_key_sets(cfg.security, tmp_path / "keys")
    run = load_config(overrides=sets, env={})
    signer = signer_from_config(run.security, "trainer")
    assert load_trusted_keys(run.security.trusted_keys).verify(signer.sign(_weights())) is (
        Verdict.OK
    )
    remove_ephemeral_key(tmp_path / "keys")
    assert not (tmp_path / "keys" / "model.key").exists()
    # A configured signing key is left alone.
    assert ephemeral_key_sets(run.security, tmp_path / "other") == []
    # Key paths are not part of the config fingerprint (a new pair every `up`).
    assert run.fingerprint() == cfg.fingerprint()


def test_keys_command(tmp_path):
    out = subprocess.run(mfrpinp_cmd("keys", "--out", str(tmp_path)), capture_output=True,
                         text=True, timeout=60)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "key id" in out.stdout and (tmp_path / "model.key").is_file()
    again = subprocess.run(mfrpinp_cmd("keys", "--out", str(tmp_path)), capture_output=True,
                           text=True, timeout=60)  # fmt: skip
    assert again.returncode == 2 and "--force" in again.stderr
