"""API keys and scopes: every route of the app's router, walked, is 401 without a key and 403
with a key lacking its scope (a route added without a scope fails here); the keys file's
bad input; rotation; the key's name (never the key) in the logs and the metrics."""

from __future__ import annotations

import hmac
import json
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.routing import APIRoute, iter_route_contexts
from starlette.routing import Mount, Route

from app.api import auth
from app.api.deps import required_scope
from app.api.main import create_app
from app.api.settings import Settings
from app.scoring import ServedModel

from . import fake
from .conftest import MakeClient
from .helpers import TestClient, assert_problem, bearer, nominal, write_keys

# Every route of the app and the scope it needs; None: open to all (probes).
EXPECTED: dict[tuple[str, str], auth.Scope | None] = {
    ("POST", "/v1/predict"): "infer",
    ("POST", "/v1/predict/batch"): "infer",
    ("POST", "/v1/models/{name}/predict"): "infer",
    ("POST", "/v1/models/{name}/predict/batch"): "infer",
    ("POST", "/v2/models/{name}/infer"): "infer",
    ("POST", "/v2/models/{name}/versions/{version}/infer"): "infer",
    ("POST", "/v1/reliability"): "analyze",
    ("POST", "/v1/models/{name}/reliability"): "analyze",
    ("GET", "/v1/model"): "read",
    ("GET", "/v1/schema"): "read",
    ("GET", "/v1/models"): "read",
    ("GET", "/v1/models/{name}"): "read",
    ("GET", "/v1/models/{name}/schema"): "read",
    ("GET", "/v2"): "read",
    ("POST", "/v2/repository/index"): "read",
    ("GET", "/v2/models/{name}"): "read",
    ("GET", "/v2/models/{name}/versions/{version}"): "read",
    ("GET", "/openapi.json"): "read",
    ("GET", "/docs"): "read",
    ("GET", "/docs/oauth2-redirect"): "read",
    ("GET", "/redoc"): "read",
    ("GET", "/static-offline-docs"): "read",  # the documents' scripts and styles
    ("GET", "/metrics"): "metrics",
    ("POST", "/admin/reload"): "admin",
    ("GET", "/admin/models/{name}/manifest"): "admin",
    ("POST", "/v2/repository/models/{name}/load"): "admin",
    ("POST", "/v2/repository/models/{name}/unload"): "admin",
    ("GET", "/v2/health/live"): None,
    ("GET", "/v2/health/ready"): None,
    ("GET", "/v2/models/{name}/ready"): None,
    ("GET", "/v2/models/{name}/versions/{version}/ready"): None,
}
DOCS = {key for key in EXPECTED if key[1].startswith(("/openapi.json", "/docs", "/redoc", "/static-offline-docs"))}


def walk(app: FastAPI) -> dict[tuple[str, str], auth.Scope | None]:
    """Every (method, path) the app's router serves (included routers flattened), with the
    scope it was registered with."""
    found: dict[tuple[str, str], auth.Scope | None] = {}
    for context in iter_route_contexts(app.routes):
        route = context.route
        if isinstance(route, Mount):
            found["GET", route.path] = required_scope(route)
        elif isinstance(route, APIRoute | Route):
            for method in context.methods or ():
                if method != "HEAD":  # Starlette's own twin of each GET
                    found[method, str(context.path)] = required_scope(route)
        else:
            raise AssertionError(f"a route of an unknown kind: {route!r}")
    return found


def concrete(path: str) -> str:
    if path == "/static-offline-docs":
        return path + "/swagger-ui.css"
    return path.replace("{name}", fake.NAME).replace("{version}", "fake-1")


@pytest.fixture(scope="module")
def keys_file(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, str]]:
    """Keys "all" (every scope), "none" (no scope), and "no-<scope>": every scope but one."""
    scopes: dict[str, list[str]] = {"all": list(auth.SCOPES), "none": []}
    scopes |= {f"no-{s}": [t for t in auth.SCOPES if t != s] for s in auth.SCOPES}
    path = tmp_path_factory.mktemp("keys") / "keys.json"
    return path, write_keys(path, scopes)


@pytest.fixture
def keyed(make_client: MakeClient, keys_file: tuple[Path, dict[str, str]]) -> Iterator[tuple[TestClient, dict[str, str]]]:
    path, keys = keys_file
    with make_client(api_keys_file=path) as client:
        yield client, keys


def assert_auth_problem(response: Any, status: int, path: str) -> dict[str, Any]:
    """problem+json with ``status`` and a bearer challenge; under /v2 with OIP's ``error`` too."""
    assert response.status_code == status, (path, response.status_code, response.text[:300])
    assert response.headers["content-type"] == "application/problem+json"
    assert response.headers["www-authenticate"].startswith('Bearer realm="atgp"')
    body: dict[str, Any] = response.json()
    extra = {"error"} if path.startswith("/v2") else set()
    assert set(body) == {"type", "title", "status", "detail", "instance", "errors"} | extra
    assert body["status"] == status and body["detail"]
    if extra:
        assert body["error"] == body["detail"]
    return body


def test_every_route_has_the_scope_the_table_gives(make_client: MakeClient, keys_file: tuple[Path, dict[str, str]]) -> None:
    with make_client(api_keys_file=keys_file[0]) as client:
        assert walk(client.app) == EXPECTED  # type: ignore[arg-type]


def test_every_route_refuses_a_caller_without_its_scope(keyed: tuple[TestClient, dict[str, str]]) -> None:
    """Walked from the router: no key → 401, a key lacking the route's scope (or any) → 403,
    a key lacking any other scope → neither; open routes never refuse."""
    client, keys = keyed
    for (method, template), scope in walk(client.app).items():  # type: ignore[arg-type]
        path = concrete(template)

        def call(key: str | None, path: str = path, method: str = method) -> Any:
            return client.request(method, path, headers=bearer(key) if key else {})

        if scope is None:
            for key in (None, keys["none"]):
                assert call(key).status_code not in (401, 403), (method, path)
            continue
        body = assert_auth_problem(call(None), 401, path)
        assert "Authorization: Bearer" in body["detail"]
        assert_auth_problem(call("not-a-key"), 401, path)
        for name in ("none", f"no-{scope}"):
            response = call(keys[name])
            problem = assert_auth_problem(response, 403, path)
            assert f'scope="{scope}"' in response.headers["www-authenticate"], path
            assert repr(scope) in problem["detail"] and repr(name) in problem["detail"]
        for other in auth.SCOPES:
            if other != scope:
                assert call(keys[f"no-{other}"]).status_code not in (401, 403), (method, path, other)


def test_public_docs_opens_the_documents_and_nothing_else(
    make_client: MakeClient, keys_file: tuple[Path, dict[str, str]]
) -> None:
    with make_client(api_keys_file=keys_file[0], public_docs=True) as client:
        walked = walk(client.app)  # type: ignore[arg-type]
        assert walked == {key: None if key in DOCS else scope for key, scope in EXPECTED.items()}
        for method, template in DOCS:
            assert client.request(method, concrete(template)).status_code == 200, template
        assert client.get("/v1/model").status_code == 401


@pytest.mark.parametrize(
    "header",
    ["", "Bearer", "Bearer ", "Basic dXNlcjpwYXNz", "Token abc", "bearer"],
)
def test_what_is_not_a_bearer_key_is_401_without_invalid_token(keyed: tuple[TestClient, dict[str, str]], header: str) -> None:
    client, _ = keyed
    response = client.get("/v1/models", headers={"Authorization": header})
    assert_auth_problem(response, 401, "/v1/models")
    assert "invalid_token" not in response.headers["www-authenticate"]


def test_the_scheme_is_case_insensitive_and_a_key_opens_its_scopes(keyed: tuple[TestClient, dict[str, str]]) -> None:
    client, keys = keyed
    response = client.post("/v1/predict", json={"dh": nominal()}, headers={"Authorization": f"bEaReR {keys['all']}"})
    assert response.status_code == 200
    assert client.get("/v1/model", headers=bearer(keys["no-infer"])).status_code == 200
    assert_problem(client.post("/v1/predict", json={"dh": nominal()}, headers=bearer(keys["no-infer"])), 403)


def test_without_keys_everything_is_open(client: TestClient) -> None:
    """No keys file (the loopback default): the README's commands work as they always did."""
    assert client.post("/v1/predict", json={"dh": nominal()}).status_code == 200
    assert client.get("/metrics").status_code == 200
    assert client.post("/admin/reload").status_code == 200
    assert "securitySchemes" not in client.get("/openapi.json").json()["components"]


def test_the_document_declares_the_bearer_scheme_and_each_scope(keyed: tuple[TestClient, dict[str, str]]) -> None:
    client, keys = keyed
    document = client.get("/openapi.json", headers=bearer(keys["all"])).json()
    assert document["components"]["securitySchemes"]["APIKey"] == {
        "type": "http",
        "scheme": "bearer",
        "description": document["components"]["securitySchemes"]["APIKey"]["description"],
    }
    paths = document["paths"]
    assert paths["/v1/predict"]["post"]["security"] == [{"APIKey": ["infer"]}]
    assert paths[f"/v1/models/{fake.NAME}/reliability"]["post"]["security"] == [{"APIKey": ["analyze"]}]
    assert paths["/admin/reload"]["post"]["security"] == [{"APIKey": ["admin"]}]
    assert paths["/v2/health/ready"]["get"]["security"] == []
    assert {"401", "403"} <= set(paths["/v1/predict/batch"]["post"]["responses"])
    assert "401" not in paths["/v2/health/live"]["get"]["responses"]


# -- the keys file ------------------------------------------------------------------------------
def _keys(path: Path, document: Any) -> Path:
    path.write_text(document if isinstance(document, str) else json.dumps(document))
    return path


GOOD = {"name": "mes", "sha256": auth.hash_key("k"), "scopes": ["infer"]}


@pytest.mark.parametrize(
    ("document", "where"),
    [
        ("{not json", "not JSON"),
        ([], "the document: Input should be a valid dictionary"),
        ({"key": []}, "keys: Field required"),
        ({"keys": [{**GOOD, "sha256": "abc"}]}, "keys[0].sha256: not 64 hex digits"),
        ({"keys": [{**GOOD, "sha256": "z" * 64}]}, "keys[0].sha256: not 64 hex digits"),
        ({"keys": [GOOD, {**GOOD, "name": "b", "scopes": ["infer", "write"]}]}, "keys[1].scopes[1]: unknown scope 'write'"),
        ({"keys": [{**GOOD, "name": "a b"}]}, "keys[0].name:"),
        ({"keys": [{k: v for k, v in GOOD.items() if k != "scopes"}]}, "keys[0].scopes: Field required"),
        ({"keys": [{**GOOD, "scope": ["infer"]}]}, "keys[0].scope: Extra inputs are not permitted"),
        ({"keys": [GOOD, {**GOOD, "sha256": auth.hash_key("j")}]}, "keys[1].name: 'mes' is given twice"),
        ({"keys": [GOOD, {**GOOD, "name": "b"}]}, "keys[1].sha256: the same key as an earlier entry"),
    ],
)
def test_a_bad_keys_file_is_refused_in_one_line_naming_the_file_and_the_field(
    tmp_path: Path, document: Any, where: str
) -> None:
    path = _keys(tmp_path / "keys.json", document)
    with pytest.raises(auth.KeysFileError) as info:
        auth.read_keys(path)
    message = str(info.value)
    assert message.startswith(f"API keys file {path}: ") and where in message, message
    assert "\n" not in message
    with pytest.raises(auth.KeysFileError):  # nothing is served with it
        create_app(Settings(store=tmp_path, api_keys_file=path), fake.serving(fake.served_model()))


def test_a_missing_keys_file_is_refused(tmp_path: Path) -> None:
    with pytest.raises(auth.KeysFileError, match=r"API keys file .*absent\.json: cannot be read \(No such file"):
        auth.KeyRing(tmp_path / "absent.json")


def test_every_key_is_compared_whichever_matches(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The time of a check does not depend on which key matched: each is compared, in constant time."""
    names = [f"k{i}" for i in range(5)]
    keys = write_keys(tmp_path / "keys.json", {name: ["read"] for name in names})
    ring = auth.KeyRing(tmp_path / "keys.json")
    calls: list[tuple[bytes, bytes]] = []
    real = hmac.compare_digest
    monkeypatch.setattr(hmac, "compare_digest", lambda a, b: calls.append((a, b)) or real(a, b))
    for name in (names[0], names[-1]):
        calls.clear()
        assert ring.authenticate(f"Bearer {keys[name]}").name == name
        assert len(calls) == len(names)
    calls.clear()
    with pytest.raises(auth.Unauthenticated):
        ring.authenticate("Bearer nope")
    assert len(calls) == len(names)


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_the_ring_follows_its_file_and_keeps_the_old_keys_over_a_bad_one(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "keys.json"
    old = write_keys(path, {"mes": ["infer"]})
    clock = Clock()
    ring = auth.KeyRing(path, clock)
    new_path = tmp_path / "new.json"
    new = write_keys(new_path, {"mes": ["infer"], "scada": ["read"]})
    new_path.replace(path)  # moved into place, as docs/deploy.md says
    assert ring.authenticate(f"Bearer {old['mes']}").name == "mes"  # not looked at within a second
    clock.now = 1.5
    assert ring.authenticate(f"Bearer {new['scada']}").name == "scada"
    with pytest.raises(auth.Unauthenticated):
        ring.authenticate(f"Bearer {old['mes']}")  # revoked
    path.write_text('{"keys": [{"name": "x", "sha256": "12", "scopes": []}]}')
    clock.now = 3.0
    with caplog.at_level(logging.ERROR, "atgp.auth"):
        assert ring.authenticate(f"Bearer {new['scada']}").name == "scada"  # the keys in force stay
    (record,) = [r for r in caplog.records if r.name == "atgp.auth" and r.levelno == logging.ERROR]
    assert "keys[0].sha256: not 64 hex digits" in record.__dict__["error"]
    assert ring.reload("signal") is False  # SIGHUP's path: the same
    assert ring.authenticate(f"Bearer {new['mes']}").name == "mes"


def test_admin_reload_reads_the_keys_file(make_client: MakeClient, tmp_path: Path) -> None:
    path = tmp_path / "keys.json"
    keys = write_keys(path, {"ops": ["admin", "read"]})
    with make_client(api_keys_file=path) as client:
        written = write_keys(tmp_path / "next.json", {"ops": ["admin", "read"], "mes": ["infer"]})
        (tmp_path / "next.json").replace(path)
        assert client.post("/admin/reload", headers=bearer(keys["ops"])).status_code == 200
        assert client.post("/v1/predict", json={"dh": nominal()}, headers=bearer(written["mes"])).status_code == 200
        path.write_text("{")
        body = assert_problem(client.post("/admin/reload", headers=bearer(written["ops"])), 503)
        assert "keys.json cannot be used" in body["detail"]
        assert client.get("/v1/models", headers=bearer(written["ops"])).status_code == 200  # kept


def test_logs_and_metrics_name_the_key_and_never_show_it(
    make_client: MakeClient, tmp_path: Path, caplog: pytest.LogCaptureFixture, served_model: ServedModel
) -> None:
    keys = write_keys(tmp_path / "keys.json", {"mes": ["infer", "metrics"], "scada": ["read"]})
    with make_client(api_keys_file=tmp_path / "keys.json") as client, caplog.at_level(logging.INFO, "atgp.access"):
        client.post("/v1/predict", json={"dh": nominal()}, headers=bearer(keys["mes"]))
        client.post("/v1/predict", json={"dh": nominal()}, headers=bearer(keys["scada"]))  # 403
        client.get("/v1/model")  # 401
        metrics = client.get("/metrics", headers=bearer(keys["mes"])).text
    lines = [(r.__dict__["route"], r.__dict__["status"], r.__dict__["key"]) for r in caplog.records if r.name == "atgp.access"]
    assert lines[:3] == [("/v1/predict", 200, "mes"), ("/v1/predict", 403, "scada"), ("/v1/model", 401, "none")]
    assert 'atgp_http_requests_by_key_total{key="mes",status="200"} 1.0' in metrics
    assert 'atgp_http_requests_by_key_total{key="scada",status="403"} 1.0' in metrics
    assert 'atgp_http_requests_by_key_total{key="none",status="401"} 1.0' in metrics
    text = caplog.text + metrics
    assert all(key not in text for key in keys.values())


def test_trusted_hosts_refuse_another_host_with_a_problem(make_client: MakeClient) -> None:
    with make_client(trusted_hosts=("atgp.cell.local", "*.plant.example")) as client:
        assert client.get("/v2/health/live", headers={"Host": "atgp.cell.local"}).status_code == 200
        assert client.get("/v2/health/live", headers={"Host": "a.plant.example:8000"}).status_code == 200
        response = client.get("/v1/models", headers={"Host": "evil.example"})
        body = assert_problem(response, 400, ["header", "host"])
        assert client.get("/v2/health/live", headers={"Host": "evil.example"}).json()["error"]  # OIP's shape
        assert "'evil.example'" in body["detail"] and "ATGP_TRUSTED_HOSTS" in body["detail"]
