"""The service on a real trained bundle, through the default loader (``app.bundle``):
every route serves exactly what :func:`app.scoring.score` computes for the same inputs."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from app.api.main import create_app
from app.api.settings import Settings
from app.bundle import load_served_model
from app.scoring import score

from .helpers import TestClient, perturbed


def test_served_values_equal_score_on_a_trained_bundle(default_store: Path) -> None:
    model = load_served_model(default_store)
    dh = perturbed(64, seed=11)
    expected = score(model, dh, 1.0)
    with TestClient(create_app(Settings(store=default_store))) as client:
        manifest = client.get("/v1/model").json()
        assert (manifest["name"], manifest["version"]) == (model.name, model.version)

        single = client.post("/v1/predict", json={"dh": dh[5].tolist(), "tolerance_mm": 1.0}).json()
        np.testing.assert_allclose(single["mean_mm"], expected.mean_mm[5], rtol=0, atol=1e-9)
        np.testing.assert_allclose(single["std_mm"], expected.std_mm[5], rtol=0, atol=1e-9)
        np.testing.assert_allclose(single["p_fail"], expected.p_fail[5], rtol=0, atol=1e-9)
        assert single["pass"] == expected.step_pass[5].tolist()

        batch = client.post("/v1/predict/batch", json={"dh": dh.tolist(), "tolerance_mm": 1.0}).json()
        for field, want in [
            ("mean_mm", expected.mean_mm),
            ("std_mm", expected.std_mm),
            ("p_fail", expected.p_fail),
        ]:
            np.testing.assert_allclose(batch[field], want, rtol=0, atol=1e-9)
        assert batch["pass"] == expected.step_pass.tolist()
        assert batch["out_of_domain"] == expected.out_of_domain.tolist()
        assert batch["summary"] == expected.summary.as_dict()

        buffer = io.BytesIO()
        np.save(buffer, dh.astype(">f8"))
        npz = client.post(
            "/v1/predict/batch?tolerance_mm=1.0",
            content=buffer.getvalue(),
            headers={"Content-Type": "application/x-npy", "Accept": "application/x-npz"},
        )
        with np.load(io.BytesIO(npz.content)) as arrays:
            np.testing.assert_allclose(arrays["mean_mm"], expected.mean_mm, rtol=0, atol=1e-9)
            np.testing.assert_array_equal(arrays["pass"], expected.step_pass)

        infer = client.post(
            f"/v2/models/{model.name}/infer",
            json={
                "inputs": [
                    {"name": "dh", "shape": list(dh.shape), "datatype": "FP64", "data": dh.ravel().tolist()}
                ],
                "parameters": {"tolerance_mm": 1.0},
                "outputs": [{"name": "p_fail"}],
            },
        ).json()
        np.testing.assert_allclose(
            np.reshape(infer["outputs"][0]["data"], (64, 10)), expected.p_fail, atol=1e-9
        )
