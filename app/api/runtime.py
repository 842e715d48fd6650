"""The served model of one process: loading, readiness, and reload without downtime.

The model in service is one immutable :class:`Loaded` snapshot held in
:attr:`Runtime.current`. A reload builds the next snapshot in a worker thread and swaps it
in with a single attribute assignment, so a request that already holds the old snapshot
finishes with it, and a failed reload leaves the old one serving.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import anyio.to_thread
import numpy as np
from numpy.typing import NDArray

from app.api.metrics import Metrics
from app.api.settings import Settings
from app.domain.kinematics import N_STEPS, nominal_dh
from app.scoring import Scores, ServedModel, score

__all__ = ["Loaded", "Loader", "ReloadOutcome", "Runtime", "default_loader"]

Loader = Callable[[Settings], ServedModel]

_log = logging.getLogger("atgp.runtime")


def default_loader(settings: Settings) -> ServedModel:
    """Load the bundle named by the settings from the store."""
    from app.bundle import load_served_model  # lazy: the store is optional until serving

    served: ServedModel = load_served_model(settings.store, settings.model, settings.model_version)
    return served


@dataclass(frozen=True)
class Loaded:
    """A served model plus what every response reuses, computed once per load."""

    model: ServedModel
    ref: dict[str, str]  # {"name", "version"}
    nominal_mm: list[list[float]]
    manifest_json: bytes


@dataclass(frozen=True)
class ReloadOutcome:
    ok: bool
    at: str
    trigger: str
    error: str | None = None

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class Runtime:
    """Holds the current :class:`Loaded` (``None`` until a load succeeds) and reloads it."""

    def __init__(self, settings: Settings, loader: Loader, metrics: Metrics) -> None:
        self.settings = settings
        self.metrics = metrics
        self.current: Loaded | None = None
        self.last_reload: ReloadOutcome | None = None
        self._loader = loader
        self._lock = threading.Lock()  # one load at a time (startup, SIGHUP, /admin/reload)

    @property
    def not_ready_message(self) -> str:
        """Why no model serves: the latest load's error (while ``current`` is None)."""
        error = self.last_reload.error if self.last_reload else None
        return f"model not ready: {error or 'it has not been loaded yet'}"

    def score(self, loaded: Loaded, dh: NDArray[np.float64], tolerance_mm: float | None) -> Scores:
        """:func:`app.scoring.score`, counted."""
        scores = score(loaded.model, dh, tolerance_mm)
        self.metrics.trajectories.inc(len(dh))
        return scores

    async def reload(self, trigger: str) -> ReloadOutcome:
        """Load the model again in a thread; never raises, the outcome says what happened."""
        return await anyio.to_thread.run_sync(self.reload_sync, trigger)

    def reload_sync(self, trigger: str) -> ReloadOutcome:
        with self._lock:
            at = datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z")
            try:
                loaded = self._prepare(self._loader(self.settings))
            except Exception as exc:  # any loader failure keeps the old model serving
                outcome = ReloadOutcome(False, at, trigger, f"{type(exc).__name__}: {exc}")
                _log.error("model load failed", extra={"trigger": trigger, "error": outcome.error})
            else:
                self.current = loaded  # the atomic swap
                outcome = ReloadOutcome(True, at, trigger)
                self.metrics.model_loaded(loaded.ref["name"], loaded.ref["version"])
                _log.info("model loaded", extra={"trigger": trigger, "model": loaded.ref})
            self.last_reload = outcome
            self.metrics.reloads.labels(trigger=trigger, result="success" if outcome.ok else "failure").inc()
            return outcome

    def _prepare(self, model: ServedModel) -> Loaded:
        if self.settings.tolerance_mm is not None:
            model = dataclasses.replace(model, tolerance_mm=self.settings.tolerance_mm)
        nominal = np.asarray(model.nominal_mm, dtype=np.float64)
        if nominal.shape != (N_STEPS, 3) or not np.isfinite(nominal).all():
            raise ValueError(f"nominal_mm must be a finite ({N_STEPS}, 3) array, got shape {nominal.shape}")
        if not (math.isfinite(model.tolerance_mm) and model.tolerance_mm > 0):
            raise ValueError(f"tolerance_mm must be finite and > 0, got {model.tolerance_mm}")
        score(model, nominal_dh()[None])  # a model that cannot score the nominal trajectory is not ready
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
