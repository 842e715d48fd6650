"""Writing a store: :func:`publish` a new version of a bundle, :func:`point` a name at an
existing one (``atgp rollback``). The layout, the pointers and loading are
:mod:`app.bundles.store`'s.

Crash safety rests on three facts. A bundle is written and fsynced in full under
``.staging`` before one ``rename`` makes it appear under its final path, so a bundle
directory is either absent or complete. Pointers move last, each by ``os.replace`` of an
fsynced temporary file, so they only ever name complete bundles. And a publisher holds an
flock on its own staging directory for its lifetime, so the next publish can tell a
crashed publisher's leftovers (lock free) from a live one's work (lock held) without
trusting pids or clocks. (A crash between the rename and the pointers leaves a signed
bundle newer than its pointer; a verifying loader then refuses that name until it is
published again or pointed at with ``atgp rollback``: it cannot tell that from a replay.)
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
from app.bundles.errors import BundleNotFound, StoreBusy, StoreError
from app.bundles.manifest import IDENTITY, Manifest
from app.bundles.pointers import LATEST, next_sequence, pointer_record, read_pointer, write_pointer
from app.bundles.store import FROM_ENV, check_inside, check_token
from app.bundles.verify import MANIFEST, MANIFEST_MAX, SIGNATURE, Bundle, read_regular, sha256
from app.files.atomic import fsync_dir, locked, write_new

__all__ = ["STAGING", "library_versions", "point", "publish"]

LOCK_FILE = ".lock"
STAGING = ".staging"
LOCK_TIMEOUT_S = 30.0
VERSION_FORMAT = "%Y%m%dT%H%M%S%fZ"

_VERSION = re.compile(r"\d{8}T\d{12}Z")
_MODULES = {"numpy": "numpy", "scipy": "scipy", "scikit-learn": "sklearn", "joblib": "joblib", "cryptography": "cryptography"}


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
    check_token(name, "bundle name")
    for file in files:
        check_token(file, "artifact file", pointer_name=False)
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
                check_inside(root, name_dir, f"bundle name {name!r}")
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
    check_token(name, "bundle name")
    check_token(version, "bundle version")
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
