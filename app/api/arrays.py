"""DH arrays in and scores out: bounds, NPY decoding, JSON and NPZ encoding.

Inputs arrive as (n, 10, 15) float64 arrays however they were sent (JSON lists, NPY, OIP
tensors); :func:`check_dh` applies the one set of bounds to all of them. Outputs are built
by :func:`result_fields` from a :class:`~app.scoring.Scores`, once, for every format.
"""

from __future__ import annotations

import io
import json
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from app.api.errors import ApiProblem, FieldError, invalid_input
from app.api.runtime import Loaded
from app.api.schemas import ANGLE_LIMIT_DEG, LENGTH_MAX_MM
from app.kinematics import ANGLE_COLUMNS, COLUMNS, N_COLUMNS, N_STEPS
from app.scoring import Scores

__all__ = [
    "OUTPUTS",
    "check_batch_size",
    "check_dh",
    "dh_from_npy",
    "json_bytes",
    "npz_bytes",
    "result_fields",
]

_IS_ANGLE = np.array([c in ANGLE_COLUMNS for c in COLUMNS])
# Valid when LOW < value <= HIGH: angles in [-360, 360], lengths in (0, 10000].
_LOW = np.where(_IS_ANGLE, np.nextafter(-ANGLE_LIMIT_DEG, -np.inf), 0.0)
_HIGH = np.where(_IS_ANGLE, ANGLE_LIMIT_DEG, LENGTH_MAX_MM)
_MAX_ERRORS = 20

# Response field → Scores attribute, for the per-trajectory arrays.
OUTPUTS: dict[str, str] = {
    "mean_mm": "mean_mm",
    "std_mm": "std_mm",
    "deviation_mm": "deviation_mm",
    "p_fail": "p_fail",
    "pass": "step_pass",
    "trajectory_pass": "trajectory_pass",
    "out_of_domain": "out_of_domain",
}


def check_dh(
    dh: NDArray[np.float64], loc: Sequence[str | int], *, layout: Literal["batch", "single", "flat"] = "batch"
) -> None:
    """422 naming the first offending entries unless every entry is finite and in bounds.

    ``dh`` has shape (n, 10, 15); ``layout`` is how the client sent it, so that each error's
    ``loc`` indexes what the client wrote: ``[i, t, j]``, ``[t, j]`` or the flat ``[k]``.
    """
    bad = ~((dh > _LOW) & (dh <= _HIGH))  # NaN compares False, so it is caught too
    if not bad.any():
        return
    errors: list[FieldError] = []
    for i, t, j in np.argwhere(bad)[:_MAX_ERRORS].tolist():
        value, name = float(dh[i, t, j]), COLUMNS[j]
        index = {"batch": [i, t, j], "single": [t, j], "flat": [(i * N_STEPS + t) * N_COLUMNS + j]}[layout]
        if not np.isfinite(value):
            msg, kind = f"{name} must be a finite number, got {value}", "finite_number"
        elif _IS_ANGLE[j]:
            msg, kind = (
                f"{name} = {value:g} deg is out of range (|angle| ≤ {ANGLE_LIMIT_DEG:g})",
                "out_of_range",
            )
        else:
            msg, kind = (
                f"{name} = {value:g} mm is out of range (0 < length ≤ {LENGTH_MAX_MM:g})",
                "out_of_range",
            )
        errors.append({"loc": [*loc, *index], "msg": msg, "type": kind})
    raise invalid_input(errors)


def check_batch_size(n: int, limit: int, loc: Sequence[str | int], setting: str) -> None:
    """422 for an empty batch, 413 for one over ``limit``."""
    if n == 0:
        raise invalid_input([{"loc": list(loc), "msg": "the batch is empty", "type": "too_short"}])
    if n > limit:
        raise ApiProblem(
            413,
            "batch-too-large",
            f"{n} trajectories exceed the limit of {limit} per request ({setting})",
            errors=[{"loc": list(loc), "msg": f"at most {limit} trajectories", "type": "too_long"}],
        )


def dh_from_npy(body: bytes, limit: int) -> NDArray[np.float64]:
    """An (n, 10, 15) float32/float64 NPY file (either byte order, C or Fortran order) as float64.

    The header is checked before any data is read: no pickles, no object or integer
    dtypes, the right shape, at most ``limit`` trajectories, and exactly the bytes it promises.
    """
    stream = io.BytesIO(body)
    try:
        version = np.lib.format.read_magic(stream)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(stream)
        elif version == (2, 0):
            shape, _, dtype = np.lib.format.read_array_header_2_0(stream)
        else:
            raise ValueError(f"unsupported NPY format version {version[0]}.{version[1]}")
    except Exception as exc:  # numpy's header parser: ValueError, IndexError, tokenize.TokenError...
        raise ApiProblem(
            400,
            "malformed-npy",
            f"the body is not a valid NPY file: {exc}",
            errors=[{"loc": ["body"], "msg": str(exc)}],
        ) from None
    if dtype.kind != "f" or dtype.itemsize not in (4, 8) or dtype.fields is not None:
        msg = f"dtype must be float32 or float64 (either byte order), got {dtype.str!r}"
        raise invalid_input([{"loc": ["body", "dtype"], "msg": msg, "type": "dtype"}])
    if len(shape) != 3 or tuple(shape[1:]) != (N_STEPS, N_COLUMNS):
        msg = f"shape must be (N, {N_STEPS}, {N_COLUMNS}), got {tuple(shape)}"
        raise invalid_input([{"loc": ["body", "shape"], "msg": msg, "type": "shape"}])
    check_batch_size(shape[0], limit, ["body", "shape", 0], "ATGP_MAX_BATCH_NPY")
    promised = shape[0] * N_STEPS * N_COLUMNS * dtype.itemsize
    if len(body) - stream.tell() != promised:
        msg = f"the header promises {promised} bytes of data, the body holds {len(body) - stream.tell()}"
        raise ApiProblem(400, "malformed-npy", msg, errors=[{"loc": ["body"], "msg": msg}])
    array = np.load(io.BytesIO(body), allow_pickle=False)
    dh = np.ascontiguousarray(array, dtype=np.float64)
    check_dh(dh, ["body"])
    return dh


def result_fields(loaded: Loaded, scores: Scores, *, single: bool) -> dict[str, Any]:
    """The JSON response fields; ``single`` drops the leading trajectory axis."""
    out: dict[str, Any] = {
        "model": loaded.ref,
        "tolerance_mm": scores.tolerance_mm,
        "nominal_mm": loaded.nominal_mm,
    }
    for field, attr in OUTPUTS.items():
        array = np.asarray(getattr(scores, attr))
        out[field] = (array[0] if single else array).tolist()
    return out


def npz_bytes(loaded: Loaded, scores: Scores) -> bytes:
    """The batch response as NPZ: one member per array, plus ``header``, the rest as UTF-8
    JSON in a uint8 array (``json.loads(npz["header"].tobytes())``)."""
    header = {"model": loaded.ref, "tolerance_mm": scores.tolerance_mm, "summary": scores.summary.as_dict()}
    arrays = {field: np.asarray(getattr(scores, attr)) for field, attr in OUTPUTS.items()}
    arrays["nominal_mm"] = np.asarray(loaded.model.nominal_mm, dtype=np.float64)
    arrays["header"] = np.frombuffer(json_bytes(header), dtype=np.uint8)
    buffer = io.BytesIO()
    np.savez(buffer, allow_pickle=False, **arrays)
    return buffer.getvalue()


def json_bytes(obj: Any) -> bytes:
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()
