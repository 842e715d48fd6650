"""One version across workers: the generation file, its changes, and workers that apply them.

Two workers are played in one process (each a Runtime and a Workers on the same directory,
named by two live pids: this process's and its parent's), so that the exchange through the
directory is exercised as it is between processes; tests/api/test_clients.py runs it for
real, with uvicorn's worker processes."""

from __future__ import annotations

import asyncio
import json
import os
from pathlib import Path
from typing import Any

import pytest

from app.api.metrics import Metrics
from app.api.runtime import Runtime
from app.api.settings import Settings
from app.api.workers import Change, Record, Workers, agree, publish
from app.scoring import ServedModel

from . import fake


def versions(*steps: str | Exception) -> fake.Source:
    """A source whose successive loads of each name give ``steps`` (a version, or an error)."""
    counts: dict[str, int] = {}

    def load(name: str, version: str | None) -> ServedModel:
        i = counts[name] = counts.get(name, -1) + 1
        step = steps[min(i, len(steps) - 1)]
        if isinstance(step, Exception):
            raise step
        return fake.served_model(step) if name == fake.NAME else fake.served_model(step, fake.OTHER, fake.OTHER_STUDY)

    return fake.Source(load, [fake.NAME, fake.OTHER])


def worker(directory: Path | None, source: fake.Source, pid: int, timeout_s: float = 5.0) -> Workers:
    return Workers(Runtime(Settings(), source, Metrics()), directory, timeout_s, pid=pid)


async def started(w: Workers) -> Workers:
    w.adopt()
    await w.start(await w.runtime.reload("startup"))
    return w


def served(w: Workers) -> dict[str, str]:
    return {name: loaded.ref["version"] for name, loaded in w.runtime.catalog.models.items()}


def test_a_record_merges_the_changes_a_worker_has_not_applied() -> None:
    record = Record()
    for change in (Change("load", (fake.OTHER,), add=("extra",)), Change("unload", ("extra",), unload=True)):
        record = record.then(change)
    assert (record.generation, record.unloaded, record.added) == (2, ("extra",), ("extra",))
    assert record.names_since(0) == (fake.OTHER, "extra")
    assert record.names_since(1) == ("extra",)
    assert record.then(Change("signal")).names_since(1) is None  # a full reload among them: everything
    assert record.then(Change("load", ("extra",))).unloaded == ()  # loaded again
    long = Record()
    for _ in range(70):
        long = long.then(Change("load", (fake.NAME,)))
    assert len(long.changes) == 64 and long.names_since(1) is None  # too far behind: everything


def test_publish_counts_the_generations_in_the_file(tmp_path: Path) -> None:
    assert publish(tmp_path, Change("signal")).generation == 1
    record = publish(tmp_path, Change("unload", (fake.OTHER,), unload=True))
    saved = json.loads((tmp_path / "generation.json").read_text())
    assert saved["generation"] == record.generation == 2 and saved["unloaded"] == [fake.OTHER]


def test_a_reload_reaches_every_worker_and_says_how_many_switched(tmp_path: Path) -> None:
    async def test() -> None:
        a = await started(worker(tmp_path, versions("v1", "v2", "v3"), os.getpid()))
        b = await started(worker(tmp_path, versions("v1", "v2", "v3"), os.getppid()))
        try:
            assert agree(a.states()) and len(a.states()) == 2
            report = await a.trigger(Change("http"))
            assert (report.generation, report.workers, report.switched, report.ok) == (1, 2, 2, True)
            assert served(a) == served(b) == {fake.NAME: "v2", fake.OTHER: "v2"}  # b switched before a answered
            # a load of one name leaves the others as they are
            report = await b.trigger(Change("load", (fake.OTHER,)))
            assert report.switched == 2
            assert served(a) == served(b) == {fake.NAME: "v2", fake.OTHER: "v3"}
            assert {s.generation for s in a.states()} == {2}
        finally:
            await a.stop()
            await b.stop()
        assert list(tmp_path.glob("worker-*.json")) == []

    asyncio.run(test())


def test_a_worker_that_fails_to_load_keeps_its_version_and_says_so(tmp_path: Path) -> None:
    async def test() -> None:
        a = await started(worker(tmp_path, versions("v1", "v2"), os.getpid()))
        b = await started(worker(tmp_path, versions("v1", RuntimeError("bundle is corrupt")), os.getppid()))
        try:
            report = await a.trigger(Change("http"))
            assert (report.workers, report.switched, report.ok) == (2, 1, False)
            assert "bundle is corrupt" in report.failed[os.getppid()]
            assert "1 of 2 workers switched" in report.summary()
            assert served(a)[fake.NAME] == "v2" and served(b)[fake.NAME] == "v1"
            assert not agree(a.states())
            (state,) = [s for s in a.states() if s.pid == os.getppid()]
            assert not state.ok and state.models[fake.NAME] == "v1" and "bundle is corrupt" in str(state.error)
        finally:
            await a.stop()
            await b.stop()

    asyncio.run(test())


def test_a_worker_that_does_not_answer_in_time_is_named(tmp_path: Path) -> None:
    async def test() -> None:
        a = await started(worker(tmp_path, versions("v1", "v2"), os.getpid(), timeout_s=0.3))
        b = worker(tmp_path, versions("v1", "v2"), os.getppid())
        b.adopt()
        await b.start(await b.runtime.reload("startup"))
        assert b._watcher is not None
        b._watcher.cancel()  # stuck: it never looks again
        try:
            report = await a.trigger(Change("http"))
            assert report.late == (os.getppid(),) and not report.ok and "did not answer in time" in report.summary()
        finally:
            await a.stop()
            await b.stop()

    asyncio.run(test())


def test_a_worker_started_late_serves_what_the_others_do(tmp_path: Path) -> None:
    async def test() -> None:
        a = await started(worker(tmp_path, versions("v1", "v2"), os.getpid()))
        try:
            await a.trigger(Change("unload", (fake.OTHER,), unload=True))
            b = await started(worker(tmp_path, versions("v1"), os.getppid()))  # a replacement, after it
            try:
                assert fake.OTHER not in served(b) and b.generation == 1
                assert b.runtime.catalog.state(fake.OTHER) is not None
                assert b.runtime.catalog.state(fake.OTHER).reason == "unloaded"  # type: ignore[union-attr]
            finally:
                await b.stop()
        finally:
            await a.stop()

    asyncio.run(test())


@pytest.mark.parametrize("shared", [False, True])
def test_one_process_with_or_without_a_directory(tmp_path: Path, shared: bool) -> None:
    async def test() -> Any:
        a = await started(worker(tmp_path if shared else None, versions("v1", "v2"), os.getpid()))
        try:
            report = await a.trigger(Change("signal"))
            return report, served(a), a.states()
        finally:
            await a.stop()

    report, models, states = asyncio.run(test())
    assert (report.workers, report.switched) == (1, 1) and models[fake.NAME] == "v2"
    assert [s.models for s in states] == [models]
