"""What a request will cost in memory, estimated before its body is read (the admission's
estimates, :mod:`app.api.admission`).

**The cost model** (:func:`estimate`) is linear in the body's bytes and its trajectories (or,
for JSON, its numbers), calibrated on the real server with ``bench/load.py calibrate``: one
request at a time against a fresh server process, its cost the peak resident memory
(``VmHWM``, reset through ``/proc/PID/clear_refs`` before the request) minus the resident
memory before it, for NPY (float64, float32) and JSON bodies (full precision, 3 decimals,
"1.0"), JSON / NPZ / summary answers, 1,000 to 100,000 trajectories. Its terms: the body is
held twice while it is read (the chunks and the joined bytes); a float32, big-endian or
Fortran-order NPY body is converted to float64 (1,200 bytes a trajectory); a JSON body is
parsed into Python floats in lists (~56 bytes a number with its float64 copy, which is 4 to
10 times the body's size depending on how the numbers are written); then the scores
(~800 bytes a trajectory) with the out-of-domain fallback (~1,450 bytes a trajectory when
every one is out of domain), then the answer (NPZ ~700 bytes, JSON
~9 kB a trajectory: Python lists, then the text). The estimate came to 1.04 to 1.5 times the
measured peak for every batch of 10,000 trajectories or more, the most for in-domain batches
answered as NPZ or summary (which do not need the fallback); the table is in
docs/reliability.md.

A JSON body's numbers are not known before it has arrived: while it does, it holds an upper
bound (as many numbers as its bytes allow at 4 bytes a number); once it is in,
:mod:`app.api.guard` counts its commas (at memory speed) and the hold is set to what that many
numbers cost (:attr:`BodyCost.recost`), which is judged against the budget like any estimate.
"""

from __future__ import annotations

import io
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from app.api.body import NPY
from app.domain.study import SPEC_STUDY
from app.files.npzfile import read_npy_header
from app.scoring import numbers_per_step

__all__ = [
    "SMALL_BODY",
    "SPEC_NUMBERS_PER_STEP",
    "SPEC_SHAPE",
    "BodyCost",
    "BodyCoster",
    "Output",
    "answer_bytes",
    "body_cost",
    "estimate",
    "npy_header",
]

Output = Literal["json", "npz", "binary", "summary"]

_MiB = 2**20
# Bodies up to this size are never queued: one trajectory's JSON is ~2.5 kB, and what so
# small a body can cost is far below the budget's resolution.
SMALL_BODY = 64 * 1024

# Calibrated costs (see the module docstring and docs/reliability.md), in bytes.
_FIXED = 16 * _MiB  # per request: buffers, the model's chunked temporaries, allocator slack
# Calibrated on SPEC's study, T × C = 10 × 15. A model of another study declares its shape
# (declare_output): a trajectory's array is then T·C float64s, and the per-step terms (the
# scores, the fallback, the answer) are T/10 of these, times the study's numbers per step
# over SPEC's 9 (16 with an orientation tolerance's rotation vectors and their std).
SPEC_SHAPE = (SPEC_STUDY.n_steps, SPEC_STUDY.n_columns)
SPEC_NUMBERS_PER_STEP = numbers_per_step(SPEC_STUDY)
_SCORES = 800  # mean, std (10 x 3 float64 each), deviation, p_fail (10 each), flags
# Scoring's out-of-domain fallback (app.scoring.score): a copy of each such trajectory and its
# physics positions. Costed as if every trajectory were out of domain: a body cannot say.
_FALLBACK = 1_450
# per trajectory; binary: the OIP binary tensors, one copy of each output as NPZ writes it
_OUTPUT = {"json": 9_000, "npz": 700, "binary": 700, "summary": 0}
_PER_NUMBER = 56  # a JSON number parsed: a Python float in a list, and its float64 copy
_MIN_BYTES_PER_NUMBER = 4  # "1.0," the shortest a client writes numbers (json.dumps: "1.0, ")
_NPY_HEADER = 128  # what numpy.save writes before the data of an (N, 10, 15) array


def estimate(
    body_bytes: int,
    *,
    output: Output = "json",
    npy: tuple[int, bool] | None = None,
    numbers: int | None = None,
    max_json_trajectories: int | None = None,
    shape: tuple[int, int] = SPEC_SHAPE,
    per_step_numbers: int = SPEC_NUMBERS_PER_STEP,
) -> int:
    """The bytes a request with a body of ``body_bytes`` will hold at its peak.

    ``npy`` is (trajectories, converted) for an NPY body: the count its header declares
    (exact; 0 for a body the route refuses before decoding it), and whether it must be
    converted to C-order native float64. Otherwise the body is costed as JSON, by its
    ``numbers`` (counted in the body once it is in; before that, as many as the bytes allow
    at 4 a number), of which at most ``max_json_trajectories`` trajectories can be answered.

    The body is held throughout, and twice while it is read (its chunks and the joined
    bytes); then comes the largest of the decoding (JSON: Python floats in lists), the
    scoring (the array, the scores, the out-of-domain fallback) and the answer. ``shape`` is
    the (T, C) of the route's model, ``per_step_numbers`` its outputs' numbers per step.
    """
    values = shape[0] * shape[1]
    per_step = _per_step(shape, per_step_numbers)
    scores = math.ceil(per_step * _SCORES)
    if npy is not None:
        n, converted = npy
        array = values * 8 if converted else 0
        decoding = 0
    else:
        if numbers is None:
            numbers = math.ceil(body_bytes / _MIN_BYTES_PER_NUMBER)
        n = math.ceil(numbers / values)
        if max_json_trajectories is not None:
            n = min(n, max_json_trajectories)
        array, decoding = values * 8, numbers * _PER_NUMBER
    scoring = n * (array + scores + math.ceil(per_step * _FALLBACK))
    answering = n * (array + scores + answer_bytes(output, shape, per_step_numbers))
    return _FIXED + body_bytes + max(body_bytes, decoding, scoring, answering)


def answer_bytes(output: Output, shape: tuple[int, int] = SPEC_SHAPE, per_step_numbers: int = SPEC_NUMBERS_PER_STEP) -> int:
    """One trajectory's answer as ``output``, for a model of ``shape`` (T, C) whose outputs
    have ``per_step_numbers`` numbers a step."""
    return math.ceil(_per_step(shape, per_step_numbers) * _OUTPUT[output])


def _per_step(shape: tuple[int, int], per_step_numbers: int) -> float:
    """The per-step terms of a model of ``shape`` against SPEC's, which they are calibrated on."""
    return shape[0] / SPEC_STUDY.n_steps * per_step_numbers / SPEC_NUMBERS_PER_STEP


def npy_header(prefix: bytes) -> tuple[int, tuple[int, ...], np.dtype[Any], bool] | None:
    """(header length, shape, dtype, Fortran order) from the start of an NPY body; None while
    ``prefix`` is too short to hold the header, or when it is no NPY header (the route will
    say why)."""
    stream = io.BytesIO(prefix)
    try:
        shape, fortran, dtype = read_npy_header(stream)
    except Exception:  # too short so far, or malformed: numpy raises ValueError and others
        return None
    return stream.tell(), shape, dtype, fortran


def _npy_trajectories(shape: tuple[int, ...], dtype: np.dtype[Any], expected: tuple[int, int]) -> int:
    """The trajectories an NPY header declares that the batch routes will decode (0 for an
    array they refuse on its header: not of the ``expected`` (T, C), or of another dtype)."""
    if (
        len(shape) != 3
        or shape[1:] != expected
        or dtype.kind != "f"
        or dtype.itemsize not in (4, 8)
    ):
        return 0
    return shape[0]


@dataclass(frozen=True)
class BodyCost:
    """A body's estimated cost; for a chunked body, also what is known of its size."""

    cost: int
    what: str  # for the 413: what the cost is for
    body_limit: int | None = None  # chunked NPY: the bytes its header promises, at most
    recost: Callable[[int, int], int] | None = None  # JSON: the cost from (its bytes, its numbers)


def body_cost(
    media: str | None,
    declared: int | None,
    prefix: bytes | None,
    *,
    output: Output,
    max_body_bytes: int,
    max_json_trajectories: int,
    shape: tuple[int, int] = SPEC_SHAPE,
    per_step_numbers: int = SPEC_NUMBERS_PER_STEP,
) -> BodyCost:
    """The estimate for a body of ``media`` type and ``declared`` length (None: chunked, of
    unknown length), whose first bytes are ``prefix`` (what has arrived of it, at least its
    NPY header when it is NPY). A JSON body is costed for as many numbers as its size allows
    (a chunked one as the largest allowed), and ``recost`` gives its estimate once it is in
    and its numbers have been counted. ``prefix`` None: nothing has been read
    yet (the client waits for "100 Continue"), and an NPY body is taken to be what
    ``numpy.save`` writes, C-order native float64, until its header says otherwise.
    ``shape`` is the (T, C) of the model the route serves, ``per_step_numbers`` its outputs'
    numbers per step."""
    size = declared if declared is not None else max_body_bytes
    values = shape[0] * shape[1]
    if media == NPY:
        n, dtype, limit, converted = 0, np.dtype(np.float64), None, False
        header = npy_header(prefix) if prefix is not None else None
        if prefix is None:
            n = max(0, size - _NPY_HEADER) // (values * 8)
        elif header is not None:
            length, array_shape, dtype, fortran = header
            if declared is None:  # the header says how long the body is
                size = limit = length + math.prod(array_shape) * dtype.itemsize
            data = max(0, size - length) // (values * dtype.itemsize)
            n = min(_npy_trajectories(array_shape, dtype, shape), data)
            converted = fortran or dtype != np.float64  # np.float64 is the native byte order
        what = f"{n:,} {dtype.name} trajectories from NPY, answered as {output}"
        cost = estimate(size, output=output, npy=(n, converted), shape=shape, per_step_numbers=per_step_numbers)
        return BodyCost(cost, what, body_limit=limit)

    def json_cost(size: int, numbers: int | None = None) -> int:
        return estimate(
            size,
            output=output,
            numbers=numbers,
            max_json_trajectories=max_json_trajectories,
            shape=shape,
            per_step_numbers=per_step_numbers,
        )

    what = f"a JSON body of {size:,} bytes, answered as {output}"
    return BodyCost(json_cost(size), what, recost=json_cost)


# (the body's first bytes, None before any has arrived; its Content-Length) → its estimate
BodyCoster = Callable[[bytes | None, int | None], BodyCost]
