"""/v1/models and /v1/models/{name}/…: every served model by name, each checked by its own
study (the default model's routes are tests/api/routes/test_v1.py; bad input of every class on
every route, tests/robustness/test_bad_input.py)."""

from __future__ import annotations

import io
import json
from typing import Any

import numpy as np
import pytest

from app.domain.study import SPEC_STUDY
from app.domain.study_io import io_schema
from app.scoring import ServedModel, outputs_of, score

from .. import fake
from ..conftest import MakeClient
from ..helpers import TestClient, assert_problem

OUTPUTS = outputs_of(SPEC_STUDY)  # the outputs of a study without an orientation tolerance


def npy(array: np.ndarray[Any, Any]) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=False)
    return buffer.getvalue()


def batch(model: ServedModel, n: int) -> np.ndarray[Any, Any]:
    """``n`` trajectories of the model's study, a little off its nominal one."""
    rng = np.random.default_rng(3)
    return model.study.nominal_dh() + rng.normal(0, 0.05, (n, model.study.n_steps, model.study.n_columns))


def test_the_list_names_every_model_its_study_and_shape_and_the_default(client: TestClient) -> None:
    body = client.get("/v1/models").json()
    assert body == {
        "default": fake.NAME,
        "models": [
            {"name": fake.NAME, "version": "fake-1", "state": "READY", "reason": "", "default": True,
             "study": "ur5-paper", "shape": [10, 15]},
            {"name": fake.OTHER, "version": "fake-1", "state": "READY", "reason": "", "default": False,
             "study": fake.OTHER_STUDY.name, "shape": [8, 15]},
        ],
        "workers": None,  # one process
    }  # fmt: skip


def test_a_failed_model_is_listed_with_its_reason(make_client: MakeClient, served_model: ServedModel) -> None:
    def load(name: str, version: str | None) -> ServedModel:
        if name == fake.OTHER:
            raise RuntimeError("no such bundle")
        return served_model

    with make_client(fake.Source(load, [fake.NAME, fake.OTHER])) as client:
        (other,) = [m for m in client.get("/v1/models").json()["models"] if m["name"] == fake.OTHER]
        assert other == {
            "name": fake.OTHER, "version": None, "state": "UNAVAILABLE",
            "reason": "RuntimeError: no such bundle", "default": False, "study": None, "shape": None,
        }  # fmt: skip
        problem = assert_problem(client.post(f"/v1/models/{fake.OTHER}/predict", json={"dh": []}), 503)
        assert "no such bundle" in problem["detail"]


@pytest.mark.parametrize("name", [fake.NAME, fake.OTHER])
def test_the_manifest_and_schema_are_the_model_s(client: TestClient, name: str) -> None:
    study = fake.served_model().study if name == fake.NAME else fake.OTHER_STUDY
    manifest = client.get(f"/v1/models/{name}").json()
    assert (manifest["name"], manifest["study"]["name"]) == (name, study.name)
    assert manifest["schema"] == json.loads(json.dumps(io_schema(study)))
    schema = client.get(f"/v1/models/{name}/schema").json()
    assert schema["model"] == {"name": name, "version": "fake-1"} and schema["study"] == study.name
    assert schema["input"]["shape"] == [study.n_steps, study.n_columns]
    assert [c["name"] for c in schema["input"]["columns"]] == list(study.columns)
    assert [o["name"] for o in schema["outputs"]] == [o.name for o in OUTPUTS]


def test_the_default_routes_are_the_default_model_s(client: TestClient) -> None:
    assert client.get("/v1/model").json() == client.get(f"/v1/models/{fake.NAME}").json()
    assert client.get("/v1/schema").json() == client.get(f"/v1/models/{fake.NAME}/schema").json()


@pytest.mark.parametrize(
    "path", ["/v1/models/nope", "/v1/models/nope/schema", "/v1/models/nope/predict", "/v1/models/nope/predict/batch"]
)
def test_an_unknown_name_is_404_naming_the_served_ones(client: TestClient, path: str) -> None:
    response = client.get(path) if not path.endswith("predict") and "batch" not in path else client.post(path, json={})
    problem = assert_problem(response, 404, ["path", "name"])
    assert fake.NAME in problem["detail"] and fake.OTHER in problem["detail"]


def test_one_trajectory_of_another_study_equals_score(client: TestClient, other_model: ServedModel) -> None:
    dh = batch(other_model, 1)[0]
    body = client.post(f"/v1/models/{fake.OTHER}/predict", json={"dh": dh.tolist()}).json()
    expected = score(other_model, dh[None])
    assert body["model"] == {"name": fake.OTHER, "version": "fake-1"}
    assert body["tolerance_mm"] == other_model.study.tolerance_mm
    for output in OUTPUTS:
        np.testing.assert_array_equal(np.asarray(body[output.name]), getattr(expected, output.name)[0])


def test_a_batch_of_another_study_in_json_npy_and_npz(client: TestClient, other_model: ServedModel) -> None:
    dh = batch(other_model, 5)
    expected = score(other_model, dh)
    path = f"/v1/models/{fake.OTHER}/predict/batch"
    as_json = client.post(path, json={"dh": dh.tolist()}).json()
    assert as_json["summary"] == expected.summary.as_dict()
    np.testing.assert_array_equal(np.asarray(as_json["mean_mm"]), expected.mean_mm)
    as_npz = client.post(
        path, content=npy(dh), headers={"Content-Type": "application/x-npy", "Accept": "application/x-npz"}
    )
    with np.load(io.BytesIO(as_npz.content)) as npz:
        for output in OUTPUTS:
            np.testing.assert_array_equal(npz[output.name], getattr(expected, output.name))
        assert npz["nominal_mm"].shape == (8, 3)


@pytest.mark.parametrize("route", ["predict", "predict/batch"])
def test_another_model_s_shape_names_the_expected_one_the_study_and_the_model_it_fits(
    client: TestClient, served_model: ServedModel, route: str
) -> None:
    dh = served_model.study.nominal_dh().tolist()
    body = {"dh": dh if route == "predict" else [dh]}
    problem = assert_problem(client.post(f"/v1/models/{fake.OTHER}/{route}", json=body), 422, ["body", "dh"])
    (error,) = problem["errors"]
    assert "10 × 15 matrices" in error["msg"] and "8 steps × 15 columns" in error["msg"]
    assert f"study {fake.OTHER_STUDY.name}" in error["msg"] and f"/v1/models/{fake.NAME}/" in error["msg"]


def test_bounds_errors_name_the_study_s_columns(client: TestClient, other_model: ServedModel) -> None:
    """The UR10e's a2 and a3 are negative: a positive a2 is out of its bounds, at [i, t, j]."""
    dh = batch(other_model, 2)
    a2 = other_model.study.columns.index("a2")
    dh[1, 4, a2] = 612.7
    problem = assert_problem(
        client.post(f"/v1/models/{fake.OTHER}/predict/batch", json={"dh": dh.tolist()}), 422, ["body", "dh", 1, 4, a2]
    )
    assert "a2" in problem["errors"][0]["msg"]
    npy_problem = assert_problem(
        client.post(
            f"/v1/models/{fake.OTHER}/predict/batch", content=npy(dh), headers={"Content-Type": "application/x-npy"}
        ),
        422,
        ["body", 1, 4, a2],
    )
    assert "a2" in npy_problem["errors"][0]["msg"]


def test_the_admission_costs_a_batch_by_the_named_model_s_shape(
    make_client: MakeClient, other_model: ServedModel
) -> None:
    """An NPY body of the UR10e's 8 × 15 is 3,000 trajectories to its route, and none (it is
    refused on its header) to the default model's."""
    body = npy(batch(other_model, 3000))
    headers = {"Content-Type": "application/x-npy"}
    with make_client(memory_budget_mb=4) as client:
        named = assert_problem(client.post(f"/v1/models/{fake.OTHER}/predict/batch", content=body, headers=headers), 413)
        assert "3,000 float64 trajectories" in named["detail"]
        default = assert_problem(client.post("/v1/predict/batch", content=body, headers=headers), 413)
        assert "(0 float64 trajectories" in default["detail"]
