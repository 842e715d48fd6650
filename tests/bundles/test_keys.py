"""Ed25519 key files: a new pair, what signs and verifies, and every wrong file in one line."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec, rsa

from app.bundles import keys


def test_new_pair_signs_and_verifies_and_is_never_overwritten(tmp_path: Path) -> None:
    private, public, key_id = keys.new_key_pair(tmp_path / "k", "trainer")
    assert (private.name, public.name) == ("trainer.key", "trainer.pub")
    assert stat.S_IMODE(private.stat().st_mode) == 0o600
    assert public.read_text().startswith("-----BEGIN PUBLIC KEY-----")
    signing, verify = keys.signing_key(private), keys.verify_key(public)
    assert signing is not None and verify is not None and signing.key_id == verify.key_id == key_id
    record = signing.sign("manifest", b"bytes")
    assert verify.verify("manifest", b"bytes", record) is None
    assert "does not verify" in str(verify.verify("manifest", b"other bytes", record))
    assert "does not verify" in str(verify.verify("pointer", b"bytes", record))  # contexts never mix
    with pytest.raises(keys.BadInput, match="exists"):
        keys.new_key_pair(tmp_path / "k", "trainer")


def test_no_key_configured_is_none(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(keys.VERIFY_KEY_FILE_ENV, raising=False)
    monkeypatch.delenv(keys.SIGNING_KEY_FILE_ENV, raising=False)
    assert keys.verify_key() is None and keys.signing_key() is None


def _pem_public(key: object) -> bytes:
    return key.public_key().public_bytes(  # type: ignore[attr-defined, no-any-return]
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
    )


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        (b"not a key at all", "not a PEM public key"),
        (_pem_public(rsa.generate_private_key(public_exponent=65537, key_size=2048)), "an RSA key, not Ed25519"),
        (_pem_public(ec.generate_private_key(ec.SECP256R1())), "an elliptic-curve (ECDSA) key, not Ed25519"),
    ],
    ids=["garbage", "rsa", "ecdsa"],
)
def test_a_public_key_that_is_not_ed25519_is_refused_naming_the_file_and_variable(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, content: bytes, needle: str
) -> None:
    path = tmp_path / "bad.pub"
    path.write_bytes(content)
    monkeypatch.setenv(keys.VERIFY_KEY_FILE_ENV, str(path))
    with pytest.raises(keys.KeyFileError) as info:
        keys.verify_key()
    msg = str(info.value)
    assert "\n" not in msg and needle in msg and f"{keys.VERIFY_KEY_FILE_ENV}={path}" in msg


def test_missing_symlinked_or_open_private_key_files_are_refused(tmp_path: Path) -> None:
    private, public, _ = keys.new_key_pair(tmp_path)
    with pytest.raises(keys.KeyFileError, match="no such file"):
        keys.verify_key(tmp_path / "absent.pub")
    link = tmp_path / "link.pub"
    link.symlink_to(public)
    with pytest.raises(keys.KeyFileError, match="cannot be read"):
        keys.verify_key(link)
    os.chmod(private, 0o644)
    with pytest.raises(keys.KeyFileError, match="readable by others"):
        keys.signing_key(private)
    os.chmod(public, 0o600)
    with pytest.raises(keys.KeyFileError, match="not an unencrypted PEM private key"):
        keys.signing_key(public)
