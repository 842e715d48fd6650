"""atgp migrate (pickled bundles of earlier versions into data bundles) and atgp export
(a data bundle's scikit-learn estimator)."""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path
from typing import Any

import joblib
import numpy as np
import pytest
from conftest import ORIENTATION_STUDY

from app.bundles import store
from app.bundles.convert import export, migrate
from app.bundles.load import load_served_model
from app.domain.study import SPEC_STUDY, Study
from app.domain.uncertainty import sample_dh
from app.learning.config import load_config
from app.learning.model import ATGPRegressor
from app.learning.rebuild import estimator_from_parts
from app.runs.train import run_training


def write_pickled_store(
    root: Path, name: str = "default", version: str = "20250101T000000000000Z", study: Study = SPEC_STUDY
) -> ATGPRegressor:
    """A store as the pickled format left it: joblib artifacts, a manifest without 'format',
    plain-text pointers; with an orientation tolerance, the rotation model as that format
    held it (``rotation_regressors``, ``rotation_model``, ``fallback_std_deg``). Returns the
    estimator its artifacts hold."""
    trained = run_training(load_config("default", pool_size=1500), study=study)
    model = trained.result.model
    path = root / name / version
    path.mkdir(parents=True)
    artifacts = {}
    parts: list[tuple[str, Any]] = [("preprocessing", model.chain_), ("regressors", model.regressors_)]
    if model.rotation_ is not None:
        parts.append(("rotation_regressors", model.rotation_.regressors_))
    for key, obj in parts:
        buf = io.BytesIO()
        joblib.dump(obj, buf)
        (path / f"{key}.joblib").write_bytes(buf.getvalue())
        artifacts[key] = {"file": f"{key}.joblib", "sha256": hashlib.sha256(buf.getvalue()).hexdigest(), "bytes": len(buf.getvalue())}
    fields = {k: v for k, v in trained.manifest.items() if k != "provenance"}
    fields["training"] = fields["training"] | {"pool": {"size": 1500, "source": "/home/someone/data.npz"}}
    if model.rotation_ is not None:
        fields |= {"rotation_model": model.rotation_.get_model_params(), "fallback_std_deg": model.rotation_.fallback_std_mm_.tolist()}
    doc = fields | {"name": name, "version": version, "created": "2025-01-01T00:00:00Z", "libraries": {}, "artifacts": artifacts}
    (path / "manifest.json").write_text(json.dumps(doc))
    (root / name / "latest").write_text(version)
    (root / "latest").write_text(f"{name}/{version}")
    return model


def test_a_pickled_store_is_refused_until_migrated(tmp_path: Path) -> None:
    write_pickled_store(tmp_path)
    with pytest.raises(store.StoreError, match="atgp migrate"):
        load_served_model(tmp_path, key=None)
    with pytest.raises(store.StoreError, match=r"pickled bundle.*atgp migrate"):
        load_served_model(tmp_path, "default", "20250101T000000000000Z", key=None)


def test_migrate_keeps_the_predictions_and_moves_local_paths_to_provenance(tmp_path: Path) -> None:
    model = write_pickled_store(tmp_path)
    old = estimator_from_parts(model.get_model_params(), model.chain_, model.regressors_, study=SPEC_STUDY, fallback_std_mm=model.fallback_std_mm_)
    (done,) = migrate(tmp_path)
    assert (done.name, done.old_version) == ("default", "20250101T000000000000Z")
    served = load_served_model(tmp_path, key=None)
    assert served.version == done.new_version
    dh = sample_dh(3000, 8, study=SPEC_STUDY)
    for got, want in zip(served.surrogate.predict(dh, return_std=True), old.predict(dh, return_std=True), strict=True):
        assert np.array_equal(got, want)
    manifest = store.load(tmp_path, key=None).manifest
    assert manifest.training["pool"]["source"] == "file" and "/home/someone" not in json.dumps(manifest.public())
    assert manifest.provenance == {"migrated_from": "default/20250101T000000000000Z", "target_data": "/home/someone/data.npz"}
    assert migrate(tmp_path) == []  # done once: nothing left


def test_migrate_keeps_an_orientation_bundles_rotations(tmp_path: Path) -> None:
    """A pickled bundle of an orientation study (its rotation model in ``rotation_regressors``
    and the manifest's ``rotation_model`` and ``fallback_std_deg``) becomes a data bundle
    whose state holds the rotation model: the same rotations, bit for bit."""
    study = Study.from_dict(ORIENTATION_STUDY)
    model = write_pickled_store(tmp_path, "drill", study=study)
    assert model.rotation_ is not None
    (done,) = migrate(tmp_path)
    served = load_served_model(tmp_path, "drill", key=None)
    assert served.version == done.new_version
    manifest = store.load(tmp_path, "drill", key=None).manifest.to_dict()
    assert "rotation_model" not in manifest and "fallback_std_deg" not in manifest  # in the state now
    dh = sample_dh(2000, 8, study=study)
    dh[:1, :, study.columns.index("theta2")] += 4.0  # out of domain: the rotation's fallback
    for got, want in zip(served.surrogate.predict_rotation(dh), model.predict_rotation(dh), strict=True):
        assert np.array_equal(got, want)
    for got, want in zip(served.surrogate.fallback_rotation(dh[:1]), model.fallback_rotation(dh[:1]), strict=True):
        assert np.array_equal(got, want)


def test_export_writes_an_estimator_that_predicts_what_the_bundle_does(tmp_path: Path, default_store: Path) -> None:
    out = tmp_path / "model.joblib"
    bundle = export(default_store, None, None, out)
    estimator: Any = joblib.load(out)
    assert isinstance(estimator, ATGPRegressor) and len(estimator.regressors_) == 30
    served = load_served_model(default_store, bundle.name, bundle.version)
    dh = sample_dh(2000, 9, study=SPEC_STUDY)
    for got, want in zip(estimator.predict(dh, return_std=True), served.surrogate.predict(dh, return_std=True), strict=True):
        assert np.array_equal(got, want)
    # Its scikit-learn regressors are the fitted ones: each one's own predict agrees too.
    from app.learning.reference import predict_one_by_one

    mean, _ = predict_one_by_one(estimator, dh[:50])
    np.testing.assert_allclose(mean, served.surrogate.predict(dh[:50]), rtol=0, atol=1e-6)


def test_export_rebuilds_the_rotation_model_of_an_orientation_bundle(tmp_path: Path, orientation_store: Path) -> None:
    out = tmp_path / "model.joblib"
    bundle = export(orientation_store, None, None, out)
    estimator: Any = joblib.load(out)
    served = load_served_model(orientation_store, bundle.name, bundle.version)
    rotation = estimator.rotation_
    assert isinstance(rotation, ATGPRegressor) and rotation.target == "rotvec_deg" and rotation.chain_ is estimator.chain_
    assert rotation.get_model_params() == estimator.get_model_params() | {"features": rotation.features, "target": "rotvec_deg"}
    dh = sample_dh(2000, 9, study=served.study)
    for got, want in zip(estimator.predict_rotation(dh), served.surrogate.predict_rotation(dh), strict=True):
        assert np.array_equal(got, want)
    for got, want in zip(estimator.predict_rotation(dh[:1]), served.surrogate.predict_rotation(dh[:1]), strict=True):
        assert np.array_equal(got, want)
    from app.learning.reference import predict_one_by_one  # its scikit-learn regressors are the fitted ones

    mean, _ = predict_one_by_one(rotation, dh[:50])
    np.testing.assert_allclose(mean, served.surrogate.predict_rotation(dh[:50])[0], rtol=0, atol=1e-8)
