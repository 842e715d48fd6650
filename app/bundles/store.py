"""Versioned model bundles on disk: atomic publish, verified load.

Layout of a store::

    <store>/.lock                 flock target that serialises publishers
    <store>/.staging/<id>/        bundles being written; never read by load or list
    <store>/latest                "name/version" of the store's default bundle
    <store>/<name>/latest         "version" of that name's newest bundle
    <store>/<name>/<version>/     manifest.json, [manifest.json.sig], <key>.joblib ...

Crash safety rests on three facts. A bundle is written and fsynced in full under
``.staging`` before one ``rename`` makes it appear under its final path, so a bundle
directory is either absent or complete. Pointers move last, each by ``os.replace`` of an
fsynced temporary file, so they only ever name complete bundles. And a publisher holds an
flock on its own staging directory for its lifetime, so the next publish can tell a
crashed publisher's leftovers (lock free) from a live one's work (lock held) without
trusting pids or clocks.

Loading never unpickles bytes it has not verified: pointers and names are checked as plain
tokens, the manifest's signature (when a key is configured) before anything else, library
versions next, then the size and SHA-256 of every artifact, and only then ``joblib.load``
from the verified in-memory bytes.

Publish and load are the two halves of these invariants: the order of writes in one is
what the checks of the other rely on.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import hmac
import importlib.metadata
import io
import json
import os
import platform
import re
import shutil
import sys
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from functools import cache
from pathlib import Path
from typing import Any

import joblib

from app.errors import BundleRefused
from app.files.atomic import fsync_dir, locked, new_file, write_atomic, write_new

__all__ = [
    "SIGNING_KEY_ENV",
    "Bundle",
    "BundleInvalid",
    "BundleNotFound",
    "InvalidName",
    "LibraryMismatch",
    "SignatureError",
    "StoreBusy",
    "StoreError",
    "check_name",
    "library_versions",
    "list_bundles",
    "load",
    "publish",
    "resolve",
]

SIGNING_KEY_ENV = "ATGP_SIGNING_KEY"
MANIFEST = "manifest.json"
SIGNATURE = "manifest.json.sig"
LATEST = "latest"
LOCK_FILE = ".lock"
STAGING = ".staging"
LOCK_TIMEOUT_S = 30.0
VERSION_FORMAT = "%Y%m%dT%H%M%S%fZ"

_TOKEN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
_VERSION = re.compile(r"\d{8}T\d{12}Z")
_SHA256 = re.compile(r"[0-9a-f]{64}")
_REQUIRED = ("name", "version", "created", "libraries", "artifacts")
_EXACT = ("scikit-learn", "joblib")  # pickles of their classes change between any releases
_MINOR = ("numpy", "scipy")  # array pickles are stable within a minor series
_MODULES = {"numpy": "numpy", "scipy": "scipy", "scikit-learn": "sklearn", "joblib": "joblib"}
_POINTER_MAX = 256
_CHUNK = 1 << 20


class StoreError(BundleRefused):
    """Base of every store error; ``str(e)`` is one line naming the bundle and file."""


class BundleNotFound(StoreError):
    """No such name or version, an empty store, or no latest pointer."""


class BundleInvalid(StoreError):
    """The bundle exists but is damaged: manifest, file, size, hash or unpickling."""


class LibraryMismatch(BundleInvalid):
    """The bundle was written with library versions this process cannot safely load."""


class SignatureError(BundleInvalid):
    """A signing key is configured and the signature is missing or wrong."""


class InvalidName(StoreError):
    """A name, version, key or pointer that is not a plain safe token, or escapes the store."""


class StoreBusy(StoreError):
    """The store lock could not be taken in time."""


@dataclass(frozen=True)
class Bundle:
    """A published bundle: identity, parsed manifest and (optionally) its loaded artifacts."""

    name: str
    version: str
    path: Path
    manifest: dict[str, Any]
    artifacts: dict[str, Any]  # key -> loaded object; empty when loaded with artifacts=False


# --- small helpers ---------------------------------------------------------------------


def _is_token(value: object) -> bool:
    return isinstance(value, str) and _TOKEN.fullmatch(value) is not None and ".." not in value


def _check_token(value: object, what: str, *, pointer_name: bool = True) -> str:
    """Return ``value`` if it is a safe single path component, else raise InvalidName.

    ``latest`` is refused as a name or version because it would collide with a pointer
    file; artifact keys (``pointer_name=False``) become ``<key>.joblib`` and may use it.
    """
    if not _is_token(value) or (pointer_name and value == LATEST):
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
        raise InvalidName(f"{what}: {path} resolves to {path.resolve()}, outside the store {root.resolve()}")


def _write_pointer(root: Path, target: Path, text: str) -> None:
    # The temporary lives in .staging so that a crash between write and replace leaves
    # debris only where the next publish cleans up; rename across directories of one
    # filesystem is still atomic.
    write_atomic(target, text.encode("ascii"), staging=root / STAGING)


def _read_pointer(path: Path) -> str | None:
    """The stripped text of a pointer file, or None if there is none."""
    try:
        with open(path, "rb") as f:
            raw = f.read(_POINTER_MAX + 1)
    except (FileNotFoundError, NotADirectoryError):
        return None
    except OSError as e:
        raise InvalidName(f"pointer {path} cannot be read: {e.strerror}") from e
    if len(raw) > _POINTER_MAX:
        raise InvalidName(f"pointer {path} is longer than {_POINTER_MAX} bytes; expected a short version")
    try:
        return raw.decode("ascii").strip()
    except UnicodeDecodeError:
        raise InvalidName(f"pointer {path} holds non-ASCII bytes; expected a plain version token") from None


def _sign(raw: bytes, key: bytes) -> str:
    return hmac.new(key, raw, hashlib.sha256).hexdigest()


def _signing_key(explicit: bytes | None) -> bytes | None:
    if explicit is not None:
        if not explicit:
            raise StoreError(
                "signing key is empty: pass None (use $ATGP_SIGNING_KEY or no key) or a real key"
            )
        return explicit
    env = os.environ.get(SIGNING_KEY_ENV, "")
    return env.encode("utf-8") if env else None  # an empty variable means "not configured"


def _to_json(doc: Mapping[str, Any], what: str) -> bytes:
    try:
        text = json.dumps(doc, indent=2, sort_keys=True, allow_nan=False, ensure_ascii=False)
    except (TypeError, ValueError) as e:
        # Strict JSON (no NaN, no numpy scalars): the manifest is served over HTTP as is.
        raise StoreError(f"{what} is not strict JSON: {e}") from e
    return (text + "\n").encode("utf-8")


@cache
def _library_versions() -> tuple[tuple[str, str], ...]:
    found = [("python", platform.python_version())]
    for lib, module in _MODULES.items():
        # An imported module's own version is the truth; otherwise the installed
        # distribution's, which spares publishers and readers a one-second sklearn import.
        loaded = sys.modules.get(module)
        version = getattr(loaded, "__version__", None) or importlib.metadata.version(lib)
        found.append((lib, str(version)))
    return tuple(found)


def library_versions() -> dict[str, str]:
    """Versions of python, numpy, scipy, scikit-learn and joblib in this process."""
    return dict(_library_versions())


def _major_minor(version: str) -> tuple[int, int] | None:
    m = re.match(r"(\d+)\.(\d+)", version)
    return (int(m.group(1)), int(m.group(2))) if m else None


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


def _dump(directory: Path, key: str, obj: Any, name: str) -> dict[str, Any]:
    file = f"{key}.joblib"
    path = directory / file
    try:
        with new_file(path) as f:
            joblib.dump(obj, f)
    except OSError:
        raise  # disk trouble: publish reports it with the path
    except Exception as e:  # pickling errors come in many types
        raise StoreError(
            f"cannot publish {name}: artifact {key!r} cannot be serialised ({type(e).__name__}: {e})"
        ) from e
    digest = hashlib.sha256()
    size = 0
    with open(path, "rb") as f:  # hash what is on disk, not what we think we wrote
        while chunk := f.read(_CHUNK):
            digest.update(chunk)
            size += len(chunk)
    return {"file": file, "sha256": digest.hexdigest(), "bytes": size}


# --- publish ---------------------------------------------------------------------------


def publish(
    store: Path | str,
    name: str,
    artifacts: Mapping[str, Any],
    manifest: Mapping[str, Any],
    *,
    signing_key: bytes | None = None,
    lock_timeout: float = LOCK_TIMEOUT_S,
) -> Bundle:
    """Write a new version of bundle ``name`` and make it the latest, atomically.

    Parameters
    ----------
    store : path of the store (created if missing).
    name : bundle name, a plain token.
    artifacts : key -> object; each is ``joblib.dump``-ed to ``<key>.joblib``.
    manifest : extra JSON fields; ``name``, ``version``, ``created``, ``libraries`` and
        ``artifacts`` are reserved and filled in here.
    signing_key : HMAC key; default ``$ATGP_SIGNING_KEY``; with a key, ``manifest.json.sig``
        is written.
    lock_timeout : seconds to wait for the store lock before raising StoreBusy.

    Returns
    -------
    Bundle whose ``artifacts`` are the caller's objects and ``manifest`` the written one.
    """
    _check_token(name, "bundle name")
    keys = sorted(_check_token(k, "artifact key", pointer_name=False) for k in artifacts)
    reserved = sorted(set(manifest) & set(_REQUIRED))
    if reserved:
        raise StoreError(
            f"cannot publish {name}: manifest field(s) {reserved} are reserved and set by publish"
        )
    key = _signing_key(signing_key)
    fields = dict(manifest)
    _to_json(fields, f"manifest for {name}")  # fail before writing any large artifact
    root = Path(store)
    staging_root = root / STAGING
    try:
        root.mkdir(parents=True, exist_ok=True)
        with _store_lock(root, lock_timeout):
            staging_root.mkdir(exist_ok=True)
            _remove_stale_staging(staging_root)
            stage = _Staging(staging_root)
        try:
            entries = {k: _dump(stage.path, k, artifacts[k], name) for k in keys}
            with _store_lock(root, lock_timeout):
                name_dir = root / name
                if not name_dir.exists():
                    name_dir.mkdir()
                    fsync_dir(root)
                _check_inside(root, name_dir, f"bundle name {name!r}")
                when, version = _new_version(name_dir)
                doc = {
                    **fields,
                    "name": name,
                    "version": version,
                    "created": when.isoformat(timespec="microseconds").replace("+00:00", "Z"),
                    "libraries": library_versions(),
                    "artifacts": entries,
                }
                # The manifest is written under the lock because it carries the version,
                # which is only unique once chosen under the lock; it is small.
                raw = _to_json(doc, f"manifest for {name}")
                write_new(stage.path / MANIFEST, raw)
                if key is not None:
                    write_new(stage.path / SIGNATURE, _sign(raw, key).encode("ascii"))
                fsync_dir(stage.path)
                target = name_dir / version
                os.rename(stage.path, target)
                stage.published = True
                fsync_dir(name_dir)
                fsync_dir(staging_root)
                _write_pointer(root, name_dir / LATEST, version)
                _write_pointer(root, root / LATEST, f"{name}/{version}")
        finally:
            stage.close()
    except OSError as e:
        where = f" ({e.filename})" if e.filename else ""
        raise StoreError(f"cannot publish {name} to store {root}: {e.strerror or e}{where}") from e
    return Bundle(name, version, target, json.loads(raw), dict(artifacts))


# --- resolve, list, load ---------------------------------------------------------------


def resolve(store: Path | str, name: str | None = None, version: str | None = None) -> tuple[str, str]:
    """The (name, version) that ``load`` would open, following latest pointers.

    ``name=None`` means the store's default bundle (``<store>/latest``); a ``version``
    given with ``name=None`` is taken as a version of the default bundle's name.
    ``version=None`` means ``<store>/<name>/latest``.
    """
    if name is not None:
        _check_token(name, "bundle name")
    if version is not None:
        _check_token(version, "bundle version")
    root = Path(store)
    if not root.is_dir():
        raise BundleNotFound(f"store {root} does not exist or is not a directory")
    if name is None:
        pointer = root / LATEST
        text = _read_pointer(pointer)
        if text is None:
            raise BundleNotFound(
                f"store {root} has no default bundle: {pointer} is missing (publish one first)"
            )
        parts = text.split("/")
        if len(parts) != 2:
            raise InvalidName(f"pointer {pointer} should hold 'name/version', found {text[:80]!r}")
        name = _check_token(parts[0], f"bundle name in pointer {pointer}")
        if version is None:
            version = _check_token(parts[1], f"bundle version in pointer {pointer}")
    name_dir = root / name
    if not name_dir.is_dir():
        raise BundleNotFound(f"store {root} has no bundle named {name!r}")
    _check_inside(root, name_dir, f"bundle {name}")
    if version is None:
        pointer = name_dir / LATEST
        text = _read_pointer(pointer)
        if text is None:
            raise BundleNotFound(f"bundle {name} has no latest pointer: {pointer} is missing")
        version = _check_token(text, f"bundle version in pointer {pointer}")
    path = name_dir / version
    _check_inside(root, path, f"bundle {name}/{version}")
    if not path.is_dir():
        raise BundleNotFound(f"bundle {name}/{version} does not exist in store {root}")
    return name, version


def list_bundles(store: Path | str) -> list[tuple[str, str]]:
    """Sorted (name, version) of every published bundle; a missing store lists nothing.

    Only directories under valid names holding a ``manifest.json`` count; ``.staging`` and
    pointers never do. Contents are not verified here (``load(..., artifacts=False)`` does).
    """
    root = Path(store)
    if not root.is_dir():
        return []
    found = []
    for name_dir in root.iterdir():
        if not (_is_token(name_dir.name) and name_dir.name != LATEST and name_dir.is_dir()):
            continue
        for path in name_dir.iterdir():
            if (
                _is_token(path.name)
                and path.name != LATEST
                and (path / MANIFEST).is_file()
                and path.resolve().is_relative_to(root.resolve())
            ):
                found.append((name_dir.name, path.name))
    return sorted(found)


def _parse_manifest(raw: bytes, bid: str, name: str, version: str) -> dict[str, Any]:
    try:
        doc = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise BundleInvalid(f"bundle {bid}: {MANIFEST} is not UTF-8 ({e.reason} at byte {e.start})") from e
    except json.JSONDecodeError as e:
        raise BundleInvalid(
            f"bundle {bid}: {MANIFEST} is not valid JSON ({e.msg} at line {e.lineno} column {e.colno})"
        ) from e
    if not isinstance(doc, dict):
        raise BundleInvalid(f"bundle {bid}: {MANIFEST}: expected a JSON object, found {type(doc).__name__}")
    missing = [k for k in _REQUIRED if k not in doc]
    if missing:
        raise BundleInvalid(f"bundle {bid}: {MANIFEST} lacks required field(s) {missing}")
    if (doc["name"], doc["version"]) != (name, version):
        # A signed manifest copied to another path would otherwise pass as that bundle.
        raise BundleInvalid(
            f"bundle {bid}: {MANIFEST} says it is {doc['name']}/{doc['version']}, expected {name}/{version}"
        )
    return doc


def _check_libraries(bid: str, recorded: object) -> None:
    if not isinstance(recorded, dict):
        raise BundleInvalid(
            f"bundle {bid}: {MANIFEST}: 'libraries' must be an object, found {type(recorded).__name__}"
        )
    ours = library_versions()
    for lib in (*_EXACT, *_MINOR):
        theirs = recorded.get(lib)
        if not isinstance(theirs, str):
            raise LibraryMismatch(
                f"bundle {bid}: {MANIFEST} records no {lib} version (found {theirs!r}); "
                f"this process has {lib} {ours[lib]}"
            )
        if lib in _EXACT:
            ok, rule = theirs == ours[lib], "exactly"
        else:
            mm = _major_minor(theirs)
            ok, rule = mm is not None and mm == _major_minor(ours[lib]), "in major.minor"
        if not ok:
            raise LibraryMismatch(
                f"bundle {bid}: {MANIFEST}: written with {lib} {theirs}, this process has {lib} {ours[lib]}; "
                f"{lib} must match {rule} to load the bundle's pickles safely"
            )


def _artifact_entries(bid: str, listed: object) -> list[tuple[str, str, str, int]]:
    if not isinstance(listed, dict):
        raise BundleInvalid(
            f"bundle {bid}: {MANIFEST}: 'artifacts' must be an object, found {type(listed).__name__}"
        )
    entries = []
    for key, entry in listed.items():
        where = f"bundle {bid}: {MANIFEST}: artifacts[{key!r}]"
        if not _is_token(key):
            raise BundleInvalid(f"{where}: the key is not a plain safe token")
        if not isinstance(entry, dict):
            raise BundleInvalid(
                f"{where}: expected an object with file, sha256, bytes, found {type(entry).__name__}"
            )
        file, sha, size = entry.get("file"), entry.get("sha256"), entry.get("bytes")
        if not _is_token(file):
            raise BundleInvalid(f"{where}: 'file' must be a plain file name in the bundle, found {file!r}")
        if not (isinstance(sha, str) and _SHA256.fullmatch(sha)):
            raise BundleInvalid(f"{where}: 'sha256' must be 64 lowercase hex digits, found {sha!r}")
        if not (isinstance(size, int) and not isinstance(size, bool) and size >= 0):
            raise BundleInvalid(f"{where}: 'bytes' must be a non-negative integer, found {size!r}")
        assert isinstance(file, str)
        entries.append((key, file, sha, size))
    return entries


def _verified_bytes(path: Path, bid: str, key: str, file: str, sha: str, size: int, keep: bool) -> bytes:
    """Check one artifact's size and SHA-256; return its bytes if ``keep``."""
    digest = hashlib.sha256()
    chunks: list[bytes] = []
    try:
        with open(path / file, "rb") as f:
            found = os.fstat(f.fileno()).st_size
            if found != size:
                how = "truncated" if found < size else "longer than recorded"
                raise BundleInvalid(f"bundle {bid}: {file}: expected {size} bytes, found {found} ({how})")
            while chunk := f.read(_CHUNK):
                digest.update(chunk)
                if keep:
                    chunks.append(chunk)
    except FileNotFoundError:
        raise BundleInvalid(
            f"bundle {bid}: {file}: artifact {key!r} is listed in {MANIFEST} but the file is missing"
        ) from None
    except OSError as e:
        raise BundleInvalid(f"bundle {bid}: {file}: cannot be read ({e.strerror})") from e
    if digest.hexdigest() != sha:
        raise BundleInvalid(
            f"bundle {bid}: {file}: sha256 mismatch: expected {sha}, found {digest.hexdigest()}"
        )
    return b"".join(chunks)


def load(
    store: Path | str,
    name: str | None = None,
    version: str | None = None,
    *,
    artifacts: bool = True,
    signing_key: bytes | None = None,
) -> Bundle:
    """Open a bundle, verify it in full, and (unless ``artifacts=False``) unpickle it.

    Order: names and pointers; ``manifest.json`` read; its signature when a key is given
    or ``$ATGP_SIGNING_KEY`` is set; its fields; library versions (scikit-learn and joblib
    equal, numpy and scipy equal in major.minor); size and SHA-256 of every artifact; and
    only then ``joblib.load`` of the verified bytes. ``artifacts=False`` does all of the
    checks and skips the unpickling.
    """
    key = _signing_key(signing_key)
    name, version = resolve(store, name, version)
    bid = f"{name}/{version}"
    path = Path(store) / name / version
    try:
        raw = (path / MANIFEST).read_bytes()
    except FileNotFoundError:
        raise BundleInvalid(f"bundle {bid}: {MANIFEST} is missing (expected {path / MANIFEST})") from None
    except OSError as e:
        raise BundleInvalid(f"bundle {bid}: {MANIFEST} cannot be read ({e.strerror})") from e
    if key is not None:
        try:
            found = (path / SIGNATURE).read_bytes()[:_POINTER_MAX].strip()
        except FileNotFoundError:
            raise SignatureError(
                f"bundle {bid}: {SIGNATURE} is missing and a signing key is configured; "
                "unsigned bundles are refused"
            ) from None
        except OSError as e:
            raise SignatureError(f"bundle {bid}: {SIGNATURE} cannot be read ({e.strerror})") from e
        # Constant-time comparison; the expected value is never echoed, since that would
        # hand whoever edited the manifest a valid signature for it.
        if not hmac.compare_digest(_sign(raw, key).encode("ascii"), found):
            raise SignatureError(
                f"bundle {bid}: {SIGNATURE} does not match the HMAC-SHA256 of {MANIFEST} under the "
                "configured key (wrong key, or the manifest or signature was altered)"
            )
    manifest = _parse_manifest(raw, bid, name, version)
    _check_libraries(bid, manifest["libraries"])
    entries = _artifact_entries(bid, manifest["artifacts"])
    # Every file is verified before the first joblib.load: unpickling runs code.
    payloads = {
        k: _verified_bytes(path, bid, k, file, sha, size, artifacts) for k, file, sha, size in entries
    }
    loaded: dict[str, Any] = {}
    if artifacts:
        files = {k: file for k, file, _, _ in entries}
        for k, data in payloads.items():
            try:
                loaded[k] = joblib.load(io.BytesIO(data))
            except Exception as e:  # anything an unpickler raises
                raise BundleInvalid(
                    f"bundle {bid}: {files[k]}: artifact {k!r} failed to load ({type(e).__name__}: {e})"
                ) from e
    return Bundle(name, version, path, manifest, loaded)
