"""Ed25519 key pairs that sign bundles and their pointers, and the checks of their files.

The private key (``<name>.key``, PEM PKCS #8, mode 0600) stays with the trainer, named
by ``ATGP_SIGNING_KEY_FILE``; the public key (``<name>.pub``, PEM SubjectPublicKeyInfo)
goes to every loader (the service, ``atgp score``, the Dask workers), named by
``ATGP_VERIFY_KEY_FILE``. A signature is over a context string and the signed bytes, so
that a manifest's signature can never pass as a pointer's. ``cryptography`` is imported
only where a key is used.
"""

from __future__ import annotations

import base64
import hashlib
import os
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from app.bundles.errors import StoreError
from app.errors import BadFile, BadInput

__all__ = [
    "RETIRED_KEY_ENV",
    "SIGNING_KEY_FILE_ENV",
    "VERIFY_KEY_FILE_ENV",
    "KeyFileError",
    "SigningKey",
    "VerifyKey",
    "check_retired_key",
    "new_key_pair",
    "signing_key",
    "verify_key",
    "verify_key_from_pem",
]

SIGNING_KEY_FILE_ENV = "ATGP_SIGNING_KEY_FILE"
VERIFY_KEY_FILE_ENV = "ATGP_VERIFY_KEY_FILE"
RETIRED_KEY_ENV = "ATGP_SIGNING_KEY"
_MAX_KEY_FILE = 16 * 1024


class KeyFileError(BadFile):
    """A key file that is missing, unreadable, too open, or not an Ed25519 key of its kind."""


def check_retired_key() -> None:
    """Refuse the HMAC key of earlier versions, saying what replaced it."""
    if os.environ.get(RETIRED_KEY_ENV):
        raise StoreError(
            f"{RETIRED_KEY_ENV} (a shared HMAC secret) is no longer read: bundles are signed with Ed25519; "
            f"make a pair with `atgp keys new --out DIR`, give the trainer {SIGNING_KEY_FILE_ENV}=DIR/NAME.key "
            f"and loaders {VERIFY_KEY_FILE_ENV}=DIR/NAME.pub, and unset {RETIRED_KEY_ENV}"
        )


def _kind(key: object) -> str:
    name = type(key).__name__.removeprefix("_")
    for prefix, kind in (("RSA", "RSA"), ("EC", "elliptic-curve (ECDSA)"), ("Elliptic", "elliptic-curve (ECDSA)"),
                         ("DSA", "DSA"), ("Ed448", "Ed448"), ("X25519", "X25519"), ("X448", "X448")):  # fmt: skip
        if name.startswith(prefix):
            return kind
    return name


def _key_id(public_raw: bytes) -> str:
    return hashlib.sha256(public_raw).hexdigest()[:16]


def _signed(context: str, data: bytes) -> bytes:
    return b"atgp " + context.encode("ascii") + b"\n" + data


@dataclass(frozen=True)
class VerifyKey:
    """An Ed25519 public key; ``key_id`` names it in signatures and messages."""

    key: Any  # cryptography's Ed25519PublicKey
    key_id: str
    where: str

    def pem(self) -> bytes:
        """The public key as the PEM of a ``.pub`` file (what a Dask worker is sent)."""
        from cryptography.hazmat.primitives import serialization

        return bytes(self.key.public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))

    def verify(self, context: str, data: bytes, signature: object) -> str | None:
        """None if ``signature`` (a signature record) signs ``context`` + ``data`` under this
        key, else why not (one phrase)."""
        from cryptography.exceptions import InvalidSignature

        if not isinstance(signature, dict) or signature.get("algorithm") != "ed25519":
            return "it is not an Ed25519 signature record"
        if signature.get("key_id") != self.key_id:
            return f"it was made with key {signature.get('key_id')!r}, the configured key is {self.key_id}"
        try:
            raw = base64.b64decode(str(signature.get("signature", "")), validate=True)
            self.key.verify(raw, _signed(context, data))
        except (ValueError, InvalidSignature):
            return f"it does not verify under key {self.key_id} (altered, or signed by another key of that id)"
        return None


@dataclass(frozen=True)
class SigningKey:
    """An Ed25519 private key, held by the trainer only."""

    key: Any  # cryptography's Ed25519PrivateKey
    key_id: str

    def sign(self, context: str, data: bytes) -> dict[str, str]:
        """The signature record of ``context`` + ``data``."""
        raw = self.key.sign(_signed(context, data))
        return {"algorithm": "ed25519", "key_id": self.key_id, "signature": base64.b64encode(raw).decode("ascii")}


def _read_key_file(path: Path, what: str) -> bytes:
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    except FileNotFoundError:
        raise KeyFileError(f"{what}={path}: no such file") from None
    except OSError as exc:
        raise KeyFileError(f"{what}={path}: cannot be read ({exc.strerror})") from None
    with os.fdopen(fd, "rb") as f:
        info = os.fstat(f.fileno())
        if not stat.S_ISREG(info.st_mode) or info.st_size > _MAX_KEY_FILE:
            raise KeyFileError(f"{what}={path}: not a key file (expected a small PEM file)")
        if what == SIGNING_KEY_FILE_ENV and info.st_mode & 0o077:
            raise KeyFileError(
                f"{what}={path}: readable by others (mode {stat.S_IMODE(info.st_mode):04o}); chmod 600 it"
            )
        return f.read()


def verify_key(path: Path | str | None = None) -> VerifyKey | None:
    """The public key of ``path``, else of ``$ATGP_VERIFY_KEY_FILE``; None when neither is set."""
    what = VERIFY_KEY_FILE_ENV
    path = path if path is not None else os.environ.get(what) or None
    if path is None:
        return None
    return verify_key_from_pem(_read_key_file(Path(path), what), f"{what}={path}")


def verify_key_from_pem(data: bytes, where: str) -> VerifyKey:
    """The Ed25519 public key of PEM ``data``; KeyFileError naming ``where`` otherwise."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    try:
        key = serialization.load_pem_public_key(data)
    except (ValueError, TypeError) as exc:
        reason = str(exc).split(".")[0] or type(exc).__name__
        raise KeyFileError(f"{where}: not a PEM public key ({reason}); expected an Ed25519 .pub file") from None
    if not isinstance(key, Ed25519PublicKey):
        raise KeyFileError(f"{where}: an {_kind(key)} key, not Ed25519 (make one with atgp keys new)")
    raw = key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return VerifyKey(key, _key_id(raw), where)


def signing_key(path: Path | str | None = None) -> SigningKey | None:
    """The private key of ``path``, else of ``$ATGP_SIGNING_KEY_FILE``; None when neither is set."""
    what = SIGNING_KEY_FILE_ENV
    path = path if path is not None else os.environ.get(what) or None
    if path is None:
        return None
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    data = _read_key_file(Path(path), what)
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as exc:
        reason = str(exc).split(".")[0] or type(exc).__name__
        raise KeyFileError(f"{what}={path}: not an unencrypted PEM private key ({reason})") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise KeyFileError(f"{what}={path}: an {_kind(key)} key, not Ed25519 (make one with atgp keys new)")
    raw = key.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return SigningKey(key, _key_id(raw))


def new_key_pair(out_dir: Path, name: str = "atgp") -> tuple[Path, Path, str]:
    """Write ``out_dir/<name>.key`` (mode 0600) and ``out_dir/<name>.pub``; returns their
    paths and the key id. Refuses to replace an existing file."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    if not name or "/" in name or name.startswith(".") or len(name) > 64:
        raise BadInput(f"key name {name!r}: expected a plain file name of at most 64 characters")
    out_dir.mkdir(parents=True, exist_ok=True)
    private, public = out_dir / f"{name}.key", out_dir / f"{name}.pub"
    for path in (private, public):
        if path.exists() or path.is_symlink():
            raise BadInput(f"{path}: exists; choose another --name or directory (keys are never overwritten)")
    key = Ed25519PrivateKey.generate()
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    pub = key.public_key()
    fd = os.open(private, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(pem)
    public.write_bytes(pub.public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))
    return private, public, _key_id(pub.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw))
