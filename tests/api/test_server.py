"""serve(): settings exported to the workers; and a real server process, SIGHUP included."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from pydantic import SecretStr

from app.api import server
from app.api.settings import Settings
from app.api.workers import DIR_ENV

from .helpers import nominal

ROOT = Path(__file__).resolve().parents[2]


def test_serve_exports_the_settings_and_runs_the_factory(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    calls: list[tuple[tuple[Any, ...], dict[str, Any]]] = []
    monkeypatch.setattr("uvicorn.run", lambda *a, **kw: calls.append((a, kw)))
    monkeypatch.setattr(os, "environ", dict(os.environ))  # serve() writes to it
    settings = Settings(store=tmp_path, port=9001, log_level="warning", admin_token=SecretStr("t"))
    os.environ["ATGP_MODEL"] = "stale"  # a leftover must not override the settings
    server.serve(settings)
    ((args, kwargs),) = calls
    assert args == ("app.api.main:create_app",)
    assert kwargs["factory"] is True and kwargs["access_log"] is False
    assert (kwargs["host"], kwargs["port"], kwargs["workers"], kwargs["log_level"]) == (
        "127.0.0.1",
        9001,
        1,
        "warning",
    )
    assert os.environ["ATGP_STORE"] == str(tmp_path) and os.environ["ATGP_WORKERS"] == "1"
    assert os.environ["ATGP_ADMIN_TOKEN"] == "t" and "ATGP_MODEL" not in os.environ
    assert Settings().port == 9001  # what a worker would read


def test_several_workers_share_a_directory_for_the_reloads(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    seen: list[tuple[Any, Path, bool]] = []

    def supervise(config: Any, directory: Path) -> None:
        seen.append((config, directory, directory.is_dir()))

    monkeypatch.setattr(server, "supervise", supervise)
    monkeypatch.setattr(os, "environ", dict(os.environ))
    server.serve(Settings(store=tmp_path, port=9001, workers=3))
    ((config, directory, existed),) = seen
    assert (config.workers, config.port, config.factory) == (3, 9001, True)
    assert existed and os.environ[DIR_ENV] == str(directory)  # what the workers read
    assert not directory.exists()  # removed when the server exits


def test_main_reports_bad_settings_in_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ATGP_PORT", "http")
    with pytest.raises(SystemExit) as exit_info:
        server.main()
    assert str(exit_info.value).startswith("invalid settings: ATGP_PORT:")


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


@pytest.fixture
def live_server(tmp_path: Path) -> Iterator[tuple[str, subprocess.Popen[bytes], Path]]:
    port = _free_port()
    log = tmp_path / "stderr.log"
    env = {
        **{k: v for k, v in os.environ.items() if not k.startswith("ATGP_")},
        "PYTHONPATH": str(ROOT),
        "ATGP_STORE": str(tmp_path),
        "ATGP_PORT": str(port),
    }
    # The service on tests.api.fake's model: no trained bundle needed.
    command = "from app.api import server, settings; server.serve(settings.Settings(), 'tests.api.fake:create_app')"
    with log.open("wb") as stderr:
        process = subprocess.Popen([sys.executable, "-c", command], cwd=ROOT, env=env, stderr=stderr)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 20
        while True:
            assert process.poll() is None, log.read_text()
            try:
                if httpx.get(base + "/v2/health/ready", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, log.read_text()
            time.sleep(0.05)
        yield base, process, log
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
            try:
                process.wait(10)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


def _version(base: str) -> str:
    version: str = httpx.get(base + "/v1/model").json()["version"]
    return version


@pytest.mark.slow
def test_a_real_server_serves_reloads_on_sighup_and_stops(
    live_server: tuple[str, subprocess.Popen[bytes], Path],
) -> None:
    base, process, log = live_server
    with httpx.Client(base_url=base, timeout=5) as client:
        response = client.post("/v1/predict", json={"dh": nominal()}, headers={"X-Request-ID": "e2e-1"})
        assert response.status_code == 200 and response.headers["x-request-id"] == "e2e-1"
        before = _version(base)
        process.send_signal(signal.SIGHUP)
        deadline = time.monotonic() + 10
        while _version(base) == before:
            assert time.monotonic() < deadline, "SIGHUP did not reload"
            time.sleep(0.05)
        assert process.poll() is None
        after = client.post("/v1/predict", json={"dh": nominal()})
        assert after.status_code == 200 and after.json()["model"]["version"] == _version(base) != before
        assert (
            client.post("/v1/predict", content=b"{", headers={"Content-Type": "application/json"}).status_code
            == 400
        )
        ready = client.get("/v2/health/ready").json()
        assert ready["last_reload"] == {**ready["last_reload"], "ok": True, "trigger": "signal"}
    process.send_signal(signal.SIGINT)
    process.wait(10)
    lines = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    access = [entry for entry in lines if entry["logger"] == "atgp.access"]
    assert any(entry["request_id"] == "e2e-1" and entry["route"] == "/v1/predict" for entry in access)
    assert any(entry["logger"] == "atgp.runtime" and entry.get("trigger") == "signal" for entry in lines)
    assert not any(entry["logger"] == "uvicorn.access" for entry in lines)
