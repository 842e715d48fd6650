"""Bundles to and from scikit-learn: ``atgp migrate`` and ``atgp export --sklearn``.

:func:`migrate` converts the pickled bundles of earlier versions into data bundles. It is
the one place that still unpickles: run it only on a store you trust (its artifacts'
hashes are checked, but whoever could write the store could also have rewritten them).
For each name it takes the version its ``latest`` pointer names, rebuilds the estimator
exactly as the old loader did (:func:`app.learning.rebuild.estimator_from_parts`; with an orientation
tolerance, its rotation model from ``rotation_model``, ``rotation_regressors`` and
``fallback_std_deg`` too, which the new state holds), and publishes its state
as a new version of that name, signed when ``$ATGP_SIGNING_KEY_FILE`` is set; the old
directories stay (loaders refuse them) until you delete them.

:func:`export` goes the other way for those who want the scikit-learn objects: the fitted
:class:`~app.learning.model.ATGPRegressor` rebuilt from a verified data bundle's arrays
(no refit: the same numbers, so it predicts what the bundle predicts), written with
joblib. That file is for your own Python session; no loader of this project reads it.
"""

from __future__ import annotations

import hashlib
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from app.bundles import publishing, store
from app.bundles.load import model_files, read_state
from app.domain.study import Study, StudyError
from app.files.atomic import replacing

if TYPE_CHECKING:  # scikit-learn only where it is used
    from app.learning.model import ATGPRegressor

__all__ = ["Migrated", "estimator", "export", "migrate"]

_PUBLIC_TRAINING = ("labels", "pool")


@dataclass(frozen=True)
class Migrated:
    """One name converted: the pickled version it came from and the data version it became."""

    name: str
    old_version: str
    new_version: str


def estimator(bundle: store.Bundle) -> ATGPRegressor:
    """The fitted :class:`~app.learning.model.ATGPRegressor` of a verified bundle, its
    scikit-learn objects rebuilt from the arrays (no refit)."""
    from app.learning.rebuild import estimator_from_state

    doc, arrays = read_state(bundle)
    m = bundle.manifest
    try:
        return estimator_from_state(dict(m.model), doc, arrays, Study.from_dict(m.study), m.fallback_std_mm)
    except (ValueError, StudyError) as exc:
        raise store.BundleInvalid(f"bundle {bundle.name}/{bundle.version}: cannot be rebuilt ({exc})") from None


def export(store_dir: Path, name: str | None, version: str | None, out: Path) -> store.Bundle:
    """Write the fitted estimator of a verified bundle to ``out`` with joblib; returns the bundle."""
    import joblib

    bundle = store.load(store_dir, name, version)
    model = estimator(bundle)
    with replacing(out) as tmp:
        joblib.dump(model, tmp)
    return bundle


def _old_pointer(path: Path) -> str | None:
    """The text of a pointer of the pickled store format ("version" or "name/version")."""
    try:
        text = path.read_bytes()[:256].decode("ascii").strip()
    except (OSError, UnicodeDecodeError):
        return None
    return None if text.startswith("{") else text


def _old_manifest(path: Path) -> dict[str, Any] | None:
    """A pickled bundle's manifest (no ``format`` field), else None."""
    try:
        doc = json.loads((path / store.MANIFEST).read_bytes().decode("utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return doc if isinstance(doc, dict) and "format" not in doc else None


def _unpickled(path: Path, bid: str, manifest: dict[str, Any]) -> dict[str, Any]:
    """The old bundle's artifacts, each checked against its recorded size and SHA-256 first."""
    import joblib

    out = {}
    for key, entry in (manifest.get("artifacts") or {}).items():
        file = str(entry.get("file", ""))
        if not store.is_token(file):
            raise store.BundleInvalid(f"bundle {bid}: artifact {key!r} names no plain file")
        data = store.read_regular(path / file, None, f"bundle {bid}: {file}")
        if data is None or len(data) != entry.get("bytes") or hashlib.sha256(data).hexdigest() != entry.get("sha256"):
            raise store.BundleInvalid(f"bundle {bid}: {file} is missing or does not match its recorded size and sha256")
        try:
            out[key] = joblib.load(io.BytesIO(data))
        except Exception as exc:  # anything an unpickler raises
            raise store.BundleInvalid(f"bundle {bid}: {file} failed to unpickle ({type(exc).__name__}: {exc})") from None
    return out


def _fields(old: dict[str, Any], bid: str) -> dict[str, Any]:
    """The new manifest's fields from an old one: local paths and commands move to provenance."""
    training = dict(old.get("training") or {})
    provenance: dict[str, Any] = {"migrated_from": bid}
    pool = dict(training.get("pool") or {})
    if pool and not str(pool.get("source", "")).startswith("simulated"):
        provenance["target_data"], pool["source"] = pool.get("source"), "file"
        training["pool"] = pool
    if isinstance(training.get("labels"), dict):
        labels = training["labels"]
        provenance["labels"] = {k: v for k, v in labels.items() if k not in ("measured", "calls")}
        training["labels"] = {k: labels.get(k) for k in ("source", "measured", "calls")}
    keep = ("config", "seed", "study", "model", "schema", "nominal_mm", "tolerance_mm", "fallback_std_mm")
    fields = {k: old[k] for k in keep if k in old}
    fields.setdefault("fallback_std_mm", [1e-6, 1e-6, 1e-6])  # what the old loader used without one
    return fields | {"training": training, "provenance": provenance}


def _convert(root: Path, name: str, version: str, out: Path) -> Migrated:
    from app.learning.rebuild import estimator_from_parts

    bid = f"{name}/{version}"
    path = root / name / version
    old = _old_manifest(path)
    if old is None:
        raise store.BundleInvalid(f"bundle {bid}: not a pickled bundle (no manifest of the old format)")
    if "study" not in old:
        raise store.BundleInvalid(f"bundle {bid}: its manifest holds no study (written by a much older version: retrain it)")
    parts = _unpickled(path, bid, old)
    try:
        study = Study.from_dict(old["study"])
        rotation = None
        if study.orientation:  # its rotation model: its own regressors on the same chain
            rotation = estimator_from_parts(dict(old["rotation_model"]), parts["preprocessing"],
                                            parts["rotation_regressors"], study=study,
                                            fallback_std_mm=old["fallback_std_deg"])  # fmt: skip
        model = estimator_from_parts(
            dict(old["model"]), parts["preprocessing"], parts["regressors"], study=study,
            fallback_std_mm=old.get("fallback_std_mm"), rotation=rotation,
        )  # fmt: skip
    except (KeyError, TypeError, ValueError, StudyError) as exc:
        raise store.BundleInvalid(f"bundle {bid}: does not describe an ATGP model ({exc})") from None
    fields = _fields(old, bid)
    if out == root:  # the old pointer goes as the new version takes its place
        (root / name / store.LATEST).unlink(missing_ok=True)
    bundle = publishing.publish(out, name, model_files(*model.to_state()), fields)
    return Migrated(name, version, bundle.version)


def migrate(store_dir: Path, out_dir: Path | None = None) -> list[Migrated]:
    """Convert the latest pickled version of every name of ``store_dir`` into a data bundle
    of format 2 (:data:`app.bundles.manifest.FORMAT`), published to ``out_dir`` (default: the same store). Names whose latest is
    already a data bundle are left alone, so running it again finishes an interrupted run."""
    root, out = Path(store_dir), Path(out_dir) if out_dir is not None else Path(store_dir)
    if not root.is_dir():
        raise store.BundleNotFound(f"store {root} does not exist")
    default = _old_pointer(root / store.LATEST)
    names = sorted(p.name for p in root.iterdir() if store.is_token(p.name) and p.name != store.LATEST and p.is_dir())
    todo = []
    for name in names:
        version = _old_pointer(root / name / store.LATEST)
        if version is not None and store.is_token(version) and _old_manifest(root / name / version) is not None:
            todo.append((name, version))
    if out == root and default is not None:
        (root / store.LATEST).unlink()  # every publish below rewrites it; the old default's name goes last
    default_name = default.split("/")[0] if default else None
    todo.sort(key=lambda item: item[0] == default_name)
    return [_convert(root, name, version, out) for name, version in todo]
