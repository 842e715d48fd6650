"""``atgp serve``: the HTTP service over every bundle in the store."""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

from app.cli.options import add_common, nonneg_float, positive_float, positive_int, store_dir, tolerance_mm
from app.learning.config import load_config

__all__ = ["cmd_serve", "register"]

_SERVE_LIMITS = ("memory_budget_mb", "queue_timeout_s", "body_timeout_s", "work_timeout_s", "drain_timeout_s")


def cmd_serve(args: argparse.Namespace) -> int:
    from app.bundles import store
    from app.runs.train import train

    store_path = store_dir(args)
    if not args.model and not args.models and not store.list_bundles(store_path):
        if not args.quiet:
            print(f"no bundle in {store_path}: training the default preset first", file=sys.stderr)
        train(load_config("default"), store_path)
    env = {
        "ATGP_STORE": str(store_path),
        "ATGP_MODELS": args.models,
        "ATGP_MODEL": args.model,
        "ATGP_MODEL_VERSION": args.model_version,
        "ATGP_HOST": args.host,
        "ATGP_PORT": None if args.port is None else str(args.port),
        "ATGP_WORKERS": None if args.workers is None else str(args.workers),
        "ATGP_TOLERANCE_MM": None if args.tolerance_mm is None else str(args.tolerance_mm),
        "ATGP_LOG_LEVEL": args.log_level,
        **{
            f"ATGP_{name.upper()}": None if getattr(args, name) is None else str(getattr(args, name))
            for name in _SERVE_LIMITS
        },
    }
    os.environ.update({k: v for k, v in env.items() if v is not None})
    from app.api.server import serve
    from app.api.settings import Settings

    serve(Settings())
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser(
        "serve", help="serve the HTTP API, every bundle in the store (trains the default one first if the store is empty)"
    )
    p.add_argument(
        "--models", help="bundle names to serve, comma-separated (ATGP_MODELS; default: every name in the store)"
    )
    p.add_argument("--model", help="the default model, served at /v1/predict etc. (ATGP_MODEL; default: the store's latest)")
    p.add_argument("--model-version", help="the default model's version (ATGP_MODEL_VERSION; default: its latest)")
    p.add_argument("--host", help="ATGP_HOST (default 127.0.0.1)")
    p.add_argument("--port", type=positive_int, help="ATGP_PORT (default 8000)")
    p.add_argument("--workers", type=positive_int, help="ATGP_WORKERS (default 1)")
    p.add_argument("--tolerance-mm", type=tolerance_mm, help="override the bundle's default tolerance")
    p.add_argument("--log-level", choices=["debug", "info", "warning", "error"])
    p.add_argument(
        "--memory-budget-mb",
        type=positive_int,
        help="ATGP_MEMORY_BUDGET_MB (default 2048): memory that admitted batch work may use at once",
    )
    p.add_argument(
        "--queue-timeout-s",
        type=nonneg_float,
        help="ATGP_QUEUE_TIMEOUT_S (default 10): longest wait for the budget, then 503",
    )
    p.add_argument(
        "--body-timeout-s",
        type=positive_float,
        help="ATGP_BODY_TIMEOUT_S (default 30): longest wait for a request body, then 408",
    )
    p.add_argument(
        "--work-timeout-s",
        type=positive_float,
        help="ATGP_WORK_TIMEOUT_S (default 60): longest a request's work may run, then 504",
    )
    p.add_argument(
        "--drain-timeout-s",
        type=nonneg_float,
        help="ATGP_DRAIN_TIMEOUT_S (default 30): on SIGTERM, longest wait for admitted requests",
    )
    add_common(p)
    p.set_defaults(func=cmd_serve)
