"""The models one process serves: loading, readiness, and reload without downtime.

Everything served is one immutable :class:`Catalog` held in :attr:`Runtime.catalog`: the
loaded models by name, the name of the default one (what ``/v1/predict`` and the other
unnamed routes use), and per bundle name its state, as the model-repository index reports
it. A reload builds the next catalog in a worker thread and swaps it in with a single
attribute assignment, so a request that already holds the old catalog (or one model of
it) finishes with it.

A reload loads every name afresh, or only the names it is given (the repository
extension's load). A name whose load fails keeps serving its previous model if it had one
(the index says the reload failed and why), and is not served otherwise; the other names
are not affected. The repository extension also changes which names are served:
:attr:`Runtime.unloaded` are left out of every reload until loaded again, and
:attr:`Runtime.added` are served beside the source's plan. Where the names come from is
a :class:`Source`: by default the store (:class:`StoreSource`), tests pass their own.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import threading
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal, Protocol

import anyio.to_thread
import numpy as np
from numpy.typing import NDArray

from app.api.metrics import Metrics
from app.api.settings import Settings
from app.scoring import Scores, ServedModel, score

__all__ = [
    "BundleState",
    "Catalog",
    "Loaded",
    "Plan",
    "ReloadOutcome",
    "Runtime",
    "Source",
    "StoreSource",
]

_log = logging.getLogger("atgp.runtime")


Plan = tuple[list[tuple[str, str | None]], str | None]  # (name, version) to serve, and the default's name


class Source(Protocol):
    """Where the served models come from."""

    def plan(self, settings: Settings) -> Plan:
        """The bundles to serve, ``(name, version)`` each (None: the name's latest), and the
        default's name (None when there is none)."""
        ...

    def load(self, settings: Settings, name: str, version: str | None) -> ServedModel:
        """One bundle, verified."""
        ...

    def names(self, settings: Settings) -> list[str]:
        """Every bundle name there is to load, served or not (the repository extension loads any)."""
        ...


class StoreSource:
    """The bundles of ``settings.store``: the names ``settings.models`` lists, else every name
    in the store, each at its latest version.

    The default is ``settings.model`` (at ``settings.model_version``), else the store's
    latest bundle (``<store>/latest``: that name and version, or that name at
    ``settings.model_version``), else, when ``settings.models`` leaves the store's latest
    out, the first name listed. The default is always served. A store whose latest pointer
    cannot be followed serves nothing: its default is unknown, and the reason says why.
    """

    def plan(self, settings: Settings) -> Plan:
        from app.bundles import store  # lazy: the store is optional until serving

        root = settings.store
        names = list(settings.models or dict.fromkeys(name for name, _ in store.list_bundles(root)))
        default, version = settings.model, settings.model_version
        if default is None:
            try:
                pointed, latest = store.resolve(root, None, settings.model_version)
            except store.BundleNotFound:
                if not names:
                    raise store.BundleNotFound(f"no bundle in store {root}") from None
                raise
            if settings.models and pointed not in names:
                default = names[0]
            else:
                default, version = pointed, latest
        if default not in names:
            names.append(default)
        return [(name, version if name == default else None) for name in names], default

    def load(self, settings: Settings, name: str, version: str | None) -> ServedModel:
        from app.bundles.load import load_served_model

        served: ServedModel = load_served_model(settings.store, name, version)
        return served

    def names(self, settings: Settings) -> list[str]:
        from app.bundles import store

        return list(dict.fromkeys(name for name, _ in store.list_bundles(settings.store)))


@dataclass(frozen=True)
class Loaded:
    """A served model plus what every response reuses, computed once per load."""

    model: ServedModel
    ref: dict[str, str]  # {"name", "version"}
    nominal_mm: list[list[float]]
    manifest_json: bytes

    @property
    def name(self) -> str:
        return self.model.name


@dataclass(frozen=True)
class BundleState:
    """One entry of the model-repository index."""

    name: str
    version: str | None  # the version served, or the one that failed to load
    state: Literal["READY", "UNAVAILABLE"]
    reason: str  # "" when the latest load of this name succeeded

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Catalog:
    """What one process serves: an immutable snapshot, replaced whole by a reload."""

    models: Mapping[str, Loaded] = field(default_factory=dict)
    default: str | None = None
    index: tuple[BundleState, ...] = ()

    @property
    def current(self) -> Loaded | None:
        """The default model, if it serves."""
        return self.models.get(self.default) if self.default is not None else None

    def state(self, name: str) -> BundleState | None:
        return next((entry for entry in self.index if entry.name == name), None)


@dataclass(frozen=True)
class ReloadOutcome:
    ok: bool
    at: str
    trigger: str
    error: str | None = None

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class Runtime:
    """Holds the current :class:`Catalog` (empty until a load succeeds) and reloads it."""

    def __init__(self, settings: Settings, source: Source, metrics: Metrics) -> None:
        self.settings = settings
        self.metrics = metrics
        self.catalog = Catalog()
        self.last_reload: ReloadOutcome | None = None
        self._source = source
        self._lock = threading.Lock()  # one load at a time (startup, SIGHUP, /admin/reload)
        # The repository extension's changes to what is served, kept across reloads.
        self.unloaded: frozenset[str] = frozenset()
        self.added: tuple[str, ...] = ()

    @property
    def current(self) -> Loaded | None:
        """The default model, if it serves."""
        return self.catalog.current

    def not_ready_message(self, name: str | None = None) -> str:
        """Why the model ``name`` (default: the default model) does not serve."""
        catalog = self.catalog
        name = name if name is not None else catalog.default
        entry = catalog.state(name) if name is not None else None
        error = entry.reason if entry is not None else None
        if error is None and self.last_reload is not None:
            error = self.last_reload.error
        return f"model not ready: {error or 'it has not been loaded yet'}"

    def score(self, loaded: Loaded, dh: NDArray[np.float64], tolerance_mm: float | None) -> Scores:
        """:func:`app.scoring.score`, counted."""
        scores = score(loaded.model, dh, tolerance_mm)
        self.metrics.trajectories.inc(len(dh))
        return scores

    def names(self) -> list[str]:
        """Every name the source could load; [] when it cannot be listed."""
        try:
            return self._source.names(self.settings)
        except Exception:  # the store cannot be read: nothing to load
            return []

    async def reload(self, trigger: str, names: Collection[str] | None = None) -> ReloadOutcome:
        """Load every model again (or only ``names``) in a thread; never raises, the outcome
        says what happened."""
        return await anyio.to_thread.run_sync(self.reload_sync, trigger, names)

    def reload_sync(self, trigger: str, names: Collection[str] | None = None) -> ReloadOutcome:
        with self._lock:
            at = datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z")
            try:
                plan, default = self._source.plan(self.settings)
            except Exception as exc:  # nothing can be listed: everything keeps serving as it was
                outcome = ReloadOutcome(False, at, trigger, f"{type(exc).__name__}: {exc}")
                _log.error("model load failed", extra={"trigger": trigger, "error": outcome.error})
            else:
                listed = [name for name, _ in plan]
                plan = [*plan, *((name, None) for name in self.added if name not in listed)]
                catalog, errors = self._load(plan, default, names)
                self.catalog = catalog  # the atomic swap
                outcome = ReloadOutcome(not errors, at, trigger, "; ".join(errors) or None)
                self.metrics.models_loaded(catalog.models.values(), catalog.current is not None)
                served = [loaded.ref for loaded in catalog.models.values()]
                _log.info("models loaded", extra={"trigger": trigger, "models": served, "errors": errors})
            self.last_reload = outcome
            self.metrics.reloads.labels(trigger=trigger, result="success" if outcome.ok else "failure").inc()
            return outcome

    def _load(
        self, plan: list[tuple[str, str | None]], default: str | None, only: Collection[str] | None
    ) -> tuple[Catalog, list[str]]:
        previous = self.catalog.models
        models: dict[str, Loaded] = {}
        index: list[BundleState] = []
        errors: list[str] = []
        for name, version in plan:
            entry = self.catalog.state(name)
            if name in self.unloaded:
                index.append(BundleState(name, None, "UNAVAILABLE", "unloaded"))
                continue
            if only is not None and name not in only and entry is not None and entry.reason != "unloaded":
                if name in previous:  # not asked for: as it was
                    models[name] = previous[name]
                index.append(entry)
                continue
            try:
                loaded = self._prepare(self._source.load(self.settings, name, version))
            except Exception as exc:  # any failure of one bundle leaves the others serving
                reason = f"{type(exc).__name__}: {exc}"
                errors.append(f"{name}: {reason}")
                _log.error("model load failed", extra={"model": name, "error": reason})
                kept = previous.get(name)
                if kept is not None:
                    models[name] = kept
                    index.append(BundleState(name, kept.ref["version"], "READY", f"reload failed, still serving: {reason}"))
                else:
                    index.append(BundleState(name, version, "UNAVAILABLE", reason))
            else:
                models[name] = loaded
                index.append(BundleState(name, loaded.ref["version"], "READY", ""))
        return Catalog(models, default, tuple(index)), errors

    def _prepare(self, model: ServedModel) -> Loaded:
        if self.settings.tolerance_mm is not None:
            model = dataclasses.replace(model, tolerance_mm=self.settings.tolerance_mm)
        study = model.study
        nominal = np.asarray(model.nominal_mm, dtype=np.float64)
        if nominal.shape != (study.n_steps, 3) or not np.isfinite(nominal).all():
            raise ValueError(
                f"nominal_mm must be a finite ({study.n_steps}, 3) array, got shape {nominal.shape}"
            )
        if not (math.isfinite(model.tolerance_mm) and model.tolerance_mm > 0):
            raise ValueError(f"tolerance_mm must be finite and > 0, got {model.tolerance_mm}")
        score(model, study.nominal_dh()[None])  # a model that cannot score its nominal trajectory is not ready
        ref = {"name": str(model.name), "version": str(model.version)}
        manifest = {**_jsonable(model.manifest), **ref, "tolerance_mm": model.tolerance_mm}
        manifest.setdefault("nominal_mm", nominal.tolist())
        try:
            manifest_json = json.dumps(manifest, allow_nan=False).encode()
        except ValueError as exc:  # NaN or infinity
            raise ValueError(f"the manifest is not strict JSON: {exc}") from None
        return Loaded(model=model, ref=ref, nominal_mm=nominal.tolist(), manifest_json=manifest_json)


def _jsonable(value: Any) -> Any:
    """Manifest values as plain JSON types: arrays to lists, paths and dates to text (NaN and
    infinity stay, and fail the load: the store refuses them in a manifest too)."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray | np.generic):
        return _jsonable(value.tolist())
    if value is None or isinstance(value, str | int | float | bool):
        return value
    if isinstance(value, Path | datetime):
        return str(value)
    return repr(value)
