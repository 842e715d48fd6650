"""Run the service with uvicorn: ``python -m app.api.server`` (settings from ``ATGP_*``)."""

from __future__ import annotations

import os
import sys

import uvicorn
from pydantic import ValidationError

from app.api.logs import uvicorn_log_config
from app.api.settings import ENV_PREFIX, Settings

__all__ = ["APP_FACTORY", "SHUTDOWN_AFTER_DRAIN_S", "WORKER_HEALTHCHECK_S", "serve"]

APP_FACTORY = "app.api.main:create_app"
WORKER_HEALTHCHECK_S = 60
SHUTDOWN_AFTER_DRAIN_S = 2


def serve(settings: Settings, factory: str = APP_FACTORY) -> None:
    """Serve ``settings`` until interrupted, with the app that ``factory`` ("module:function")
    builds.

    Every worker builds its app with ``factory()`` from the environment, so the settings
    are exported as ``ATGP_*`` first (fields left unset are removed, so that stale
    variables cannot override them). Access logs are ours (JSON), not uvicorn's.
    """
    env = settings.to_env()
    for name in type(settings).model_fields:
        key = ENV_PREFIX + name.upper()
        if key in env:
            os.environ[key] = env[key]
        else:
            os.environ.pop(key, None)
    uvicorn.run(
        factory,
        factory=True,
        host=settings.host,
        port=settings.port,
        workers=settings.workers,
        log_level=settings.log_level,
        log_config=uvicorn_log_config(settings.log_level),
        access_log=False,
        # With workers > 1, uvicorn's supervisor waits this long for a replacement worker to be
        # ready (SIGHUP to the supervisor) or for a worker to answer its health ping. Its default,
        # 5 s, is less than a new worker takes to import, load and check a bundle on a busy
        # machine: the restart was then aborted and the old model kept serving.
        timeout_worker_healthcheck=WORKER_HEALTHCHECK_S,
        # The app drains first (app.api.guard: up to ATGP_DRAIN_TIMEOUT_S for the requests in
        # flight); uvicorn then waits only this long for what is left before cancelling it.
        timeout_graceful_shutdown=SHUTDOWN_AFTER_DRAIN_S,
    )


def main() -> None:
    try:
        settings = Settings()
    except ValidationError as exc:
        problems = "; ".join(
            f"{ENV_PREFIX}{'.'.join(map(str, e['loc'])).upper()}: {e['msg']}" for e in exc.errors()
        )
        sys.exit(f"invalid settings: {problems}")
    serve(settings)


if __name__ == "__main__":
    main()
