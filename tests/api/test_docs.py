"""/docs and /redoc in a real headless browser with no route out: both render every
operation from assets the service serves itself (a stock FastAPI app's /docs renders nothing)."""

from __future__ import annotations

import re
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import httpx
import pytest
import uvicorn
from fastapi import FastAPI

from app.api.main import create_app
from app.api.settings import Settings
from app.scoring import ServedModel

from . import fake
from browser import Browser


@contextmanager
def live(app: FastAPI) -> Iterator[str]:
    """``app`` on a free loopback port in a thread; yields its base URL."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_config=None, log_level="warning", ws="none"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 20
        while not server.started:
            assert thread.is_alive() and time.monotonic() < deadline, "the server did not start"
            time.sleep(0.02)
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(10)
        sock.close()


@pytest.fixture(scope="module")
def service(served_model: ServedModel, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    app = create_app(Settings(store=tmp_path_factory.mktemp("store")), lambda _: served_model)
    with live(app) as base:
        yield base


@pytest.fixture(scope="module")
def spec(service: str) -> dict[str, Any]:
    document: dict[str, Any] = httpx.get(service + "/openapi.json").json()
    return document


# ReDoc's "API docs by Redocly" footer always asks for this logo, and hides it when it fails.
REDOC_LOGO = "https://cdn.redoc.ly/redoc/logo-mini.svg"


def _local(requested: tuple[str, ...], base: str, allowed: tuple[str, ...] = ()) -> bool:
    return all(url.startswith(base + "/") or url in allowed for url in requested)


def test_swagger_ui_renders_every_path_offline(browser: Browser, service: str, spec: dict[str, Any]) -> None:
    page = browser.render(service + "/docs")
    rendered = set(re.findall(r'class="opblock-summary-path" data-path="([^"]+)"', page.dom))
    assert rendered == set(spec["paths"]), page.dom[:2000]
    assert f"{service}/openapi.json" in page.requested and _local(page.requested, service), page.requested


def test_redoc_renders_every_operation_offline(browser: Browser, service: str, spec: dict[str, Any]) -> None:
    page = browser.render(service + "/redoc")
    rendered = set(re.findall(r'data-item-id="(?:tag/[^"/]+/)?operation/([^"]+)"', page.dom))
    operations = {op["operationId"] for item in spec["paths"].values() for op in item.values()}
    assert rendered == operations, page.dom[:2000]
    assert f"{service}/openapi.json" in page.requested, page.requested
    assert _local(page.requested, service, allowed=(REDOC_LOGO,)), page.requested


def test_a_stock_fastapi_docs_page_is_blank_here(browser: Browser) -> None:
    """The control: with its assets on a CDN, /docs renders nothing in this browser, so the
    tests above would catch a page that needs the internet."""
    app = FastAPI()
    app.get("/hello")(lambda: {})
    with live(app) as base:
        page = browser.render(base + "/docs")
    assert "opblock-summary-path" not in page.dom
    assert not _local(page.requested, base), page.requested  # it asked a CDN, and got nothing


# Clicks through Swagger UI as a user would: try GET /v1/models, authorize with the key, try again.
_DRIVER = """<script>
(() => {
  const KEY = %(key)s;
  const log = [];
  const $ = (selector, root = document) => root.querySelector(selector);
  function type(input, value) {
    Object.getOwnPropertyDescriptor(HTMLInputElement.prototype, "value").set.call(input, value);
    input.dispatchEvent(new Event("input", {bubbles: true}));
  }
  const block = () => $('.opblock-summary-path[data-path="/v1/models"]')?.closest(".opblock");
  const status = () => $(".live-responses-table tbody .response-col_status", block() || document)?.textContent.trim();
  const steps = [
    () => { const b = block(); if (!b) return false; ($(".opblock-summary-control", b) || $(".opblock-summary", b)).click(); return true; },
    () => { const t = $(".try-out__btn", block()); if (!t) return false; t.click(); return true; },
    () => { const e = $(".btn.execute", block()); if (!e) return false; e.click(); return true; },
    () => { const s = status(); if (!s) return false; log.push("before:" + s.slice(0, 3)); return true; },
    () => { const a = $(".auth-wrapper .btn.authorize"); if (!a) return false; a.click(); return true; },
    () => { const i = $(".modal-ux input"); if (!i) return false; type(i, KEY); return true; },
    () => { const b = $(".modal-ux .auth-btn-wrapper .btn.authorize"); if (!b) return false; b.click(); return true; },
    () => { const c = $(".modal-ux .btn-done") || $(".modal-ux .close-modal"); if (!c) return false; c.click(); return true; },
    () => { const e = $(".btn.execute", block()) || $(".btn-clear", block()); if (!e) return false; e.click(); return true; },
    () => { const s = status(); if (!s || s.startsWith("401")) return false; log.push("after:" + s.slice(0, 3)); return true; },
  ];
  let step = 0;
  const progress = document.createElement("pre"); progress.id = "driver-step"; document.body.append(progress);
  const timer = setInterval(() => {
    try { if (steps[step]()) step += 1; } catch (err) { log.push("error:" + err); step = steps.length; }
    progress.textContent = "step " + step + " " + log.join(" ");
    if (step >= steps.length) {
      clearInterval(timer);
      const out = document.createElement("pre"); out.id = "driver-log"; out.textContent = log.join(" ");
      document.body.append(out);
    }
  }, 100);
})();
</script>"""


def test_swagger_ui_s_authorize_button_sends_the_key(
    browser: Browser, served_model: ServedModel, tmp_path_factory: pytest.TempPathFactory
) -> None:
    """With API keys and public documents: Swagger UI's "Try it out" of GET /v1/models is
    401 before Authorize, and 200 once the key is typed into the Authorize dialog."""
    import json

    from fastapi.responses import HTMLResponse

    from .helpers import write_keys

    tmp = tmp_path_factory.mktemp("authorize")
    keys = write_keys(tmp / "keys.json", {"reader": ["read"]})
    app = create_app(
        Settings(store=tmp, api_keys_file=tmp / "keys.json", public_docs=True), fake.serving(served_model)
    )
    with live(app) as base:
        page = httpx.get(base + "/docs").text  # the service's own /docs, the driver added
        driven = page.replace("</body>", _DRIVER % {"key": json.dumps(keys["reader"])} + "</body>")

        app.add_route("/authorize-test", lambda _: HTMLResponse(driven))
        dom = browser.render(base + "/authorize-test", budget_ms=30_000).dom
    log = re.search(r'<pre id="driver-log">([^<]*)</pre>', dom)
    assert log is not None, re.findall(r'<pre id="driver-step">[^<]*</pre>', dom)
    assert log.group(1) == "before:401 after:200", log.group(1)
