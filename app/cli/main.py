"""`atgp`: simulate, train, evaluate, reliability, score, campaign and serve (thin: parse, call, print).

Errors the user can fix print one line to stderr and exit 1 (2 for bad arguments, from
argparse); nothing half-written is left behind. Each command family is a module of this
package with its parser entry and its ``cmd_*`` functions; this one builds the parser
and maps errors to exit codes.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from app.cli import campaign, data, evaluate, reliability, score, serve, train
from app.domain.study import StudyError
from app.files.datasets import DataError
from app.learning.config import ConfigError

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="atgp", description="UR5 ATGP surrogate: simulate data, train, evaluate, score files, serve."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for family in (data, train, evaluate, reliability, score, campaign, serve):
        family.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from pydantic import ValidationError

    from app.analysis.response import WorkLimitExceeded
    from app.bundles.store import StoreError
    from app.runs.cluster import ClusterError
    from app.runs.labels import LabelError

    args = build_parser().parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except (
        ConfigError, DataError, StudyError, StoreError, ClusterError, LabelError, ValueError, OSError, WorkLimitExceeded
    ) as exc:
        print(f"atgp {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except ValidationError as exc:  # settings from ATGP_* variables
        first = exc.errors()[0]
        print(
            f"atgp {args.command}: error: {'.'.join(map(str, first['loc']))}: {first['msg']}", file=sys.stderr
        )
        return 1
    except KeyboardInterrupt:
        print(f"atgp {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
