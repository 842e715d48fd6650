"""DH arrays in and scores out: bounds, NPY decoding, JSON and NPZ encoding.

Inputs arrive as (n, 10, 15) float64 arrays however they were sent (JSON lists, NPY, OIP
tensors); :func:`check_dh` applies the one set of bounds to all of them. Outputs are built
by :func:`result_fields` from a :class:`~app.scoring.Scores`, once, for every format.
"""

from __future__ import annotations

import gc
import io
import json
import struct
import threading
import zlib
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any, Literal

import numpy as np
import pydantic_core
from numpy.typing import NDArray
from pydantic import ValidationError

from app.api.body import parse_json
from app.api.errors import ApiProblem, FieldError, invalid_input
from app.api.runtime import Loaded
from app.api.schemas import ANGLE_LIMIT_DEG, LENGTH_MAX_MM, BatchRequest, PredictRequest
from app.domain.kinematics import ANGLE_COLUMNS, COLUMNS, N_COLUMNS, N_STEPS, nominal_dh
from app.scoring import Scores

__all__ = [
    "OUTPUTS",
    "check_batch_size",
    "check_dh",
    "dh_from_json",
    "dh_from_npy",
    "gc_paused",
    "json_bytes",
    "npz",
    "npz_body",
    "result_fields",
]

_IS_ANGLE = np.array([c in ANGLE_COLUMNS for c in COLUMNS])
# Valid when LOW < value <= HIGH: angles in [-360, 360], lengths in (0, 10000].
_LOW = np.where(_IS_ANGLE, np.nextafter(-ANGLE_LIMIT_DEG, -np.inf), 0.0)
_HIGH = np.where(_IS_ANGLE, ANGLE_LIMIT_DEG, LENGTH_MAX_MM)
_MAX_ERRORS = 20
_BOUNDS_BLOCK = 8192  # rows of 15 per block of the bounds check (~1 MB of float64)

# Above this many trajectories, building or reading their Python lists pauses the cyclic GC.
_GC_PAUSE_TRAJECTORIES = 256
_GC_PAUSE_BYTES = 256 * 1024
# JSON bodies above this size try dh_from_json's fast path (8 trajectories are ~20 kB).
_FAST_JSON_BYTES = 16 * 1024
_STAND_IN = {True: nominal_dh().tolist(), False: [nominal_dh().tolist()]}  # by single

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
    if _in_bounds(dh):
        return
    bad = ~((dh > _LOW) & (dh <= _HIGH))  # NaN compares False, so it is caught too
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


def _in_bounds(dh: NDArray[np.float64]) -> bool:
    """Every entry finite and in bounds; in cache-sized row blocks (100,000 trajectories are
    120 MB: whole-array temporaries would cost 15 M-element passes through memory)."""
    rows = dh.reshape(-1, N_COLUMNS)
    if len(rows) <= _BOUNDS_BLOCK:  # one request's worth: the plain expression is cheapest
        return bool(((rows > _LOW) & (rows <= _HIGH)).all())
    block = _BOUNDS_BLOCK
    low, high = np.empty((block, N_COLUMNS), dtype=bool), np.empty((block, N_COLUMNS), dtype=bool)
    for start in range(0, len(rows), block):
        part = rows[start : start + block]
        k = len(part)
        np.greater(part, _LOW, out=low[:k])
        np.less_equal(part, _HIGH, out=high[:k])
        np.logical_and(low[:k], high[:k], out=low[:k])
        if not low[:k].all():
            return False
    return True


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
            shape, fortran_order, dtype = np.lib.format.read_array_header_1_0(stream)
        elif version == (2, 0):
            shape, fortran_order, dtype = np.lib.format.read_array_header_2_0(stream)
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
    # A view of the body, as np.load would read it (a Fortran-order file holds the transpose):
    # little-endian float64 in C order, what np.save writes, is then used without a copy
    # (read-only; 100,000 trajectories are 120 MB), anything else converted once.
    data = np.frombuffer(body, dtype=dtype, count=shape[0] * N_STEPS * N_COLUMNS, offset=stream.tell())
    array = data.reshape(shape[::-1]).transpose() if fortran_order else data.reshape(shape)
    dh = np.ascontiguousarray(array, dtype=np.float64)
    check_dh(dh, ["body"])
    return dh


def dh_from_json(
    model: type[PredictRequest] | type[BatchRequest], body: bytes
) -> tuple[NDArray[np.float64], float | None]:
    """A ``/v1`` JSON body's DH matrices as one (n, 10, 15) float64 array, and its tolerance.

    ``model`` is :class:`PredictRequest` (n = 1) or :class:`BatchRequest`. A large body that
    is plainly valid takes a fast path: pydantic-core's JSON parser (the one that
    ``model_validate_json`` uses, so the same floats) to Python lists, which numpy turns
    into the array and checks as a whole, instead of the model validating every number as
    an object (10,000 trajectories: about a third less time, measured side by side). The
    other keys (the tolerance, anything unknown) are the model's to judge all the same.
    Whatever the fast path is not sure of (booleans, which numpy would turn into 1.0 and
    0.0; null, strings, the wrong nesting or shape, non-finite numbers) goes through the
    model's own validation, which raises the usual 400 or 422, or accepts it and gives the
    same values. Small bodies (one trajectory is ~2.5 kB) go straight to the model, which is
    as fast there. Bounds are :func:`check_dh`'s, after this.
    """
    single = model is PredictRequest
    if len(body) > _FAST_JSON_BYTES:
        fast = _fast_dh_json(body, single)
        if fast is not None:
            return fast
    request = parse_json(model, body)
    with gc_paused(len(request.dh) > _GC_PAUSE_TRAJECTORIES):
        dh = np.asarray(request.dh, dtype=np.float64)
    return (dh[None] if single else dh), request.tolerance_mm


def _fast_dh_json(body: bytes, single: bool) -> tuple[NDArray[np.float64], float | None] | None:
    """The fast path of :func:`dh_from_json`; None sends the body to the model's validation."""
    # A valid body holds numbers and the keys "dh" and "tolerance_mm": never a "u" (true,
    # null, \\u escapes) nor an "s" (false). One-byte searches run at memory speed.
    if b"u" in body or b"s" in body:
        return None
    try:
        with gc_paused(len(body) > _GC_PAUSE_BYTES):
            obj = pydantic_core.from_json(body, allow_inf_nan=False)
            if type(obj) is not dict or "dh" not in obj:
                return None
            dh = np.array(obj.pop("dh"))  # and the lists go now, while the collector is paused
    except (ValueError, TypeError, OverflowError):  # not JSON, ragged lists, huge integers
        return None
    if dh.dtype not in (np.float64, np.int64) or dh.ndim != (2 if single else 3):
        return None
    if dh.shape[-2:] != (N_STEPS, N_COLUMNS) or dh.size == 0:
        return None
    dh = dh.astype(np.float64, copy=False)
    if not np.isfinite(dh).all():
        return None
    # Everything but "dh" (the tolerance, unknown keys) is the model's to judge: the same
    # JSON with a stand-in trajectory, so that its rules are the only ones.
    model: type[PredictRequest] | type[BatchRequest] = PredictRequest if single else BatchRequest
    try:
        rest = model.model_validate_json(pydantic_core.to_json({**obj, "dh": _STAND_IN[single]}))
    except (ValidationError, pydantic_core.PydanticSerializationError, ValueError):
        return None
    return (dh[None] if single else dh), rest.tolerance_mm


def result_fields(loaded: Loaded, scores: Scores, *, single: bool) -> dict[str, Any]:
    """The JSON response fields; ``single`` drops the leading trajectory axis."""
    out: dict[str, Any] = {
        "model": loaded.ref,
        "tolerance_mm": scores.tolerance_mm,
        "nominal_mm": loaded.nominal_mm,
    }
    with gc_paused(len(scores.trajectory_pass) > _GC_PAUSE_TRAJECTORIES):
        for field, attr in OUTPUTS.items():
            array = np.asarray(getattr(scores, attr))
            out[field] = (array[0] if single else array).tolist()
    return out


def npz_body(loaded: Loaded, scores: Scores) -> memoryview:
    """The batch response as NPZ: one member per array, plus ``header``, the rest as UTF-8
    JSON in a uint8 array (``json.loads(npz["header"].tobytes())``)."""
    header = {"model": loaded.ref, "tolerance_mm": scores.tolerance_mm, "summary": scores.summary.as_dict()}
    arrays = {field: np.asarray(getattr(scores, attr)) for field, attr in OUTPUTS.items()}
    arrays["nominal_mm"] = np.asarray(loaded.model.nominal_mm, dtype=np.float64)
    arrays["header"] = np.frombuffer(json_bytes(header), dtype=np.uint8)
    return npz(arrays)


# ZIP records (PKWARE APPNOTE 4.3.7, 4.3.12, 4.3.16), little-endian, for stored members.
_LOCAL = struct.Struct("<IHHHHHIIIHH")
_CENTRAL = struct.Struct("<IHHHHHHIIIHHHHHII")
_END = struct.Struct("<IHHHHIIH")
_ZIP_VERSION = 20  # 2.0: what zipfile writes for stored members
_MADE_BY = (3 << 8) | _ZIP_VERSION  # Unix
_DOS_DATE = (0 << 9) | (1 << 5) | 1  # 1980-01-01, 00:00:00: the output depends on the data only
_FILE_MODE = 0o600 << 16  # rw-------, as zipfile gives written members
_ZIP32 = 0xFFFFFFFF


def npz(arrays: dict[str, NDArray[Any]]) -> memoryview:
    """``numpy.savez`` of ``arrays`` (no compression, no pickles) into one buffer.

    Writes the ZIP container itself: one CRC-32 pass and one copy of each array into a
    buffer allocated once. Kept because it still beats numpy's own ``savez``: for 100,000
    trajectories (a 65 MB file) 1.75× faster and 14 MiB less peak memory than savez into a
    BytesIO (``bench/bench_npz.py``, docs/benchmarks.md). ``numpy.load`` and ``zipfile``
    read it as they read savez's. Files that would need ZIP64 (a member or the
    archive over 4 GiB) are left to ``savez``.
    """
    members: list[tuple[bytes, bytes, NDArray[Any]]] = []
    for key, value in arrays.items():
        array = np.ascontiguousarray(value)
        header = io.BytesIO()
        np.lib.format.write_array_header_1_0(header, np.lib.format.header_data_from_array_1_0(array))
        members.append((f"{key}.npy".encode(), header.getvalue(), array.reshape(-1).view(np.uint8)))
    directory = sum(_CENTRAL.size + len(name) for name, _, _ in members)
    total = sum(_LOCAL.size + len(name) + len(head) + data.size for name, head, data in members)
    if total + directory + _END.size > _ZIP32 or len(members) >= 0xFFFF:
        buffer = io.BytesIO()
        np.savez(buffer, allow_pickle=False, **arrays)
        return memoryview(buffer.getvalue())
    out = np.empty(total + directory + _END.size, dtype=np.uint8)
    entries: list[tuple[bytes, int, int, int]] = []
    offset = 0

    def put(data: bytes | NDArray[np.uint8]) -> None:
        nonlocal offset
        chunk = np.frombuffer(data, dtype=np.uint8) if isinstance(data, bytes) else data
        out[offset : offset + chunk.size] = chunk
        offset += chunk.size

    for name, head, data in members:
        crc = zlib.crc32(data.data, zlib.crc32(head))
        size = len(head) + data.size
        entries.append((name, crc, size, offset))
        put(_LOCAL.pack(0x04034B50, _ZIP_VERSION, 0, 0, 0, _DOS_DATE, crc, size, size, len(name), 0))
        put(name)
        put(head)
        put(data)
    start = offset
    for name, crc, size, local in entries:
        # signature, made by, needed, flags, method, time, date, crc, sizes, name, extra,
        # comment, disk, internal and external attributes, local header offset
        fields = (0x02014B50, _MADE_BY, _ZIP_VERSION, 0, 0, 0, _DOS_DATE, crc, size, size, len(name))
        put(_CENTRAL.pack(*fields, 0, 0, 0, 0, _FILE_MODE, local))
        put(name)
    put(_END.pack(0x06054B50, 0, 0, len(entries), len(entries), offset - start, start, 0))
    return out.data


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


class _GcPauses:
    lock = threading.Lock()
    depth = 0
    reenable = False


@contextmanager
def gc_paused(pause: bool = True) -> Iterator[None]:
    """Pause the cyclic garbage collector inside the block (when ``pause``).

    Turning 10,000 trajectories into Python lists or back creates ~10^5 lists, and every 700
    container allocations start a collection: ``tolist()`` of a (10000, 10, 3) array took
    129 ms with the collector and 13 ms without. The lists hold only numbers (no cycles), so
    nothing is lost by collecting later. Process-wide, re-entrant and thread-safe: the first
    block in disables the collector if it was enabled, the last one out enables it again.
    """
    if not pause:
        yield
        return
    with _GcPauses.lock:
        if _GcPauses.depth == 0:
            _GcPauses.reenable = gc.isenabled()
            gc.disable()
        _GcPauses.depth += 1
    try:
        yield
    finally:
        with _GcPauses.lock:
            _GcPauses.depth -= 1
            if _GcPauses.depth == 0 and _GcPauses.reenable:
                gc.enable()
