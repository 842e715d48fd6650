"""The service's settings: one pydantic-settings class, read from ``ATGP_*`` variables.

Every worker process builds its own :class:`Settings` from the environment, so
:func:`app.api.server.serve` exports the parent's settings with :meth:`Settings.to_env`
before uvicorn spawns them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import AllowInfNan, Field, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from app.bundles.store import StoreError, check_name
from app.domain.study import Tolerance
from app.errors import BadInput

__all__ = ["ENV_PREFIX", "Settings", "load_settings"]

ENV_PREFIX = "ATGP_"

_MiB = 2**20


class Settings(BaseSettings):
    """Service configuration; each field ``x`` is read from ``ATGP_X``."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="ignore", protected_namespaces=())

    store: Path = Field(default=Path("model_store"), description="Directory holding the model bundles.")
    models: Annotated[tuple[str, ...], NoDecode] | None = Field(
        default=None,
        description="Bundle names to serve, comma-separated (each at its latest version); every name in "
        "the store when unset.",
    )
    model: str | None = Field(
        default=None,
        description="The default model (served by /v1/predict and the other unnamed routes); the store's "
        "latest bundle when unset.",
    )
    model_version: str | None = Field(
        default=None, description="The default model's version; its latest when unset."
    )
    tolerance_mm: Tolerance | None = Field(
        default=None, description="Overrides the bundle's default tolerance (mm)."
    )
    max_batch_json: int = Field(default=10_000, gt=0, description="Most trajectories in one JSON request.")
    max_batch_npy: int = Field(
        default=100_000, gt=0, description="Most trajectories in one NPY (or OIP binary-tensor) request."
    )
    # 100,000 x 10 x 15 float64 is 120,000,000 bytes; 10,000 JSON trajectories are ~30 MB.
    max_body_bytes: int = Field(default=128 * _MiB, gt=0, description="Largest request body, in bytes.")
    reliability_max_samples: int = Field(
        default=1_000_000, gt=0, description="Most samples a stage of one reliability analysis."
    )
    reliability_max_seconds: Annotated[float, AllowInfNan(False)] = Field(
        default=60.0, gt=0, description="Most seconds of work of one reliability analysis."
    )
    reliability_concurrency: int = Field(
        default=1, gt=0, description="Reliability analyses at a time per worker process (429 beyond)."
    )
    # Admission and limits (app.api.admission, app.api.guard, app.api.limits).
    memory_budget_mb: int = Field(
        default=2048, gt=0, description="Memory (MiB) that admitted batch work may use at once."
    )
    queue_length: int = Field(
        default=64, ge=0, description="Most requests waiting for the budget; beyond it 503 at once."
    )
    queue_timeout_s: float = Field(
        default=10.0, ge=0, allow_inf_nan=False, description="Longest wait for the budget before a 503."
    )
    body_timeout_s: float = Field(
        default=30.0, gt=0, allow_inf_nan=False, description="Longest wait for a request body before a 408."
    )
    work_timeout_s: float = Field(
        default=60.0, gt=0, allow_inf_nan=False, description="Longest a request's work may run before a 504."
    )
    drain_timeout_s: float = Field(
        default=30.0, ge=0, allow_inf_nan=False, description="On SIGTERM, longest wait for admitted requests."
    )
    log_level: Literal["debug", "info", "warning", "error", "critical"] = Field(
        default="info", description="Least severe level that the service logs."
    )
    workers: int = Field(default=1, gt=0, description="Worker processes, each serving every model.")
    host: str = Field(default="127.0.0.1", description="Address to listen on.")
    port: int = Field(default=8000, ge=0, le=65535, description="Port to listen on (0: any free one).")
    grpc_port: int | None = Field(
        default=None,
        ge=0,
        le=65535,
        description="Also serve the Open Inference Protocol over gRPC on this port (same host, models, limits "
        "and keys as REST); off when unset.",
    )
    reload_timeout_s: float = Field(
        default=60.0,
        gt=0,
        allow_inf_nan=False,
        description="With several workers, longest a reload's trigger waits for every worker to switch before "
        "answering with those that did.",
    )
    # Who may call, and how (app.api.auth, docs/deploy.md).
    api_keys_file: Path | None = Field(
        default=None,
        description="JSON file of the API keys: {\"keys\": [{\"name\", \"sha256\", \"scopes\"}]}, the SHA-256 "
        "of each key only. Unset: no authentication, allowed on a loopback host only (or with insecure_no_auth).",
    )
    insecure_no_auth: bool = Field(
        default=False,
        description="Serve a non-loopback host without API keys: anyone who reaches the port may use everything.",
    )
    public_docs: bool = Field(
        default=False, description="/docs, /redoc and /openapi.json without a key (else they need the read scope)."
    )
    client_share: Annotated[float, AllowInfNan(False)] = Field(
        default=0.5,
        gt=0,
        le=1,
        description="With API keys: the most one key may hold of the memory budget, of the queue and of the "
        "concurrent reliability analyses (a share; its other requests wait, or get 503 / 429).",
    )
    trusted_hosts: Annotated[tuple[str, ...], NoDecode] | None = Field(
        default=None,
        description="Host header values accepted, comma-separated (e.g. atgp.cell.local,*.plant.example); "
        "others get 400. Unset: any host.",
    )
    limit_concurrency: int | None = Field(
        default=None,
        gt=0,
        description="Most connections and requests at once per worker process; beyond it uvicorn answers 503.",
    )
    ssl_certfile: Path | None = Field(default=None, description="Serve HTTPS with this PEM certificate (chain).")
    ssl_keyfile: Path | None = Field(
        default=None, description="The certificate's PEM private key (when not in the certificate file)."
    )

    @field_validator("trusted_hosts")
    @classmethod
    def _check_hosts(cls, value: tuple[str, ...] | None) -> tuple[str, ...] | None:
        for host in value or ():
            if "*" in host[1:] or (host.startswith("*") and host != "*" and not host.startswith("*.")):
                raise ValueError(f"{host!r}: a wildcard is '*' alone or '*.' before a domain (*.example.com)")
        return value

    @model_validator(mode="after")
    def _check_tls(self) -> Settings:
        if self.ssl_keyfile is not None and self.ssl_certfile is None:
            raise ValueError("ssl_keyfile needs ssl_certfile")
        return self

    @field_validator("models", "trusted_hosts", mode="before")
    @classmethod
    def _split_commas(cls, value: object) -> object:
        if isinstance(value, str):
            value = tuple(item.strip() for item in value.split(",") if item.strip())
        return value

    @field_validator("models")
    @classmethod
    def _check_models(cls, value: tuple[str, ...] | None) -> tuple[str, ...] | None:
        if value is None:
            return None
        if not value:
            raise ValueError("name at least one bundle, or leave it unset to serve every bundle")
        for name in value:
            try:
                check_name(name)
            except StoreError as exc:
                raise ValueError(str(exc)) from None
        return tuple(dict.fromkeys(value))

    def to_env(self) -> dict[str, str]:
        """The ``ATGP_*`` variables that rebuild these settings in another process."""
        env: dict[str, str] = {}
        for name in type(self).model_fields:
            value = getattr(self, name)
            if value is None:
                continue
            if isinstance(value, tuple):
                value = ",".join(value)
            env[ENV_PREFIX + name.upper()] = str(value)
        return env


def load_settings(**overrides: Any) -> Settings:
    """The settings of ``ATGP_*`` variables and ``overrides`` (which win); BadInput naming
    the first field that does not validate."""
    try:
        return Settings(**overrides)
    except ValidationError as exc:
        first = exc.errors()[0]
        raise BadInput(f"{'.'.join(map(str, first['loc']))}: {first['msg']}") from None
