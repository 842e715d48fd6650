"""A bundle's files checked: the bytes of a directory or of a shipment become a :class:`Bundle`.

Every file is read as a regular file, never through a symlink, and within a size bound;
the manifest's signature is checked when a verify key is given, then the size and
SHA-256 of every artifact it lists. What a caller gets are those verified bytes.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import stat
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from app.bundles import keys
from app.bundles.errors import BundleInvalid, SignatureError
from app.bundles.manifest import Manifest

__all__ = ["MANIFEST", "SIGNATURE", "Bundle", "check_signature", "read_files", "read_regular", "sha256", "verify"]

MANIFEST = "manifest.json"
SIGNATURE = "manifest.sig"
MANIFEST_MAX = 16 << 20
SIGNATURE_MAX = 4096
_TOKEN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")


@dataclass(frozen=True)
class Bundle:
    """A published bundle: identity, manifest and its verified files (name -> bytes)."""

    name: str
    version: str
    manifest: Manifest
    files: Mapping[str, bytes]  # manifest.json, manifest.sig if signed, and every artifact
    path: Path | None = None  # where it was read or written; None for shipped bytes
    pointer: Mapping[str, Any] | None = None  # the pointer record it was reached by

    @property
    def signed(self) -> bool:
        return SIGNATURE in self.files

    def artifact(self, file: str) -> bytes:
        """A listed artifact's verified bytes."""
        if file not in self.files or file in (MANIFEST, SIGNATURE):
            raise BundleInvalid(f"bundle {self.name}/{self.version}: {MANIFEST} lists no artifact {file!r}")
        return self.files[file]


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def read_regular(path: Path, limit: int | None, what: str) -> bytes | None:
    """The bytes of the regular file ``path`` (None if absent), never through a symlink."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    except FileNotFoundError:
        return None
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise BundleInvalid(f"{what} is a symlink; a bundle's files must be regular files") from None
        raise BundleInvalid(f"{what} cannot be read ({e.strerror})") from None
    with os.fdopen(fd, "rb") as f:
        info = os.fstat(f.fileno())
        if not stat.S_ISREG(info.st_mode):
            raise BundleInvalid(f"{what} is not a regular file")
        if limit is not None and info.st_size > limit:
            raise BundleInvalid(f"{what} is {info.st_size} bytes, more than the {limit} a file of its kind may be")
        return f.read()


def check_signature(key: keys.VerifyKey, bid: str, raw: bytes, signature: bytes | None) -> None:
    if signature is None:
        raise SignatureError(f"bundle {bid}: {SIGNATURE} is missing and a verify key is configured; unsigned bundles are refused")
    try:
        record = json.loads(signature.decode("ascii"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        record = None
    why = key.verify("manifest", raw, record)
    if why is not None:
        raise SignatureError(f"bundle {bid}: {SIGNATURE} does not sign {MANIFEST}: {why}")


def verify(name: str, version: str, files: Mapping[str, bytes], key: keys.VerifyKey | None) -> Bundle:
    """The bundle that ``files`` (file name -> bytes, as :attr:`Bundle.files`) make, checked
    as :func:`load` checks one on disk: manifest, signature (with a key), every artifact's
    size and SHA-256. Nothing but the listed files is kept."""
    bid = f"{name}/{version}"
    raw = files.get(MANIFEST)
    if raw is None:
        raise BundleInvalid(f"bundle {bid}: {MANIFEST} is missing")
    if key is not None:
        check_signature(key, bid, raw, files.get(SIGNATURE))
    manifest = Manifest.from_bytes(raw, bid)
    if (manifest.name, manifest.version) != (name, version):
        # A signed manifest copied to another path would otherwise pass as that bundle.
        raise BundleInvalid(f"bundle {bid}: {MANIFEST} says it is {manifest.name}/{manifest.version}")
    kept = {MANIFEST: raw} | ({SIGNATURE: files[SIGNATURE]} if SIGNATURE in files else {})
    for entry in manifest.artifacts.values():
        data = files.get(entry.file)
        if data is None:
            raise BundleInvalid(f"bundle {bid}: {entry.file}: listed in {MANIFEST} but the file is missing")
        if len(data) != entry.bytes:
            how = "truncated" if len(data) < entry.bytes else "longer than recorded"
            raise BundleInvalid(f"bundle {bid}: {entry.file}: expected {entry.bytes} bytes, found {len(data)} ({how})")
        if sha256(data) != entry.sha256:
            raise BundleInvalid(f"bundle {bid}: {entry.file}: sha256 mismatch: expected {entry.sha256}, found {sha256(data)}")
        kept[entry.file] = data
    return Bundle(name, version, manifest, kept)


def read_files(path: Path, bid: str) -> dict[str, bytes]:
    """The manifest, its signature and the listed artifacts of a bundle directory, as bytes."""
    raw = read_regular(path / MANIFEST, MANIFEST_MAX, f"bundle {bid}: {MANIFEST}")
    if raw is None:
        raise BundleInvalid(f"bundle {bid}: {MANIFEST} is missing")
    files = {MANIFEST: raw}
    signature = read_regular(path / SIGNATURE, SIGNATURE_MAX, f"bundle {bid}: {SIGNATURE}")
    if signature is not None:
        files[SIGNATURE] = signature
    try:
        listed = json.loads(raw.decode("utf-8")).get("artifacts")
    except (UnicodeDecodeError, json.JSONDecodeError, AttributeError):
        return files  # verify() says what is wrong with the manifest
    for entry in listed.values() if isinstance(listed, dict) else ():
        file = entry.get("file") if isinstance(entry, dict) else None
        if isinstance(file, str) and _TOKEN.fullmatch(file) is not None and ".." not in file:
            assert isinstance(file, str)
            data = read_regular(path / file, None, f"bundle {bid}: {file}")
            if data is not None:
                files[file] = data
        elif file is not None:
            raise BundleInvalid(f"bundle {bid}: {MANIFEST}: artifact file {file!r} is not a plain file name in the bundle")
    return files
