"""``--study FILE`` on atgp simulate and train: another arm end to end, and bad study files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.bundles import store
from app.bundles.load import load_served_model
from app.cli import main
from app.domain.study import load_study
from app.domain.uncertainty import sample_dh

STUDIES = Path(__file__).resolve().parents[2] / "docs" / "studies"


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_simulate_and_train_a_ur3_study(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    study_file = STUDIES / "ur3-bench.json"
    study = load_study(study_file)
    data = tmp_path / "d.npz"
    code, out, _ = _run(capsys, "simulate", "--study", str(study_file), "--samples", "40", "--seed", "3", "--out", str(data))
    assert code == 0 and "study ur3-bench" in out
    with np.load(data) as f:
        assert f["dh"].shape == (40, 8, 15) and f["position_mm"].shape == (40, 8, 3)
        np.testing.assert_array_equal(f["dh"], sample_dh(40, 3, study=study))
        np.testing.assert_array_equal(f["position_mm"], study.forward_kinematics(f["dh"]))
    config = tmp_path / "small.json"
    config.write_text(json.dumps({"pool_size": 300}))
    code, out, _ = _run(
        capsys, "train", "--study", str(study_file), "--config", str(config), "--store", str(tmp_path / "s"), "--quiet"
    )
    assert code == 0
    served = load_served_model(tmp_path / "s", "ur3-bench")  # published under the study's name
    assert served.study == study and served.tolerance_mm == 0.8
    assert served.manifest["schema"]["input"]["shape"] == [8, 15]
    # atgp score uses the bundle's study: an 8 × 15 file of it scores, SPEC's 10 × 15 does not
    out_file = tmp_path / "o.npz"
    assert main(["score", "--store", str(tmp_path / "s"), "--model", "ur3-bench", "--input", str(data),
                 "--out", str(out_file), "--quiet"]) == 0  # fmt: skip
    with np.load(out_file) as f:
        assert f["mean_mm"].shape == (40, 8, 3)
    spec = tmp_path / "spec.npz"
    assert main(["simulate", "--samples", "5", "--seed", "1", "--out", str(spec), "--quiet"]) == 0
    capsys.readouterr()
    code, _, err = _run(capsys, "score", "--store", str(tmp_path / "s"), "--model", "ur3-bench", "--input", str(spec),
                        "--out", str(tmp_path / "x.npz"))  # fmt: skip
    assert code == 1 and "expected shape (n, 8, 15)" in err and "ur3-bench" in err
    assert not (tmp_path / "x.npz").exists()


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("{oops", "not valid JSON"),
        ('{"name": "x", "robot": "UR99", "path": [[0,0,0,0,0,0]], "uncertainty": {}, "tolerance_mm": 1}', "robot: unknown preset 'UR99'"),
        ('{"name": "x", "robot": "UR5", "path": [[0,0,0,0,0,0]], "uncertainty": {"a7": {"dist": "normal", "std": 1}}, "tolerance_mm": 1}', "uncertainty.a7: unknown column"),
        ('{"name": "x", "robot": "UR5", "path": [[0,0,0,0,0,0]], "uncertainty": {}, "tolerance_mm": NaN}', "tolerance_mm"),
        (None, "no such study file"),
    ],
    ids=["bad JSON", "unknown preset", "unknown column", "non-finite", "missing"],
)
@pytest.mark.parametrize("command", ["simulate", "train"])
def test_bad_study_files_are_one_line_and_change_nothing(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, text: str | None, needle: str, command: str
) -> None:
    study = tmp_path / "s.json"
    if text is not None:
        study.write_text(text)
    extra = ["--samples", "5", "--seed", "1", "--out", str(tmp_path / "d.npz")] if command == "simulate" else [
        "--store", str(tmp_path / "store")]  # fmt: skip
    code, out, err = _run(capsys, command, "--study", str(study), *extra)
    assert code == 1 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"atgp {command}: error: ") and needle in lines[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ([] if text is None else ["s.json"])
    assert not store.list_bundles(tmp_path / "store")
