"""The service's fast paths give what the plain ones gave: JSON bodies, JSON and NPZ out, NPY in."""

from __future__ import annotations

import gc
import io
import json
import zipfile
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.api import arrays
from app.api.body import parse_json
from app.api.errors import ApiProblem
from app.api.schemas import BatchRequest, PredictRequest
from app.domain.kinematics import nominal_dh

from .helpers import perturbed

# Above the size where dh_from_json tries its fast path.
N_FAST = 16


def _model_path(model: type[PredictRequest] | type[BatchRequest], body: bytes) -> Any:
    """What the model's own validation makes of a body: (array, tolerance) or the problem."""
    try:
        request = parse_json(model, body)
    except ApiProblem as exc:
        return ("problem", exc.status, exc.errors)
    dh = np.asarray(request.dh, dtype=np.float64)
    return (dh[None] if model is PredictRequest else dh), request.tolerance_mm


def _served(model: type[PredictRequest] | type[BatchRequest], body: bytes) -> Any:
    try:
        return arrays.dh_from_json(model, body)
    except ApiProblem as exc:
        return ("problem", exc.status, exc.errors)


def _same(a: Any, b: Any) -> bool:
    if isinstance(a[0], str) or isinstance(b[0], str):  # a problem
        return bool(a == b)
    return bool(np.array_equal(a[0], b[0]) and a[0].dtype == b[0].dtype and a[1] == b[1])


def test_a_valid_batch_takes_the_fast_path_with_the_same_values() -> None:
    body = json.dumps({"dh": perturbed(N_FAST).tolist(), "tolerance_mm": 1.25}).encode()
    assert len(body) > arrays._FAST_JSON_BYTES
    fast = arrays._fast_dh_json(body, single=False)
    assert fast is not None
    assert _same(fast, _model_path(BatchRequest, body))


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(1, 24),
    seed=st.integers(0, 2**32 - 1),
    ints=st.booleans(),
    tolerance=st.one_of(st.none(), st.floats(1e-3, 1e3), st.integers(1, 100)),
    indent=st.sampled_from([None, 1]),
)
def test_fast_and_model_paths_agree_on_valid_bodies(
    n: int, seed: int, ints: bool, tolerance: float | None, indent: int | None
) -> None:
    dh: list[Any] = perturbed(n, seed=seed % 1000).tolist()
    if ints:  # JSON integers are numbers too
        dh[0][0] = [round(v) for v in dh[0][0]]
    payload: dict[str, Any] = {"dh": dh}
    if tolerance is not None:
        payload["tolerance_mm"] = tolerance
    body = json.dumps(payload, indent=indent).encode()
    assert _same(_served(BatchRequest, body), _model_path(BatchRequest, body))


def _big(**changes: Any) -> dict[str, Any]:
    return {"dh": perturbed(N_FAST).tolist(), **changes}


def _with(path: tuple[int, int, int], value: Any) -> dict[str, Any]:
    payload = _big()
    i, t, j = path
    payload["dh"][i][t][j] = value
    return payload


BAD_BODIES: dict[str, bytes] = {
    "boolean": json.dumps(_with((3, 2, 1), True)).encode(),
    "false": json.dumps(_with((3, 2, 1), False)).encode(),
    "null": json.dumps(_with((0, 0, 0), None)).encode(),
    "string": json.dumps(_with((5, 9, 14), "90")).encode(),
    "nested object": json.dumps(_with((1, 1, 1), {"x": 1})).encode(),
    "NaN literal": json.dumps(_with((2, 3, 4), float("nan"))).encode(),
    "Infinity literal": json.dumps(_with((2, 3, 4), float("inf"))).encode(),
    "overflowing number": json.dumps(_big()).encode().replace(b"90.0", b"1e400", 1),
    "huge integer": json.dumps(_with((0, 1, 2), 10**400)).encode(),
    "short row": json.dumps({"dh": [*_big()["dh"][:-1], [row[:-1] for row in _big()["dh"][0]]]}).encode(),
    "ragged": json.dumps({"dh": [*_big()["dh"], [[1.0] * 15] * 9]}).encode(),
    "flat": json.dumps({"dh": [1.5] * 15 * 10 * N_FAST * 2}).encode(),
    "empty": json.dumps({"dh": [], "pad": "x" * 20_000}).encode(),
    "unknown key": json.dumps(_big(extra=1)).encode(),
    "zero tolerance": json.dumps(_big(tolerance_mm=0)).encode(),
    "negative tolerance": json.dumps(_big(tolerance_mm=-1.0)).encode(),
    "huge tolerance": json.dumps(_big(tolerance_mm=1e300)).encode(),
    "string tolerance": json.dumps(_big(tolerance_mm="1")).encode(),
    "boolean tolerance": json.dumps(_big(tolerance_mm=True)).encode(),
    "null tolerance": json.dumps(_big(tolerance_mm=None)).encode(),
    "not an object": json.dumps(_big()["dh"]).encode(),
    "not JSON": json.dumps(_big()).encode()[:-1],
    "escaped key": json.dumps(_big()).encode().replace(b'"dh"', b'"\\u0064h"', 1),
}


@pytest.mark.parametrize("name", list(BAD_BODIES))
def test_anything_doubtful_is_left_to_the_model(name: str) -> None:
    body = BAD_BODIES[name]
    assert len(body) > arrays._FAST_JSON_BYTES
    assert arrays._fast_dh_json(body, single=False) is None  # "null tolerance" is valid, but has a "u"
    assert _same(_served(BatchRequest, body), _model_path(BatchRequest, body))


def test_single_trajectories_agree_with_the_model() -> None:
    for payload in ({"dh": nominal_dh().tolist()}, {"dh": nominal_dh().tolist(), "tolerance_mm": 2}):
        body = json.dumps(payload).encode()
        assert _same(_served(PredictRequest, body), _model_path(PredictRequest, body))
    padded = json.dumps({"dh": nominal_dh().tolist()}, indent=200).encode()  # past the size cut
    assert len(padded) > arrays._FAST_JSON_BYTES
    assert arrays._fast_dh_json(padded, single=True) is not None
    assert _same(_served(PredictRequest, padded), _model_path(PredictRequest, padded))
    batch = json.dumps({"dh": [nominal_dh().tolist()]}, indent=200).encode()
    assert _same(_served(PredictRequest, batch), _model_path(PredictRequest, batch))


def test_json_bytes_is_json_and_refuses_non_finite_numbers() -> None:
    obj = {"a": [0.1, 1e-05, 1e22, -0.0, 5e-324, 123456789.123], "b": True, "c": None, "µ": "≤ 1"}
    assert json.loads(arrays.json_bytes(obj)) == obj
    for bad in (float("nan"), float("inf"), -float("inf")):
        with pytest.raises(ValueError):
            arrays.json_bytes({"x": [1.0, bad]})
    # Names that only look like non-finite numbers go through json.dumps, which accepts them.
    named = {"model": {"name": "NaN-Infinity", "version": "I"}, "x": 1.5}
    assert json.loads(arrays.json_bytes(named)) == named
    with pytest.raises(TypeError):  # what json.dumps says to types it cannot write
        arrays.json_bytes({"x": np.int64(1)})


def _savez(values: dict[str, np.ndarray]) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, allow_pickle=False, **values)
    return buffer.getvalue()


def _assert_same_npz(a: bytes, b: bytes) -> None:
    with np.load(io.BytesIO(a), allow_pickle=False) as x, np.load(io.BytesIO(b), allow_pickle=False) as y:
        assert sorted(x.files) == sorted(y.files)
        for name in x.files:
            assert x[name].dtype == y[name].dtype and x[name].shape == y[name].shape
            np.testing.assert_array_equal(x[name], y[name])


def test_npz_reads_back_as_savez_writes() -> None:
    rng = np.random.default_rng(0)
    values = {
        "mean_mm": rng.normal(size=(7, 10, 3)),
        "pass": rng.random((7, 10)) > 0.5,
        "empty": np.zeros((0, 10)),
        "fortran": np.asfortranarray(rng.normal(size=(4, 5))),
        "header": np.frombuffer(b'{"a": 1}', dtype=np.uint8),
    }
    written = bytes(arrays.npz(values))
    with zipfile.ZipFile(io.BytesIO(written)) as archive:
        assert archive.testzip() is None  # every CRC-32 checks
        assert [i.filename for i in archive.infolist()] == [f"{k}.npy" for k in values]
    _assert_same_npz(written, _savez(values))


def test_npz_leaves_zip64_sizes_to_savez(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(arrays, "_ZIP32", 1000)
    values = {"x": np.arange(1000.0)}
    _assert_same_npz(bytes(arrays.npz(values)), _savez(values))


@pytest.mark.parametrize("dtype", ["<f8", ">f8", "<f4", ">f4"])
@pytest.mark.parametrize("fortran", [False, True])
def test_npy_bodies_decode_as_np_load(dtype: str, fortran: bool) -> None:
    dh = perturbed(5).astype(dtype)
    if fortran:
        dh = np.asfortranarray(dh)
    buffer = io.BytesIO()
    np.save(buffer, dh)
    decoded = arrays.dh_from_npy(buffer.getvalue(), 10)
    assert decoded.dtype == np.float64 and decoded.flags.c_contiguous
    np.testing.assert_array_equal(decoded, np.load(io.BytesIO(buffer.getvalue())).astype(np.float64))


def test_bounds_in_blocks_flag_the_same_entries() -> None:
    dh = np.repeat(nominal_dh()[None], 2000, axis=0)  # 20,000 rows: several blocks
    arrays.check_dh(dh, ["body"])
    dh[1999, 9, 14] = 400.0
    dh[1500, 0, 6] = np.nan
    with pytest.raises(ApiProblem) as info:
        arrays.check_dh(dh, ["body"])
    assert [e["loc"] for e in info.value.errors] == [["body", 1500, 0, 6], ["body", 1999, 9, 14]]


def test_gc_pauses_nest_and_restore_the_collector() -> None:
    assert gc.isenabled()
    with arrays.gc_paused():
        with arrays.gc_paused():
            assert not gc.isenabled()
        assert not gc.isenabled()
    assert gc.isenabled()
    with arrays.gc_paused(False):
        assert gc.isenabled()
    gc.disable()
    try:
        with arrays.gc_paused():
            pass
        assert not gc.isenabled()  # it was off before: it stays off
    finally:
        gc.enable()
