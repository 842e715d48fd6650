"""``atgp keys``, ``rollback``, ``migrate`` and ``export``: signing keys and the store's pointers
and formats (docs/bundles.md)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from app.cli.options import add_common, add_model, store_dir

__all__ = ["cmd_export", "cmd_keys_new", "cmd_migrate", "cmd_rollback", "register"]


def cmd_keys_new(args: argparse.Namespace) -> int:
    from app.bundles.keys import SIGNING_KEY_FILE_ENV, VERIFY_KEY_FILE_ENV, new_key_pair

    private, public, key_id = new_key_pair(Path(args.out), args.name)
    if not args.quiet:
        print(f"wrote {private} (private, mode 0600: the trainer's {SIGNING_KEY_FILE_ENV}) and {public} "
              f"(public: {VERIFY_KEY_FILE_ENV} of the service, atgp score and the workers); key id {key_id}")  # fmt: skip
    return 0


def cmd_rollback(args: argparse.Namespace) -> int:
    from app.bundles import publishing

    record = publishing.point(store_dir(args), args.model, args.to, args.reason)
    if not args.quiet:
        print(f"{args.model}: latest is now {args.to} (was {record['rollback']['from']}), "
              f"pointer sequence {record['sequence']}, reason: {record['rollback']['reason']}")  # fmt: skip
    return 0


def cmd_migrate(args: argparse.Namespace) -> int:
    from app.bundles.convert import migrate

    done = migrate(store_dir(args), Path(args.out) if args.out else None)
    if not args.quiet:
        for m in done:
            print(f"migrated {m.name}/{m.old_version} (pickled) to {m.name}/{m.new_version} (data)")
        if not done:
            print(f"nothing to migrate in {store_dir(args)}: no name's latest is a pickled bundle")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from app.bundles.convert import export

    bundle = export(store_dir(args), args.model, args.model_version, Path(args.sklearn))
    if not args.quiet:
        print(f"wrote {args.sklearn}: the fitted ATGPRegressor of {bundle.name}/{bundle.version} "
              "(joblib: load it only in a Python session you trust; no atgp command reads it)")  # fmt: skip
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("keys", help="Ed25519 signing keys for bundles (docs/bundles.md)")
    q = p.add_subparsers(dest="step", required=True, metavar="STEP").add_parser(
        "new", help="write DIR/NAME.key (private, 0600, for the trainer) and DIR/NAME.pub (for loaders)"
    )
    q.add_argument("--out", required=True, metavar="DIR", help="directory for the pair (created if missing)")
    q.add_argument("--name", default="atgp", help="file name of the pair (default atgp)")
    add_common(q, store=False)
    q.set_defaults(func=cmd_keys_new)
    p = sub.add_parser("rollback", help="point a bundle name back at an older version: a signed, logged record")
    p.add_argument("--model", required=True, help="bundle name")
    p.add_argument("--to", required=True, metavar="VERSION", help="the version to serve")
    p.add_argument("--reason", required=True, help="why: recorded in the pointer and logged by loaders")
    add_common(p)
    p.set_defaults(func=cmd_rollback)
    p = sub.add_parser("migrate", help="convert a trusted store's pickled bundles into data bundles (unpickles!)")
    p.add_argument("--out", metavar="DIR", help="publish into this store instead of converting in place")
    add_common(p)
    p.set_defaults(func=cmd_migrate)
    p = sub.add_parser("export", help="write a bundle's fitted scikit-learn estimator with joblib")
    p.add_argument("--sklearn", required=True, metavar="FILE", help="output file (replaced atomically)")
    add_model(p)
    add_common(p)
    p.set_defaults(func=cmd_export)
