"""The service's settings: one pydantic-settings class, read from ``ATGP_*`` variables.

Every worker process builds its own :class:`Settings` from the environment, so
:func:`app.api.server.serve` exports the parent's settings with :meth:`Settings.to_env`
before uvicorn spawns them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import AllowInfNan, Field, SecretStr, ValidationError, field_validator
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
    admin_token: SecretStr | None = Field(
        default=None,
        description="Enables the admin scope, guarded by 'Authorization: Bearer <token>': POST /admin/reload, and the "
        "model repository's load and unload (REST and gRPC).",
    )

    @field_validator("models", mode="before")
    @classmethod
    def _split_models(cls, value: object) -> object:
        if isinstance(value, str):
            value = tuple(name.strip() for name in value.split(",") if name.strip())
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
            if isinstance(value, SecretStr):
                value = value.get_secret_value()
            elif isinstance(value, tuple):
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
