"""The served models: loads, failed loads per name, the swap, overrides, the manifest as JSON,
and which names a store gives (every name, ATGP_MODELS, the default)."""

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
from app.api.runtime import Plan, Runtime, Source, StoreSource
from app.api.settings import Settings
from app.bundles import store
from app.scoring import ServedModel

from . import fake


def runtime(source: Source, **settings: Any) -> Runtime:
    return Runtime(Settings(**settings), source, Metrics())


def test_a_load_swaps_in_a_new_catalog_and_leaves_the_old_one_intact(served_model: ServedModel) -> None:
    models = iter([served_model, dataclasses.replace(served_model, version="next")])
    rt = runtime(fake.Source(lambda name, _: next(models)))
    assert rt.current is None and rt.not_ready_message() == "model not ready: it has not been loaded yet"
    assert rt.reload_sync("startup").ok
    first = rt.catalog
    assert first.current is not None
    assert first.current.ref == {"name": served_model.name, "version": served_model.version}
    assert rt.reload_sync("http").ok
    assert rt.current is not None and rt.current.ref["version"] == "next"
    assert first.current.ref["version"] == served_model.version and first.current.model is served_model


def test_a_failed_load_keeps_the_current_model(served_model: ServedModel) -> None:
    outcomes: list[Any] = [served_model, OSError("disk gone")]

    def load(name: str, version: str | None) -> ServedModel:
        outcome = outcomes.pop(0)
        if isinstance(outcome, Exception):
            raise outcome
        return outcome  # type: ignore[no-any-return]

    rt = runtime(fake.Source(load))
    rt.reload_sync("startup")
    current = rt.current
    outcome = rt.reload_sync("signal")
    assert not outcome.ok and outcome.error == "ur5-atgp: OSError: disk gone" and outcome.trigger == "signal"
    assert rt.current is current and rt.last_reload == outcome
    (entry,) = rt.catalog.index
    assert entry.state == "READY" and entry.version == served_model.version
    assert entry.reason == "reload failed, still serving: OSError: disk gone"


def test_one_model_failing_does_not_stop_the_others(served_model: ServedModel, other_model: ServedModel) -> None:
    def load(name: str, version: str | None) -> ServedModel:
        if name == other_model.name:
            raise ValueError("manifest's study is not valid")
        return served_model

    rt = runtime(fake.Source(load, [served_model.name, other_model.name]))
    outcome = rt.reload_sync("startup")
    assert not outcome.ok and outcome.error == f"{other_model.name}: ValueError: manifest's study is not valid"
    assert list(rt.catalog.models) == [served_model.name]
    assert [(e.name, e.state) for e in rt.catalog.index] == [
        (served_model.name, "READY"),
        (other_model.name, "UNAVAILABLE"),
    ]
    assert rt.not_ready_message(other_model.name) == "model not ready: ValueError: manifest's study is not valid"


def test_nothing_to_list_keeps_everything(served_model: ServedModel) -> None:
    calls = [0]

    class Flaky(fake.Source):
        def plan(self, settings: Settings) -> Plan:
            calls[0] += 1
            if calls[0] > 1:
                raise store.BundleNotFound("store model_store does not exist")
            return super().plan(settings)

    rt = runtime(Flaky(lambda name, _: served_model))
    rt.reload_sync("startup")
    before = rt.catalog
    outcome = rt.reload_sync("signal")
    assert not outcome.ok and outcome.error == "BundleNotFound: store model_store does not exist"
    assert rt.catalog is before


def test_the_tolerance_override_applies_to_every_load(served_model: ServedModel) -> None:
    rt = runtime(fake.serving(served_model), tolerance_mm=0.25)
    rt.reload_sync("startup")
    assert rt.current is not None and rt.current.model.tolerance_mm == 0.25
    assert json.loads(rt.current.manifest_json)["tolerance_mm"] == 0.25
    assert served_model.tolerance_mm == 1.35


def test_the_default_s_version_is_pinned_and_the_others_are_latest(
    served_model: ServedModel, other_model: ServedModel
) -> None:
    asked: dict[str, str | None] = {}

    def load(name: str, version: str | None) -> ServedModel:
        asked[name] = version
        return served_model if name == served_model.name else other_model

    rt = runtime(fake.Source(load, [served_model.name, other_model.name]), model_version="v7")
    rt.reload_sync("startup")
    assert asked == {served_model.name: "v7", other_model.name: None}


def test_the_manifest_becomes_plain_json(served_model: ServedModel) -> None:
    training = {
        **served_model.manifest["training"],
        "path": Path("/models/x"),
        "counts": np.arange(3),
        "scalar": np.float32(0.5),
        "odd": {1: object()},
    }
    manifest = {**served_model.manifest, "training": training}
    rt = runtime(fake.serving(dataclasses.replace(served_model, manifest=manifest)))
    rt.reload_sync("startup")
    assert rt.current is not None
    doc = json.loads(rt.current.manifest_json)["training"]
    assert doc["path"] == "/models/x" and doc["counts"] == [0, 1, 2] and doc["scalar"] == 0.5
    assert doc["odd"]["1"].startswith("<object")
    assert np.shape(json.loads(rt.current.manifest_json)["nominal_mm"]) == (10, 3)


def test_the_public_manifest_has_no_provenance_and_the_admin_one_has_it(served_model: ServedModel) -> None:
    rt = runtime(fake.serving(served_model))
    rt.reload_sync("startup")
    assert rt.current is not None
    public, full = json.loads(rt.current.manifest_json), json.loads(rt.current.admin_manifest_json)
    assert "provenance" not in public and "/home/cell" not in rt.current.manifest_json.decode()
    assert full["provenance"]["labels"]["command"].startswith("/home/cell")
    assert {k: v for k, v in full.items() if k != "provenance"} == public


def test_a_manifest_of_another_format_is_not_served(served_model: ServedModel) -> None:
    rt = runtime(fake.serving(dataclasses.replace(served_model, manifest={**served_model.manifest, "format": 7})))
    outcome = rt.reload_sync("startup")
    assert not outcome.ok and rt.current is None and outcome.error is not None
    assert "ManifestError" in outcome.error and "unknown format 7" in outcome.error


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_a_manifest_that_is_not_strict_json_fails_the_load(served_model: ServedModel, bad: float) -> None:
    """The store refuses such a manifest at publish; from any other loader it is not served."""
    training = {**served_model.manifest["training"], "pf_mcs": bad}
    manifest = {**served_model.manifest, "training": training}
    rt = runtime(fake.serving(dataclasses.replace(served_model, manifest=manifest)))
    outcome = rt.reload_sync("startup")
    assert not outcome.ok and rt.current is None
    assert outcome.error is not None
    assert outcome.error.startswith(f"{served_model.name}: ValueError: the manifest is not strict JSON")


def test_loads_are_serialised() -> None:
    active, overlaps = [0], [0]

    def slow(name: str, version: str | None) -> ServedModel:
        active[0] += 1
        overlaps[0] = max(overlaps[0], active[0])
        time.sleep(0.05)
        active[0] -= 1
        return fake.served_model()

    rt = runtime(fake.Source(slow))
    threads = [threading.Thread(target=rt.reload_sync, args=("http",)) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert overlaps[0] == 1


# -- what a store gives ------------------------------------------------------------------------
def _versions(store_dir: Path) -> dict[str, str]:
    return {name: store.resolve(store_dir, name)[1] for name, _ in store.list_bundles(store_dir)}


def test_the_store_serves_every_name_and_its_latest_is_the_default(two_study_store: Path) -> None:
    plan, default = StoreSource().plan(Settings(store=two_study_store))
    latest = store.resolve(two_study_store)[1]
    assert plan == [("default", latest), ("ur10e-place", None)] and default == "default"


@pytest.mark.parametrize(
    ("settings", "names", "default"),
    [
        ({"models": ("ur10e-place",)}, ["ur10e-place"], "ur10e-place"),  # the store's latest is not served
        ({"models": ("ur10e-place", "default")}, ["ur10e-place", "default"], "default"),
        ({"model": "ur10e-place"}, ["default", "ur10e-place"], "ur10e-place"),
        ({"models": ("default",), "model": "ur10e-place"}, ["default", "ur10e-place"], "ur10e-place"),
    ],
)
def test_models_restricts_and_model_picks_the_default(
    two_study_store: Path, settings: dict[str, Any], names: list[str], default: str
) -> None:
    plan, chosen = StoreSource().plan(Settings(store=two_study_store, **settings))
    assert [name for name, _ in plan] == names and chosen == default


def test_the_pinned_version_is_the_default_s(two_study_store: Path) -> None:
    versions = _versions(two_study_store)
    pinned = Settings(store=two_study_store, model="ur10e-place", model_version=versions["ur10e-place"])
    assert StoreSource().plan(pinned)[0] == [("default", None), ("ur10e-place", versions["ur10e-place"])]


def test_an_empty_store_lists_nothing(tmp_path: Path) -> None:
    with pytest.raises(store.BundleNotFound, match="no bundle in store"):
        StoreSource().plan(Settings(store=tmp_path))


def test_a_name_the_store_lacks_is_unavailable_and_the_rest_serve(two_study_store: Path) -> None:
    rt = runtime(StoreSource(), store=two_study_store, models=("default", "nope"))
    outcome = rt.reload_sync("startup")
    assert not outcome.ok and "nope: BundleNotFound" in str(outcome.error)
    assert list(rt.catalog.models) == ["default"]
    assert {e.name: e.state for e in rt.catalog.index} == {"default": "READY", "nope": "UNAVAILABLE"}
