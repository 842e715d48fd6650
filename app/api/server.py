"""Run the service with uvicorn: ``python -m app.api.server`` (settings from ``ATGP_*``).

With several workers, the main process is uvicorn's supervisor with one change: SIGHUP no
longer replaces the workers one by one (which dropped requests); it publishes a reload that
every worker applies in place (:mod:`app.api.workers`), through a directory made here for
this server's workers and removed when it exits.
"""

from __future__ import annotations

import logging
import os
import shutil
import socket
import sys
import tempfile
from pathlib import Path
from typing import Any

import uvicorn
from pydantic import ValidationError
from uvicorn.supervisors import Multiprocess

from app.api.logs import configure_logging, uvicorn_log_config
from app.api.settings import ENV_PREFIX, Settings
from app.api.workers import DIR_ENV, Change, publish

_log = logging.getLogger("atgp.server")

__all__ = ["APP_FACTORY", "SHUTDOWN_AFTER_DRAIN_S", "WORKER_HEALTHCHECK_S", "serve"]

APP_FACTORY = "app.api.main:create_app"
WORKER_HEALTHCHECK_S = 60
SHUTDOWN_AFTER_DRAIN_S = 2


def serve(settings: Settings, factory: str = APP_FACTORY) -> None:
    """Serve ``settings`` until interrupted, with the app that ``factory`` ("module:function")
    builds.

    Every worker builds its app with ``factory()`` from the environment, so the settings
    are exported as ``ATGP_*`` first (fields left unset are removed, so that stale
    variables cannot override them). Access logs are ours (JSON), not uvicorn's. With
    several workers, SIGHUP to this process reloads every worker in place.
    """
    env = settings.to_env()
    for name in type(settings).model_fields:
        key = ENV_PREFIX + name.upper()
        if key in env:
            os.environ[key] = env[key]
        else:
            os.environ.pop(key, None)
    options: dict[str, Any] = dict(
        factory=True,
        host=settings.host,
        port=settings.port,
        workers=settings.workers,
        log_level=settings.log_level,
        log_config=uvicorn_log_config(settings.log_level),
        access_log=False,
        # With workers > 1, uvicorn's supervisor waits this long for a worker to answer its
        # health ping, or for a replacement (after a crash) to be ready. Its default, 5 s, is
        # less than a new worker takes to import, load and check a bundle on a busy machine.
        timeout_worker_healthcheck=WORKER_HEALTHCHECK_S,
        # The app drains first (app.api.guard: up to ATGP_DRAIN_TIMEOUT_S for the requests in
        # flight); uvicorn then waits only this long for what is left before cancelling it.
        timeout_graceful_shutdown=SHUTDOWN_AFTER_DRAIN_S,
    )
    if settings.workers == 1:
        uvicorn.run(factory, **options)  # SIGHUP reloads in place (app.api.main)
        return
    configure_logging(settings.log_level)  # the supervisor's own lines (SIGHUP) as JSON too
    directory = Path(tempfile.mkdtemp(prefix="atgp-workers-"))
    os.environ[DIR_ENV] = str(directory)
    try:
        supervise(uvicorn.Config(factory, **options), directory)
    finally:
        shutil.rmtree(directory, ignore_errors=True)


def supervise(config: uvicorn.Config, directory: Path) -> None:
    """Run ``config.workers`` workers on one socket until a stop signal (uvicorn's supervisor)."""
    _Supervisor(config, sockets=[config.bind_socket()], directory=directory).run()


class _Supervisor(Multiprocess):
    """uvicorn's supervisor of the worker processes, SIGHUP reloading them in place."""

    def __init__(self, config: uvicorn.Config, sockets: list[socket.socket], directory: Path) -> None:
        super().__init__(config, sockets)
        self.directory = directory

    def handle_hup(self) -> None:
        try:
            record = publish(self.directory, Change("signal"))
        except (OSError, TimeoutError) as exc:  # the workers keep serving what they have
            _log.error("reload not published", extra={"error": str(exc)})
            return
        _log.info("SIGHUP: every worker reloads in place", extra={"generation": record.generation})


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
