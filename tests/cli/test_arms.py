"""Arms as they are built, through the command line: a URDF arm with a tool and an orientation
tolerance end to end (simulate, train, evaluate, reliability, score), and each bad study
refused in one line with exit 1 and nothing published."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.bundles import store
from app.bundles.load import load_served_model
from app.domain.study import load_study
from app.domain.uncertainty import sample_dh
from app.scoring import outputs_of

from cli.helpers import assert_one_line_error, run

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"


def _study(directory: Path, **changes: Any) -> Path:
    shutil.copy(FIXTURES / "arm3.urdf", directory / "arm3.urdf")
    doc = {
        "name": "arm3-glue",
        "robot": {"urdf": "arm3.urdf", "base": "base_link", "tip": "tool0"},
        "tool": {"xyz": [0, 0, 120], "rpy": [0, 0, 0]},
        "path": {"from": [-20, 10, 0], "to": [30, 40, 90], "steps": 6},
        "uncertainty": {
            "theta1": {"dist": "uniform", "std": 0.01}, "theta2": {"dist": "uniform", "std": 0.01},
            "theta3": {"dist": "uniform", "std": 0.01}, "elbow.x": {"dist": "normal", "std": 0.1},
            "wrist.roll": {"dist": "normal", "std": 0.005}, "tool.z": {"dist": "normal", "std": 0.2},
        },
        "tolerance_mm": 0.3,
        "orientation_tolerance_deg": 0.03,
    } | changes  # fmt: skip
    path = directory / "arm3.study.json"
    path.write_text(json.dumps(doc))
    return path


def test_a_urdf_arm_with_a_tool_and_an_orientation_tolerance_end_to_end(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    study_file = _study(tmp_path)
    study = load_study(study_file)
    data, st = tmp_path / "d.npz", tmp_path / "store"
    code, out, _ = run(capsys, "simulate", "--study", str(study_file), "--samples", "60", "--seed", "3", "--out", str(data))
    assert code == 0
    with np.load(data) as f:
        assert f["rotvec_deg"].shape == (60, 6, 3)
        np.testing.assert_array_equal(f["rotvec_deg"], study.rotvec_deg(sample_dh(60, 3, study=study)))
    config = tmp_path / "small.json"
    config.write_text(json.dumps({"pool_size": 600}))
    code, out, err = run(capsys, "train", "--study", str(study_file), "--config", str(config), "--store", str(st))
    assert code == 0 and "published arm3-glue/" in out, err
    (tmp_path / "arm3.urdf").unlink()  # the bundle holds the URDF: nothing outside it is needed
    served = load_served_model(st)
    assert served.study == study and study.urdf is not None
    assert served.manifest["study"]["robot"]["urdf_sha256"] == study.urdf.sha256
    code, out, err = run(capsys, "evaluate", "--store", str(st), "--samples", "3000", "--seed", "9", "--out",
                         str(tmp_path / "ev"), "--no-figures")  # fmt: skip
    assert code == 0, err
    assert "orientation within 0.03 deg: rotvec MAE" in out
    report = json.loads((tmp_path / "ev" / "report.json").read_text())
    assert report["orientation"]["errors_deg"]["mae"] < 1e-4
    code, out, err = run(capsys, "reliability", "--store", str(st), "--samples", "4000", "--method", "mc",
                         "--sensitivity", "--out", str(tmp_path / "rel"), "--quiet")  # fmt: skip
    assert code == 0, err
    doc = json.loads((tmp_path / "rel" / "reliability.json").read_text())
    assert doc["orientation"]["sensitivity"]["output"] == "max_rotation_deg"
    code, out, err = run(capsys, "score", "--store", str(st), "--input", str(data), "--out", str(tmp_path / "o.npz"), "--quiet")
    assert code == 0, err
    with np.load(tmp_path / "o.npz") as f:
        assert {o.name for o in outputs_of(study)} <= set(f.files) and f["rotvec_deg"].shape == (60, 6, 3)
        npz_rotation = f["rotation_deg"]
    code, _, err = run(capsys, "score", "--store", str(st), "--input", str(data), "--out", str(tmp_path / "o.zarr"), "--quiet")
    assert code == 0, err
    import zarr

    group = zarr.open_group(str(tmp_path / "o.zarr"), mode="r")
    assert {o.name for o in outputs_of(study)} <= set(group.array_keys())
    np.testing.assert_array_equal(group["rotation_deg"][:], npz_rotation)


BAD = [
    ({"robot": {"urdf": "arm3.urdf", "base": "base_link", "tip": "nowhere"}}, "no link 'nowhere'"),
    ({"robot": {"urdf": "arm3.urdf", "base": "link_2", "tip": "camera"}}, "is not reachable from base 'link_2'"),
    ({"robot": {"urdf": "arm3.urdf", "base": "base_link", "tip": "slider"}}, "joint 'rail' on the chain base_link → slider is prismatic"),
    ({"uncertainty": {"knee.z": {"dist": "normal", "std": 0.1}}}, "has no joint 'knee'"),
    ({"path": [[0, 100, 0]]}, "path.0.1: 100 deg is beyond joint elbow's limit"),
    ({"orientation_tolerance_deg": 0}, "orientation_tolerance_deg: Input should be greater than 0"),
    ({"orientation_tolerance_deg": -1}, "orientation_tolerance_deg: Input should be greater than 0"),
    ({"tool": {"xyz": [0, 120]}}, "tool.xyz: List should have at least 3 items"),
    ({"robot": {"dh": [{"d": 100, "a": 0, "alpha": 90}] * 3, "convention": "distal"}},
     "robot.convention: Input should be 'standard' or 'modified'"),
]  # fmt: skip


@pytest.mark.parametrize(("changes", "needle"), BAD)
@pytest.mark.parametrize("command", ["simulate", "train"])
def test_a_bad_study_is_one_line_and_exit_1_and_nothing_is_written(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, changes: dict[str, Any], needle: str, command: str
) -> None:
    study_file = _study(tmp_path, **changes)
    out = tmp_path / "d.npz"
    args = ["--out", str(out), "--samples", "5", "--seed", "1"] if command == "simulate" else ["--store", str(tmp_path / "s")]
    code, _, err = run(capsys, command, "--study", str(study_file), *args)
    assert code == 1
    assert_one_line_error(err, command, needle)
    assert not out.exists() and store.list_bundles(tmp_path / "s") == []


def test_a_urdf_that_is_not_xml_is_one_line(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    study_file = _study(tmp_path)
    (tmp_path / "arm3.urdf").write_text("this is not xml <robot")
    code, _, err = run(capsys, "train", "--study", str(study_file), "--store", str(tmp_path / "s"))
    assert code == 1
    assert_one_line_error(err, "train", "robot.urdf: arm3.urdf: not well-formed XML")
    assert store.list_bundles(tmp_path / "s") == []


def test_a_urdf_naming_meshes_is_no_error(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """arm3.urdf names package://nowhere/meshes/base.dae: ignored, never opened."""
    study_file = _study(tmp_path)
    assert "package://nowhere" in (tmp_path / "arm3.urdf").read_text()
    code, _, err = run(capsys, "simulate", "--study", str(study_file), "--samples", "5", "--seed", "1", "--out",
                       str(tmp_path / "d.npz"))  # fmt: skip
    assert code == 0 and "Traceback" not in err and "error" not in err
    assert (tmp_path / "d.npz").exists()


def test_a_label_command_on_an_orientation_study_is_refused(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    study_file = _study(tmp_path)
    code, _, err = run(capsys, "train", "--study", str(study_file), "--store", str(tmp_path / "s"), "--label-command", "true")
    assert code == 1
    assert_one_line_error(err, "train", "a label source measures positions only")
