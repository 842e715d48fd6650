"""A data bundle served: the same numbers as the fitted estimator, bit for bit (linear
kernel, every study) or as close as numpy allows (rbf); every way its files can disagree
refused in one line naming the bundle, the file and the field."""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.bundles import store
from app.bundles.load import STATE_JSON, STATE_NPZ, load_served_model, model_files, served_model
from app.domain.study import SPEC_STUDY, Study, load_study
from app.domain.uncertainty import sample_dh
from app.learning.config import load_config
from app.learning.model import ATGPRegressor
from app.runs.train import run_training
from app.scoring import OUTPUTS, ServedModel, score

ROOT = Path(__file__).resolve().parents[2]
STUDIES = [None, ROOT / "tests/fixtures/ur10e-place.study.json", ROOT / "docs/studies/puma-weld.json",
           ROOT / "docs/studies/ur3-bench.json"]  # fmt: skip


def _trained(study: Study, preset: str = "default", **overrides: Any) -> tuple[ATGPRegressor, dict[str, Any], dict[str, bytes]]:
    trained = run_training(load_config(preset, **overrides), study=study)
    return trained.result.model, trained.manifest, trained.files


def _published(tmp_path: Path, manifest: dict[str, Any], files: dict[str, bytes]) -> ServedModel:
    store.publish(tmp_path, "m", files, manifest, signing_key=None)
    return load_served_model(tmp_path, key=None)


def _inputs(study: Study, n: int = 5000) -> np.ndarray:
    dh = sample_dh(n, 404, study=study)
    dh[:2, :, study.columns.index("theta2")] += 4.0  # two trajectories out of domain
    return dh


@pytest.mark.parametrize("study_file", STUDIES, ids=lambda p: "spec" if p is None else p.stem)
def test_a_linear_kernel_data_bundle_predicts_what_the_fitted_estimator_does_bit_for_bit(
    tmp_path: Path, study_file: Path | None
) -> None:
    study = SPEC_STUDY if study_file is None else load_study(study_file)
    model, manifest, files = _trained(study, pool_size=1500)
    served = _published(tmp_path, manifest, files)
    dh = _inputs(study)
    mean, std = served.surrogate.predict(dh, return_std=True)
    ref_mean, ref_std = model.predict(dh, return_std=True)
    assert np.array_equal(mean, ref_mean) and np.array_equal(std, ref_std)
    assert np.array_equal(served.surrogate.out_of_domain(dh), model.out_of_domain(dh))
    assert served.surrogate.out_of_domain(dh)[:2].all()
    for got, want in zip(served.surrogate.predict_one(dh[5:6]), model.predict_one(dh[5:6]), strict=True):  # type: ignore[attr-defined]
        assert np.array_equal(got, want)
    reference = ServedModel("m", "v", model, served.nominal_mm, served.tolerance_mm, {}, study=study)
    for a, b in ((score(served, dh), score(reference, dh)), (score(served, dh[7:8]), score(reference, dh[7:8]))):
        for output in OUTPUTS:
            assert np.array_equal(getattr(a, output.name), getattr(b, output.name)), output.name


def test_the_paper_s_rbf_preset_as_data_matches_scikit_learn(tmp_path: Path) -> None:
    """The kernel, distances and PCA are scikit-learn's arithmetic to the bit; the std's
    triangular solve is a product with the inverse factor. Measured on these 4,000
    trajectories (pool 1,500): at most 1.2e-13 mm apart in the mean (one ulp of a position,
    where BLAS rounds the same product differently) and 5.5e-12 mm in the std (~0.3 mm)."""
    model, manifest, files = _trained(SPEC_STUDY, "paper", pool_size=1500)
    served = _published(tmp_path, manifest, files)
    dh = sample_dh(4000, 405, study=SPEC_STUDY)
    mean, std = served.surrogate.predict(dh, return_std=True)
    ref_mean, ref_std = model.predict(dh, return_std=True)
    assert float(np.abs(mean - ref_mean).max()) <= 1e-12
    assert float(np.abs(std - ref_std).max()) <= 1e-10
    assert np.array_equal(served.surrogate.out_of_domain(dh), model.out_of_domain(dh))


@pytest.fixture(scope="module")
def default_files() -> tuple[ATGPRegressor, dict[str, Any], dict[str, bytes]]:
    return _trained(SPEC_STUDY, pool_size=1500)


def _npz(files: dict[str, bytes]) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(files[STATE_NPZ]), allow_pickle=False) as npz:
        return {k: npz[k] for k in npz.files}


def _refused(tmp_path: Path, manifest: dict[str, Any], files: dict[str, bytes], *needles: str) -> str:
    """Published as given (the hashes then match: a broken trainer, or one who rewrote them)."""
    store.publish(tmp_path, "m", files, manifest, signing_key=None)
    with pytest.raises(store.BundleInvalid) as info:
        load_served_model(tmp_path, key=None)
    msg = str(info.value)
    assert "\n" not in msg and "bundle m/" in msg and str(tmp_path) not in msg
    for needle in needles:
        assert needle in msg, (needle, msg)
    return msg


def test_arrays_that_do_not_match_their_json_are_refused(tmp_path: Path, default_files: Any) -> None:
    model, manifest, files = default_files
    doc, arrays = model.to_state()
    arrays = dict(arrays)
    arrays["plan.w"] = arrays["plan.w"][:, :, :-1]
    _refused(tmp_path / "a", manifest, model_files(doc, arrays), STATE_NPZ, "'plan.w'", "shape", STATE_JSON)
    arrays = dict(model.to_state()[1])
    del arrays["chain.center"]
    _refused(tmp_path / "b", manifest, model_files(doc, arrays), STATE_NPZ, "'chain.center'", "missing")
    arrays = dict(model.to_state()[1])
    arrays["structure.index"] = arrays["structure.index"].astype(np.float64)
    _refused(tmp_path / "c", manifest, model_files(doc, arrays), "'structure.index'", "dtype")
    bad = json.loads(json.dumps(doc))
    bad["plan"]["p"] += 1
    _refused(tmp_path / "d", manifest, model_files(bad, model.to_state()[1]), STATE_JSON, "'plan.p'")
    bad = json.loads(json.dumps(doc))
    bad["format"] = 9
    _refused(tmp_path / "e", manifest, model_files(bad, model.to_state()[1]), STATE_JSON, "'format'")
    other = load_study(STUDIES[1])  # type: ignore[arg-type]
    _refused(tmp_path / "f", manifest | {"study": other.to_dict()}, files, STATE_JSON, "study")


def test_a_truncated_npy_inside_the_bundle_is_refused(tmp_path: Path, default_files: Any) -> None:
    _, manifest, files = default_files
    raw = bytearray(files[STATE_NPZ])
    # Shorten the data of the first member in the archive and patch its sizes, so the zip
    # itself stays readable: the member's NPY header then declares more than it holds.
    import zipfile

    with zipfile.ZipFile(io.BytesIO(bytes(raw))) as z:
        first = z.infolist()[0]
        members = {i.filename: z.read(i.filename) for i in z.infolist()}
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as z:
        for name, data in members.items():
            z.writestr(name, data[:-16] if name == first.filename else data)
    msg = _refused(tmp_path, manifest, {**files, STATE_NPZ: out.getvalue()}, STATE_NPZ, first.filename, "truncated")
    assert "declares shape" in msg


def test_a_pickle_inside_the_npz_is_refused_and_never_run(tmp_path: Path, default_files: Any) -> None:
    model, manifest, files = default_files
    marker = tmp_path / "ran"
    arrays = model.to_state()[1]
    trap = np.empty(1, dtype=object)
    trap[0] = _Trap(marker)
    buf = io.BytesIO()
    np.savez(buf, **(dict(arrays) | {"chain.center": trap}))
    _refused(tmp_path / "s", manifest, {**files, STATE_NPZ: buf.getvalue()}, STATE_NPZ, "Python objects")
    assert not marker.exists()


class _Trap:
    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self) -> tuple[Any, tuple[str]]:
        import os

        return (os.mkdir, (self.marker,))


def test_a_bundle_served_from_shipped_bytes_is_the_same(tmp_path: Path, default_files: Any) -> None:
    _, manifest, files = default_files
    b = store.publish(tmp_path, "m", files, manifest, signing_key=None)
    shipped = served_model(store.verify_files("m", b.version, b.files, None))
    on_disk = load_served_model(tmp_path, key=None)
    dh = sample_dh(100, 3, study=SPEC_STUDY)
    assert np.array_equal(shipped.surrogate.predict(dh), on_disk.surrogate.predict(dh))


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
