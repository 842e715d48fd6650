"""Stand-ins for trained bundles: exact kinematics of a study, constant 1e-3 mm uncertainty.

``create_app(settings, source)`` serves such models through a :class:`Source`; ``load`` is
a source whose every load serves a new version (fake-1, fake-2, ...) so that reloads show,
and ``create_app`` the service on it: the app factory of a real server process in tests.
``create_slow_app`` serves a model that takes ``$ATGP_FAKE_DELAY_S`` to score a batch (work
that outlasts a limit, requests in flight at a signal).
"""

from __future__ import annotations

import itertools
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import FastAPI
from numpy.typing import NDArray

from app.api import main
from app.api.runtime import Plan
from app.api.settings import Settings
from app.domain.study import SPEC_STUDY, Study, load_study
from app.domain.study_io import io_schema
from app.scoring import ServedModel

NAME = "ur5-atgp"
OTHER = "ur10e-place"  # a model of another study: 8 steps, negative a2 and a3
STD_MM = 1e-3
DOMAIN_HALF_WIDTH = 1.0  # deg or mm from nominal
FALLBACK_STD_MM = 0.5  # out of domain
OTHER_STUDY = load_study(Path(__file__).resolve().parents[1] / "fixtures" / "ur10e-place.study.json")


class FakeSurrogate:
    def __init__(self, study: Study = SPEC_STUDY) -> None:
        self.study = study

    def predict(
        self, dh: NDArray[np.floating], return_std: bool = False
    ) -> NDArray[np.float64] | tuple[NDArray[np.float64], NDArray[np.float64]]:
        mean = self.study.forward_kinematics(np.asarray(dh, dtype=np.float64))
        return (mean, np.full(mean.shape, STD_MM)) if return_std else mean

    def out_of_domain(self, dh: NDArray[np.floating]) -> NDArray[np.bool_]:
        far = np.abs(np.asarray(dh) - self.study.nominal_dh()) > DOMAIN_HALF_WIDTH
        return np.asarray(far.any(axis=(1, 2)))

    def fallback(self, dh: NDArray[np.floating]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        mean = self.study.forward_kinematics(np.asarray(dh, dtype=np.float64))
        return mean, np.full(mean.shape, FALLBACK_STD_MM)


class SlowSurrogate(FakeSurrogate):
    """Scores a batch (more than one trajectory) only after ``delay_s``; one at once."""

    def __init__(self, delay_s: float, study: Study = SPEC_STUDY) -> None:
        super().__init__(study)
        self.delay_s = delay_s

    def predict(
        self, dh: NDArray[np.floating], return_std: bool = False
    ) -> NDArray[np.float64] | tuple[NDArray[np.float64], NDArray[np.float64]]:
        if len(dh) > 1:
            time.sleep(self.delay_s)
        return super().predict(dh, return_std)


def manifest(name: str, version: str, study: Study) -> dict[str, Any]:
    """Shaped like a published manifest (format 2, app.bundles.manifest), with a local path
    in its provenance, which the public view must never show."""
    return {
        "format": 2,
        "name": name,
        "version": version,
        "created": "2026-01-01T00:00:00.000000Z",
        "sequence": 1,
        "config": {"preset": "fake", "seed": 0},
        "seed": 0,
        "study": study.to_dict(),
        "model": {"features": "exact"},
        "schema": io_schema(study),
        "nominal_mm": study.nominal_trajectory_mm(),  # an array, as a careless trainer might leave it
        "tolerance_mm": study.tolerance_mm,
        "fallback_std_mm": [FALLBACK_STD_MM] * 3,
        "training": {
            "target_labels": 0,
            "seconds": 0.0,
            "pf_mcs": 0.0135,
            "pool": {"size": 40, "source": "file"},
            "labels": {"source": "command", "measured": 12},
        },
        # what a real arm's bundle knows of its data, and no stranger should read
        "provenance": {
            "target_data": "/home/cell/data/ur5-measured.npz",
            "labels": {"source": "command", "command": "/home/cell/bin/measure --arm 10.0.3.7"},
        },
        "libraries": {"numpy": np.__version__},
        "artifacts": {},
    }


def served_model(
    version: str = "fake-1", name: str = NAME, study: Study = SPEC_STUDY, delay_s: float | None = None
) -> ServedModel:
    return ServedModel(
        name=name,
        version=version,
        surrogate=FakeSurrogate(study) if delay_s is None else SlowSurrogate(delay_s, study),
        nominal_mm=study.nominal_trajectory_mm(),
        tolerance_mm=study.tolerance_mm,
        manifest=manifest(name, version, study),
        study=study,
    )


def other_model(version: str = "fake-1") -> ServedModel:
    return served_model(version, OTHER, OTHER_STUDY)


Loader = Callable[[str, str | None], ServedModel]


class Source:
    """Serves ``names`` (default: the first), each load from ``load(name, version)``; the
    default at ``settings.model_version``, as the store's source does."""

    def __init__(self, load: Loader, names: Sequence[str] = (NAME,), default: str | None = None) -> None:
        self._load = load
        self._names = list(names)
        self._default = default or (self._names[0] if self._names else None)

    def plan(self, settings: Settings) -> Plan:
        pinned = settings.model_version
        return [(name, pinned if name == self._default else None) for name in self._names], self._default

    def load(self, settings: Settings, name: str, version: str | None) -> ServedModel:
        return self._load(name, version)

    def names(self, settings: Settings) -> list[str]:
        return [*self._names, *self.also]

    also: tuple[str, ...] = ()  # names there are to load beyond the plan


def serving(*models: ServedModel, default: str | None = None) -> Source:
    """A source serving exactly these models (the first is the default)."""
    by_name = {model.name: model for model in models}
    return Source(lambda name, _: by_name[name], list(by_name), default)


def failing(message: str = "no bundle in the store", names: Sequence[str] = (NAME,)) -> Source:
    """A source whose every load fails with RuntimeError(message)."""

    def load(name: str, version: str | None) -> ServedModel:
        raise RuntimeError(message)

    return Source(load, names)


_loads = itertools.count(1)


def load() -> Source:
    """SPEC's fake model, a new version at each load."""
    return Source(lambda name, _: served_model(version=f"fake-{next(_loads)}"))


def create_app() -> FastAPI:
    """``app.api.main.create_app`` (settings from ``ATGP_*``) serving :func:`load`."""
    return main.create_app(source=load())


def create_slow_app() -> FastAPI:
    """:func:`create_app` serving a model whose batches take ``$ATGP_FAKE_DELAY_S`` to score."""
    delay_s = float(os.environ["ATGP_FAKE_DELAY_S"])
    return main.create_app(source=Source(lambda name, _: served_model(f"fake-{next(_loads)}", delay_s=delay_s)))
