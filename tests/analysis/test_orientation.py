"""Orientation in atgp evaluate and atgp reliability: rotation errors and coverage, the Pf
curve against the angle at the study's distance, Sobol indices of the largest rotation, and
the pages that show them (the session's orientation bundle)."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.analysis.reliability import reliability, write_reliability
from app.analysis.report import evaluate
from app.analysis.report_files import write_report
from app.bundles.load import load_served_model
from app.scoring import ServedModel


@pytest.fixture(scope="module")
def model(orientation_store: Path) -> ServedModel:
    return load_served_model(orientation_store)


def _at(curve: list[dict[str, object]], key: str, value: float) -> dict[str, object]:
    return next(p for p in curve if p[key] == value)


def test_evaluate_reports_the_orientation(model: ServedModel, tmp_path: Path) -> None:
    study = model.study
    report = evaluate(model, 6000, seed=5, chunk=2500)
    o = report["orientation"]
    assert o["tolerance_deg"] == study.orientation_tolerance_deg and o["distance_mm"] == study.tolerance_mm
    assert o["errors_deg"]["mae"] < 1e-4 and o["errors_deg"]["max"] < 1e-3
    assert 0.85 <= o["interval_coverage_95"] <= 1.0
    # both curves meet the study's Pf at the study's tolerances: one failure rule, position or orientation
    angle = float(study.orientation_tolerance_deg or 0)
    for key in ("mcs", "surrogate"):
        assert _at(o["curve"][key], "tolerance_deg", angle)["pf"] == report[key]["pf"]
        assert _at(report["curve"][key], "tolerance_mm", study.tolerance_mm)["pf"] == report[key]["pf"]
    assert report["mcs"]["failures"] > 0 and report["misclassified"] <= 3
    paths = write_report(report, tmp_path, model, figures=False)
    page = (tmp_path / "report.html").read_text()
    assert "Pf against the orientation tolerance" in page and "orientation-curve" in page
    assert tmp_path / "report.json" in paths
    # a chunking does not change the counts
    again = evaluate(model, 6000, seed=5, chunk=6000)["orientation"]
    assert again["curve"] == o["curve"] and again["interval_coverage_95"] == o["interval_coverage_95"]


def test_reliability_has_the_angles_curve_and_the_rotations_sobol_indices(model: ServedModel, tmp_path: Path) -> None:
    study = model.study
    doc = reliability(model, samples=20_000, method="mc", sensitivity=True, seed=3)
    o = doc["orientation"]
    angle = float(study.orientation_tolerance_deg or 0)
    # the same crude-MC population: both curves give the study's Pf at the study's tolerances
    assert _at(o["curve"], "tolerance_deg", angle)["pf"] == _at(doc["curve"], "tolerance_mm", study.tolerance_mm)["pf"]
    pfs = [p["pf"] for p in o["curve"]]
    assert pfs == sorted(pfs, reverse=True) and pfs[0] > pfs[-1]
    sens = o["sensitivity"]
    assert sens["output"] == "max_rotation_deg" and set(sens["total"]) == set(study.uncertain_columns)
    # the orientation does not depend on lengths: a2, a3 and the tool's length have no share in it
    for length in ("a2", "a3", "tool.z"):
        assert abs(sens["total"][length]) < 0.01
    # the largest deviation's own indices (not its orientation failures'): the lengths move it
    assert doc["sensitivity"]["output"] == "max_deviation_mm" and doc["sensitivity"]["total"]["a2"] > 0.02
    assert max(sens["total"][c] for c in ("theta1", "theta4", "theta5")) > 0.2
    assert doc["details"]["evaluations"] >= 2 * 20_000
    written = {p.name for p in write_reliability(doc, tmp_path, model)}
    assert {"pf_orientation_curve.svg", "sensitivity_rotation.svg", "report.html"} <= written
    page = (tmp_path / "report.html").read_text()
    assert "Sobol indices of the largest rotation" in page
