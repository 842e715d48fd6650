"""docs/deploy/nginx.conf as it stands, in front of a real service: normal requests (with
their API key) pass, a client that trickles its request head is cut by nginx within its
client_header_timeout, while the same client straight to uvicorn stays connected."""

from __future__ import annotations

import os
import re
import socket
import ssl
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from app.api.main import create_app
from app.api.settings import Settings

from api import fake
from api.helpers import bearer, nominal, write_keys
from api.test_docs import live
from api.test_server import make_certificate

CONFIG = Path(__file__).resolve().parents[1] / "docs" / "deploy" / "nginx.conf"
HEADER_TIMEOUT_S = float(re.search(r"client_header_timeout (\d+)s;", CONFIG.read_text()).group(1))  # type: ignore[union-attr]


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def proxy_config(upstream: int, listen: int, cert: Path, key: Path) -> str:
    """The example with its ports and certificate paths replaced, nothing else."""
    text = CONFIG.read_text()
    for old, new in (
        ("server 127.0.0.1:8000;", f"server 127.0.0.1:{upstream};"),
        ("listen 8443 ssl;", f"listen 127.0.0.1:{listen} ssl;"),
        ("/etc/atgp/tls/cert.pem", str(cert)),
        ("/etc/atgp/tls/key.pem", str(key)),
    ):
        assert old in text, old
        text = text.replace(old, new)
    return text


@pytest.fixture
def proxied(nginx: str, tmp_path: Path) -> Iterator[tuple[str, str, ssl.SSLContext, dict[str, str]]]:
    """The service (API keys on) and nginx in front of it: (proxy URL, service URL, trust, keys)."""
    keys = write_keys(tmp_path / "keys.json", {"mes": ["infer", "read"]})
    app = create_app(
        Settings(store=tmp_path, api_keys_file=tmp_path / "keys.json"), fake.serving(fake.served_model())
    )
    cert, key = make_certificate(tmp_path)
    trust = ssl.create_default_context(cafile=str(cert))
    with live(app) as service:
        port = _free_port()
        prefix = tmp_path / "nginx"
        (prefix / "logs").mkdir(parents=True)
        (prefix / "nginx.conf").write_text(proxy_config(int(service.rsplit(":", 1)[1]), port, cert, key))
        globals_ = f"daemon off; pid {prefix}/nginx.pid; error_log {prefix}/logs/error.log;"
        if os.geteuid() == 0:
            globals_ += " user root;"  # its workers may then read the test's private directories
        command = [nginx, "-p", str(prefix), "-c", str(prefix / "nginx.conf"), "-g", globals_]
        log = prefix / "logs" / "stderr.log"
        with log.open("wb") as stderr:
            process = subprocess.Popen(command, stderr=stderr)
        base = f"https://127.0.0.1:{port}"
        try:
            deadline = time.monotonic() + 20
            while True:
                assert process.poll() is None, log.read_text()
                try:
                    httpx.get(base + "/v2/health/live", verify=trust, timeout=1)
                    break
                except httpx.TransportError:
                    assert time.monotonic() < deadline, "nginx did not start"
                    time.sleep(0.05)
            yield base, service, trust, keys
        finally:
            process.terminate()
            process.wait(10)


def trickle(host: str, port: int, context: ssl.SSLContext | None, seconds: float) -> float | None:
    """Send a request head one byte a second, never ending it; the seconds until the server
    closed the connection, or None if it was still open after ``seconds``."""
    raw = socket.create_connection((host, port), timeout=5)
    conn: socket.socket = context.wrap_socket(raw, server_hostname=host) if context else raw
    start = time.monotonic()
    try:
        conn.sendall(b"GET /v2/health/live HTTP/1.1\r\nHost: atgp.cell.local\r\n")
        conn.settimeout(1.0)
        while time.monotonic() - start < seconds:
            try:
                conn.sendall(b"X")
                if conn.recv(4096) == b"":
                    return time.monotonic() - start
                return time.monotonic() - start  # an answer before the head ended: cut all the same
            except TimeoutError:
                continue  # nothing from the server in this second: still open
            except (BrokenPipeError, ConnectionResetError, ssl.SSLError):
                return time.monotonic() - start
        return None
    finally:
        conn.close()


@pytest.mark.slow
def test_the_example_proxy_cuts_a_trickling_client_and_serves_the_others(
    proxied: tuple[str, str, ssl.SSLContext, dict[str, str]],
) -> None:
    base, service, trust, keys = proxied
    results: dict[str, float | None] = {}
    host, port = "127.0.0.1", int(base.rsplit(":", 1)[1])
    budget = HEADER_TIMEOUT_S + 5
    threads = [
        threading.Thread(target=lambda: results.update(proxy=trickle(host, port, trust, budget))),
        threading.Thread(
            target=lambda: results.update(direct=trickle(host, int(service.rsplit(":", 1)[1]), None, budget))
        ),
    ]
    for thread in threads:
        thread.start()
    with httpx.Client(base_url=base, verify=trust, timeout=10) as client:
        while any(thread.is_alive() for thread in threads):  # normal requests pass meanwhile
            response = client.post("/v1/predict", json={"dh": nominal()}, headers=bearer(keys["mes"]))
            assert response.status_code == 200 and response.json()["model"]["name"] == fake.NAME
            assert client.post("/v1/predict", json={"dh": nominal()}).status_code == 401  # the key is checked behind it
            time.sleep(1)
    for thread in threads:
        thread.join()
    print(f"trickling client: cut by nginx after {results['proxy']} s; straight to uvicorn: {results['direct']}")
    assert results["proxy"] is not None and HEADER_TIMEOUT_S - 1 <= results["proxy"] <= HEADER_TIMEOUT_S + 3, results
    assert results["direct"] is None, results  # uvicorn alone keeps it
