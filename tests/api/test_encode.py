"""Scores to bodies: every output of the table, in JSON and NPZ, and JSON that refuses NaN."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from app.api import encode
from app.domain.study import SPEC_STUDY
from app.scoring import outputs_of, score

from . import fake
from .helpers import catalog, perturbed

OUTPUTS = outputs_of(SPEC_STUDY)  # the outputs of a study without an orientation tolerance

CATALOG = catalog(fake.served_model(), fake.other_model())


@pytest.mark.parametrize("name", [fake.NAME, fake.OTHER])
def test_the_bodies_hold_every_output_of_the_table_in_its_shape(name: str) -> None:
    loaded = CATALOG.models[name]
    study = loaded.model.study
    dh = np.repeat(study.nominal_dh()[None], 3, axis=0)
    scores = score(loaded.model, dh)
    single = encode.result_body(loaded, scores, single=True)
    batch = encode.batch_body(loaded, scores)
    assert list(single) == ["model", "tolerance_mm", "nominal_mm", *(o.name for o in OUTPUTS)]
    assert set(batch) == {*single, "summary"}
    for output in OUTPUTS:
        assert np.shape(batch[output.name]) == output.shape(3, study.n_steps)
        assert np.shape(single[output.name]) == output.shape(1, study.n_steps)[1:]
    with np.load(io.BytesIO(encode.npz_body(loaded, scores)), allow_pickle=False) as npz:
        assert npz.files == [o.name for o in OUTPUTS] + ["nominal_mm", "header"]
        for output in OUTPUTS:
            assert npz[output.name].dtype == output.numpy_dtype
            np.testing.assert_array_equal(npz[output.name], getattr(scores, output.name))
        header = json.loads(npz["header"].tobytes())
        assert header == encode.summary_body(loaded, scores)


def test_json_bytes_is_json_and_refuses_non_finite_numbers() -> None:
    obj = {"a": [0.1, 1e-05, 1e22, -0.0, 5e-324, 123456789.123], "b": True, "c": None, "µ": "≤ 1"}
    assert json.loads(encode.json_bytes(obj)) == obj
    for bad in (float("nan"), float("inf"), -float("inf")):
        with pytest.raises(ValueError):
            encode.json_bytes({"x": [1.0, bad]})
    # Names that only look like non-finite numbers go through json.dumps, which accepts them.
    named = {"model": {"name": "NaN-Infinity", "version": "I"}, "x": 1.5}
    assert json.loads(encode.json_bytes(named)) == named
    with pytest.raises(TypeError):  # what json.dumps says to types it cannot write
        encode.json_bytes({"x": np.int64(1)})


def test_the_json_is_the_scores_to_the_last_bit() -> None:
    loaded = CATALOG.models[fake.NAME]
    dh = perturbed(5)
    scores = score(loaded.model, dh)
    body = json.loads(encode.json_bytes(encode.batch_body(loaded, scores)))
    for output in OUTPUTS:
        np.testing.assert_array_equal(np.asarray(body[output.name]), getattr(scores, output.name))
