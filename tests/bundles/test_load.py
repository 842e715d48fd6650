"""From a published bundle to a ServedModel, and scoring with it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.bundles import store
from app.bundles.load import load_served_model
from app.domain.failure import p_fail
from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import sample_dh, simulate
from app.learning.model import ATGPRegressor
from app.scoring import score


def _in_memory(bundle: store.Bundle) -> ATGPRegressor:
    return ATGPRegressor.from_parts(
        dict(bundle.manifest["model"]), bundle.artifacts["preprocessing"], bundle.artifacts["regressors"], study=SPEC_STUDY
    )


def test_loaded_model_predicts_what_the_trained_one_does(
    default_bundle: store.Bundle, default_store: Path
) -> None:
    served = load_served_model(default_store)
    assert (served.name, served.version) == (default_bundle.name, default_bundle.version)
    assert served.tolerance_mm == 1.35
    np.testing.assert_array_equal(served.nominal_mm, SPEC_STUDY.nominal_trajectory_mm())
    assert served.manifest == default_bundle.manifest
    dh = sample_dh(3000, 99, study=SPEC_STUDY)
    mean, std = served.surrogate.predict(dh, return_std=True)
    ref_mean, ref_std = _in_memory(default_bundle).predict(dh, return_std=True)
    np.testing.assert_array_equal(mean, ref_mean)
    np.testing.assert_array_equal(std, ref_std)
    explicit = load_served_model(default_store, default_bundle.name, default_bundle.version)
    np.testing.assert_array_equal(explicit.surrogate.predict(dh), mean)


def test_score_agrees_with_its_definitions(default_store: Path) -> None:
    served = load_served_model(default_store)
    dh, truth = simulate(4000, 2024, study=SPEC_STUDY)
    s = score(served, dh)
    mean, std = served.surrogate.predict(dh, return_std=True)
    np.testing.assert_array_equal(s.mean_mm, mean)
    np.testing.assert_array_equal(s.std_mm, std)
    dev = np.linalg.norm(mean - SPEC_STUDY.nominal_trajectory_mm(), axis=-1)
    np.testing.assert_allclose(s.deviation_mm, dev, rtol=1e-15)
    np.testing.assert_array_equal(s.step_pass, s.deviation_mm <= 1.35)
    np.testing.assert_array_equal(s.trajectory_pass, s.step_pass.all(axis=1))
    np.testing.assert_array_equal(s.p_fail, p_fail(mean, std, SPEC_STUDY.nominal_trajectory_mm(), 1.35))
    assert not s.out_of_domain.any()
    true_pass = (np.linalg.norm(truth - SPEC_STUDY.nominal_trajectory_mm(), axis=-1) <= 1.35).all(axis=1)
    assert s.summary.failures == int((~s.trajectory_pass).sum()) == int((~true_pass).sum())
    assert s.summary.n == 4000
    # A request's tolerance overrides the bundle's.
    loose = score(served, dh, tolerance_mm=5.0)
    assert loose.tolerance_mm == 5.0 and loose.trajectory_pass.all()
    with pytest.raises(ValueError, match="tolerance_mm must be > 0"):
        score(served, dh, tolerance_mm=0.0)
    with pytest.raises(ValueError, match="shape"):
        score(served, dh[:, :, :14])


def _republish(root: Path, bundle: store.Bundle, artifacts: dict[str, Any], **manifest: Any) -> None:
    reserved = {"name", "version", "created", "libraries", "artifacts"}
    fields = {k: v for k, v in bundle.manifest.items() if k not in reserved} | manifest
    store.publish(root, "broken", artifacts, {k: v for k, v in fields.items() if v is not None})


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"regressors": 29}, "do not describe an ATGP model"),
        ({"nominal_mm": None}, "do not describe an ATGP model"),
        ({"model": {"kernel": "linear", "bogus": 1}}, "do not describe an ATGP model"),
    ],
    ids=["29 regressors", "no nominal", "unknown model parameter"],
)
def test_bundles_that_are_not_atgp_models_are_invalid(
    tmp_path: Path, default_bundle: store.Bundle, change: dict[str, Any], match: str
) -> None:
    artifacts = dict(default_bundle.artifacts)
    manifest = {k: v for k, v in change.items() if k != "regressors"}
    if "regressors" in change:
        artifacts["regressors"] = artifacts["regressors"][: change["regressors"]]
    _republish(tmp_path, default_bundle, artifacts, **manifest)
    with pytest.raises(store.BundleInvalid, match=match) as info:
        load_served_model(tmp_path, "broken")
    assert "\n" not in str(info.value)


def test_missing_bundles_are_one_line_errors(tmp_path: Path, default_store: Path) -> None:
    with pytest.raises(store.StoreError) as info:
        load_served_model(tmp_path / "empty")
    assert "\n" not in str(info.value)
    with pytest.raises(store.BundleNotFound):
        load_served_model(default_store, "default", "20000101T000000000000Z")


def test_a_urdf_bundle_loads_and_scores_without_a_urdf_parser_in_a_fresh_process(tmp_path: Path) -> None:
    """The manifest's study holds the parsed chain: loading and scoring a URDF bundle (the
    service's and ``atgp score``'s path) imports neither yourdfpy nor trimesh nor lxml."""
    import json
    import shutil
    import subprocess
    import sys

    from app.domain.study import load_study
    from app.learning.config import load_config
    from app.runs.train import train

    fixtures = Path(__file__).resolve().parents[1] / "fixtures"
    shutil.copy(fixtures / "arm3.urdf", tmp_path / "arm3.urdf")
    doc = {
        "name": "arm3", "robot": {"urdf": "arm3.urdf", "base": "base_link", "tip": "tool0"},
        "path": [[0, 10, 20], [10, 20, 30], [20, 30, 40]], "tolerance_mm": 0.5,
        "uncertainty": {"theta1": {"dist": "normal", "std": 0.01}, "elbow.x": {"dist": "normal", "std": 0.1}},
    }  # fmt: skip
    (tmp_path / "arm3.study.json").write_text(json.dumps(doc))
    study = load_study(tmp_path / "arm3.study.json")
    bundle = train(load_config("default", pool_size=300), tmp_path / "store", study=study, name=study.name)
    (tmp_path / "arm3.urdf").unlink()
    code = f"""
import json, sys
import numpy as np
from app.bundles.load import load_served_model
from app.scoring import score
served = load_served_model({str(tmp_path / "store")!r})
print(json.dumps({{
    "modules": sorted(m for m in ("yourdfpy", "trimesh", "lxml") if m in sys.modules),
    "mean": score(served, served.study.nominal_dh()[None]).mean_mm.tolist(),
}}))
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    out = json.loads(done.stdout)
    assert out["modules"] == []
    served = load_served_model(tmp_path / "store")
    assert served.version == bundle.version
    np.testing.assert_array_equal(out["mean"], score(served, study.nominal_dh()[None]).mean_mm)
