"""Request bodies to DH arrays: JSON and NPY in, checked against the model's study.

However a body arrives (JSON lists, NPY, OIP tensors), it becomes an (n, T, C) float64
array, and the model's study judges it with :meth:`app.domain.study.Study.check_dh`, the
one check of the product; :func:`check_dh` only re-addresses its errors to what the
client wrote (``[i, t, j]`` in a batch, ``[t, j]`` in a single trajectory, ``[k]`` in flat
OIP data). A body whose DH matrices have another shape than the model's study gets a 422
naming the expected shape, the study, and the served models it would fit.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import pydantic_core
from numpy.typing import NDArray
from pydantic import ValidationError

from app.api.body import parse_json
from app.api.errors import ApiProblem, FieldError, invalid_input
from app.api.gcpause import gc_paused
from app.api.runtime import Catalog, Loaded
from app.api.schemas import Options, request_models
from app.domain.study_io import InputError
from app.files.npzfile import read_npy_header

__all__ = ["Layout", "check_batch_size", "check_dh", "dh_from_json", "dh_from_npy", "may_hold_booleans", "wrong_shape"]

Layout = Literal["batch", "single", "flat"]

_MAX_ERRORS = 20
# Above this many trajectories, building or reading their Python lists pauses the cyclic GC.
_GC_PAUSE_TRAJECTORIES = 256
_GC_PAUSE_BYTES = 256 * 1024


def check_dh(loaded: Loaded, dh: NDArray[np.float64], loc: Sequence[str | int], layout: Layout = "batch") -> None:
    """422 naming the first offending entries unless the model's study accepts every entry.

    ``dh`` has the study's shape (n, T, C); ``layout`` is how the client sent it, so that
    each error's ``loc`` indexes what the client wrote: ``[i, t, j]``, ``[t, j]`` or ``[k]``.
    """
    study = loaded.model.study
    try:
        study.check_dh(dh, max_errors=_MAX_ERRORS)
    except InputError as exc:
        steps, columns = study.n_steps, study.n_columns
        errors: list[FieldError] = []
        for error in exc.errors:
            where = list(error["loc"])
            if where:
                i, t, j = where
                where = {"batch": [i, t, j], "single": [t, j], "flat": [(i * steps + t) * columns + j]}[layout]
            errors.append({"loc": [*loc, *where], "msg": error["msg"], "type": error["type"]})
        raise invalid_input(errors) from None


def wrong_shape(
    loaded: Loaded, catalog: Catalog, got: Sequence[int], loc: Sequence[str | int], holder: str = ""
) -> ApiProblem:
    """422 for DH matrices of shape ``got`` (T', C') sent to a model of another study;
    ``holder`` names what holds them when ``loc`` does not ("the NPY file")."""
    study = loaded.model.study
    msg = (
        f"{holder + ' holds ' if holder else ''}{got[0]} × {got[1]} matrices, but model {loaded.name} expects "
        f"{study.n_steps} steps × {study.n_columns} columns ({' '.join(study.columns)}; study {study.name})"
    )
    fits = [
        other.name
        for other in catalog.models.values()
        if other.name != loaded.name and (other.model.study.n_steps, other.model.study.n_columns) == tuple(got)
    ]
    if fits:
        msg += f"; that is the shape of model {', '.join(fits)}: send it to /v1/models/{fits[0]}/…"
    return invalid_input([{"loc": list(loc), "msg": msg, "type": "shape"}])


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


# -- NPY ----------------------------------------------------------------------------------
def dh_from_npy(loaded: Loaded, catalog: Catalog, body: bytes, limit: int) -> NDArray[np.float64]:
    """An (n, T, C) float32/float64 NPY file (either byte order, C or Fortran order) as float64,
    checked by the model's study.

    The header is checked before any data is read: no pickles, no object or integer
    dtypes, the study's shape, at most ``limit`` trajectories, and exactly the bytes it promises.
    """
    study = loaded.model.study
    stream = io.BytesIO(body)
    try:
        shape, fortran_order, dtype = read_npy_header(stream)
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
    if len(shape) != 3:
        msg = f"shape must be (N, {study.n_steps}, {study.n_columns}) for study {study.name}, got {tuple(shape)}"
        raise invalid_input([{"loc": ["body", "shape"], "msg": msg, "type": "shape"}])
    if tuple(shape[1:]) != (study.n_steps, study.n_columns):
        raise wrong_shape(loaded, catalog, shape[1:], ["body", "shape"], "the NPY file")
    check_batch_size(shape[0], limit, ["body", "shape", 0], "ATGP_MAX_BATCH_NPY")
    count = shape[0] * study.n_steps * study.n_columns
    promised = count * dtype.itemsize
    if len(body) - stream.tell() != promised:
        msg = f"the header promises {promised} bytes of data, the body holds {len(body) - stream.tell()}"
        raise ApiProblem(400, "malformed-npy", msg, errors=[{"loc": ["body"], "msg": msg}])
    # A view of the body, as np.load would read it (a Fortran-order file holds the transpose):
    # little-endian float64 in C order, what np.save writes, is then used without a copy
    # (read-only; 100,000 trajectories are 120 MB), anything else converted once.
    data = np.frombuffer(body, dtype=dtype, count=count, offset=stream.tell())
    array = data.reshape(shape[::-1]).transpose() if fortran_order else data.reshape(shape)
    dh = np.ascontiguousarray(array, dtype=np.float64)
    check_dh(loaded, dh, ["body"])
    return dh


# -- JSON ---------------------------------------------------------------------------------
def may_hold_booleans(body: bytes) -> bool:
    """Whether a JSON body may hold ``true`` or ``false`` anywhere.

    The fast path of :func:`dh_from_json` hands the parsed lists to ``numpy.array``, which
    turns a boolean among numbers into 1.0 or 0.0; the request models refuse booleans as
    numbers. JSON spells its booleans only as these two literals (escapes exist only inside
    strings), so a body holding neither byte string holds no boolean; one that does (also
    inside a string) goes to the model. Searching bytes runs at memory speed.
    """
    return b"true" in body or b"false" in body


def _fast_json(body: bytes, single: bool) -> tuple[NDArray[np.float64], dict[str, Any]] | None:
    """``dh`` as a float64 array and the body's other fields, when ``dh`` is plainly a
    rectangular array of finite numbers of the right depth; None sends the body to the model."""
    if may_hold_booleans(body):
        return None
    try:
        with gc_paused(len(body) > _GC_PAUSE_BYTES):
            # pydantic-core's JSON parser, the one model_validate_json uses: the same floats
            obj = pydantic_core.from_json(body, allow_inf_nan=False)
            if type(obj) is not dict or "dh" not in obj:
                return None
            dh = np.array(obj.pop("dh"))  # and the lists go now, while the collector is paused
    except (ValueError, TypeError, OverflowError):  # not JSON, ragged lists, huge integers
        return None
    if dh.dtype not in (np.float64, np.int64) or dh.ndim != (2 if single else 3) or dh.size == 0:
        return None
    dh = dh.astype(np.float64, copy=False)
    if not np.isfinite(dh).all():
        return None
    return dh, obj


def dh_from_json(
    loaded: Loaded, catalog: Catalog, body: bytes, *, single: bool
) -> tuple[NDArray[np.float64], float | None]:
    """A ``/v1`` JSON body's DH matrices as one (n, T, C) float64 array, and its tolerance.

    Two paths, one set of rules. A body whose ``dh`` is plainly a rectangular array of
    finite numbers (no booleans: :func:`may_hold_booleans`) is parsed into Python lists that
    numpy turns into the array as a whole, and its other fields are judged by
    :class:`~app.api.schemas.Options`, the request models' own rules for them (one
    trajectory: 15 µs instead of 37; 10,000: about a third less time). Anything else goes
    to the study's request model, which gives the usual 400 or 422 naming the field, or
    accepts it with the same values. Bounds are :func:`check_dh`'s, after this.
    """
    study = loaded.model.study
    expected = (study.n_steps, study.n_columns)
    fast = _fast_json(body, single)
    if fast is not None:
        dh, rest = fast
        if dh.shape[-2:] != expected:
            raise wrong_shape(loaded, catalog, dh.shape[-2:], ["body", "dh"])
        if not rest:  # nothing else to judge
            return (dh[None] if single else dh), None
        try:
            options = Options.model_validate_json(pydantic_core.to_json(rest))
        except (ValidationError, pydantic_core.PydanticSerializationError, ValueError):
            options = None  # the model says what is wrong
        if options is not None:
            return (dh[None] if single else dh), options.tolerance_mm
    single_model, batch_model = request_models(*expected)
    try:
        request = parse_json(single_model if single else batch_model, body)
    except ApiProblem as problem:
        raise _with_expected_shape(problem, loaded) from None
    listed: Any = request.dh  # type: ignore[attr-defined]  # the study's model has it
    with gc_paused(len(listed) > _GC_PAUSE_TRAJECTORIES):
        array = np.asarray(listed, dtype=np.float64)
    return (array[None] if single else array), request.tolerance_mm


def _with_expected_shape(problem: ApiProblem, loaded: Loaded) -> ApiProblem:
    """The model's shape errors (a list too short or too long in ``dh``) say what it expects."""
    study = loaded.model.study
    hint = f" (model {loaded.name} expects {study.n_steps} steps × {study.n_columns} columns: study {study.name})"
    for error in problem.errors:
        if error.get("type") in ("too_short", "too_long") and list(error["loc"][:2]) == ["body", "dh"]:
            error["msg"] = str(error["msg"]) + hint
    if problem.status == 422:
        return invalid_input(problem.errors)
    return problem
