"""Request bodies to DH arrays: the study's check with the client's locations, the JSON fast
path against the request models, NPY decoding, and a body sent to a model of another study."""

from __future__ import annotations

import io
import json
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.api import decode
from app.api.body import parse_json
from app.api.errors import ApiProblem
from app.api.runtime import Catalog, Loaded
from app.api.schemas import Options, request_models
from app.domain.kinematics import COLUMNS
from app.domain.study import SPEC_STUDY

from . import fake
from .helpers import catalog, perturbed

CATALOG = catalog(fake.served_model(), fake.other_model())
SPEC = CATALOG.models[fake.NAME]
OTHER = CATALOG.models[fake.OTHER]
SINGLE, BATCH = request_models(10, 15)


def _errors(loaded: Loaded, dh: Any, layout: decode.Layout = "batch") -> list[dict[str, Any]]:
    with pytest.raises(ApiProblem) as info:
        decode.check_dh(loaded, np.asarray(dh, dtype=np.float64), ["body"], layout)
    assert info.value.status == 422
    return info.value.errors


# -- the study's check, addressed as the client wrote it ----------------------------------
def test_valid_arrays_pass() -> None:
    decode.check_dh(SPEC, np.stack([SPEC_STUDY.nominal_dh()] * 3), ["body"])
    decode.check_dh(OTHER, OTHER.model.study.nominal_dh()[None], ["body"])


def test_locations_follow_the_layout() -> None:
    dh = np.stack([SPEC_STUDY.nominal_dh()] * 2)
    dh[1, 2, 3] = np.inf
    assert [e["loc"] for e in _errors(SPEC, dh)] == [["body", 1, 2, 3]]
    assert [e["loc"] for e in _errors(SPEC, dh, "flat")] == [["body", 150 + 2 * 15 + 3]]
    assert [e["loc"] for e in _errors(SPEC, dh[1:], "single")] == [["body", 2, 3]]


def test_reports_are_capped() -> None:
    errors = _errors(SPEC, np.full((10, 10, 15), np.nan))
    assert len(errors) == 20 and all("finite" in str(e["msg"]) for e in errors)


def test_bounds_are_the_study_s_per_column() -> None:
    dh = SPEC_STUDY.nominal_dh()[None].copy()
    dh[0, 0, COLUMNS.index("theta6")] = -360.0  # allowed
    dh[0, 1, COLUMNS.index("alpha4")] = -360.0001
    dh[0, 2, COLUMNS.index("a3")] = 0.0
    dh[0, 3, COLUMNS.index("d6")] = 10_000.0  # allowed
    errors = _errors(SPEC, dh)
    assert [e["loc"][1:] for e in errors] == [[0, 1, COLUMNS.index("alpha4")], [0, 2, COLUMNS.index("a3")]]
    assert errors[0]["msg"] == "alpha4 = -360 deg is outside [-360, 360] deg"
    assert errors[1]["msg"] == "a3 = 0 mm is outside (0, 10000] mm"


def test_the_sign_rule_of_a_negative_length() -> None:
    """The UR10e publishes a2 and a3 negative: they accept only negative values."""
    study = OTHER.model.study
    dh = study.nominal_dh()[None].copy()
    j = study.columns.index("a2")
    dh[0, 4, j] = 612.7
    (error,) = _errors(OTHER, dh)
    assert error["loc"] == ["body", 0, 4, j] and error["msg"] == "a2 = 612.7 mm is outside [-10000, 0) mm"


def test_bounds_in_blocks_flag_the_same_entries() -> None:
    dh = np.repeat(SPEC_STUDY.nominal_dh()[None], 2000, axis=0)  # 20,000 rows: several blocks
    decode.check_dh(SPEC, dh, ["body"])
    dh[1999, 9, 14] = 400.0
    dh[1500, 0, 6] = np.nan
    assert [e["loc"] for e in _errors(SPEC, dh)] == [["body", 1500, 0, 6], ["body", 1999, 9, 14]]


# -- JSON: the fast path and the request models agree ---------------------------------------
def _model_path(body: bytes, single: bool) -> Any:
    """What the study's request model makes of a body: (array, tolerance) or the problem."""
    try:
        request = parse_json(SINGLE if single else BATCH, body)
    except ApiProblem as exc:
        return ("problem", exc.status, [e["loc"] for e in exc.errors])
    dh = np.asarray(request.dh, dtype=np.float64)  # type: ignore[attr-defined]
    return (dh[None] if single else dh), request.tolerance_mm


def _served(body: bytes, single: bool, loaded: Loaded = SPEC, served: Catalog = CATALOG) -> Any:
    try:
        return decode.dh_from_json(loaded, served, body, single=single)
    except ApiProblem as exc:
        return ("problem", exc.status, [e["loc"] for e in exc.errors])


def _same(a: Any, b: Any) -> bool:
    if isinstance(a[0], str) or isinstance(b[0], str):  # a problem
        return bool(a == b)
    return bool(np.array_equal(a[0], b[0]) and a[0].dtype == b[0].dtype and a[1] == b[1])


def test_the_byte_test_finds_every_boolean_and_nothing_a_valid_body_holds() -> None:
    """The fast path's one assumption: a body without the bytes "true" and "false" holds no
    boolean, and a valid body's keys and numbers never spell them."""
    assert decode.may_hold_booleans(b'{"dh": [[1.0, true]]}')
    assert decode.may_hold_booleans(b'{"dh": [[false, 1.0]]}')
    assert decode.may_hold_booleans(b'{"dh": [[1.0]], "true": 1}')  # conservative: a key
    assert not decode.may_hold_booleans(b'{"dh": [[1.0, null]]}')  # null: numpy makes objects
    fields = {*SINGLE.model_fields, *BATCH.model_fields, *Options.model_fields}
    assert not any("true" in f or "false" in f for f in fields)
    valid = json.dumps({"dh": perturbed(20).tolist(), "tolerance_mm": 1.25e-3}).encode()
    assert not decode.may_hold_booleans(valid)
    assert np.array([[1.0, True]]).dtype == np.float64  # why it matters: numpy takes True for 1.0


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(1, 24),
    seed=st.integers(0, 999),
    ints=st.booleans(),
    tolerance=st.one_of(st.none(), st.floats(1e-3, 1e3), st.integers(1, 100)),
    indent=st.sampled_from([None, 1]),
)
def test_the_fast_and_model_paths_agree_on_valid_bodies(
    n: int, seed: int, ints: bool, tolerance: float | None, indent: int | None
) -> None:
    dh: list[Any] = perturbed(n, seed=seed).tolist()
    if ints:  # JSON integers are numbers too
        dh[0][0] = [round(v) for v in dh[0][0]]
    payload: dict[str, Any] = {"dh": dh}
    if tolerance is not None:
        payload["tolerance_mm"] = tolerance
    body = json.dumps(payload, indent=indent).encode()
    assert decode._fast_json(body, single=False) is not None
    assert _same(_served(body, False), _model_path(body, False))
    one = json.dumps({**payload, "dh": dh[0]}, indent=indent).encode()
    assert _same(_served(one, True), _model_path(one, True))


def _big(**changes: Any) -> dict[str, Any]:
    return {"dh": perturbed(16).tolist(), **changes}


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
    "flat": json.dumps({"dh": [1.5] * 15 * 10 * 16 * 2}).encode(),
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
def test_anything_doubtful_gets_what_the_model_says(name: str) -> None:
    body = BAD_BODIES[name]
    assert _same(_served(body, False), _model_path(body, False))


def test_single_trajectories_agree_with_the_model() -> None:
    for payload in ({"dh": SPEC_STUDY.nominal_dh().tolist()}, {"dh": SPEC_STUDY.nominal_dh().tolist(), "tolerance_mm": 2}):
        body = json.dumps(payload).encode()
        assert _same(_served(body, True), _model_path(body, True))
    batch = json.dumps({"dh": [SPEC_STUDY.nominal_dh().tolist()]}, indent=200).encode()
    assert _same(_served(batch, True), _model_path(batch, True))


# -- a body of another study's shape ---------------------------------------------------------
def test_a_body_of_another_served_model_s_shape_says_which() -> None:
    body = json.dumps({"dh": [OTHER.model.study.nominal_dh().tolist()]}).encode()
    problem = _served(body, False)
    assert problem == ("problem", 422, [["body", "dh"]])
    with pytest.raises(ApiProblem) as info:
        decode.dh_from_json(SPEC, CATALOG, body, single=False)
    (error,) = info.value.errors
    assert error["type"] == "shape"
    assert "8 × 15 matrices" in error["msg"] and "model ur5-atgp expects 10 steps × 15 columns" in error["msg"]
    assert "study ur5-paper" in error["msg"] and "that is the shape of model ur10e-place" in error["msg"]
    with pytest.raises(ApiProblem) as info:  # the reverse, on the other model
        decode.dh_from_json(OTHER, CATALOG, json.dumps({"dh": SPEC_STUDY.nominal_dh().tolist()}).encode(), single=True)
    assert "that is the shape of model ur5-atgp" in info.value.errors[0]["msg"]


def test_a_shape_no_model_serves_names_only_the_expected_one() -> None:
    with pytest.raises(ApiProblem) as info:
        decode.dh_from_json(SPEC, CATALOG, json.dumps({"dh": [[1.0] * 15] * 9}).encode(), single=True)
    assert "expects 10 steps" in info.value.detail and "that is the shape" not in info.value.detail


# -- NPY --------------------------------------------------------------------------------------
def _npy(array: np.ndarray[Any, Any]) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


@pytest.mark.parametrize("dtype", ["<f8", ">f8", "<f4", ">f4"])
@pytest.mark.parametrize("fortran", [False, True])
def test_npy_bodies_decode_as_np_load(dtype: str, fortran: bool) -> None:
    dh = perturbed(5).astype(dtype)
    if fortran:
        dh = np.asfortranarray(dh)
    body = _npy(dh)
    decoded = decode.dh_from_npy(SPEC, CATALOG, body, 10)
    assert decoded.dtype == np.float64 and decoded.flags.c_contiguous
    np.testing.assert_array_equal(decoded, np.load(io.BytesIO(body)).astype(np.float64))


def test_an_npy_file_of_another_study_s_shape_says_so() -> None:
    with pytest.raises(ApiProblem) as info:
        decode.dh_from_npy(OTHER, CATALOG, _npy(perturbed(2)), 10)
    (error,) = info.value.errors
    assert error["loc"] == ["body", "shape"] and "that is the shape of model ur5-atgp" in error["msg"]


def test_an_npy_shape_of_booleans_is_malformed(bool_shape_npy: bytes) -> None:
    with pytest.raises(ApiProblem) as info:
        decode.dh_from_npy(SPEC, CATALOG, bool_shape_npy, 10)
    assert info.value.status == 400 and "must hold integers" in info.value.detail
