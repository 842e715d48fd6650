"""The one exception tree of ``app``: every error a user can fix is an :class:`AtgpError`.

::

    AtgpError                 str(e) is one line naming what is wrong and where
    ├── BadInput              a value given by the user: arguments, a study, a config, DH matrices
    ├── BadFile               a file that cannot be used: missing, malformed, wrong shape
    ├── BundleRefused         a store or bundle that is not served: absent, damaged, unsigned
    ├── Unavailable           something outside the process failed: a label command, a cluster
    └── WorkTimeout           work that ran past the limit it was given

The command line prints an ``AtgpError`` as one line and exits 1; anything else is a bug
and keeps its traceback. The service turns each into problem+json in one place
(:mod:`app.api.errors`). ``BadInput`` and ``BadFile`` are also ``ValueError`` so that
code written against the standard library's convention keeps catching them.
"""

from __future__ import annotations

__all__ = ["AtgpError", "BadFile", "BadInput", "BundleRefused", "Unavailable", "WorkTimeout"]


class AtgpError(Exception):
    """Base of every error the user can act on; the message is folded to one line."""

    def __init__(self, message: str, *args: object) -> None:
        # One line whatever a wrapped exception said, so logs and HTTP bodies stay tidy.
        super().__init__(" ".join(str(message).split()), *args)


class BadInput(AtgpError, ValueError):
    """A value the user gave that cannot be used."""


class BadFile(AtgpError, ValueError):
    """A file the user named that cannot be used."""


class BundleRefused(AtgpError):
    """A store or bundle that is not loaded: not found, damaged, or not verified."""


class Unavailable(AtgpError):
    """A process, program or cluster outside this one that could not do its part."""


class WorkTimeout(AtgpError):
    """Work that ran past its time limit; nothing was written."""
