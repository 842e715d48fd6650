"""Offline training: pool → active loop → published bundle (preprocessing + 30 regressors)."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app import store
from app.datasets import load_labelled
from app.domain.kinematics import (
    COLUMNS,
    N_COLUMNS,
    N_STEPS,
    OUTPUT_COLUMNS,
    forward_kinematics,
    nominal_trajectory_mm,
)
from app.domain.uncertainty import sample_dh
from app.learning.active import Iteration, run_active_loop
from app.learning.config import TrainConfig

__all__ = ["SCHEMA", "train"]

SCHEMA: dict[str, Any] = {
    "input": {
        "name": "dh",
        "shape": [N_STEPS, N_COLUMNS],
        "columns": list(COLUMNS),
        "units": {c: ("deg" if c.startswith(("theta", "alpha")) else "mm") for c in COLUMNS},
        "convention": "standard DH, T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i); row t = time step t",
    },
    "output": {
        "name": "position_mm",
        "shape": [N_STEPS, 3],
        "columns": list(OUTPUT_COLUMNS),
        "units": "mm",
        "frame": "base at the origin, no tool offset",
    },
}


def train(
    config: TrainConfig,
    store_dir: Path,
    target_data: Path | None = None,
    progress: Callable[[Iteration], None] | None = None,
) -> store.Bundle:
    """Run the config's pipeline and publish the bundle; returns it."""
    store.check_name(config.name)  # refuse a name publish would refuse before training, not after
    start = time.perf_counter()
    if target_data is not None:
        pool_dh, pool_mm = load_labelled(target_data)
        if len(pool_dh) < config.max_labels:
            raise ValueError(
                f"{target_data}: {len(pool_dh)} trajectories, fewer than max_labels={config.max_labels}"
            )
        source = str(target_data)
    else:
        pool_dh = sample_dh(config.pool_size, config.seed)
        pool_mm = None
        source = f"simulated, seed {config.seed}"
    fk_calls = 0

    def label(indices: NDArray[np.intp]) -> NDArray[np.float64]:
        nonlocal fk_calls
        fk_calls += len(indices)
        return pool_mm[indices] if pool_mm is not None else forward_kinematics(pool_dh[indices])

    truth = None
    if config.selection == "max_error":  # the paper's oracle needs every candidate's truth
        truth = pool_mm if pool_mm is not None else forward_kinematics(pool_dh)
    result = run_active_loop(config, pool_dh, label, truth, progress)
    chain = result.model.chain_
    summary = result.summary() | {
        "preset": config.preset,
        "pool": {"size": len(pool_dh), "source": source},
        "label_calls": fk_calls,
        "oracle": config.selection == "max_error",
        "pca_components": chain.n_components_,
        "pca_cumulative_variance": chain.cumulative_variance_[:60].round(6).tolist(),
        "outliers_removed": chain.n_removed_,
        "seconds": time.perf_counter() - start,
    }
    manifest = {
        "config": config.model_dump(),
        "seed": config.seed,
        "model": result.model.get_model_params(),
        "schema": SCHEMA,
        "nominal_mm": nominal_trajectory_mm().tolist(),
        "tolerance_mm": config.tolerance_mm,
        "training": summary,
    }
    artifacts = {"preprocessing": chain, "regressors": result.model.regressors_}
    return store.publish(store_dir, config.name, artifacts, manifest)
