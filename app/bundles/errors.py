"""The store's errors: every one a :class:`~app.errors.BundleRefused` naming the bundle."""

from __future__ import annotations

from app.errors import BundleRefused

__all__ = ["BundleInvalid", "BundleNotFound", "InvalidName", "SignatureError", "StoreBusy", "StoreError"]


class StoreError(BundleRefused):
    """Base of every store error; ``str(e)`` is one line naming the bundle and file."""


class BundleNotFound(StoreError):
    """No such name or version, an empty store, or no latest pointer."""


class BundleInvalid(StoreError):
    """The bundle exists but is damaged: manifest, file, size or hash."""


class SignatureError(BundleInvalid):
    """A verify key is configured and a signature is missing or wrong, or a pointer went back."""


class InvalidName(StoreError):
    """A name, version or pointer that is not a plain safe token, or escapes the store."""


class StoreBusy(StoreError):
    """The store lock could not be taken in time."""
