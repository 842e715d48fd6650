"""Offline training: pool → active loop → published bundle (preprocessing + 3T regressors).

Labels come from one of three places: the study's exact FK (simulated candidates, the
default), a labelled pool of the user's (``target_data``: the loop picks from it and a
label reveals a stored position), or a :class:`~app.runs.labels.LabelSource` that
measures the simulated candidates the loop picks (``labels``: a program, a campaign).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.bundles import publishing, store
from app.bundles.load import model_files
from app.domain.study import Study
from app.domain.study_io import io_schema
from app.domain.uncertainty import sample_dh
from app.errors import BadInput
from app.files.datasets import DataError, check_measured, load_labelled, load_rotations
from app.learning.active import Iteration, LoopResult, run_active_loop
from app.learning.config import TrainConfig
from app.learning.long_paths import candidate_pool_size
from app.learning.model import ATGPRegressor
from app.runs.labels import LabelError, LabelSource

__all__ = ["Trained", "run_training", "train"]


@dataclass(frozen=True)
class Trained:
    """A trained model before publishing: the loop's result, the manifest's fields (all but
    the identity the store sets) and the bundle's files (:func:`app.bundles.load.model_files`)."""

    result: LoopResult
    manifest: dict[str, Any]
    files: dict[str, bytes]


def train(
    config: TrainConfig,
    store_dir: Path,
    target_data: Path | None = None,
    progress: Callable[[Iteration], None] | None = None,
    *,
    study: Study,
    name: str | None = None,
    labels: LabelSource | None = None,
) -> store.Bundle:
    """Run the config's pipeline on ``study`` and publish the bundle as ``name`` (default:
    the config's); returns it. See :func:`run_training` for ``target_data`` and ``labels``."""
    name = name or config.name
    store.check_name(name)  # refuse a name publish would refuse before training, not after
    trained = run_training(config, study=study, target_data=target_data, labels=labels, progress=progress)
    return publishing.publish(store_dir, name, trained.files, trained.manifest)


def run_training(
    config: TrainConfig,
    *,
    study: Study,
    target_data: Path | None = None,
    labels: LabelSource | None = None,
    progress: Callable[[Iteration], None] | None = None,
    fitted: Callable[[ATGPRegressor], None] | None = None,
) -> Trained:
    """The active loop on ``study`` and the manifest of its model, nothing written.

    ``target_data``: an NPZ of ``dh`` and ``position_mm`` to pick from instead of simulated
    candidates. ``labels``: measures the simulated candidates the loop picks instead of
    the study's FK; its failures (:class:`~app.runs.labels.LabelError`) propagate.
    ``fitted`` sees every model the loop fits (:func:`~app.learning.active.run_active_loop`).
    The manifest's ``training.stop`` says why the loop stopped (``reason``: ``target``,
    ``budget`` or ``pool``), after how many ``labels``, and the rule's figures
    (``criterion``) against their ``threshold``.
    """
    if target_data is not None and labels is not None:
        raise BadInput("give either target data or a label source, not both")
    if labels is not None and study.orientation:
        raise BadInput(
            f"study {study.name} has an orientation tolerance, and a label source measures positions only: "
            "train it on simulated labels or --target-data with rotvec_deg"
        )
    if labels is not None and config.selection == "max_error":
        raise BadInput(
            "selection max_error needs every candidate's true position, and a label source measures "
            "only what the loop picks: choose selection max_std or u"
        )
    if not study.uncertain_columns:
        raise BadInput(f"study {study.name} has no uncertain column: there is nothing to learn")
    start = time.perf_counter()
    provenance: dict[str, Any] = {}  # what only the trainer's machine knows: for admin, never public
    pool_rot = None
    if target_data is not None:
        pool_dh, pool_mm = load_labelled(target_data, study=study)
        pool_rot = load_rotations(target_data, len(pool_dh), study=study) if study.orientation else None
        if len(pool_dh) < config.max_labels:
            raise DataError(
                f"{target_data}: {len(pool_dh)} trajectories, fewer than max_labels={config.max_labels}"
            )
        source, provenance["target_data"] = "file", str(target_data)
    else:
        pool_dh = sample_dh(candidate_pool_size(config, study), config.seed, study=study)
        pool_mm = None
        source = f"simulated, seed {config.seed}"
    calls: list[int] = []

    def label(indices: NDArray[np.intp]) -> NDArray[np.float64]:
        calls.append(len(indices))
        if labels is not None:
            measured = labels.measure(pool_dh[indices])
            try:
                return check_measured(measured, len(indices), study, "label source")
            except DataError as exc:
                raise LabelError(str(exc)) from None
        return pool_mm[indices] if pool_mm is not None else study.forward_kinematics(pool_dh[indices])

    def label_rotation(indices: NDArray[np.intp]) -> NDArray[np.float64]:
        return pool_rot[indices] if pool_rot is not None else study.rotvec_deg(pool_dh[indices])

    truth = None
    if config.selection == "max_error":  # the paper's oracle needs every candidate's truth
        truth = pool_mm if pool_mm is not None else study.forward_kinematics(pool_dh)
    result = run_active_loop(
        config, pool_dh, label, truth, progress, study=study, fitted=fitted,
        label_rotation=label_rotation if study.orientation else None,
    )  # fmt: skip
    model = result.model
    chain = model.chain_
    summary = result.summary() | {
        "preset": config.preset,
        "pool": {"size": len(pool_dh), "source": source},
        "oracle": config.selection == "max_error",
        "pca_components": chain.n_components_,
        "pca_cumulative_variance": chain.cumulative_variance_[:60].round(6).tolist(),
        "outliers_removed": chain.n_removed_,
        "seconds": time.perf_counter() - start,
    }
    if model.features != "pca":
        summary["structure"] = model.structure_.describe()
    if labels is not None:  # how many in public; what measured them (a command line, a path) for admin
        described = labels.describe()
        summary["labels"] = {"source": described.get("source"), "measured": sum(calls), "calls": calls}
        provenance["labels"] = described
    manifest = {
        "config": config.model_dump(),
        "seed": config.seed,
        "study": study.to_dict(),
        "model": model.get_model_params(),
        "schema": io_schema(study),
        "nominal_mm": study.nominal_trajectory_mm().tolist(),
        "tolerance_mm": study.tolerance_mm,
        "fallback_std_mm": model.fallback_std_mm_.tolist(),
        "training": summary,
        "provenance": provenance,
    }
    if model.rotation_ is not None:  # its arrays are in the state (the surrogate's "rotation")
        rotation = model.rotation_
        summary["rotation_structure"] = rotation.structure_.describe() if rotation.features != "pca" else None
        summary["rotation_determined"] = bool(rotation.determined_.all())
    return Trained(result, manifest, model_files(*model.to_state()))
