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

from app.bundles import store
from app.bundles.convert import export, migrate
from app.bundles.load import load_served_model
from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import sample_dh
from app.learning.config import load_config
from app.learning.model import ATGPRegressor
from app.runs.train import run_training


def write_pickled_store(root: Path, name: str = "default", version: str = "20250101T000000000000Z") -> ATGPRegressor:
    """A store as the pickled format left it: joblib artifacts, a manifest without 'format',
    plain-text pointers. Returns the estimator its artifacts hold."""
    trained = run_training(load_config("default", pool_size=1500), study=SPEC_STUDY)
    model = trained.result.model
    path = root / name / version
    path.mkdir(parents=True)
    artifacts = {}
    for key, obj in (("preprocessing", model.chain_), ("regressors", model.regressors_)):
        buf = io.BytesIO()
        joblib.dump(obj, buf)
        (path / f"{key}.joblib").write_bytes(buf.getvalue())
        artifacts[key] = {"file": f"{key}.joblib", "sha256": hashlib.sha256(buf.getvalue()).hexdigest(), "bytes": len(buf.getvalue())}
    fields = {k: v for k, v in trained.manifest.items() if k != "provenance"}
    fields["training"] = fields["training"] | {"pool": {"size": 1500, "source": "/home/someone/data.npz"}}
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
    old = ATGPRegressor.from_parts(model.get_model_params(), model.chain_, model.regressors_, study=SPEC_STUDY, fallback_std_mm=model.fallback_std_mm_)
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
