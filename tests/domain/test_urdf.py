"""URDF robots as studies: the chain from base to tip, its columns, limits, the text kept
with the study, and every bad input refused in one line (tests/fixtures/arm3.urdf)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.domain.study import Study, StudyError, load_study

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
ARM3 = FIXTURES / "arm3.urdf"


def _doc(**changes: Any) -> dict[str, Any]:
    doc = {
        "name": "arm3",
        "robot": {"urdf": "arm3.urdf", "base": "base_link", "tip": "tool0"},
        "path": [[0, 10, 20], [10, 20, 30]],
        "uncertainty": {"theta1": {"dist": "normal", "std": 0.01}, "elbow.x": {"dist": "normal", "std": 0.1}},
        "tolerance_mm": 0.5,
    }
    doc.update(changes)
    return doc


@pytest.fixture
def study_dir(tmp_path: Path) -> Path:
    shutil.copy(ARM3, tmp_path / "arm3.urdf")
    return tmp_path


def _write(directory: Path, doc: dict[str, Any]) -> Path:
    path = directory / "s.study.json"
    path.write_text(json.dumps(doc))
    return path


def test_the_chain_its_columns_and_the_text_kept_with_the_study(study_dir: Path) -> None:
    study = load_study(_write(study_dir, _doc()))
    assert study.urdf is not None
    assert [j.name for j in study.urdf.joints] == ["shoulder", "elbow", "wrist", "flange"]  # the branches left out
    assert study.columns == ("theta1", "theta2", "theta3", "elbow.x")
    assert study.n_joints == 3 and study.nominal_dh()[0, 3] == 50.0  # 0.05 m in mm
    assert study.spreads[1].per == "trajectory"
    doc = study.to_dict()
    assert doc["robot"]["urdf_text"] == ARM3.read_text() and len(doc["robot"]["urdf_sha256"]) == 64
    (study_dir / "arm3.urdf").unlink()  # the study travels with its text: no file needed
    again = Study.from_dict(json.loads(json.dumps(doc)))
    assert again == study
    np.testing.assert_array_equal(again.nominal_trajectory_mm(), study.nominal_trajectory_mm())


def test_the_study_names_its_urdf_by_file_name_never_by_a_local_path(study_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> None:
    """What a bundle's public manifest shows of the robot: the file's name and text, not where
    the trainer kept it."""
    elsewhere = tmp_path_factory.mktemp("studies")
    study = load_study(_write(elsewhere, _doc(robot={"urdf": str(study_dir / "arm3.urdf"), "base": "base_link", "tip": "tool0"})))
    doc = study.to_dict()
    assert doc["robot"]["urdf"] == "arm3.urdf" and str(study_dir) not in json.dumps(doc)
    assert Study.from_dict(json.loads(json.dumps(doc))) == study == load_study(_write(study_dir, _doc()))


def test_meshes_are_never_loaded(study_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import trimesh

    def refuse(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("a mesh was loaded")

    monkeypatch.setattr(trimesh, "load", refuse)
    monkeypatch.setattr(trimesh, "load_mesh", refuse)
    study = load_study(_write(study_dir, _doc()))  # arm3.urdf names package://nowhere/meshes/base.dae
    assert study.urdf is not None and "nowhere" in study.urdf.text


def test_a_hash_that_does_not_match_the_text_is_refused(study_dir: Path) -> None:
    doc = load_study(_write(study_dir, _doc())).to_dict()
    doc["robot"]["urdf_text"] = doc["robot"]["urdf_text"].replace("0.4", "0.5")
    with pytest.raises(StudyError, match=r"^robot.urdf_sha256: .* is not the SHA-256 of urdf_text"):
        Study.from_dict(doc)


BAD_URDF = [
    ("not xml at all", r"robot.urdf: arm3.urdf: not well-formed XML"),
    ("<robot name='x'><link name='a'></robot>", r"not well-formed XML"),
    ("<!DOCTYPE r [<!ENTITY e 'x'>]><robot name='r'/>", r"declares a DOCTYPE"),
    ("<sdf version='1.6'/>", r"the root element is <sdf>, not <robot>"),
]


@pytest.mark.parametrize(("text", "message"), BAD_URDF)
def test_a_urdf_that_is_not_one_is_refused(study_dir: Path, text: str, message: str) -> None:
    (study_dir / "arm3.urdf").write_text(text)
    with pytest.raises(StudyError, match=message) as info:
        load_study(_write(study_dir, _doc()))
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"robot": {"urdf": "arm3.urdf", "base": "base_link", "tip": "nose"}}, r"tip: no link 'nose' in the URDF"),
        ({"robot": {"urdf": "arm3.urdf", "base": "link_2", "tip": "camera"}}, r"tip: link 'camera' is not reachable from base 'link_2'"),
        ({"robot": {"urdf": "arm3.urdf", "base": "tool0", "tip": "base_link"}}, r"not reachable from base 'tool0'"),
        ({"robot": {"urdf": "arm3.urdf", "base": "base_link", "tip": "slider"}}, r"joint 'rail' on the chain base_link → slider is prismatic"),
        ({"robot": {"urdf": "missing.urdf", "base": "base_link", "tip": "tool0"}}, r"robot.urdf: .*missing.urdf: no such file"),
        ({"robot": {"urdf": "arm3.urdf", "base": "base_link"}}, r"robot.tip: Field required"),
        ({"uncertainty": {"knee.x": {"dist": "normal", "std": 0.1}}}, r"uncertainty.knee.x: the chain base_link → tool0 has no joint 'knee'"),
        ({"uncertainty": {"elbow.w": {"dist": "normal", "std": 0.1}}}, r"uncertainty.elbow.w: unknown column"),
        ({"uncertainty": {"theta4": {"dist": "normal", "std": 0.1}}}, r"uncertainty.theta4: unknown column"),
        ({"uncertainty": {"d1": {"dist": "normal", "std": 0.1}}}, r"uncertainty.d1: unknown column"),
        ({"path": [[0, 90, 0]]}, r"path.0.1: 90 deg is beyond joint elbow's limit \[-85.9437, 85.9437\] deg"),
        ({"path": [[0, 0]]}, r"path.0: expected 3 joint angles"),
    ],
)
def test_bad_urdf_studies_are_refused_naming_the_key(study_dir: Path, changes: dict[str, Any], message: str) -> None:
    with pytest.raises(StudyError, match=message) as info:
        load_study(_write(study_dir, _doc(**changes)))
    assert "\n" not in str(info.value)


def test_a_continuous_joint_has_no_limit(study_dir: Path) -> None:
    study = load_study(_write(study_dir, _doc(path=[[0, 10, 359]])))
    assert study.urdf is not None and study.urdf.moving[2].limit_rad is None


def test_a_manifest_study_rebuilds_its_chain_without_parsing_the_urdf(
    study_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    study = load_study(_write(study_dir, _doc()))
    assert study.urdf is not None
    doc = json.loads(json.dumps(study.to_dict()))  # as a manifest stores it
    chain = doc["robot"]["chain"]
    assert [j["name"] for j in chain] == ["shoulder", "elbow", "wrist", "flange"]
    assert chain[1] == {"name": "elbow", "type": "revolute", "xyz_m": [0.05, 0.0, 0.1], "rpy_rad": [0.0, 0.1, 0.0],
                        "axis": [0.0, -1.0, 0.0], "limit_rad": [-1.5, 1.5]}  # fmt: skip

    def refuse(*args: Any) -> None:
        raise AssertionError("the URDF was parsed")

    monkeypatch.setattr("app.domain.studyfile.read_chain", refuse)
    again = Study.from_dict(doc)
    assert again == study and again.urdf is not None and again.urdf.joints == study.urdf.joints
    dh = study.nominal_dh()[None] + np.random.default_rng(3).normal(0.0, 0.5, (40, *study.nominal_dh().shape))
    np.testing.assert_array_equal(again.forward_kinematics(dh), study.forward_kinematics(dh))
    with pytest.raises(AssertionError, match="the URDF was parsed"):  # a study file without the chain is parsed
        load_study(_write(study_dir, _doc()))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda r: r.pop("urdf_text"), r"^robot.chain: only with the urdf_text and urdf_sha256"),
        (lambda r: r.pop("urdf_sha256"), r"^robot.chain: only with the urdf_text and urdf_sha256"),
        (lambda r: r["chain"][0].update(axis=[0, 0, 2]), r"^robot.chain.0.axis: \[0.0, 0.0, 2.0\] is not a unit vector"),
        (lambda r: r["chain"][1].update(limit_rad=[1.5, -1.5]), r"^robot.chain.1.limit_rad: .* is not \[lower, upper\]"),
        (lambda r: r["chain"][2].update(type="prismatic"), r"^robot.chain.2.type: "),
        (lambda r: r.update(urdf_text=r["urdf_text"] + " "), r"^robot.urdf_sha256: .* is not the SHA-256 of urdf_text"),
    ],
)
def test_a_chain_that_does_not_fit_its_text_is_refused(study_dir: Path, change: Any, message: str) -> None:
    doc = load_study(_write(study_dir, _doc())).to_dict()
    change(doc["robot"])
    with pytest.raises(StudyError, match=message):
        Study.from_dict(doc)


_MODULES = """
import json, sys
from app.domain.study import Study, load_study
study = {read}
study.forward_kinematics(study.nominal_dh()[None])
print(json.dumps(sorted(m for m in ("yourdfpy", "trimesh", "lxml", "scipy", "sklearn", "joblib") if m in sys.modules)))
"""


def _fresh_modules(read: str) -> list[str]:
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", _MODULES.format(read=read)], capture_output=True, text=True, check=True)
    modules: list[str] = json.loads(done.stdout)
    return modules


def test_a_manifest_study_imports_no_urdf_parser_nor_scipy_in_a_fresh_process(study_dir: Path) -> None:
    file = _write(study_dir, _doc())
    manifest_study = study_dir / "manifest-study.json"
    manifest_study.write_text(json.dumps(load_study(file).to_dict()))
    assert _fresh_modules(f"Study.from_dict(json.loads(open({str(manifest_study)!r}).read()))") == []
    # the same check sees the parser where the study file is read
    assert {"lxml", "yourdfpy", "trimesh"} <= set(_fresh_modules(f"load_study({str(file)!r})"))
