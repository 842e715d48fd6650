"""Scores to response bodies: JSON fields and NPZ files, every output of the model's study from
:func:`app.scoring.outputs_of`."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pydantic_core

from app.api.gcpause import gc_paused
from app.api.runtime import Loaded
from app.files.npzfile import npz_bytes
from app.scoring import Scores, outputs_of

__all__ = ["batch_body", "json_bytes", "npz_body", "result_body", "summary_body"]

# Above this many trajectories, building their Python lists pauses the cyclic GC.
_GC_PAUSE_TRAJECTORIES = 256


def result_body(loaded: Loaded, scores: Scores, *, single: bool) -> dict[str, Any]:
    """The JSON response fields: the model, the tolerance, the nominal trajectory and every
    output; ``single`` drops the leading trajectory axis."""
    out: dict[str, Any] = {
        "model": loaded.ref,
        "tolerance_mm": scores.tolerance_mm,
        "nominal_mm": loaded.nominal_mm,
    }
    with gc_paused(len(scores.trajectory_pass) > _GC_PAUSE_TRAJECTORIES):
        for output in outputs_of(loaded.model.study):
            array = getattr(scores, output.name)
            out[output.name] = (array[0] if single else array).tolist()
    return out


def batch_body(loaded: Loaded, scores: Scores) -> dict[str, Any]:
    return {**result_body(loaded, scores, single=False), "summary": scores.summary.as_dict()}


def summary_body(loaded: Loaded, scores: Scores) -> dict[str, Any]:
    return {"model": loaded.ref, "tolerance_mm": scores.tolerance_mm, "summary": scores.summary.as_dict()}


def npz_body(loaded: Loaded, scores: Scores) -> memoryview:
    """The batch response as NPZ: one member per output and ``nominal_mm``, plus ``header``,
    the rest as UTF-8 JSON in a uint8 array (``json.loads(npz["header"].tobytes())``)."""
    header = {"model": loaded.ref, "tolerance_mm": scores.tolerance_mm, "summary": scores.summary.as_dict()}
    arrays = {output.name: np.asarray(getattr(scores, output.name)) for output in outputs_of(loaded.model.study)}
    arrays["nominal_mm"] = np.asarray(loaded.model.nominal_mm, dtype=np.float64)
    arrays["header"] = np.frombuffer(json_bytes(header), dtype=np.uint8)
    return npz_bytes(arrays)


def json_bytes(obj: Any) -> bytes:
    """Compact JSON, refusing NaN and ±Infinity (ValueError) as ``json.dumps(allow_nan=False)``.

    Written by pydantic-core's serializer, ~10× faster than ``json.dumps`` on the float
    lists of a response (shortest round-trip floats, ``1e-5`` for ``1e-05``; UTF-8 rather
    than ``\\u`` escapes). What it cannot write, or output that might hold a non-finite
    number (it writes them as ``NaN`` and ``Infinity``), goes to ``json.dumps``, which decides.
    """
    try:
        out: bytes = pydantic_core.to_json(obj)
    except (pydantic_core.PydanticSerializationError, ValueError, TypeError):
        out = b""
    # One-byte searches run at memory speed; the exact ones only when those find something.
    suspect = (b"N" in out or b"I" in out) and (b"NaN" in out or b"Infinity" in out)
    if not out or suspect:
        return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()
    return out
