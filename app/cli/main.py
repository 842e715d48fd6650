"""`atgp`: simulate, train, evaluate, reliability, score, campaign, keys, rollback, migrate, export and serve (thin: parse, call, print).

An error the user can fix (any :class:`app.errors.AtgpError`) prints one line to stderr
and exits 1 (2 for bad arguments, from argparse); nothing half-written is left behind.
Any other exception is a bug: it keeps its traceback and exits 70.

Each command family is a module of this package with its parser entry and its ``cmd_*``
functions; this one builds the parser and maps errors to exit codes.
"""

from __future__ import annotations

import argparse
import ctypes
import sys
import traceback
from collections.abc import Callable, Sequence

from app.cli import bundles, campaign, data, evaluate, reliability, score, serve, train
from app.errors import AtgpError

__all__ = ["EXIT_BUG", "build_parser", "keep_freed_memory", "main"]

EXIT_BUG = 70  # EX_SOFTWARE (sysexits.h): an internal software error


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The whole parser; given the ``command`` the arguments name, ``serve``'s flags only if
    it is that one: they are read off the service's settings, whose imports cost every
    other command 50 ms of its start."""
    parser = argparse.ArgumentParser(
        prog="atgp", description="UR5 ATGP surrogate: simulate data, train, evaluate, score files, serve."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for family in (data, train, evaluate, reliability, score, campaign, bundles):
        family.register(sub)
    serve.register(sub, flags=command in (None, "serve"))
    return parser


# glibc's mallopt parameters, and the values a command runs with (see keep_freed_memory)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_TRIM_BYTES, _MMAP_BYTES = 128 << 20, 32 << 20


def keep_freed_memory() -> bool:
    """Let the main thread's heap keep what a chunk frees for the next chunk (glibc only;
    False elsewhere, where nothing changes).

    glibc returns the top of the main heap to the system whenever more than its trim
    threshold is free there, and adapts that threshold to the last large block freed, so a
    chunk's temporaries of some MB came back as fresh zeroed pages every chunk: 72,000 minor
    faults and 0.9 s of system time in 8.4 s for 2 million trajectories in one process, against
    31,000 and 0.2 s in 7.5 s with these fixed thresholds (blocks over 32 MB still get their
    own mapping, and at most 128 MB stays free in the heap). Worker threads, with heaps of
    their own, never had this.
    """
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # not glibc (or no dynamic libc): its own defaults
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_BYTES) and mallopt(_M_TRIM_THRESHOLD, _TRIM_BYTES))


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; its exit status: 0, 1 for an error the user can fix (one line on
    stderr), 2 for bad arguments (argparse), 70 for a bug (its traceback), 130 if interrupted."""
    argv = sys.argv[1:] if argv is None else list(argv)
    named = next((a for a in argv if not a.startswith("-")), None)  # the command comes first
    args = build_parser(named).parse_args(argv)
    if args.command != "serve":  # the service keeps glibc's defaults: its memory is budgeted as measured
        keep_freed_memory()
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except AtgpError as exc:
        print(f"atgp {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"atgp {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception:
        traceback.print_exc()
        print(f"atgp {args.command}: internal error: the traceback above is a bug of atgp, not of your input", file=sys.stderr)
        return EXIT_BUG


if __name__ == "__main__":
    sys.exit(main())
