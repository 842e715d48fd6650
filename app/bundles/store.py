"""Versioned model bundles on disk: atomic publish, signed pointers, verified load.

Layout of a store::

    <store>/.lock                 flock target that serialises publishers
    <store>/.staging/<id>/        bundles being written; never read by load or list
    <store>/latest                pointer record: the store's default bundle
    <store>/<name>/latest         pointer record: that name's current version
    <store>/<name>/<version>/     manifest.json, [manifest.sig], the artifacts

A bundle is data: its artifacts are files the loader reads as bytes (for a model,
``surrogate.json`` and ``surrogate.npz``: :mod:`app.bundles.load`); nothing here
unpickles or runs anything. ``manifest.json`` (:mod:`app.bundles.manifest`) lists every
artifact's size and SHA-256, and ``manifest.sig`` is an Ed25519 signature of it
(:mod:`app.bundles.keys`), so the signature covers the whole bundle. A pointer is a JSON
record ``{"record": {...}, "signature": ...}`` naming a version, the SHA-256 of its
manifest and the store's publish ``sequence``; each publish takes the next sequence and
records it in its manifest too. With a verify key, a pointer is followed only if it is
signed, names the manifest it points at, and its sequence is at least that of every
signed bundle of its name: an older pointer put back (a replay) is refused, and going
back to an older version is a new, signed, logged record (:func:`point`, ``atgp
rollback``).

Crash safety rests on three facts. A bundle is written and fsynced in full under
``.staging`` before one ``rename`` makes it appear under its final path, so a bundle
directory is either absent or complete. Pointers move last, each by ``os.replace`` of an
fsynced temporary file, so they only ever name complete bundles. And a publisher holds an
flock on its own staging directory for its lifetime, so the next publish can tell a
crashed publisher's leftovers (lock free) from a live one's work (lock held) without
trusting pids or clocks. (A crash between the rename and the pointers leaves a signed
bundle newer than its pointer; a verifying loader then refuses that name until it is
published again or pointed at with ``atgp rollback``: it cannot tell that from a replay.)

Loading checks names and pointers as plain tokens and records, reads every file with
``O_NOFOLLOW`` (a symlinked artifact is refused), verifies the manifest's signature when
a key is configured, then the size and SHA-256 of every artifact, before a caller sees a
byte. Errors name the bundle, never the filesystem.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import platform
import re
import shutil
import tempfile
from collections.abc import Mapping
from datetime import UTC, datetime, timedelta
from functools import cache
from pathlib import Path
from typing import Any, Literal

from app.bundles import keys
from app.bundles.errors import (
    BundleInvalid,
    BundleNotFound,
    InvalidName,
    SignatureError,
    StoreBusy,
    StoreError,
)
from app.bundles.manifest import IDENTITY, Manifest
from app.bundles.pointers import (
    LATEST,
    check_pointer,
    next_sequence,
    pointer_record,
    read_pointer,
    write_pointer,
)
from app.bundles.verify import (
    MANIFEST,
    MANIFEST_MAX,
    SIGNATURE,
    Bundle,
    read_files,
    read_regular,
    sha256,
    verify,
)
from app.files.atomic import fsync_dir, locked, write_new

__all__ = [
    "FROM_ENV",
    "LATEST",
    "MANIFEST",
    "SIGNATURE",
    "Bundle",
    "BundleInvalid",
    "BundleNotFound",
    "InvalidName",
    "Key",
    "SignatureError",
    "StoreBusy",
    "StoreError",
    "check_name",
    "is_token",
    "library_versions",
    "list_bundles",
    "load",
    "point",
    "publish",
    "read_regular",
    "resolve",
    "verify_files",
]

LOCK_FILE = ".lock"
STAGING = ".staging"
LOCK_TIMEOUT_S = 30.0
VERSION_FORMAT = "%Y%m%dT%H%M%S%fZ"
FROM_ENV: Literal["env"] = "env"  # the verify or signing key of the environment

_TOKEN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
_VERSION = re.compile(r"\d{8}T\d{12}Z")
_MODULES = {"numpy": "numpy", "scipy": "scipy", "scikit-learn": "sklearn", "joblib": "joblib", "cryptography": "cryptography"}
Key = keys.VerifyKey | None | Literal["env"]


# --- small helpers ---------------------------------------------------------------------


def is_token(value: object) -> bool:
    """Whether ``value`` is a plain safe path component: 1-64 of [A-Za-z0-9._-], no ``..``."""
    return isinstance(value, str) and _TOKEN.fullmatch(value) is not None and ".." not in value


def _check_token(value: object, what: str, *, pointer_name: bool = True) -> str:
    """Return ``value`` if it is a safe single path component, else raise InvalidName.

    ``latest`` is refused as a name or version because it would collide with a pointer file.
    """
    if not is_token(value) or (pointer_name and value == LATEST):
        shown = repr(value) if len(repr(value)) <= 80 else repr(value)[:77] + "..."
        raise InvalidName(
            f"{what} {shown} is not a plain safe token: expected 1-64 characters of [A-Za-z0-9._-], "
            f"starting with a letter or digit, without '..'" + (", and not 'latest'" if pointer_name else "")
        )
    assert isinstance(value, str)
    return value


def check_name(name: object) -> str:
    """``name`` if it can name a bundle (what :func:`publish` will accept), else InvalidName."""
    return _check_token(name, "bundle name")


def _check_inside(root: Path, path: Path, what: str) -> None:
    """Refuse a path that symlinks lead out of the store."""
    if not path.resolve().is_relative_to(root.resolve()):
        raise InvalidName(f"{what} resolves outside the store")


@cache
def _library_versions() -> tuple[tuple[str, str], ...]:
    import importlib.metadata
    import sys

    found = [("python", platform.python_version())]
    for lib, module in _MODULES.items():
        loaded = sys.modules.get(module)
        try:
            version = getattr(loaded, "__version__", None) or importlib.metadata.version(lib)
        except importlib.metadata.PackageNotFoundError:
            continue
        found.append((lib, str(version)))
    return tuple(found)


def library_versions() -> dict[str, str]:
    """Versions of python and the libraries that wrote a bundle (recorded, not enforced: a
    bundle of arrays reads the same with any numpy)."""
    return dict(_library_versions())


def _signing_key(explicit: keys.SigningKey | Literal["env"] | None) -> keys.SigningKey | None:
    keys.check_retired_key()
    return keys.signing_key() if explicit == FROM_ENV else explicit


def _verify_key(explicit: Key) -> keys.VerifyKey | None:
    keys.check_retired_key()
    return keys.verify_key() if explicit == FROM_ENV else explicit


# --- locking and staging ---------------------------------------------------------------


def _store_lock(root: Path, timeout: float) -> contextlib.AbstractContextManager[None]:
    lock_path = root / LOCK_FILE
    message = f"store {root}: could not lock {lock_path} within {timeout:g} s; another publish holds it"
    return locked(lock_path, timeout, lambda: StoreBusy(message))


def _remove_stale_staging(staging: Path) -> None:
    """Delete what crashed publishers left in ``.staging``; call with the store lock held.

    A live publisher holds an flock on its directory (taken under the store lock, so there
    is no unlocked window), and writes pointer temporaries only under the store lock, so
    anything whose lock we can take belongs to a dead process.
    """
    for entry in staging.iterdir():
        if entry.is_symlink() or not entry.is_dir():
            entry.unlink(missing_ok=True)
            continue
        try:
            fd = os.open(entry, os.O_RDONLY | os.O_DIRECTORY)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)  # its owner is alive and still writing
            continue
        try:
            shutil.rmtree(entry, ignore_errors=True)
        finally:
            os.close(fd)


class _Staging:
    """A private directory under ``.staging``, flocked for as long as it is open."""

    def __init__(self, staging: Path) -> None:
        self.path = Path(tempfile.mkdtemp(prefix=f"{os.getpid()}-", dir=staging))
        self.published = False
        self._fd = os.open(self.path, os.O_RDONLY | os.O_DIRECTORY)
        fcntl.flock(self._fd, fcntl.LOCK_EX)

    def close(self) -> None:
        if not self.published:
            shutil.rmtree(self.path, ignore_errors=True)
        os.close(self._fd)  # releases the flock


def _new_version(name_dir: Path) -> tuple[datetime, str]:
    """A timestamp version later than every existing one of this name (clock steps back too)."""
    when = datetime.now(UTC)
    for entry in name_dir.iterdir():
        if _VERSION.fullmatch(entry.name):
            try:
                seen = datetime.strptime(entry.name, VERSION_FORMAT).replace(tzinfo=UTC)
            except ValueError:  # digits in the right places that are not a date
                continue
            when = max(when, seen + timedelta(microseconds=1))
    while (name_dir / when.strftime(VERSION_FORMAT)).exists():
        when += timedelta(microseconds=1)
    return when, when.strftime(VERSION_FORMAT)


# --- publish ---------------------------------------------------------------------------


def publish(
    store: Path | str,
    name: str,
    files: Mapping[str, bytes],
    fields: Mapping[str, Any],
    *,
    signing_key: keys.SigningKey | Literal["env"] | None = FROM_ENV,
    lock_timeout: float = LOCK_TIMEOUT_S,
) -> Bundle:
    """Write a new version of bundle ``name`` and make it the latest, atomically.

    Parameters
    ----------
    store : path of the store (created if missing).
    name : bundle name, a plain token.
    files : artifact file name -> its bytes (each a plain token, e.g. ``surrogate.npz``).
    fields : the manifest's fields other than :data:`app.bundles.manifest.IDENTITY`, which
        are set here (format, name, version, created, sequence, libraries, artifacts).
    signing_key : the Ed25519 key that signs the manifest and the pointers; default
        ``$ATGP_SIGNING_KEY_FILE`` (none: unsigned).
    lock_timeout : seconds to wait for the store lock before raising StoreBusy.
    """
    _check_token(name, "bundle name")
    for file in files:
        _check_token(file, "artifact file", pointer_name=False)
        if file in (MANIFEST, SIGNATURE, LATEST):
            raise StoreError(f"cannot publish {name}: {file!r} is the store's own file name")
    reserved = sorted(set(fields) & set(IDENTITY))
    if reserved:
        raise StoreError(f"cannot publish {name}: manifest field(s) {reserved} are reserved and set by publish")
    key = _signing_key(signing_key)
    artifacts = {f: {"file": f, "sha256": sha256(data), "bytes": len(data)} for f, data in sorted(files.items())}
    identity = {"format": 2, "name": name, "version": "0", "created": "-", "sequence": 1,
                "libraries": library_versions(), "artifacts": artifacts}  # fmt: skip
    try:  # strict JSON (no NaN, no numpy scalars): the manifest is served over HTTP as is
        json.dumps(dict(fields), allow_nan=False)
    except (TypeError, ValueError) as e:
        raise StoreError(f"cannot publish {name}: the manifest's fields are not strict JSON ({e})") from None
    Manifest.from_dict({**fields, **identity}, f"{name} (new)")  # refuse bad fields before writing anything
    root = Path(store)
    staging_root = root / STAGING
    try:
        root.mkdir(parents=True, exist_ok=True)
        with _store_lock(root, lock_timeout):
            staging_root.mkdir(exist_ok=True)
            _remove_stale_staging(staging_root)
            stage = _Staging(staging_root)
        try:
            for file, data in files.items():
                write_new(stage.path / file, data)
            with _store_lock(root, lock_timeout):
                name_dir = root / name
                if not name_dir.exists():
                    name_dir.mkdir()
                    fsync_dir(root)
                _check_inside(root, name_dir, f"bundle name {name!r}")
                when, version = _new_version(name_dir)
                sequence = next_sequence(root, name)
                # The manifest is written under the lock: its version and sequence are only
                # unique once chosen under the lock. It is small.
                created = when.isoformat(timespec="microseconds").replace("+00:00", "Z")
                manifest = Manifest.from_dict(
                    {**fields, **identity, "version": version, "created": created, "sequence": sequence}, name
                )
                raw = manifest.to_bytes()
                written = {**files, MANIFEST: raw}
                write_new(stage.path / MANIFEST, raw)
                if key is not None:
                    signature = json.dumps(key.sign("manifest", raw)).encode("ascii")
                    write_new(stage.path / SIGNATURE, signature)
                    written[SIGNATURE] = signature
                fsync_dir(stage.path)
                target = name_dir / version
                os.rename(stage.path, target)
                stage.published = True
                fsync_dir(name_dir)
                fsync_dir(staging_root)
                for pointer, label in ((name_dir / LATEST, f"{name}/{LATEST}"), (root / LATEST, LATEST)):
                    write_pointer(root, pointer, pointer_record(label, name, version, sequence, raw), key)
        finally:
            stage.close()
    except OSError as e:
        where = f" ({e.filename})" if e.filename else ""
        raise StoreError(f"cannot publish {name} to store {root}: {e.strerror or e}{where}") from e
    return Bundle(name, version, manifest, written, target)


def point(
    store: Path | str,
    name: str,
    version: str,
    reason: str,
    *,
    signing_key: keys.SigningKey | Literal["env"] | None = FROM_ENV,
    lock_timeout: float = LOCK_TIMEOUT_S,
) -> dict[str, Any]:
    """Point ``name``'s latest (and the store's, if it names ``name``) at an existing
    ``version``: a deliberate rollback, recorded as such with ``reason`` and the next
    sequence, so that verifying loaders accept it and log it. Returns the new record."""
    _check_token(name, "bundle name")
    _check_token(version, "bundle version")
    key = _signing_key(signing_key)
    root = Path(store)
    with _store_lock(root, lock_timeout):
        raw = read_regular(root / name / version / MANIFEST, MANIFEST_MAX, f"bundle {name}/{version}: {MANIFEST}")
        if raw is None:
            raise BundleNotFound(f"bundle {name}/{version} does not exist in the store")
        Manifest.from_bytes(raw, f"{name}/{version}")
        current = read_pointer(root, root / name / LATEST)
        was = None if current is None else current["record"]["version"]
        sequence = next_sequence(root, name)
        rollback = {"from": was, "reason": " ".join(reason.split())}
        record = pointer_record(f"{name}/{LATEST}", name, version, sequence, raw, rollback=rollback)
        write_pointer(root, root / name / LATEST, record, key)
        default = read_pointer(root, root / LATEST)
        if default is not None and default["record"]["name"] == name:
            write_pointer(root, root / LATEST, {**record, "pointer": LATEST}, key)
    return record


# --- resolve, list, load ---------------------------------------------------------------


def _follow(root: Path, label: str, path: Path) -> dict[str, Any]:
    doc = read_pointer(root, path)
    if doc is None:
        raise BundleNotFound(
            "the store has no default bundle (publish one first)" if label == LATEST else f"bundle {label.split('/')[0]} has no latest pointer"
        )
    record: dict[str, Any] = doc["record"]
    _check_token(record.get("name"), f"bundle name in pointer {label}")
    _check_token(record.get("version"), f"bundle version in pointer {label}")
    return doc


def resolve(store: Path | str, name: str | None = None, version: str | None = None) -> tuple[str, str]:
    """The (name, version) that ``load`` would open, following latest pointers (unverified).

    ``name=None`` means the store's default bundle (``<store>/latest``); a ``version``
    given with ``name=None`` is taken as a version of the default bundle's name.
    ``version=None`` means ``<store>/<name>/latest``.
    """
    name, version, _ = _resolve(Path(store), name, version)
    return name, version


def _resolve(root: Path, name: str | None, version: str | None) -> tuple[str, str, dict[str, Any] | None]:
    if name is not None:
        _check_token(name, "bundle name")
    if version is not None:
        _check_token(version, "bundle version")
    if not root.is_dir():
        raise BundleNotFound("the store does not exist or is not a directory")
    pointer = None
    if name is None:
        pointer = _follow(root, LATEST, root / LATEST)
        name = str(pointer["record"]["name"])
        if version is not None:
            pointer = None  # an explicit version of the default's name
        else:
            version = str(pointer["record"]["version"])
    name_dir = root / name
    if not name_dir.is_dir():
        raise BundleNotFound(f"the store has no bundle named {name!r}")
    _check_inside(root, name_dir, f"bundle {name}")
    if version is None:
        pointer = _follow(root, f"{name}/{LATEST}", name_dir / LATEST)
        version = str(pointer["record"]["version"])
        if pointer["record"]["name"] != name:
            raise InvalidName(f"pointer {name}/{LATEST} names bundle {pointer['record']['name']!r}")
    path = name_dir / version
    _check_inside(root, path, f"bundle {name}/{version}")
    if not path.is_dir():
        raise BundleNotFound(f"bundle {name}/{version} does not exist in the store")
    return name, version, pointer


def list_bundles(store: Path | str) -> list[tuple[str, str]]:
    """Sorted (name, version) of every published bundle; a missing store lists nothing.

    Only directories under valid names holding a ``manifest.json`` count; ``.staging`` and
    pointers never do. Contents are not verified here (:func:`load` does).
    """
    root = Path(store)
    if not root.is_dir():
        return []
    found = []
    for name_dir in root.iterdir():
        if not (is_token(name_dir.name) and name_dir.name != LATEST and name_dir.is_dir()):
            continue
        for path in name_dir.iterdir():
            if (
                is_token(path.name)
                and path.name != LATEST
                and (path / MANIFEST).is_file()
                and path.resolve().is_relative_to(root.resolve())
            ):
                found.append((name_dir.name, path.name))
    return sorted(found)


def verify_files(name: str, version: str, files: Mapping[str, bytes], key: Key = FROM_ENV) -> Bundle:
    """The bundle that ``files`` (file name -> bytes, as :attr:`Bundle.files`, e.g. shipped
    to a Dask worker) make, checked as :func:`load` checks one on disk."""
    return verify(name, version, files, _verify_key(key))


def load(store: Path | str, name: str | None = None, version: str | None = None, *, key: Key = FROM_ENV) -> Bundle:
    """Open a bundle and verify it in full; its files are then the verified bytes.

    Order: names and pointers; ``manifest.json`` read (never through a symlink); its
    signature when a verify key is given or ``$ATGP_VERIFY_KEY_FILE`` is set, and the
    pointer's (signed, naming this manifest, not older than a signed bundle of the name);
    its fields; the size and SHA-256 of every artifact.
    """
    vkey = _verify_key(key)
    root = Path(store)
    name, version, pointer = _resolve(root, name, version)
    path = root / name / version
    bundle = verify(name, version, read_files(path, f"{name}/{version}"), vkey)
    if pointer is not None:
        check_pointer(root, bundle, pointer, vkey)
    return Bundle(name, version, bundle.manifest, bundle.files, path, None if pointer is None else pointer["record"])
