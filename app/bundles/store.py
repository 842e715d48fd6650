"""Versioned model bundles on disk: the layout, names and pointers, verified load.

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
back to an older version is a new, signed, logged record. Writing a store (publishing a
bundle, ``atgp rollback``) is :mod:`app.bundles.publishing`'s.

Loading checks names and pointers as plain tokens and records, reads every file with
``O_NOFOLLOW`` (a symlinked artifact is refused), verifies the manifest's signature when
a key is configured, then the size and SHA-256 of every artifact, before a caller sees a
byte. Errors name the bundle, never the filesystem.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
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
from app.bundles.pointers import LATEST, check_pointer, read_pointer
from app.bundles.verify import MANIFEST, SIGNATURE, Bundle, read_files, read_regular, verify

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
    "check_inside",
    "check_name",
    "check_token",
    "is_token",
    "list_bundles",
    "load",
    "read_regular",
    "resolve",
    "verify_files",
]

FROM_ENV: Literal["env"] = "env"  # the verify or signing key of the environment

_TOKEN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
Key = keys.VerifyKey | None | Literal["env"]


# --- small helpers ---------------------------------------------------------------------


def is_token(value: object) -> bool:
    """Whether ``value`` is a plain safe path component: 1-64 of [A-Za-z0-9._-], no ``..``."""
    return isinstance(value, str) and _TOKEN.fullmatch(value) is not None and ".." not in value


def check_token(value: object, what: str, *, pointer_name: bool = True) -> str:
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
    """``name`` if it can name a bundle (what :func:`app.bundles.publishing.publish` will accept),
    else InvalidName."""
    return check_token(name, "bundle name")


def check_inside(root: Path, path: Path, what: str) -> None:
    """Refuse a path that symlinks lead out of the store."""
    if not path.resolve().is_relative_to(root.resolve()):
        raise InvalidName(f"{what} resolves outside the store")


def _verify_key(explicit: Key) -> keys.VerifyKey | None:
    keys.check_retired_key()
    return keys.verify_key() if explicit == FROM_ENV else explicit


# --- resolve, list, load ---------------------------------------------------------------


def _follow(root: Path, label: str, path: Path) -> dict[str, Any]:
    doc = read_pointer(root, path)
    if doc is None:
        raise BundleNotFound(
            "the store has no default bundle (publish one first)" if label == LATEST else f"bundle {label.split('/')[0]} has no latest pointer"
        )
    record: dict[str, Any] = doc["record"]
    check_token(record.get("name"), f"bundle name in pointer {label}")
    check_token(record.get("version"), f"bundle version in pointer {label}")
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
        check_token(name, "bundle name")
    if version is not None:
        check_token(version, "bundle version")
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
    check_inside(root, name_dir, f"bundle {name}")
    if version is None:
        pointer = _follow(root, f"{name}/{LATEST}", name_dir / LATEST)
        version = str(pointer["record"]["version"])
        if pointer["record"]["name"] != name:
            raise InvalidName(f"pointer {name}/{LATEST} names bundle {pointer['record']['name']!r}")
    path = name_dir / version
    check_inside(root, path, f"bundle {name}/{version}")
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
