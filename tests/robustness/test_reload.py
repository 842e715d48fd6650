"""Reload without downtime, on a real server under load: new bundles are picked up on SIGHUP and
on POST /admin/reload while clients keep predicting; no request fails; a reload onto a damaged
bundle keeps the old model serving and says so in readiness and metrics."""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest

from app.api import server
from app.api.server import WORKER_HEALTHCHECK_S, serve
from app.api.settings import Settings
from app.bundles import store
from app.domain.study import SPEC_STUDY

from .support import EXTENDED_ENV, Server, copy_store, flip_byte, metric, record, republish, worker_pids

TOKEN = "reload-admin-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
GOOD = {"dh": SPEC_STUDY.nominal_dh().tolist()}


@dataclass
class Load:
    """Client threads predicting in a loop over keep-alive connections until stopped."""

    base: str
    threads: int = 2
    versions: list[list[str]] = field(default_factory=list)  # per thread, in order received
    failures: list[str] = field(default_factory=list)
    stop: threading.Event = field(default_factory=threading.Event)

    def __post_init__(self) -> None:
        self.versions = [[] for _ in range(self.threads)]
        self._threads = [
            threading.Thread(target=self._run, args=(i,), daemon=True) for i in range(self.threads)
        ]

    def _run(self, i: int) -> None:
        with httpx.Client(base_url=self.base, timeout=30) as client:
            while not self.stop.is_set():
                try:
                    response = client.post("/v1/predict", json=GOOD)
                except httpx.HTTPError as exc:
                    self.failures.append(f"{type(exc).__name__}: {exc}")
                    continue
                if response.status_code != 200:
                    self.failures.append(f"{response.status_code}: {response.text[:200]}")
                    continue
                self.versions[i].append(response.json()["model"]["version"])

    def __enter__(self) -> Load:
        for thread in self._threads:
            thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        for thread in self._threads:
            thread.join(60)

    @property
    def total(self) -> int:
        return sum(map(len, self.versions)) + len(self.failures)

    def latest(self) -> set[str]:
        return {v[-1] for v in self.versions if v}


def _until(condition: Callable[[], bool], timeout: float = 30.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def _in_order(seen: list[str], order: list[str]) -> bool:
    """``seen`` only holds versions of ``order`` and never goes back to an earlier one."""
    ranks = [order.index(v) for v in seen]
    return ranks == sorted(ranks)


@pytest.mark.slow
def test_reloads_under_load_drop_nothing(default_store: Path, tmp_path: Path) -> None:
    store_dir = copy_store(default_store, tmp_path / "store")
    v1 = store.resolve(store_dir)[1]
    with Server(tmp_path, store_dir, ATGP_ADMIN_TOKEN=TOKEN) as srv:
        srv.wait_ready()
        with httpx.Client(base_url=srv.base, timeout=30) as admin, Load(srv.base) as load:
            _until(lambda: load.total > 50, what="the load to start")
            # 1. A new bundle, picked up on SIGHUP.
            v2 = republish(store_dir).version
            os.kill(srv.pid, signal.SIGHUP)
            _until(lambda: load.latest() == {v2}, what=f"{v2} after SIGHUP")
            # 2. Another, picked up through the admin route.
            n = load.total
            v3 = republish(store_dir).version
            response = admin.post("/admin/reload", headers=AUTH)
            assert response.status_code == 200
            assert response.json()["model"]["version"] == v3 and response.json()["previous"]["version"] == v2
            _until(lambda: load.latest() == {v3} and load.total > n + 50, what=f"{v3} after /admin/reload")
            # 3. A damaged one: SIGHUP and the admin route both fail, and v3 keeps serving.
            v4 = republish(store_dir)
            flip_byte(v4.path / "regressors.joblib")
            before = load.total
            os.kill(srv.pid, signal.SIGHUP)
            _until(
                lambda: admin.get("/v2/health/ready").json()["last_reload"]["trigger"] == "signal",
                what="the failed SIGHUP reload",
            )
            failed = admin.post("/admin/reload", headers=AUTH)
            assert failed.status_code == 503 and "sha256 mismatch" in failed.json()["detail"]
            _until(lambda: load.total > before + 100, what="more load on the old model")
            ready = admin.get("/v2/health/ready")
            metrics = admin.get("/metrics").text
    assert load.failures == [], load.failures[:5]
    order = [v1, v2, v3]
    for seen in load.versions:
        assert seen and _in_order(seen, order) and seen[-1] == v3, (seen[:3], seen[-3:])
    assert ready.status_code == 200
    body = ready.json()
    assert body["model"]["version"] == v3 and body["last_reload"]["ok"] is False
    assert "sha256 mismatch" in body["last_reload"]["error"] and body["last_reload"]["trigger"] == "http"
    assert metric(metrics, "atgp_model_reloads_total", trigger="signal", result="success") == 1
    assert metric(metrics, "atgp_model_reloads_total", trigger="http", result="success") == 1
    assert metric(metrics, "atgp_model_reloads_total", trigger="signal", result="failure") == 1
    assert metric(metrics, "atgp_model_reloads_total", trigger="http", result="failure") == 1
    assert metric(metrics, "atgp_model_info", name="default", version=v3) == 1
    record("reload under load (1 worker)", f"{load.total} requests, {len(load.failures)} failed")


@pytest.mark.slow
def test_reload_under_load_with_two_workers(default_store: Path, tmp_path: Path) -> None:
    """With ATGP_WORKERS=2, SIGHUP to each worker (each publishes a reload every worker applies,
    app.api.workers) switches both, with nothing failing meanwhile."""
    store_dir = copy_store(default_store, tmp_path / "store")
    v1 = store.resolve(store_dir)[1]
    with Server(tmp_path, store_dir, workers=2) as srv:
        srv.wait_ready()
        _until(lambda: len(worker_pids(srv.pid)) == 2, what="two workers")
        with Load(srv.base, threads=3) as load:
            _until(lambda: load.total > 60, what="the load to start")
            v2 = republish(store_dir).version
            for pid in worker_pids(srv.pid):
                os.kill(pid, signal.SIGHUP)
            _until(lambda: load.latest() == {v2}, what=f"{v2} in every worker")
            n = load.total
            _until(lambda: load.total > n + 100, what="load after the switch")
    assert load.failures == [], load.failures[:5]
    for seen in load.versions:
        assert set(seen) <= {v1, v2} and set(seen[-20:]) == {v2}
    record(
        "reload under load (2 workers, SIGHUP each)", f"{load.total} requests, {len(load.failures)} failed"
    )


def test_serve_gives_a_new_worker_time_to_load(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """uvicorn's supervisor gives a replacement worker (after a crash) timeout_worker_healthcheck
    seconds to be ready; its default, 5 s, is less than a worker takes to load under load."""
    calls: list[Any] = []
    monkeypatch.setattr(server, "supervise", lambda config, directory: calls.append(config))
    monkeypatch.setattr(os, "environ", dict(os.environ))  # serve() exports the settings
    serve(Settings(store=tmp_path, workers=2))
    (config,) = calls
    assert config.timeout_worker_healthcheck == WORKER_HEALTHCHECK_S >= 30


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get(EXTENDED_ENV), reason=f"extended: set {EXTENDED_ENV}=1 (~20 s)")
def test_sighup_to_the_supervisor_reloads_both_workers_in_place_under_load(
    default_store: Path, tmp_path: Path
) -> None:
    """SIGHUP to the supervisor publishes a reload that both workers apply in place
    (app.api.workers): the same worker processes, the new bundle, no request failed."""
    store_dir = copy_store(default_store, tmp_path / "store")
    v1 = store.resolve(store_dir)[1]
    with Server(tmp_path, store_dir, workers=2) as srv:
        srv.wait_ready()
        _until(lambda: len(worker_pids(srv.pid)) == 2, what="two workers")
        first = worker_pids(srv.pid)
        with Load(srv.base, threads=2) as load:
            _until(lambda: load.total > 60, what="the load to start")
            v2 = republish(store_dir).version
            os.kill(srv.pid, signal.SIGHUP)
            _until(lambda: all(set(seen[-20:]) == {v2} for seen in load.versions), what=f"only {v2}")
        assert worker_pids(srv.pid) == first  # reloaded, not replaced
    for seen in load.versions:
        assert set(seen) <= {v1, v2}
    assert load.failures == [], load.failures[:5]
    record(
        "reload under load (2 workers, SIGHUP to the supervisor)",
        f"{load.total} requests, {len(load.failures)} failed",
    )
