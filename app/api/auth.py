"""Who may call the service: API keys, each with a name and scopes, checked in constant time.

The keys file (``ATGP_API_KEYS_FILE``) holds only the SHA-256 of each key::

    {"keys": [{"name": "mes", "sha256": "<64 hex digits>", "scopes": ["infer", "read"]}]}

A client sends ``Authorization: Bearer <key>``. :meth:`KeyRing.authenticate` hashes what it
sent and compares the digest with every stored one (``hmac.compare_digest``, no early
exit), so the time taken says nothing about which key, or how much of one, matched;
:func:`require` then checks the scope. Both raise plain exceptions, so that any transport
(HTTP here, gRPC later) maps them to its own "unauthenticated" and "permission denied".

The scopes (:data:`SCOPES`): ``infer`` scores trajectories, ``analyze`` runs reliability
analyses, ``read`` reads model metadata, schemas, the repository index and the documents,
``metrics`` reads ``/metrics``, ``admin`` reloads and reads full manifests.

Rotation without a restart: the ring re-reads the file when its identity (inode, size,
modification time) changes, looked at no more than once a second as requests arrive, so
every worker process takes a new file within a second of it being moved into place; SIGHUP
and ``POST /admin/reload`` re-read it at once. A file that cannot be used then is logged
and the keys in force stay; at startup it is an error (nothing is served without keys).

With no keys file, authentication is off: every caller is :data:`ANONYMOUS`, holding every
scope. :func:`app.api.server.serve` allows that only on a loopback address, or when
``ATGP_INSECURE_NO_AUTH`` says so.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, ValidationError

from app.errors import BadFile, BadInput

__all__ = [
    "ANONYMOUS",
    "SCOPES",
    "ApiKey",
    "Forbidden",
    "KeyRing",
    "KeysFileError",
    "Principal",
    "Scope",
    "Unauthenticated",
    "hash_key",
    "read_keys",
    "require",
]

Scope = Literal["infer", "analyze", "read", "metrics", "admin"]
SCOPES: tuple[Scope, ...] = get_args(Scope)
REALM = "atgp"
_CHECK_EVERY_S = 1.0  # how often a request may look at the keys file's identity

_log = logging.getLogger("atgp.auth")


class KeysFileError(BadFile):
    """A keys file that cannot be used; the message names the file and the field."""


class Unauthenticated(BadInput):
    """No key, or a key that is not in the keys file (HTTP 401)."""

    def __init__(self, message: str, *, invalid: bool) -> None:
        super().__init__(message)
        self.invalid = invalid  # a key was sent, and it is unknown

    @property
    def challenge(self) -> str:
        """The ``WWW-Authenticate`` value (RFC 6750)."""
        return f'Bearer realm="{REALM}"' + (', error="invalid_token"' if self.invalid else "")


class Forbidden(BadInput):
    """A known key without the scope the operation needs (HTTP 403)."""

    def __init__(self, message: str, *, scope: Scope) -> None:
        super().__init__(message)
        self.scope = scope

    @property
    def challenge(self) -> str:
        return f'Bearer realm="{REALM}", error="insufficient_scope", scope="{self.scope}"'


@dataclass(frozen=True)
class Principal:
    """Who a request is from: the key's name (what logs and metrics show) and its scopes."""

    name: str
    scopes: frozenset[Scope]


ANONYMOUS = Principal("anonymous", frozenset(SCOPES))  # authentication off


@dataclass(frozen=True)
class ApiKey:
    digest: bytes  # SHA-256 of the key
    principal: Principal

    @property
    def name(self) -> str:
        return self.principal.name


def hash_key(key: str) -> str:
    """The hex SHA-256 of a key, as the keys file holds it."""
    return hashlib.sha256(key.encode()).hexdigest()


class _Entry(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    # a metric label and a log field: short and plain
    name: Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")]
    sha256: Annotated[str, StringConstraints(pattern=r"^[0-9a-fA-F]{64}$")] = Field(
        description="64 hex digits: the SHA-256 of the key"
    )
    scopes: list[Scope]


class _KeysFile(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    keys: list[_Entry]


def _where(loc: tuple[int | str, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "the document"


def read_keys(path: Path) -> tuple[ApiKey, ...]:
    """The keys of the file at ``path``; :class:`KeysFileError` naming the file and the field."""
    try:
        text = path.read_bytes()
    except OSError as exc:
        raise KeysFileError(f"API keys file {path}: cannot be read ({exc.strerror or exc})") from None
    try:
        document = _KeysFile.model_validate(json.loads(text))
    except (ValueError, UnicodeDecodeError) as exc:
        if isinstance(exc, ValidationError):
            err = exc.errors(include_url=False)[0]
            msg = err["msg"]
            if err["type"] == "string_pattern_mismatch" and err["loc"][-1] == "sha256":
                msg = "not 64 hex digits (the SHA-256 of the key)"
            elif err["type"] == "literal_error":
                msg = f"unknown scope {err.get('input')!r}; the scopes are {', '.join(SCOPES)}"
            raise KeysFileError(f"API keys file {path}: {_where(err['loc'])}: {msg}") from None
        raise KeysFileError(f"API keys file {path}: not JSON ({exc})") from None
    keys, names, digests = [], set(), set()
    for i, entry in enumerate(document.keys):
        digest = bytes.fromhex(entry.sha256)
        if entry.name in names:
            raise KeysFileError(f"API keys file {path}: keys[{i}].name: {entry.name!r} is given twice")
        if digest in digests:
            raise KeysFileError(f"API keys file {path}: keys[{i}].sha256: the same key as an earlier entry")
        names.add(entry.name)
        digests.add(digest)
        keys.append(ApiKey(digest, Principal(entry.name, frozenset(entry.scopes))))
    return tuple(keys)


def _identity(path: Path) -> tuple[int, int, int, int] | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)


class KeyRing:
    """The keys in force, from ``path`` (None: authentication off). Reading a bad file at
    construction raises :class:`KeysFileError`; later reads log it and keep the keys."""

    def __init__(self, path: Path | None, clock: Callable[[], float] = time.monotonic) -> None:
        self.path = path
        self._clock = clock
        self._lock = threading.Lock()
        self._keys: tuple[ApiKey, ...] = ()
        self._identity: tuple[int, int, int, int] | None = None
        self._checked = clock()
        if path is not None:
            self._identity = _identity(path)
            self._keys = read_keys(path)

    @property
    def enabled(self) -> bool:
        return self.path is not None

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(key.name for key in self._keys)

    def reload(self, trigger: str) -> bool:
        """Read the file again (True if its keys are now in force); a bad file is logged and
        the keys in force stay."""
        if self.path is None:
            return True
        with self._lock:
            identity = _identity(self.path)
            try:
                keys = read_keys(self.path)
            except KeysFileError as exc:
                self._identity = identity  # not re-read until it changes again
                _log.error("API keys not reloaded, the previous keys stay", extra={"trigger": trigger, "error": str(exc)})
                return False
            self._keys, self._identity = keys, identity
        _log.info("API keys loaded", extra={"trigger": trigger, "keys": list(self.names)})
        return True

    def _follow_file(self) -> None:
        now = self._clock()
        if now - self._checked < _CHECK_EVERY_S or self.path is None:
            return
        self._checked = now
        if _identity(self.path) != self._identity:
            self.reload("file changed")

    def authenticate(self, authorization: str | None) -> Principal:
        """The principal of an ``Authorization`` header; :class:`Unauthenticated` without a
        bearer key or with one that is not in force."""
        if self.path is None:
            return ANONYMOUS
        self._follow_file()
        scheme, _, token = (authorization or "").strip().partition(" ")
        token = token.strip()
        if scheme.lower() != "bearer" or not token:
            raise Unauthenticated("this operation needs an API key: send 'Authorization: Bearer <key>'", invalid=False)
        digest = hashlib.sha256(token.encode("utf-8", "surrogateescape")).digest()
        found: ApiKey | None = None
        for key in self._keys:  # every one, whatever matched: the time does not depend on which
            if hmac.compare_digest(digest, key.digest):
                found = key
        if found is None:
            raise Unauthenticated("the API key is not valid (unknown, or revoked)", invalid=True)
        return found.principal


def require(principal: Principal, scope: Scope) -> None:
    """:class:`Forbidden` unless ``principal`` holds ``scope``."""
    if scope not in principal.scopes:
        held = ", ".join(sorted(principal.scopes)) or "none"
        raise Forbidden(
            f"the API key {principal.name!r} lacks the scope {scope!r} this operation needs (it holds: {held})",
            scope=scope,
        )
