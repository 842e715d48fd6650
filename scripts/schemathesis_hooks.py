"""Schemathesis hooks for scripts/schemathesis.sh: valid NPY files for ``application/x-npy`` bodies.

JSON Schema can say what a JSON body holds, not what is inside an NPY file, so the document
declares NPY bodies as ``format: binary``, and any bytes would count as valid data. These
hooks supply what the schema cannot: every NPY body schemathesis sends to a batch route is
an NPY file of the named model's shape, with values drawn within each column's bounds (read
from the running service's ``…/schema``). Loaded through ``SCHEMATHESIS_HOOKS``; the
service's base URL comes from ``ST_BASE_URL``, its API key from ``ST_API_KEY``.
"""

from __future__ import annotations

import io
import os
import re
from typing import Any

import httpx
import numpy as np
import schemathesis
from hypothesis import strategies as st

_MARK = b"ATGP-NPY:"  # the placeholder: ATGP-NPY:<seed>:<trajectories>
_BASE = os.environ["ST_BASE_URL"]
_AUTH = {"Authorization": f"Bearer {os.environ['ST_API_KEY']}"}


def _columns() -> dict[str, list[dict[str, Any]]]:
    """Each served model's input columns (name, unit, bounds), and the default's under ""."""
    listed = httpx.get(f"{_BASE}/v1/models", timeout=30, headers=_AUTH).json()
    out = {}
    for entry in listed["models"]:
        if entry["state"] == "READY":
            schema = httpx.get(f"{_BASE}/v1/models/{entry['name']}/schema", timeout=30, headers=_AUTH).json()
            out[entry["name"]] = [schema["input"]["shape"][0], schema["input"]["columns"]]
    out[""] = out[listed["default"]]
    return out


_MODELS = _columns()

# A placeholder, drawn by schemathesis as the body; the serializer below writes it out as an
# NPY file of the operation's model when the request is sent. (The coverage phase draws
# custom media types without the operation at hand, and a hook that edited the case's body
# would make schemathesis re-judge it, and take any binary body for invalid data.)
schemathesis.openapi.media_type(
    "application/x-npy",
    st.builds(lambda seed, n: _MARK + f"{seed}:{n}".encode(), st.integers(0, 2**32 - 1), st.integers(1, 3)),
)


def _npy(model: str, seed: int, n: int) -> bytes:
    steps, columns = _MODELS[model]
    rng = np.random.default_rng(seed)
    dh = np.empty((n, steps, len(columns)))
    for j, column in enumerate(columns):
        low, high = column["min"], column["max"]
        # strictly inside the bounds, whatever their exclusivity
        dh[:, :, j] = rng.uniform(low, high, (n, steps)) * (1 - 1e-9) + (low + high) / 2 * 1e-9
    buffer = io.BytesIO()
    np.save(buffer, dh)
    return buffer.getvalue()


@schemathesis.serializer("application/x-npy")
def npy_body(ctx: Any, value: Any) -> bytes:
    """A positive case's placeholder as a valid NPY file; a negative case's as it is (not an
    NPY file: invalid data, as a negative case's body may have to be)."""
    case = ctx.case
    positive = case.meta is not None and case.meta.generation.mode.is_positive
    placeholder = re.fullmatch(rb"ATGP-NPY:(\d+):(\d+)", value) if isinstance(value, bytes) else None
    route = re.fullmatch(r"/v1(?:/models/([^/]+))?/predict/batch", case.operation.path)
    if positive and placeholder and route:
        return _npy(route.group(1) or "", int(placeholder.group(1)), int(placeholder.group(2)))
    return value if isinstance(value, bytes) else bytes(str(value), "utf-8")
