"""serve(): settings exported to the workers; and a real server process, SIGHUP included."""

from __future__ import annotations

import json
import os
import signal
import socket
import ssl
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest

from app.api import server
from app.api.settings import Settings
from app.api.workers import DIR_ENV
from app.errors import BadFile, BadInput

from .helpers import bearer, nominal, write_keys

ROOT = Path(__file__).resolve().parents[2]


def test_serve_exports_the_settings_and_runs_the_factory(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    calls: list[tuple[tuple[Any, ...], dict[str, Any]]] = []
    monkeypatch.setattr("uvicorn.run", lambda *a, **kw: calls.append((a, kw)))
    monkeypatch.setattr(os, "environ", dict(os.environ))  # serve() writes to it
    settings = Settings(store=tmp_path, port=9001, log_level="warning", public_docs=True, limit_concurrency=500)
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
    assert kwargs["limit_concurrency"] == 500 and kwargs["ssl_certfile"] is None  # uvicorn's own cap and TLS
    assert os.environ["ATGP_PUBLIC_DOCS"] == "True" and "ATGP_MODEL" not in os.environ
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


@contextmanager
def running(
    tmp_path: Path, factory: str = "tests.api.fake:create_app", verify: Any = True, **env: str
) -> Iterator[tuple[str, subprocess.Popen[bytes], Path]]:
    """serve() in a process of its own on ``factory`` (tests.api.fake's model: no trained bundle
    needed) with ``ATGP_*`` = ``env``; yields its base URL (https with a certificate), the
    process and its log, once ready."""
    port = _free_port()
    log = tmp_path / "stderr.log"
    environment = {
        **{k: v for k, v in os.environ.items() if not k.startswith("ATGP_")},
        "PYTHONPATH": str(ROOT),
        "ATGP_STORE": str(tmp_path),
        "ATGP_PORT": str(port),
        **{f"ATGP_{k.upper()}": v for k, v in env.items()},
    }
    command = f"from app.api import server, settings; server.serve(settings.Settings(), {factory!r})"
    with log.open("wb") as stderr:
        process = subprocess.Popen([sys.executable, "-c", command], cwd=ROOT, env=environment, stderr=stderr)
    base = f"{'https' if 'ssl_certfile' in env else 'http'}://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            assert process.poll() is None, log.read_text()
            try:
                if httpx.get(base + "/v2/health/ready", timeout=1, verify=verify).status_code == 200:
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


@pytest.fixture
def live_server(tmp_path: Path) -> Iterator[tuple[str, subprocess.Popen[bytes], Path]]:
    with running(tmp_path) as served:
        yield served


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


# -- secure by default: who may serve what -----------------------------------------------------
@pytest.mark.parametrize("host", ["127.0.0.1", "127.0.0.9", "::1", "localhost", "[::1]"])
def test_a_loopback_host_serves_without_keys(host: str, tmp_path: Path) -> None:
    server.check_serving(Settings(store=tmp_path, host=host))


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "10.0.3.7", "atgp.cell.local", ""])
def test_another_host_needs_keys_or_says_it_is_open_on_purpose(host: str, tmp_path: Path) -> None:
    with pytest.raises(BadInput, match="without API keys") as info:
        server.check_serving(Settings(store=tmp_path, host=host))
    assert "\n" not in str(info.value)
    server.check_serving(Settings(store=tmp_path, host=host, insecure_no_auth=True))
    write_keys(tmp_path / "keys.json", {"mes": ["infer"]})
    server.check_serving(Settings(store=tmp_path, host=host, api_keys_file=tmp_path / "keys.json"))


def test_main_refuses_in_one_line(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("ATGP_HOST", "0.0.0.0")
    monkeypatch.setenv("ATGP_STORE", str(tmp_path))
    with pytest.raises(SystemExit) as exit_info:
        server.main()
    assert str(exit_info.value).startswith("atgp server: error: refusing to serve 0.0.0.0:8000 without API keys")


def test_tls_files_that_cannot_be_loaded_are_refused(tmp_path: Path) -> None:
    (tmp_path / "cert.pem").write_text("not a certificate")
    with pytest.raises(BadFile, match=r"TLS certificate or key .*cert\.pem: cannot be loaded"):
        server.check_serving(Settings(store=tmp_path, ssl_certfile=tmp_path / "cert.pem"))
    with pytest.raises(BadFile, match=r"absent\.pem"):
        server.check_serving(Settings(store=tmp_path, ssl_certfile=tmp_path / "absent.pem"))


def make_certificate(directory: Path) -> tuple[Path, Path]:
    """A self-signed certificate for 127.0.0.1 and localhost, and its key (PEM files)."""
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "atgp test")])
    now = datetime.datetime.now(datetime.UTC)
    certificate = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(
            x509.SubjectAlternativeName([x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
            critical=False,
        )
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(key, hashes.SHA256())
    )
    cert_file, key_file = directory / "cert.pem", directory / "key.pem"
    cert_file.write_bytes(certificate.public_bytes(serialization.Encoding.PEM))
    key_file.write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )
    return cert_file, key_file


@pytest.mark.slow
def test_tls_with_a_real_client_and_a_certificate_made_here(tmp_path: Path) -> None:
    cert, key = make_certificate(tmp_path)
    keys = write_keys(tmp_path / "keys.json", {"mes": ["infer"]})
    trust = ssl.create_default_context(cafile=str(cert))
    env = {"ssl_certfile": str(cert), "ssl_keyfile": str(key), "api_keys_file": str(tmp_path / "keys.json")}
    with running(tmp_path, verify=trust, **env) as (base, _, _):
        assert base.startswith("https://")
        with httpx.Client(base_url=base, verify=trust, timeout=10) as client:
            response = client.post("/v1/predict", json={"dh": nominal()}, headers=bearer(keys["mes"]))
            assert response.status_code == 200 and response.json()["model"]["name"] == "ur5-atgp"
            assert client.post("/v1/predict", json={"dh": nominal()}).status_code == 401
        with pytest.raises(httpx.ConnectError, match="CERTIFICATE_VERIFY_FAILED"):
            httpx.get(base + "/v2/health/live", timeout=5)  # the system's trust store does not know it
        with pytest.raises(httpx.TransportError):
            httpx.get(base.replace("https", "http") + "/v2/health/live", timeout=5)  # no plain HTTP


@pytest.mark.slow
def test_a_new_keys_file_reaches_every_worker_within_seconds(tmp_path: Path) -> None:
    """Rotation without a restart, across worker processes: the file is moved into place."""
    path = tmp_path / "keys.json"
    old = write_keys(path, {"mes": ["infer", "read"]})
    with running(tmp_path, workers="2", api_keys_file=str(path)) as (base, _, log):
        for _ in range(10):
            assert httpx.get(base + "/v1/models", headers=bearer(old["mes"]), timeout=10).status_code == 200
        new = write_keys(tmp_path / "next.json", {"mes": ["infer", "read"]})
        (tmp_path / "next.json").replace(path)
        time.sleep(1.2)  # each worker looks at the file at most once a second
        seen = set()
        for _ in range(40):  # fresh connections: the workers take them in turn
            seen.add(httpx.get(base + "/v1/models", headers=bearer(new["mes"]), timeout=10).status_code)
            seen.add(httpx.get(base + "/v1/models", headers=bearer(old["mes"]), timeout=10).status_code)
        assert seen == {200, 401}
        for _ in range(40):
            assert httpx.get(base + "/v1/models", headers=bearer(new["mes"]), timeout=10).status_code == 200
            assert httpx.get(base + "/v1/models", headers=bearer(old["mes"]), timeout=10).status_code == 401
        lines = [json.loads(line) for line in log.read_text().splitlines() if line.startswith("{")]
        reloaded = [e for e in lines if e["msg"] == "API keys loaded" and e.get("trigger") == "file changed"]
        assert len(reloaded) == 2, reloaded  # one per worker
