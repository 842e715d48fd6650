"""``atgp serve``: the HTTP service over every bundle in the store.

Its flags are the :class:`app.api.settings.Settings` fields named in :data:`SERVE_FLAGS`:
the flag's name, help, default and check are the field's, and the flags given are passed
as ``Settings(**overrides)``, so each flag wins over its ``ATGP_*`` variable, which wins
over the field's default.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Annotated, Any, Literal, get_args, get_origin

from pydantic import TypeAdapter, ValidationError
from pydantic.fields import FieldInfo

from app.cli.options import add_common, store_dir
from app.domain.study import SPEC_STUDY
from app.learning.config import load_config

__all__ = ["SERVE_FLAGS", "cmd_serve", "register"]

SERVE_FLAGS = (
    "models",
    "model",
    "model_version",
    "host",
    "port",
    "grpc_port",
    "workers",
    "tolerance_mm",
    "log_level",
    "memory_budget_mb",
    "queue_timeout_s",
    "body_timeout_s",
    "work_timeout_s",
    "drain_timeout_s",
    # who may call, and how (docs/deploy.md)
    "api_keys_file",
    "insecure_no_auth",
    "public_docs",
    "client_share",
    "trusted_hosts",
    "limit_concurrency",
    "ssl_certfile",
    "ssl_keyfile",
)
_LISTS = ("models", "trusted_hosts")  # comma-separated, split and checked by Settings itself


def cmd_serve(args: argparse.Namespace) -> int:
    from app.api.server import check_serving, serve
    from app.api.settings import load_settings
    from app.bundles import store
    from app.runs.train import train

    store_path = store_dir(args)
    overrides = {name: getattr(args, name) for name in SERVE_FLAGS if getattr(args, name) is not None}
    settings = load_settings(store=store_path, **overrides)
    check_serving(settings)  # before any training: a refusal changes nothing
    if not args.model and not args.models and not store.list_bundles(store_path):
        if not args.quiet:
            print(f"no bundle in {store_path}: training the default preset first", file=sys.stderr)
        train(load_config("default"), store_path, study=SPEC_STUDY)
    serve(settings)
    return 0


def register(sub: Any, flags: bool = True) -> None:
    """The ``serve`` parser; its flags only with ``flags`` (see :func:`app.cli.main.build_parser`)."""
    p = sub.add_parser(
        "serve", help="serve the HTTP API, every bundle in the store (trains the default one first if the store is empty)"
    )
    p.set_defaults(func=cmd_serve)
    if not flags:
        return
    from app.api.settings import ENV_PREFIX, Settings

    for name in SERVE_FLAGS:
        field = Settings.model_fields[name]
        default = "" if field.default is None else f"; default {_shown(field.default)}"
        help_text = f"{field.description} ({ENV_PREFIX}{name.upper()}{default})".replace("%", "%%")
        options: dict[str, Any] = {"help": help_text}
        if get_origin(field.annotation) is Literal:
            options["choices"] = get_args(field.annotation)
        elif field.annotation is bool:  # a switch: given, it is on
            options.update(action="store_true", default=None)
        elif name not in _LISTS:
            options["type"] = _checker(name, field)
        p.add_argument("--" + name.replace("_", "-"), **options)
    add_common(p)


def _shown(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _checker(name: str, field: FieldInfo) -> Callable[[str], Any]:
    """The flag's text as the field's value, by the field's own rules (exit 2 otherwise)."""
    form: Any = Annotated[(field.annotation, *field.metadata)] if field.metadata else field.annotation
    adapter: TypeAdapter[Any] = TypeAdapter(form)

    def check(text: str) -> Any:
        try:
            return adapter.validate_python(text)
        except ValidationError as exc:
            raise argparse.ArgumentTypeError(f"{exc.errors()[0]['msg']}, got {text}") from None

    check.__name__ = name
    return check
