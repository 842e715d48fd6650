"""A model bundle's files, and from a verified bundle to a :class:`~app.scoring.ServedModel`.

A model bundle holds two artifacts beside its manifest: ``surrogate.json`` (kinds,
scalars and names) and ``surrogate.npz`` (the arrays, stored NPY members), the state of
:mod:`app.learning.state`. Loading reads them as data: the NPZ's headers are checked
against its members' sizes, its arrays read with ``allow_pickle=False``, and the state
checked field by field against the manifest's study before the
:class:`~app.learning.served.ServedSurrogate` exists. Nothing here imports scikit-learn,
scipy or joblib.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.bundles import store
from app.bundles.verify import Bundle
from app.domain.study import Study, StudyError
from app.files.npzfile import npz_bytes, read_npz
from app.learning.served import ServedSurrogate
from app.learning.state import StateError, from_state
from app.scoring import ServedModel

__all__ = ["STATE_JSON", "STATE_NPZ", "load_served_model", "model_files", "read_state", "served_model"]

STATE_JSON = "surrogate.json"
STATE_NPZ = "surrogate.npz"


def model_files(doc: dict[str, Any], arrays: dict[str, NDArray[Any]]) -> dict[str, bytes]:
    """The artifacts of a model bundle from a surrogate's state (:func:`app.learning.state.to_state`)."""
    text = json.dumps(doc, indent=1, sort_keys=True, allow_nan=False) + "\n"
    return {STATE_JSON: text.encode("utf-8"), STATE_NPZ: bytes(npz_bytes(arrays))}


def read_state(bundle: Bundle) -> tuple[dict[str, Any], dict[str, NDArray[Any]]]:
    """The surrogate state of a verified bundle, as data: BundleInvalid naming the file and
    field when it is not one."""
    bid = f"{bundle.name}/{bundle.version}"
    try:
        doc = json.loads(bundle.artifact(STATE_JSON).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise store.BundleInvalid(f"bundle {bid}: {STATE_JSON} is not JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise store.BundleInvalid(f"bundle {bid}: {STATE_JSON}: expected a JSON object")
    try:
        arrays = read_npz(bundle.artifact(STATE_NPZ))
    except ValueError as exc:
        raise store.BundleInvalid(f"bundle {bid}: {STATE_NPZ}: {exc}") from None
    return doc, arrays


def served_model(bundle: Bundle) -> ServedModel:
    """The served model of a verified bundle; BundleInvalid (one line naming the bundle,
    the file and the field) when its files do not describe one."""
    bid = f"{bundle.name}/{bundle.version}"
    manifest = bundle.manifest
    try:
        study = Study.from_dict(manifest.study)
    except StudyError as exc:
        raise store.BundleInvalid(f"bundle {bid}: manifest.json: field 'study' is not a valid study: {exc}") from None
    doc, arrays = read_state(bundle)
    try:
        surrogate: ServedSurrogate = from_state(doc, arrays, study, manifest.fallback_std_mm, STATE_JSON, STATE_NPZ)
    except StateError as exc:
        raise store.BundleInvalid(f"bundle {bid}: {exc}") from None
    nominal = np.asarray(manifest.nominal_mm, dtype=np.float64)
    if nominal.shape != (study.n_steps, 3) or not np.isfinite(nominal).all():
        raise store.BundleInvalid(
            f"bundle {bid}: manifest.json: field 'nominal_mm' must be {study.n_steps} finite (x, y, z) rows"
        )
    return ServedModel(bundle.name, bundle.version, surrogate, nominal, manifest.tolerance_mm, manifest.to_dict(), study=study)


def load_served_model(
    store_dir: Path | str, name: str | None = None, version: str | None = None, *, key: store.Key = store.FROM_ENV
) -> ServedModel:
    """Load, verify (pointers, signature with a verify key, sizes and hashes) and assemble a
    bundle. Raises :class:`app.bundles.store.StoreError` subclasses with a one-line reason."""
    return served_model(store.load(store_dir, name, version, key=key))
