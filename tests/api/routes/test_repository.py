"""The repository extension's load and unload over REST (one process; every worker:
tests/api/test_workers.py and tests/api/test_clients.py)."""

from __future__ import annotations

from typing import Any

import pytest

from app.scoring import ServedModel

from .. import fake
from ..conftest import MakeClient
from ..fake import NAME, OTHER
from ..helpers import ADMIN_TOKEN, nominal

AUTH = {"Authorization": f"Bearer {ADMIN_TOKEN}"}


def load(name: str) -> str:
    return f"/v2/repository/models/{name}/load"


def unload(name: str) -> str:
    return f"/v2/repository/models/{name}/unload"


def index(client: Any) -> dict[str, dict[str, Any]]:
    return {e["name"]: e for e in client.post("/v2/repository/index").json()}


def counting(*extra: str) -> fake.Source:
    """Every load a new version (v1, v2, ...) of each name; ``extra`` loadable beyond the plan."""
    counts: dict[str, int] = {}

    def loader(name: str, version: str | None) -> ServedModel:
        counts[name] = counts.get(name, 0) + 1
        study = fake.OTHER_STUDY if name != NAME else fake.served_model().study
        return fake.served_model(f"v{counts[name]}", name, study)

    source = fake.Source(loader, [NAME, OTHER])
    source.also = extra
    return source


def test_unload_then_load_again(make_client: MakeClient) -> None:
    with make_client(source=counting()) as client:
        response = client.post(unload(OTHER), headers=AUTH, json={"parameters": {"unload_dependents": False}})
        assert response.status_code == 200, response.text
        body = response.json()
        assert (body["name"], body["state"], body["reason"]) == (OTHER, "UNAVAILABLE", "unloaded")
        assert body["workers"] == {"generation": 1, "workers": 1, "switched": 1, "failed": [], "late": []}
        assert client.get(f"/v2/models/{OTHER}/ready").status_code == 503
        assert index(client)[OTHER]["state"] == "UNAVAILABLE"
        assert client.post("/v2/repository/index", json={"ready": True}).json()[0]["name"] == NAME
        # a reload of everything leaves it unloaded; the others move on
        assert client.post("/admin/reload", headers=AUTH).status_code == 200
        assert index(client)[OTHER]["reason"] == "unloaded" and index(client)[NAME]["version"] == "v2"
        response = client.post(load(OTHER), headers=AUTH)  # no body, as curl sends it
        assert response.status_code == 200, response.text
        assert response.json()["state"] == "READY" and response.json()["version"] == "v2"
        assert client.get(f"/v2/models/{OTHER}/ready").status_code == 200
        assert index(client)[NAME]["version"] == "v2"  # a load is of its name alone


def test_load_reloads_one_name_and_can_serve_a_name_beyond_the_plan(make_client: MakeClient) -> None:
    with make_client(source=counting("extra")) as client:
        assert client.post(load(NAME), headers=AUTH, json={}).json()["version"] == "v2"
        assert index(client)[OTHER]["version"] == "v1"
        assert client.get(f"/v2/models/{NAME}/versions/v2/ready").status_code == 200
        assert client.post("/v1/predict", json={"dh": nominal()}).json()["model"]["version"] == "v2"
        assert "extra" not in index(client)
        assert client.post(load("extra"), headers=AUTH).json()["state"] == "READY"
        assert index(client)["extra"]["version"] == "v1"
        assert client.post(load("nope"), headers=AUTH).json() == {"error": "the store has no bundle 'nope'"}


def test_a_failed_load_leaves_the_served_version_serving(make_client: MakeClient) -> None:
    steps = iter(["v1", RuntimeError("bundle is corrupt")])

    def loader(name: str, version: str | None) -> ServedModel:
        step = next(steps)
        if isinstance(step, Exception):
            raise step
        return fake.served_model(step)

    with make_client(source=fake.Source(loader, [NAME])) as client:
        response = client.post(load(NAME), headers=AUTH)
        assert response.status_code == 503
        assert "bundle is corrupt" in response.json()["error"] and "serving ur5-atgp v1" in response.json()["error"]
        assert client.post("/v1/predict", json={"dh": nominal()}).json()["model"]["version"] == "v1"
        assert index(client)[NAME]["reason"].startswith("reload failed, still serving")


@pytest.mark.parametrize(
    ("path", "body", "status", "fragment"),
    [
        (load("nope"), None, 400, "the store has no bundle 'nope'"),
        (unload("nope"), None, 400, "model 'nope' is not served"),
        (unload(NAME), None, 400, "is the default model"),
        (load(OTHER), {"parameters": {"config": "{}"}}, 400, "parameters.config"),
        (unload(OTHER), {"parameters": {"unload_dependents": "no"}}, 400, "unload_dependents"),
        (load(OTHER), {"nope": 1}, 400, "nope"),
    ],
)
def test_bad_loads_and_unloads_are_400_and_change_nothing(
    make_client: MakeClient, path: str, body: Any, status: int, fragment: str
) -> None:
    with make_client(source=counting()) as client:
        before = index(client)
        response = client.post(path, headers=AUTH, json=body)
        assert response.status_code == status and fragment in response.json()["error"], response.text
        assert index(client) == before


def test_load_and_unload_need_the_admin_scope(make_client: MakeClient) -> None:
    with make_client() as client:
        assert client.post(unload(OTHER)).status_code == 401
        assert client.post(unload(OTHER), headers={"Authorization": "Bearer wrong"}).status_code == 403
    with make_client(admin_token=None) as client:
        response = client.post(load(OTHER), headers=AUTH)
        assert response.status_code == 403 and "ATGP_ADMIN_TOKEN" in response.json()["error"]
        assert client.get(f"/v2/models/{OTHER}/ready").status_code == 200
