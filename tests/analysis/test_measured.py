"""The measured-set evaluator against direct computation: the surrogate and the DH model alone."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.analysis import measured as measured_module
from app.analysis.measured import MEASURED_JSON, MEASURED_MD, evaluate_measured, write_measured_report
from app.bundles.load import load_served_model
from app.bundles.store import Bundle
from app.domain.failure import step_pass
from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import sample_dh
from app.scoring import ServedModel, score

N = 5000
OFFSET_MM = np.array([0.0, 0.45, -0.2])  # a "real arm": the DH model misses this


@pytest.fixture(scope="module")
def model(default_bundle: Bundle, default_store: Path) -> ServedModel:
    return load_served_model(default_store)


@pytest.fixture(scope="module")
def data(model: ServedModel) -> tuple[np.ndarray, np.ndarray]:
    dh = sample_dh(N, 31, study=SPEC_STUDY)
    return dh, model.study.forward_kinematics(dh) + OFFSET_MM


def _fails(position: np.ndarray, model: ServedModel) -> np.ndarray:
    return np.asarray(~step_pass(position, model.nominal_mm, model.tolerance_mm).all(axis=1))


def test_figures_match_direct_computation(model: ServedModel, data: tuple[np.ndarray, np.ndarray]) -> None:
    dh, truth = data
    report = evaluate_measured(model, dh, truth, source="offset arm")
    fk, s = model.study.forward_kinematics(dh), score(model, dh)
    truth_fail, dh_fail, sur_fail = _fails(truth, model), _fails(fk, model), ~s.trajectory_pass
    assert report["samples"] == N and report["source"] == "offset arm"
    assert report["measured"]["failures"] == int(truth_fail.sum())
    for key, fail, mean in (("dh_model", dh_fail, fk), ("surrogate", sur_fail, s.mean_mm)):
        r = report[key]
        assert r["failures"] == int(fail.sum())
        assert r["misclassified_breakdown"] == {
            "false_pass": int((~fail & truth_fail).sum()),
            "false_fail": int((fail & ~truth_fail).sum()),
        }
        assert r["misclassified"] == int((fail != truth_fail).sum())
        assert r["pf_relative_error"] == pytest.approx(
            abs(fail.mean() - truth_fail.mean()) / truth_fail.mean()
        )
        e = mean - truth
        assert r["errors_mm"]["mae"] == pytest.approx(np.abs(e).mean(), rel=1e-12)
        assert r["errors_mm"]["rmse"] == pytest.approx(np.sqrt(np.square(e).mean()), rel=1e-12)
        assert r["errors_mm"]["max"] == np.abs(e).max()
        for k, axis in enumerate("xyz"):
            assert r["errors_mm"]["per_axis"][axis]["bias"] == pytest.approx(e[..., k].mean(), abs=1e-12)
    # the DH model misses exactly the offset; the default bundle was trained on the FK, so it does too
    assert report["dh_model"]["errors_mm"]["mae"] == pytest.approx(np.abs(OFFSET_MM).mean())
    assert report["dh_model"]["misclassified"] > 0
    covered = np.abs(s.mean_mm - truth) <= 1.959963984540054 * s.std_mm
    assert report["surrogate"]["interval_coverage_95"] == pytest.approx(covered.mean())
    assert report["surrogate"]["out_of_domain"] == int(s.out_of_domain.sum())


def test_against_the_study_fk_the_dh_model_is_exact(model: ServedModel) -> None:
    dh = sample_dh(2000, 32, study=SPEC_STUDY)
    report = evaluate_measured(model, dh, model.study.forward_kinematics(dh))
    assert report["dh_model"]["misclassified"] == 0 and report["dh_model"]["errors_mm"]["max"] == 0.0
    assert report["dh_model"]["pf_relative_error"] == 0.0


def test_chunks_do_not_change_the_counts(
    monkeypatch: pytest.MonkeyPatch, model: ServedModel, data: tuple[np.ndarray, np.ndarray]
) -> None:
    whole = evaluate_measured(model, *data)
    monkeypatch.setattr(measured_module, "CHUNK", 777)
    parts = evaluate_measured(model, *data)
    for key in ("surrogate", "dh_model"):
        assert parts[key]["misclassified_breakdown"] == whole[key]["misclassified_breakdown"]
        assert parts[key]["errors_mm"]["mae"] == pytest.approx(whole[key]["errors_mm"]["mae"], rel=1e-12)
    assert parts["surrogate"]["interval_coverage_95"] == whole["surrogate"]["interval_coverage_95"]


def test_written_report(tmp_path: Path, model: ServedModel, data: tuple[np.ndarray, np.ndarray]) -> None:
    report = evaluate_measured(model, *data, tolerance_mm=1.2)
    paths = write_measured_report(report, tmp_path / "out")
    assert [p.name for p in paths] == [MEASURED_JSON, MEASURED_MD]
    assert json.loads(paths[0].read_text()) == report and report["tolerance_mm"] == 1.2
    text = paths[1].read_text()
    assert "| Pf |" in text and "DH model alone" in text and f"{report['measured']['failures']:,}" in text


def test_bad_arrays_are_refused(model: ServedModel, data: tuple[np.ndarray, np.ndarray]) -> None:
    dh, truth = data
    with pytest.raises(ValueError, match="position_mm: expected shape"):
        evaluate_measured(model, dh, truth[:-1])
    with pytest.raises(ValueError, match="position_mm: expected at least one trajectory"):
        evaluate_measured(model, dh[:0], truth[:0])
