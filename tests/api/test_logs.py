"""JSON log lines, and the request middleware's access log."""

from __future__ import annotations

import json
import logging
import sys

import pytest

from app.api.logs import JsonFormatter, configure_logging, uvicorn_log_config

from .helpers import TestClient, nominal


def test_json_formatter_writes_one_object_per_line() -> None:
    record = logging.LogRecord("atgp.test", logging.WARNING, __file__, 1, "hello %s", ("world",), None)
    record.request_id = "abc"
    record.color_message = "\x1b[1mhello\x1b[0m"
    line = JsonFormatter().format(record)
    assert "\n" not in line
    entry = json.loads(line)
    assert entry["msg"] == "hello world" and entry["level"] == "warning" and entry["logger"] == "atgp.test"
    assert entry["request_id"] == "abc" and "color_message" not in entry and entry["ts"]


def test_json_formatter_carries_the_traceback() -> None:
    try:
        raise ValueError("boom\nsecond line")
    except ValueError:
        record = logging.LogRecord("atgp", logging.ERROR, __file__, 1, "failed", (), sys.exc_info())
    line = JsonFormatter().format(record)
    assert "\n" not in line and "ValueError: boom" in json.loads(line)["exc"]


def test_configure_logging_is_idempotent() -> None:
    configure_logging("info")
    configure_logging("debug")
    logger = logging.getLogger("atgp")
    assert [h.get_name() for h in logger.handlers].count("atgp-json") == 1
    assert logger.level == logging.DEBUG
    assert logging.getLogger("uvicorn.access").disabled
    configure_logging("info")


def test_uvicorn_log_config_has_no_access_log() -> None:
    config = uvicorn_log_config("warning")
    assert config["loggers"]["uvicorn.access"]["handlers"] == []
    assert config["loggers"]["uvicorn"]["level"] == "WARNING"


def test_each_request_is_logged_once_with_its_fields(
    client: TestClient, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.INFO, logger="atgp.access"):
        response = client.post(
            "/v2/models/nope/infer", json={"dh": nominal()}, headers={"X-Request-ID": "req-1"}
        )
    (record,) = [r for r in caplog.records if r.name == "atgp.access"]
    fields = {k: getattr(record, k) for k in ("request_id", "method", "route", "path", "status")}
    assert fields == {
        "request_id": "req-1",
        "method": "POST",
        "route": "/v2/models/{name}/infer",
        "path": "/v2/models/nope/infer",
        "status": response.status_code,
    }
    assert 0 < record.__dict__["latency_ms"] < 10_000
