"""From a verified bundle on disk to a :class:`~app.scoring.ServedModel`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from app.bundles import store
from app.domain.study import Study, StudyError
from app.learning.model import ATGPRegressor
from app.scoring import ServedModel

__all__ = ["load_served_model"]


def load_served_model(
    store_dir: Path | str, name: str | None = None, version: str | None = None
) -> ServedModel:
    """Load, verify (hashes, libraries, signature if a key is set) and assemble a bundle.

    Raises :class:`app.bundles.store.StoreError` subclasses with a one-line reason.
    """
    bundle = store.load(store_dir, name, version)
    where = f"bundle {bundle.name}/{bundle.version}"
    if "study" not in bundle.manifest:
        raise store.BundleInvalid(f"{where}: manifest holds no study (written by an older version: retrain it)")
    try:
        study = Study.from_dict(bundle.manifest["study"])
    except StudyError as exc:
        raise store.BundleInvalid(f"{where}: manifest's study is not valid: {exc}") from None
    try:
        rotation = None
        if study.orientation:  # the rotation model: its own regressors on the same chain
            rotation = ATGPRegressor.from_parts(
                dict(bundle.manifest["rotation_model"]),
                bundle.artifacts["preprocessing"],
                bundle.artifacts["rotation_regressors"],
                study=study,
                fallback_std_mm=bundle.manifest["fallback_std_deg"],
            )
        surrogate = ATGPRegressor.from_parts(
            dict(bundle.manifest["model"]),
            bundle.artifacts["preprocessing"],
            bundle.artifacts["regressors"],
            study=study,
            fallback_std_mm=bundle.manifest.get("fallback_std_mm"),
            rotation=rotation,
        )
        nominal = np.asarray(bundle.manifest["nominal_mm"], dtype=np.float64).reshape(study.n_steps, 3)
        tolerance = float(bundle.manifest["tolerance_mm"])
    except (KeyError, TypeError, ValueError) as exc:
        raise store.BundleInvalid(
            f"{where}: manifest or artifacts do not describe an ATGP model ({exc})"
        ) from None
    return ServedModel(bundle.name, bundle.version, surrogate, nominal, tolerance, bundle.manifest, study=study)
