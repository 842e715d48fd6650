"""The app factory and its lifespan: load the models once, reload them on SIGHUP (every worker:
:mod:`app.api.workers`), serve gRPC beside REST when asked (:mod:`app.api.grpc_server`), drain
on SIGTERM.

``uvicorn --factory app.api.main:create_app`` builds the app from ``ATGP_*`` variables;
tests pass :class:`~app.api.settings.Settings` and a :class:`~app.api.runtime.Source` directly.
"""

from __future__ import annotations

import asyncio
import gc
import logging
import os
import signal
import threading
from collections.abc import AsyncIterator, Callable, Coroutine
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI
from fastapi_offline import FastAPIOffline

from app import __version__
from app.api.errors import install_handlers
from app.api.grpc_server import start_grpc
from app.api.guard import Guard, GuardMiddleware, on_stop_signals
from app.api.logs import RequestMiddleware, configure_logging
from app.api.metrics import Metrics
from app.api.oip import InferResponse
from app.api.openapi import install as install_openapi
from app.api.routes import models, ops, reliability, repository, v1, v2
from app.api.runtime import Runtime, Source, StoreSource
from app.api.schemas import ModelRef, RepositoryIndexRequest, Summary
from app.api.server import SHUTDOWN_AFTER_DRAIN_S
from app.api.settings import Settings
from app.api.workers import DIR_ENV, Change, Workers
from app.learning.blas import single_threaded_blas

__all__ = ["create_app"]

_log = logging.getLogger("atgp.app")

_DESCRIPTION = """Gaussian-process surrogates of robot-arm forward kinematics under DH-parameter uncertainty.

Each served model was trained on a study (an arm, a path of T steps, an uncertainty model):
a trajectory is its T × C DH matrix, the study's C columns (theta1 … thetan, then the
lengths and twists that are non-zero or uncertain; degrees, millimetres). The service
predicts the end-effector positions (T × 3, mm) with their uncertainty, and whether each
step stays within the tolerance of the nominal one.

`/v1/models/{name}/…` serves each model by name; `/v1/…` the default one. This document is
written for the models served when it was fetched: every model's paths appear with its name
(and version) written in, each with its study's shapes and per-column bounds
(`GET /v1/models` lists them).

Errors are RFC 9457 `application/problem+json`, except under `/v2`, where the Open
Inference Protocol's `{"error": "..."}` applies.
"""


def create_app(settings: Settings | None = None, source: Source | None = None) -> FastAPI:
    """Build the service. ``source`` lists and loads the models (default: the store); it runs
    at startup and on every reload."""
    settings = settings or Settings()
    configure_logging(settings.log_level)
    metrics = Metrics()
    runtime = Runtime(settings, source or StoreSource(), metrics)

    # /docs and /redoc load Swagger UI's and ReDoc's assets from this installed package
    # (fastapi-offline), not from a CDN: robot cells often have no route to the internet.
    app = FastAPIOffline(
        title="ATGP surrogate",
        version=__version__,
        description=_DESCRIPTION,
        lifespan=_lifespan,
        # FastAPI's OpenTelemetry hooks cost the hot path ~15 µs a request even with no
        # provider configured; this service reports through /metrics and its JSON logs.
        telemetry={"tracing": False, "metrics": False, "logs": False, "operation_spans": False},
    )
    app.state.runtime = runtime
    app.state.guard = Guard(settings, metrics)
    shared = os.environ.get(DIR_ENV) if settings.workers > 1 else None  # set by app.api.server.serve
    app.state.workers = Workers(runtime, Path(shared) if shared else None, settings.reload_timeout_s)
    install_handlers(app)
    app.add_middleware(GuardMiddleware, guard=app.state.guard)  # inside: the request middleware sees its 503s
    app.add_middleware(RequestMiddleware, metrics=metrics)
    # First: the router tries its routes in order, and these are the hot path (no path of the
    # docs' routes before them can match theirs).
    app.router.routes[:0] = [*v1.HOT_ROUTES, *models.HOT_ROUTES]
    app.include_router(v1.router)
    app.include_router(models.router)
    app.include_router(reliability.router)
    app.include_router(v2.router)
    app.include_router(repository.router)
    app.include_router(ops.router)
    if settings.admin_token is not None:
        app.include_router(ops.admin_router)
    install_openapi(
        app,
        (ModelRef, Summary, RepositoryIndexRequest, InferResponse, reliability.ReliabilityRequest),
        {**v1.OPENAPI_PATHS, **models.OPENAPI_PATHS},
    )
    return app


@asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    runtime: Runtime = app.state.runtime
    workers: Workers = app.state.workers
    # Every product the service computes is small: BLAS on one thread for the app's whole
    # life. The model limits it around each predict too; inside this block that costs a
    # counter, where changing OpenBLAS's thread count there and back cost ~45 µs a request.
    with single_threaded_blas():
        workers.adopt()  # a worker started late serves what the others do
        outcome = await runtime.reload("startup")  # a failure leaves the app up, live and not ready
        await workers.start(outcome)
        if threading.current_thread() is threading.main_thread():  # a server process, not a test client
            # What startup made (modules, the models, schemas) lives as long as the process:
            # out of the cyclic collector's sight, a full collection under load no longer
            # stops the loop for ~80 ms (200 concurrent uploads, docs/reliability.md).
            gc.collect()
            gc.freeze()
        remove_handler = _on_sighup(lambda: workers.trigger(Change("signal")))
        grpc = await start_grpc(app)
        restore_stop_signals = on_stop_signals(app.state.guard)  # drain on SIGTERM / SIGINT
        try:
            yield
        finally:
            restore_stop_signals()
            remove_handler()
            if grpc is not None:
                await grpc.stop(SHUTDOWN_AFTER_DRAIN_S)
            await workers.stop()


def _on_sighup(reload: Callable[[], Coroutine[Any, Any, object]]) -> Callable[[], None]:
    """Run ``reload()`` (a coroutine) on SIGHUP where the platform and thread allow it."""
    loop = asyncio.get_running_loop()
    tasks: set[asyncio.Task[object]] = set()  # strong references until done

    def handle() -> None:
        task = loop.create_task(reload())
        tasks.add(task)
        task.add_done_callback(tasks.discard)

    sighup = getattr(signal, "SIGHUP", None)
    try:
        if sighup is None:
            raise NotImplementedError("no SIGHUP on this platform")
        loop.add_signal_handler(sighup, handle)
    except (NotImplementedError, RuntimeError, ValueError) as exc:  # e.g. not the main thread
        _log.debug("no SIGHUP reload", extra={"reason": str(exc)})
        return lambda: None

    def remove() -> None:
        loop.remove_signal_handler(sighup)

    return remove
