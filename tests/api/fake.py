"""A stand-in for a trained bundle: exact kinematics, constant 1e-3 mm uncertainty.

``load`` serves a new version at each call (fake-1, fake-2, ...) so that reloads show;
``create_app`` is the service on it, the app factory of a real server process in tests.
``create_slow_app`` serves a model that takes ``$ATGP_FAKE_DELAY_S`` to score a batch (work
that outlasts a limit, requests in flight at a signal).
"""

from __future__ import annotations

import itertools
import os
import time
from typing import Any

import numpy as np
from fastapi import FastAPI
from numpy.typing import NDArray

from app.api import main
from app.api.settings import Settings
from app.domain.kinematics import COLUMNS, forward_kinematics, nominal_dh, nominal_trajectory_mm
from app.scoring import ServedModel

NAME = "ur5-atgp"
STD_MM = 1e-3
DOMAIN_HALF_WIDTH = 1.0  # deg or mm from nominal
FALLBACK_STD_MM = 0.5  # out of domain


class FakeSurrogate:
    def predict(
        self, dh: NDArray[np.floating], return_std: bool = False
    ) -> NDArray[np.float64] | tuple[NDArray[np.float64], NDArray[np.float64]]:
        mean = forward_kinematics(dh)
        return (mean, np.full(mean.shape, STD_MM)) if return_std else mean

    def out_of_domain(self, dh: NDArray[np.floating]) -> NDArray[np.bool_]:
        return np.asarray((np.abs(np.asarray(dh) - nominal_dh()) > DOMAIN_HALF_WIDTH).any(axis=(1, 2)))

    def fallback(self, dh: NDArray[np.floating]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        mean = forward_kinematics(dh)
        return mean, np.full(mean.shape, FALLBACK_STD_MM)


class SlowSurrogate(FakeSurrogate):
    """Scores a batch (more than one trajectory) only after ``delay_s``; one at once."""

    def __init__(self, delay_s: float) -> None:
        self.delay_s = delay_s

    def predict(
        self, dh: NDArray[np.floating], return_std: bool = False
    ) -> NDArray[np.float64] | tuple[NDArray[np.float64], NDArray[np.float64]]:
        if len(dh) > 1:
            time.sleep(self.delay_s)
        return super().predict(dh, return_std)


def manifest(name: str, version: str) -> dict[str, Any]:
    """Shaped like the trainer's manifest (store.publish adds libraries and artifacts)."""
    return {
        "name": name,
        "version": version,
        "created": "2026-01-01T00:00:00.000000Z",
        "config": {"preset": "fake", "seed": 0},
        "schema": {
            "input": {"shape": [10, 15], "columns": list(COLUMNS)},
            "output": {"shape": [10, 3], "columns": ["x", "y", "z"], "units": "mm"},
        },
        "nominal_mm": nominal_trajectory_mm(),  # an array, as a careless trainer might leave it
        "tolerance_mm": 1.35,
        "training": {"n_target": 27, "seconds": 0.0},
        "evaluation": {"rmse_mm": [0.0, 0.0, 0.0], "pf_mcs": 0.0135},
        "libraries": {"numpy": np.__version__},
        "artifacts": {},
    }


def served_model(version: str = "fake-1", name: str = NAME, delay_s: float | None = None) -> ServedModel:
    return ServedModel(
        name=name,
        version=version,
        surrogate=FakeSurrogate() if delay_s is None else SlowSurrogate(delay_s),
        nominal_mm=nominal_trajectory_mm(),
        tolerance_mm=1.35,
        manifest=manifest(name, version),
    )


_loads = itertools.count(1)


def load(settings: Settings) -> ServedModel:
    return served_model(version=f"fake-{next(_loads)}")


def create_app() -> FastAPI:
    """``app.api.main.create_app`` (settings from ``ATGP_*``) serving :func:`load`."""
    return main.create_app(loader=load)


def load_slow(settings: Settings) -> ServedModel:
    return served_model(version=f"fake-{next(_loads)}", delay_s=float(os.environ["ATGP_FAKE_DELAY_S"]))


def create_slow_app() -> FastAPI:
    """:func:`create_app` with :func:`load_slow`: batches take ``$ATGP_FAKE_DELAY_S`` to score."""
    return main.create_app(loader=load_slow)
