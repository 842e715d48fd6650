"""The Open Inference Protocol over gRPC (``inference.GRPCInferenceService``), beside REST.

With ``ATGP_GRPC_PORT`` (``atgp serve --grpc-port``) the app's lifespan starts a ``grpc.aio``
server on the same event loop as the REST routes, holding the same things: the runtime's
catalogue (a call takes one snapshot, as a request does), the memory budget and its queue,
the work deadline, the drain on SIGTERM, the API keys and their scopes. The messages are those of Triton's
``grpc_service.proto`` (vendored in :mod:`app.api.proto`), so Triton's and KServe's clients
speak to it unchanged. Offered: ServerLive, ServerReady, ModelReady, ServerMetadata,
ModelMetadata, ModelInfer, RepositoryIndex, RepositoryModelLoad and RepositoryModelUnload;
the rest answer UNIMPLEMENTED.

``ModelInfer`` takes ``dh`` as ``raw_input_contents`` (little-endian bytes, as
tritonclient.grpc sends it; ``ATGP_MAX_BATCH_NPY``) or as typed contents (``fp32_contents``,
``fp64_contents``; ``ATGP_MAX_BATCH_JSON``), through the same :func:`app.api.oip.dh_from_tensor`
as REST, and answers every output in ``raw_output_contents``, as Triton does. Errors are the
service's own (:class:`~app.api.errors.ApiProblem`) with a status code (:data:`CODES`) and
the message REST's ``{"error"}`` carries, naming the field. A message beyond
``ATGP_MAX_BODY_BYTES`` is refused by gRPC itself before it is read: RESOURCE_EXHAUSTED,
gRPC's code for it. Unlike an HTTP body, a gRPC message is received whole before the handler
runs, so a call waiting for the budget holds its message: the budget bounds the work, the
queue (``ATGP_QUEUE_LENGTH``) how many wait.

Who may call what is decided in one place, :meth:`Service.check`, with REST's keys and
scopes (:mod:`app.api.auth`): the key in the ``authorization`` metadata (``Bearer <key>``, as
tritonclient.grpc sends its ``headers=``), ``infer`` for ModelInfer, ``read`` for the
metadata and the index, ``admin`` for the repository's load and unload; health and readiness
open (:data:`SCOPES`). No key is UNAUTHENTICATED, a key without the scope PERMISSION_DENIED.
With API keys, one key's calls hold at most its share of the memory budget, as its requests do.
"""

from __future__ import annotations

import logging
import time
import uuid
from collections.abc import Awaitable, Callable, Sequence
from typing import Any

import grpc
import numpy as np
from fastapi import FastAPI
from grpc import aio

from app.api import auth
from app.api.admission import Hold, client_of
from app.api.cost import SMALL_BODY, answer_bytes, estimate
from app.api.deps import check_key, serving_of
from app.api.errors import ApiProblem, oip_message
from app.api.guard import Guard
from app.api.limits import run_held
from app.api.oip import (
    INPUT_DATATYPES,
    INPUT_NAME,
    Inference,
    Tensor,
    dh_from_tensor,
    model_metadata,
    output_arrays,
    parse_tolerance,
    select_outputs,
)
from app.api.proto import grpc_service_pb2 as pb
from app.api.routes.ops import reload_failed
from app.api.routes.v2 import SERVER_NAME, extensions
from app.api.runtime import Runtime
from app.api.workers import Report, Workers
from app.domain.study import Study
from app.scoring import numbers_per_step

__all__ = ["CODES", "Service", "start_grpc"]

_log = logging.getLogger("atgp.grpc")
SERVICE = pb.DESCRIPTOR.services_by_name["GRPCInferenceService"]
# An HTTP status of the service's errors → the gRPC status code that says the same.
CODES = {
    400: grpc.StatusCode.INVALID_ARGUMENT,
    401: grpc.StatusCode.UNAUTHENTICATED,
    403: grpc.StatusCode.PERMISSION_DENIED,
    404: grpc.StatusCode.NOT_FOUND,
    408: grpc.StatusCode.DEADLINE_EXCEEDED,
    413: grpc.StatusCode.INVALID_ARGUMENT,  # too many trajectories: the request's own fault
    415: grpc.StatusCode.INVALID_ARGUMENT,
    422: grpc.StatusCode.INVALID_ARGUMENT,
    429: grpc.StatusCode.RESOURCE_EXHAUSTED,
    503: grpc.StatusCode.UNAVAILABLE,
    504: grpc.StatusCode.DEADLINE_EXCEEDED,
}
# a 413 the budget (or the key's share of it), not the request, decides
_SLUG_CODES = {"over-budget": grpc.StatusCode.RESOURCE_EXHAUSTED, "over-share": grpc.StatusCode.RESOURCE_EXHAUSTED}
# The scope each method needs (Service.check), REST's for the same operation; None: anyone
# (health and readiness, as /v2/health/* and /v2/models/{name}/ready).
SCOPES: dict[str, auth.Scope | None] = {
    "ServerLive": None,
    "ServerReady": None,
    "ModelReady": None,
    "ServerMetadata": "read",
    "ModelMetadata": "read",
    "ModelInfer": "infer",
    "RepositoryIndex": "read",
    "RepositoryModelLoad": "admin",
    "RepositoryModelUnload": "admin",
}
_OUTPUT_COPIES = 2  # each output's bytes, then the serialised answer


def _bad(msg: str, *loc: str | int) -> ApiProblem:
    return ApiProblem(400, "invalid-input", f"{'.'.join(map(str, loc))}: {msg}" if loc else msg)


class Service:
    """The handlers, one per method of the protocol this server offers."""

    def __init__(self, app: FastAPI) -> None:
        self.runtime: Runtime = app.state.runtime
        self.guard: Guard = app.state.guard
        self.workers: Workers = app.state.workers
        self.keys: auth.KeyRing = app.state.keys
        self.version: str = app.version

    def check(self, metadata: Sequence[tuple[str, str | bytes]], scope: auth.Scope | None) -> dict[str, Any]:
        """The one place that decides whether a call's metadata may use ``scope`` (401 and 403
        problems, as REST's); what it found of the caller (``atgp.principal``)."""
        seen: dict[str, Any] = {}
        if scope is not None:
            values = [v for k, v in metadata if k == "authorization"]
            value = values[0] if values else None
            check_key(self.keys, value.decode() if isinstance(value, bytes) else value, scope, seen)
        return seen

    # -- health and metadata --------------------------------------------------------------
    async def ServerLive(self, request: pb.ServerLiveRequest, caller: dict[str, Any]) -> pb.ServerLiveResponse:
        return pb.ServerLiveResponse(live=True)

    async def ServerReady(self, request: pb.ServerReadyRequest, caller: dict[str, Any]) -> pb.ServerReadyResponse:
        return pb.ServerReadyResponse(ready=self.runtime.current is not None and not self.guard.draining)

    async def ServerMetadata(self, request: pb.ServerMetadataRequest, caller: dict[str, Any]) -> pb.ServerMetadataResponse:
        return pb.ServerMetadataResponse(name=SERVER_NAME, version=self.version, extensions=extensions())

    async def ModelReady(self, request: pb.ModelReadyRequest, caller: dict[str, Any]) -> pb.ModelReadyResponse:
        catalog = self.runtime.catalog
        if request.name not in catalog.models and catalog.state(request.name) is not None:
            return pb.ModelReadyResponse(ready=False)  # failed to load, or unloaded
        serving_of(self.runtime, request.name, request.version or None)  # NOT_FOUND naming what is served
        return pb.ModelReadyResponse(ready=True)

    async def ModelMetadata(self, request: pb.ModelMetadataRequest, caller: dict[str, Any]) -> pb.ModelMetadataResponse:
        loaded = serving_of(self.runtime, request.name, request.version or None).loaded
        metadata = model_metadata(loaded)
        tensors = {
            key: [pb.ModelMetadataResponse.TensorMetadata(**t) for t in metadata[key]] for key in ("inputs", "outputs")
        }
        return pb.ModelMetadataResponse(
            name=metadata["name"], versions=metadata["versions"], platform=metadata["platform"], **tensors
        )

    # -- the repository -------------------------------------------------------------------
    async def RepositoryIndex(self, request: pb.RepositoryIndexRequest, caller: dict[str, Any]) -> pb.RepositoryIndexResponse:
        entries = [e for e in self.runtime.catalog.index if not request.ready or e.state == "READY"]
        models = [
            pb.RepositoryIndexResponse.ModelIndex(name=e.name, version=e.version or "", state=e.state, reason=e.reason)
            for e in entries
        ]
        return pb.RepositoryIndexResponse(models=models)

    async def RepositoryModelLoad(
        self, request: pb.RepositoryModelLoadRequest, caller: dict[str, Any]
    ) -> pb.RepositoryModelLoadResponse:
        for key in request.parameters:
            raise _bad("not supported: bundles come from the store (ATGP_STORE)", "parameters", key)
        self._settled(await self.workers.load(request.model_name))
        return pb.RepositoryModelLoadResponse()

    async def RepositoryModelUnload(
        self, request: pb.RepositoryModelUnloadRequest, caller: dict[str, Any]
    ) -> pb.RepositoryModelUnloadResponse:
        for key in request.parameters:
            if key != "unload_dependents":
                raise _bad("not supported (only unload_dependents)", "parameters", key)
        self._settled(await self.workers.unload(request.model_name))
        return pb.RepositoryModelUnloadResponse()

    def _settled(self, report: Report) -> None:
        if not report.ok:
            raise reload_failed(report, self.runtime.catalog)

    # -- inference ------------------------------------------------------------------------
    async def ModelInfer(self, request: pb.ModelInferRequest, caller: dict[str, Any]) -> pb.ModelInferResponse:
        runtime = self.runtime
        serving = serving_of(runtime, request.model_name, request.model_version or None)
        loaded, settings = serving.loaded, runtime.settings
        study = loaded.model.study
        hold = Hold(self.guard.budget)
        hold.client = client_of(caller, hold.budget)
        try:
            size = request.ByteSize()
            if size > SMALL_BODY:
                await self._admit(hold, request, size, (study.n_steps, study.n_columns), numbers_per_step(study))
            inference = _parse(request, study, lambda t: dh_from_tensor(t, loaded, serving.catalog, settings))
            scores = await run_held(
                hold, runtime, settings.work_timeout_s, None, runtime.score, loaded, inference.dh, inference.tolerance_mm
            )
            arrays = output_arrays(inference, scores)
            outputs = [
                pb.ModelInferResponse.InferOutputTensor(
                    name=name, datatype="BOOL" if a.dtype == np.bool_ else "FP64", shape=list(a.shape)
                )
                for name, a in arrays.items()
            ]
            return pb.ModelInferResponse(
                model_name=loaded.ref["name"],
                model_version=loaded.ref["version"],
                id=request.id or uuid.uuid4().hex,
                parameters={"tolerance_mm": pb.InferParameter(double_param=scores.tolerance_mm)},
                outputs=outputs,
                raw_output_contents=[a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes() for a in arrays.values()],
            )
        finally:
            hold.end()

    async def _admit(
        self, hold: Hold, request: pb.ModelInferRequest, size: int, shape: tuple[int, int], per_step_numbers: int
    ) -> None:
        """Hold the call's estimate of the budget (413 beyond the whole of it, 503 after the
        queue), costed as an NPY body of the trajectories its tensor declares, for a model of
        ``shape`` (T, C) whose outputs have ``per_step_numbers`` numbers a step."""
        tensor = request.inputs[0] if request.inputs else None
        itemsize = INPUT_DATATYPES[tensor.datatype].itemsize if tensor and tensor.datatype in INPUT_DATATYPES else 8
        declared = list(tensor.shape) if tensor is not None else []
        values = shape[0] * shape[1]
        n = declared[0] if len(declared) == 3 and tuple(declared[1:]) == shape and declared[0] >= 0 else 0
        n = min(n, size // (values * itemsize))
        cost = estimate(size, output="binary", npy=(n, True), shape=shape, per_step_numbers=per_step_numbers)
        cost += n * answer_bytes("binary", shape, per_step_numbers) * (_OUTPUT_COPIES - 1)
        budget = hold.budget
        budget.check(cost, f"{n:,} trajectories over gRPC", hold.client)
        if not budget.try_take(cost, hold.client):
            await budget.wait(cost, hold.client)
        hold.add(cost)


def _parse(request: pb.ModelInferRequest, study: Study, decode: Callable[[Tensor], Any]) -> Inference:
    names = [tensor.name for tensor in request.inputs]
    if names != [INPUT_NAME]:
        raise _bad(f"expected exactly one input, {INPUT_NAME!r}; got {names}", "inputs")
    tensor = request.inputs[0]
    for key in tensor.parameters:
        if key.startswith("shared_memory"):
            raise _bad(f"{key} is not supported by this server (no shared memory)", "inputs", 0, "parameters", key)
    raw = list(request.raw_input_contents)
    contents = tensor.contents
    typed = {"FP32": contents.fp32_contents, "FP64": contents.fp64_contents}
    filled = [f.name for f, _ in contents.ListFields()]
    loc: tuple[str | int, ...] = ("inputs", 0)
    if raw:
        if len(raw) != 1:
            raise _bad(f"one raw_input_contents per input: 1, got {len(raw)}", "raw_input_contents")
        if filled:
            raise _bad("either raw_input_contents or contents, not both", "inputs", 0, "contents")
        given = Tensor(tensor.datatype, list(tensor.shape), raw[0], loc, ("raw_input_contents", 0), "binary")
    else:
        field = f"{tensor.datatype.lower()}_contents"
        if tensor.datatype in typed and filled not in ([], [field]):
            raise _bad(f"a {tensor.datatype} tensor's numbers go in {field}, got {filled}", "inputs", 0, "contents")
        dtype = INPUT_DATATYPES.get(tensor.datatype)
        numbers = typed.get(tensor.datatype)
        values: list[Any] | np.ndarray[Any, Any] = (
            [] if numbers is None or dtype is None else np.fromiter(numbers, dtype=dtype, count=len(numbers))
        )
        given = Tensor(tensor.datatype, list(tensor.shape), values, loc, (*loc, "contents", field), "json")
    dh = decode(given)
    tolerance = request.parameters.get("tolerance_mm")
    value = None
    if tolerance is not None:
        value = getattr(tolerance, tolerance.WhichOneof("parameter_choice") or "double_param")
    outputs, _ = select_outputs([(o.name, {}) for o in request.outputs], study)
    return Inference(dh, parse_tolerance(value, ("parameters",)), outputs)


def _code(problem: ApiProblem) -> grpc.StatusCode:
    slug = problem.type.rsplit(":", 1)[-1]
    return _SLUG_CODES.get(slug) or CODES.get(problem.status, grpc.StatusCode.INTERNAL)


def _handler(service: Service, name: str) -> Callable[[Any, aio.ServicerContext], Awaitable[Any]]:
    behaviour = getattr(service, name)
    scope = SCOPES[name]
    guard, metrics = service.guard, service.runtime.metrics
    health = name in ("ServerLive", "ServerReady")  # answered while draining

    async def handle(request: Any, context: aio.ServicerContext) -> Any:
        start = time.perf_counter()
        code = grpc.StatusCode.OK
        guard.in_flight += 1
        try:
            if guard.draining and not health:
                guard.budget.refuse("shutting_down")
                raise ApiProblem(503, "shutting-down", "the server is shutting down; send the call again")
            caller = service.check(context.invocation_metadata() or (), scope)
            return await behaviour(request, caller)
        except ApiProblem as problem:
            code = _code(problem)
            await context.abort(code, oip_message(problem))
        except aio.AbortError:
            raise
        except Exception:
            code = grpc.StatusCode.INTERNAL
            _log.exception("unhandled error", extra={"method": name})
            await context.abort(code, "internal server error; it has been logged")
        finally:
            guard.in_flight -= 1
            labels = {"method": name, "code": code.name}
            metrics.grpc_requests.labels(**labels).inc()
            metrics.grpc_latency.labels(**labels).observe(time.perf_counter() - start)

    return handle


def handlers(service: Service) -> grpc.GenericRpcHandler:
    """The service's methods as gRPC handlers, their messages from the proto's descriptor."""
    methods = {}
    for method in SERVICE.methods:
        if method.name not in SCOPES:
            continue  # UNIMPLEMENTED, by gRPC
        methods[method.name] = grpc.unary_unary_rpc_method_handler(
            _handler(service, method.name),
            request_deserializer=getattr(pb, method.input_type.name).FromString,
            response_serializer=getattr(pb, method.output_type.name).SerializeToString,
        )
    return grpc.method_handlers_generic_handler(SERVICE.full_name, methods)


async def start_grpc(app: FastAPI) -> aio.Server | None:
    """Serve gRPC on ``ATGP_GRPC_PORT`` (None when unset). With several workers each binds the
    port with SO_REUSEPORT and the kernel spreads the connections, as it does REST's."""
    settings = app.state.runtime.settings
    if settings.grpc_port is None:
        return None
    server = aio.server(
        options=[
            ("grpc.max_receive_message_length", settings.max_body_bytes),
            ("grpc.max_send_message_length", -1),
            ("grpc.so_reuseport", 1 if settings.workers > 1 else 0),
        ]
    )
    server.add_generic_rpc_handlers((handlers(Service(app)),))
    address = f"{settings.host}:{settings.grpc_port}"
    if server.add_insecure_port(address) == 0:
        raise RuntimeError(f"cannot serve gRPC on {address} (ATGP_GRPC_PORT)")
    await server.start()
    _log.info("grpc serving", extra={"address": address})
    return server
