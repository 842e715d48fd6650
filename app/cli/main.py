"""`atgp`: simulate, train, evaluate, reliability, score, campaign, keys, rollback, migrate, export and serve (thin: parse, call, print).

An error the user can fix (any :class:`app.errors.AtgpError`) prints one line to stderr
and exits 1 (2 for bad arguments, from argparse); nothing half-written is left behind.
Any other exception is a bug: it keeps its traceback and exits 70.

Each command family is a module of this package with its parser entry and its ``cmd_*``
functions; this one builds the parser and maps errors to exit codes.
"""

from __future__ import annotations

import argparse
import sys
import traceback
from collections.abc import Callable, Sequence

from app.cli import bundles, campaign, data, evaluate, reliability, score, serve, train
from app.errors import AtgpError
from app.runs.heap import keep_freed_memory

__all__ = ["EXIT_BUG", "build_parser", "main"]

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
