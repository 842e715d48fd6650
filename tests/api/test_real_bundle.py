"""The service on trained bundles of two studies, through the store: every route of every
model serves exactly what :func:`app.scoring.score` computes for the same inputs."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from app.api.main import create_app
from app.api.settings import Settings
from app.bundles.load import load_served_model
from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import sample_dh
from app.scoring import outputs_of, score

from .helpers import TestClient

OUTPUTS = outputs_of(SPEC_STUDY)  # the outputs of a study without an orientation tolerance


@pytest.mark.parametrize(("name", "prefix"), [("default", "/v1"), ("default", "/v1/models/default"), ("ur10e-place", "/v1/models/ur10e-place")])
def test_served_values_equal_score_on_trained_bundles(two_study_store: Path, name: str, prefix: str) -> None:
    model = load_served_model(two_study_store, name)
    dh = sample_dh(64, 11, model.study)
    expected = score(model, dh, 1.0)
    with TestClient(create_app(Settings(store=two_study_store))) as client:
        manifest = client.get(f"{prefix}/model" if prefix == "/v1" else prefix).json()
        assert (manifest["name"], manifest["version"]) == (model.name, model.version)
        assert manifest["study"] == model.study.to_dict()

        for i in (0, 5):  # the single path, bit for bit
            single = client.post(f"{prefix}/predict", json={"dh": dh[i].tolist(), "tolerance_mm": 1.0}).json()
            one = score(model, dh[i : i + 1], 1.0)
            for output in OUTPUTS:
                np.testing.assert_array_equal(np.asarray(single[output.name]), getattr(one, output.name)[0])

        batch = client.post(f"{prefix}/predict/batch", json={"dh": dh.tolist(), "tolerance_mm": 1.0}).json()
        for output in OUTPUTS:
            np.testing.assert_array_equal(np.asarray(batch[output.name]), getattr(expected, output.name))
        assert batch["summary"] == expected.summary.as_dict()

        buffer = io.BytesIO()
        np.save(buffer, dh.astype(">f8"))
        npz = client.post(
            f"{prefix}/predict/batch?tolerance_mm=1.0",
            content=buffer.getvalue(),
            headers={"Content-Type": "application/x-npy", "Accept": "application/x-npz"},
        )
        with np.load(io.BytesIO(npz.content)) as arrays:
            for output in OUTPUTS:
                np.testing.assert_array_equal(arrays[output.name], getattr(expected, output.name))

        infer = client.post(
            f"/v2/models/{model.name}/infer",
            json={
                "inputs": [{"name": "dh", "shape": list(dh.shape), "datatype": "FP64", "data": dh.ravel().tolist()}],
                "parameters": {"tolerance_mm": 1.0},
                "outputs": [{"name": "p_fail"}],
            },
        ).json()
        np.testing.assert_array_equal(np.reshape(infer["outputs"][0]["data"], dh.shape[:2]), expected.p_fail)
