"""The served-model holder: loads, failed loads, the swap, overrides, the manifest as JSON."""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.api.metrics import Metrics
from app.api.runtime import Runtime
from app.api.settings import Settings
from app.scoring import ServedModel

from . import fake


def runtime(loader: Any, **settings: Any) -> Runtime:
    return Runtime(Settings(**settings), loader, Metrics())


def test_a_load_swaps_in_a_new_snapshot_and_leaves_the_old_one_intact(served_model: ServedModel) -> None:
    models = iter([served_model, dataclasses.replace(served_model, version="next")])
    rt = runtime(lambda _: next(models))
    assert rt.current is None and rt.not_ready_message == "model not ready: it has not been loaded yet"
    assert rt.reload_sync("startup").ok
    first = rt.current
    assert first is not None and first.ref == {"name": served_model.name, "version": served_model.version}
    assert rt.reload_sync("http").ok
    assert rt.current is not None and rt.current.ref["version"] == "next"
    assert first.ref["version"] == served_model.version and first.model is served_model  # untouched


def test_a_failed_load_keeps_the_current_model(served_model: ServedModel) -> None:
    outcomes: list[Any] = [served_model, OSError("disk gone")]

    def load(_: Settings) -> ServedModel:
        outcome = outcomes.pop(0)
        if isinstance(outcome, Exception):
            raise outcome
        return outcome  # type: ignore[no-any-return]

    rt = runtime(load)
    rt.reload_sync("startup")
    current = rt.current
    outcome = rt.reload_sync("signal")
    assert not outcome.ok and outcome.error == "OSError: disk gone" and outcome.trigger == "signal"
    assert rt.current is current and rt.last_reload == outcome


def test_the_tolerance_override_applies_to_every_load(served_model: ServedModel) -> None:
    rt = runtime(lambda _: served_model, tolerance_mm=0.25)
    rt.reload_sync("startup")
    assert rt.current is not None and rt.current.model.tolerance_mm == 0.25
    assert json.loads(rt.current.manifest_json)["tolerance_mm"] == 0.25
    assert served_model.tolerance_mm == 1.35


def test_the_manifest_becomes_plain_json(served_model: ServedModel) -> None:
    manifest = {
        **served_model.manifest,
        "path": Path("/models/x"),
        "counts": np.arange(3),
        "scalar": np.float32(0.5),
        "odd": {1: object()},
    }
    rt = runtime(lambda _: dataclasses.replace(served_model, manifest=manifest))
    rt.reload_sync("startup")
    assert rt.current is not None
    doc = json.loads(rt.current.manifest_json)
    assert doc["path"] == "/models/x" and doc["counts"] == [0, 1, 2] and doc["scalar"] == 0.5
    assert doc["odd"]["1"].startswith("<object")
    assert np.shape(doc["nominal_mm"]) == (10, 3)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_a_manifest_that_is_not_strict_json_fails_the_load(served_model: ServedModel, bad: float) -> None:
    """The store refuses such a manifest at publish; from any other loader it is not served."""
    manifest = {**served_model.manifest, "evaluation": {"pf_mcs": bad}}
    rt = runtime(lambda _: dataclasses.replace(served_model, manifest=manifest))
    outcome = rt.reload_sync("startup")
    assert not outcome.ok and rt.current is None
    assert outcome.error is not None and outcome.error.startswith("ValueError: the manifest is not strict JSON")


def test_loads_are_serialised() -> None:
    active, overlaps = [0], [0]

    def slow(_: Settings) -> ServedModel:
        active[0] += 1
        overlaps[0] = max(overlaps[0], active[0])
        time.sleep(0.05)
        active[0] -= 1
        return fake.served_model()

    rt = runtime(slow)
    threads = [threading.Thread(target=rt.reload_sync, args=("http",)) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert overlaps[0] == 1
