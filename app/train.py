"""Offline training: pool → active loop → published bundle (preprocessing + 3T regressors)."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from app import store
from app.datasets import load_labelled
from app.domain.study import SPEC_STUDY, Study
from app.domain.uncertainty import sample_dh
from app.learning.active import Iteration, run_active_loop
from app.learning.config import TrainConfig

__all__ = ["train"]


def train(
    config: TrainConfig,
    store_dir: Path,
    target_data: Path | None = None,
    progress: Callable[[Iteration], None] | None = None,
    study: Study = SPEC_STUDY,
    name: str | None = None,
) -> store.Bundle:
    """Run the config's pipeline on ``study`` and publish the bundle as ``name`` (default:
    the config's); returns it."""
    name = name or config.name
    store.check_name(name)  # refuse a name publish would refuse before training, not after
    start = time.perf_counter()
    if target_data is not None:
        pool_dh, pool_mm = load_labelled(target_data, study)
        if len(pool_dh) < config.max_labels:
            raise ValueError(
                f"{target_data}: {len(pool_dh)} trajectories, fewer than max_labels={config.max_labels}"
            )
        source = str(target_data)
    else:
        pool_dh = sample_dh(config.pool_size, config.seed, study)
        pool_mm = None
        source = f"simulated, seed {config.seed}"
    fk_calls = 0

    def label(indices: NDArray[np.intp]) -> NDArray[np.float64]:
        nonlocal fk_calls
        fk_calls += len(indices)
        return pool_mm[indices] if pool_mm is not None else study.forward_kinematics(pool_dh[indices])

    truth = None
    if config.selection == "max_error":  # the paper's oracle needs every candidate's truth
        truth = pool_mm if pool_mm is not None else study.forward_kinematics(pool_dh)
    result = run_active_loop(config, pool_dh, label, truth, progress, study)
    model = result.model
    chain = model.chain_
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
    if model.features != "pca":
        summary["structure"] = model.structure_.describe()
    manifest = {
        "config": config.model_dump(),
        "seed": config.seed,
        "study": study.to_dict(),
        "model": model.get_model_params(),
        "schema": study.io_schema(),
        "nominal_mm": study.nominal_trajectory_mm().tolist(),
        "tolerance_mm": study.tolerance_mm,
        "fallback_std_mm": model.fallback_std_mm_.tolist(),
        "training": summary,
    }
    artifacts = {"preprocessing": chain, "regressors": model.regressors_}
    return store.publish(store_dir, name, artifacts, manifest)
