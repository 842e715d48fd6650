"""A data bundle served: the same numbers as the fitted estimator, bit for bit (linear
kernel, every study: modified DH, URDF chains, tools, orientation tolerances, long paths)
or as close as numpy allows (rbf); loaded and scored in a fresh process without
scikit-learn, scipy, joblib or a URDF parser; every way its files can disagree refused in
one line naming the bundle, the file and the field."""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import ORIENTATION_STUDY

from app.bundles import publishing, store
from app.bundles.load import STATE_JSON, STATE_NPZ, load_served_model, model_files, served_model
from app.domain.study import SPEC_STUDY, Study, load_study
from app.domain.uncertainty import sample_dh
from app.learning.config import load_config
from app.learning.model import ATGPRegressor
from app.runs.train import run_training
from app.scoring import ServedModel, outputs_of, score

ROOT = Path(__file__).resolve().parents[2]
STUDIES = [
    "spec",
    ROOT / "tests/fixtures/ur10e-place.study.json",
    ROOT / "docs/studies/puma-weld.json",
    ROOT / "docs/studies/ur3-bench.json",
    ROOT / "docs/studies/panda-glue.json",  # modified DH, a tool
    ROOT / "docs/studies/irb140-weld.json",  # URDF, uncertain joint origins, a tool
    ROOT / "docs/studies/kr16-glue.json",  # URDF, a tool, an orientation tolerance
    "ur5-drill",  # standard DH, a tool, an orientation tolerance (tests/conftest.py)
    "seam-80",  # a long path: the loop on 32 of its steps, the designs built in blocks of steps
]


def _study(entry: Path | str) -> Study:
    if entry == "spec":
        return SPEC_STUDY
    if entry == "ur5-drill":
        return Study.from_dict(ORIENTATION_STUDY)
    if entry == "seam-80":
        doc = SPEC_STUDY.to_dict() | {"name": "seam"}
        doc["path"] = {"from": [90, -28.4, 89.82, 58.67, -90, -179.99], "to": [60, -40, 100, 50, 90, -150], "steps": 80}
        return Study.from_dict(doc)
    return load_study(entry)


def _trained(study: Study, preset: str = "default", **overrides: Any) -> tuple[ATGPRegressor, dict[str, Any], dict[str, bytes]]:
    trained = run_training(load_config(preset, **overrides), study=study)
    return trained.result.model, trained.manifest, trained.files


def _published(tmp_path: Path, manifest: dict[str, Any], files: dict[str, bytes]) -> ServedModel:
    publishing.publish(tmp_path, "m", files, manifest, signing_key=None)
    return load_served_model(tmp_path, key=None)


def _inputs(study: Study, n: int = 5000) -> np.ndarray:
    dh = sample_dh(n, 404, study=study)
    dh[:2, :, study.columns.index("theta2")] += 4.0  # two trajectories out of domain
    return dh


@pytest.mark.parametrize("study_file", STUDIES, ids=lambda p: p if isinstance(p, str) else p.stem)
def test_a_linear_kernel_data_bundle_predicts_what_the_fitted_estimator_does_bit_for_bit(
    tmp_path: Path, study_file: Path | str
) -> None:
    study = _study(study_file)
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
    if study.orientation:  # the rotation model, out of domain too
        rotation = served.surrogate.predict_rotation(dh), served.surrogate.predict_rotation(dh[5:6])
        for got, want in zip(rotation, (model.predict_rotation(dh), model.predict_rotation(dh[5:6])), strict=True):
            assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
        for got, want in zip(served.surrogate.fallback_rotation(dh[:2]), model.fallback_rotation(dh[:2]), strict=True):
            assert np.array_equal(got, want)
        assert float(np.abs(rotation[0][0]).max()) > 0  # the rotation vectors are there, and not all zero
    reference = ServedModel("m", "v", model, served.nominal_mm, served.tolerance_mm, {}, study=study)
    names = [o.name for o in outputs_of(study)]
    assert ({"rotvec_deg", "rotvec_std_deg", "rotation_deg"} <= set(names)) == study.orientation
    for a, b in ((score(served, dh), score(reference, dh)), (score(served, dh[7:8]), score(reference, dh[7:8]))):
        for name in names:
            assert np.array_equal(getattr(a, name), getattr(b, name)), name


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
    publishing.publish(tmp_path, "m", files, manifest, signing_key=None)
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
    b = publishing.publish(tmp_path, "m", files, manifest, signing_key=None)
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


_HEAVY = ("sklearn", "scipy", "joblib", "yourdfpy", "trimesh", "lxml")
_FRESH = """
import json, sys
import numpy as np
from app.bundles.load import load_served_model
from app.scoring import outputs_of, score
served = load_served_model(sys.argv[1])
dh = np.load(sys.argv[2])
names = [o.name for o in outputs_of(served.study)]
batch, one = score(served, dh), score(served, dh[:1])
np.savez(sys.argv[3], **{n: getattr(batch, n) for n in names}, **{"one." + n: getattr(one, n) for n in names})
print(json.dumps(sorted({m.split(".")[0] for m in sys.modules} & set(sys.argv[4].split(",")))))
"""


@pytest.mark.parametrize(
    "study_file",
    ["ur5-drill", ROOT / "docs/studies/irb140-weld.json", ROOT / "docs/studies/kr16-glue.json"],
    ids=lambda p: p if isinstance(p, str) else p.stem,
)
def test_an_orientation_or_urdf_bundle_scores_as_its_estimator_in_a_fresh_process_without_the_trainers_libraries(
    tmp_path: Path, study_file: Path | str
) -> None:
    """Loading and scoring a data bundle (the service's and ``atgp score``'s path) of an
    orientation study (its rotation model is in the state) or of a URDF study (the manifest
    holds the parsed chain; the URDF is deleted before) imports neither scikit-learn, scipy
    nor joblib, nor yourdfpy, trimesh or lxml; every output, the rotations among them, is
    the fitted estimator's bit for bit."""
    if isinstance(study_file, Path):  # the study and its URDF, in a directory the bundle must not need
        for name in (study_file.name, json.loads(study_file.read_text())["robot"]["urdf"]):
            shutil.copy(study_file.parent / name, tmp_path / name)
        study = load_study(tmp_path / study_file.name)
    else:
        study = _study(study_file)
    model, manifest, files = _trained(study, pool_size=1000)
    publishing.publish(tmp_path / "store", study.name, files, manifest, signing_key=None)
    for urdf in tmp_path.glob("*.urdf"):
        urdf.unlink()
    dh = sample_dh(300, 405, study=study)
    np.save(tmp_path / "dh.npy", dh)
    env = {k: v for k, v in os.environ.items() if not k.startswith("ATGP_")} | {"PYTHONPATH": str(ROOT)}
    done = subprocess.run(
        [sys.executable, "-c", _FRESH, str(tmp_path / "store"), str(tmp_path / "dh.npy"), str(tmp_path / "out.npz"), ",".join(_HEAVY)],
        capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.strip().splitlines()[-1]) == []
    reference = ServedModel("m", "v", model, study.nominal_trajectory_mm(), study.tolerance_mm, {}, study=study)
    batch, one = score(reference, dh), score(reference, dh[:1])
    names = [o.name for o in outputs_of(study)]
    assert ("rotvec_deg" in names) == study.orientation
    with np.load(tmp_path / "out.npz", allow_pickle=False) as out:
        assert sorted(out.files) == sorted(names + [f"one.{n}" for n in names])
        for name in names:
            assert np.array_equal(out[name], getattr(batch, name)), name
            assert np.array_equal(out[f"one.{name}"], getattr(one, name)), name
    assert not batch.out_of_domain.any()  # in domain: the scores came from the regressors


@pytest.fixture(scope="module")
def orientation_files() -> tuple[ATGPRegressor, dict[str, Any], dict[str, bytes]]:
    return _trained(Study.from_dict(ORIENTATION_STUDY), pool_size=1000)


def test_a_rotation_model_that_does_not_fit_its_study_or_arrays_is_refused(
    tmp_path: Path, orientation_files: Any, default_files: Any
) -> None:
    model, manifest, _ = orientation_files
    doc, arrays = model.to_state()
    assert doc["rotation"]["target"] == "rotvec_deg" and "rotation.plan.w" in arrays
    bad = json.loads(json.dumps(doc))
    del bad["rotation"]
    _refused(tmp_path / "a", manifest, model_files(bad, arrays), STATE_JSON, "field 'rotation' is missing", "has an orientation tolerance")
    bad = json.loads(json.dumps(doc))
    bad["rotation"]["fallback_std_deg"] = [0.0, 1.0, 1.0]
    _refused(tmp_path / "b", manifest, model_files(bad, arrays), "rotation.fallback_std_deg", "3 positive numbers")
    bad = json.loads(json.dumps(doc))
    bad["rotation"]["plan"]["p"] += 1
    _refused(tmp_path / "c", manifest, model_files(bad, arrays), STATE_JSON, "'rotation.plan.p'")
    cut = dict(arrays)
    cut["rotation.plan.w"] = cut["rotation.plan.w"][:, :, :-1]
    _refused(tmp_path / "d", manifest, model_files(doc, cut), STATE_NPZ, "'rotation.plan.w'", "shape")
    cut = dict(arrays)
    del cut["rotation.gp.0.alpha"]
    _refused(tmp_path / "e", manifest, model_files(doc, cut), STATE_NPZ, "'rotation.gp.0.alpha'", "missing")
    position, _, _ = default_files  # a rotation model in the state of a study without an orientation tolerance
    extra_doc, extra = position.to_state()
    extra_doc["rotation"] = doc["rotation"]
    _refused(tmp_path / "f", default_files[1], model_files(extra_doc, extra), STATE_JSON, "field 'rotation' is there", "no orientation tolerance")
