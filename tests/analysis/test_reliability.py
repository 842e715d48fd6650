"""reliability(): the document's fixed keys, the methods against crude MC on the exact FK,
bad options, the time limit, and the written files."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.analysis.reliability import MAX_SAMPLES, reliability, write_reliability
from app.analysis.response import WorkLimitExceeded
from app.bundles.load import load_served_model
from app.domain.study import SPEC_STUDY, Study
from app.domain.uncertainty import iter_dh
from app.scoring import ServedModel

from .helpers import exact_model

CURVE_KEYS = ["tolerance_mm", "pf", "pf_ci95", "cov", "method", "evaluations"]
SENSITIVITY_KEYS = ["output", "first_order", "total", "first_order_ci95", "total_ci95"]
TOLERANCES = [1.35, 1.6, 1.85]  # Pf ≈ 1.4e-2, 2e-3, 2e-4
EXACT_SAMPLES = 1_000_000


@pytest.fixture(scope="module")
def model(default_store: Path) -> ServedModel:
    """The session's default-preset bundle (3,000-trajectory pool)."""
    return load_served_model(default_store)


@pytest.fixture(scope="module")
def exact_mc() -> dict[float, tuple[float, float]]:
    """Crude Monte Carlo on the exact FK: tolerance → (Pf, standard error), 10^6 trajectories."""
    nominal = SPEC_STUDY.nominal_trajectory_mm()
    failures = np.zeros(len(TOLERANCES), np.int64)
    for dh in iter_dh(EXACT_SAMPLES, 77, study=SPEC_STUDY):
        y = np.linalg.norm(SPEC_STUDY.forward_kinematics(dh) - nominal, axis=-1).max(axis=1)
        failures += (y[:, None] > np.array(TOLERANCES)).sum(axis=0)
    out = {}
    for t, k in zip(TOLERANCES, failures, strict=True):
        p = k / EXACT_SAMPLES
        out[t] = (p, math.sqrt(p * (1 - p) / EXACT_SAMPLES))
    return out


@pytest.mark.parametrize("method", ["is", "subset", "mc", "auto"])
def test_methods_agree_with_crude_mc_on_the_exact_fk(
    model: ServedModel, exact_mc: dict[float, tuple[float, float]], method: str
) -> None:
    """Every method on the surrogate within 3 combined standard errors of crude MC on the
    exact FK, at Pf from 1e-2 down to 2e-4."""
    doc = reliability(model, TOLERANCES, samples=200_000, method=method, seed=5)
    for point in doc["curve"]:
        truth, truth_se = exact_mc[point["tolerance_mm"]]
        se = point["cov"] * point["pf"]
        assert abs(point["pf"] - truth) <= 3 * math.hypot(se, truth_se), (point, truth, truth_se)
        assert point["evaluations"] <= 200_000 * (1 if method != "auto" else 3)
    if method in ("is", "subset", "mc"):
        assert {p["method"] for p in doc["curve"]} == {method}


def test_document_has_the_fixed_keys(model: ServedModel) -> None:
    doc = reliability(model, [1.35, 2.4], samples=100_000, sensitivity=True, seed=2)
    assert list(doc) == ["model", "study", "curve", "sensitivity", "details"]
    assert doc["model"] == {"name": model.name, "version": model.version}
    assert doc["study"] == "ur5-paper"
    for point in doc["curve"]:
        assert list(point) == CURVE_KEYS
        lo, hi = point["pf_ci95"]
        assert 0 <= lo <= point["pf"] <= hi <= 1
    # auto: crude MC resolves 1.35 mm (CoV ≈ 0.03); Pf(2.4 mm) ≈ 4e-7 takes importance sampling
    assert [p["method"] for p in doc["curve"]] == ["mc", "is"]
    assert doc["curve"][1]["cov"] < 0.1 and 1e-7 < doc["curve"][1]["pf"] < 1e-6
    sens = doc["sensitivity"]
    assert list(sens) == SENSITIVITY_KEYS
    assert list(sens["first_order"]) == list(SPEC_STUDY.uncertain_columns)
    assert max(sens["total"], key=sens["total"].get) == "a2"  # the longest link
    json.dumps(doc, allow_nan=False)
    assert "sensitivity" not in reliability(model, [1.35], samples=1000, method="mc")


def test_default_tolerances_reach_rare_events(model: ServedModel) -> None:
    doc = reliability(model, samples=50_000, seed=3)
    tolerances = [p["tolerance_mm"] for p in doc["curve"]]
    assert len(tolerances) == 25 and SPEC_STUDY.tolerance_mm in tolerances
    assert doc["curve"][-1]["pf"] < 1e-7 and doc["curve"][-1]["method"] != "mc"
    pf = [p["pf"] for p in doc["curve"]]
    assert pf == sorted(pf, reverse=True)  # Pf falls as the tolerance grows


NO_UNCERTAINTY = Study.from_dict({**SPEC_STUDY.to_dict(), "name": "fixed", "uncertainty": {}})


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"tolerances_mm": [0.0]}, "tolerance_mm"),
        ({"tolerances_mm": [-1.0]}, "tolerance_mm"),
        ({"tolerances_mm": [math.nan]}, "tolerance_mm"),
        ({"tolerances_mm": [math.inf]}, "tolerance_mm"),
        ({"tolerances_mm": []}, "tolerances"),
        ({"samples": 0}, "samples"),
        ({"samples": MAX_SAMPLES + 1}, "samples"),
        ({"method": "quasi"}, "method"),
        ({"max_seconds": 0.0}, "max_seconds"),
        ({"max_seconds": math.nan}, "max_seconds"),
    ],
)
def test_bad_options_are_refused_before_any_work(kwargs: dict[str, Any], needle: str) -> None:
    with pytest.raises(ValueError, match=needle) as info:
        reliability(exact_model(SPEC_STUDY), **kwargs)
    assert "\n" not in str(info.value)


def test_a_study_without_uncertainty() -> None:
    model = exact_model(NO_UNCERTAINTY)
    with pytest.raises(ValueError, match="no uncertain column"):
        reliability(model, [1.0], samples=100, sensitivity=True)
    with pytest.raises(ValueError, match="no uncertain column"):
        reliability(model, [1.0], samples=100, method="is")
    doc = reliability(model, [1.0], samples=100)  # nothing varies: nothing fails
    assert doc["curve"][0]["pf"] == 0.0 and doc["curve"][0]["method"] == "mc"


def test_time_limit() -> None:
    with pytest.raises(WorkLimitExceeded):
        reliability(exact_model(SPEC_STUDY), [1.35], samples=10_000_000, max_seconds=0.05)


def test_written_files(model: ServedModel, tmp_path: Path) -> None:
    doc = reliability(model, [1.35, 2.0], samples=20_000, sensitivity=True, seed=4)
    paths = write_reliability(doc, tmp_path / "out", model)
    names = ["reliability.json", "pf_curve.svg", "sensitivity.svg", "trajectory.svg", "report.html"]
    assert [p.name for p in paths] == names
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(names)  # nothing temporary
    assert json.loads((tmp_path / "out" / "reliability.json").read_text()) == doc
    page = (tmp_path / "out" / "report.html").read_text()
    assert "<script" not in page and "http://" not in page.replace('xmlns="http://www.w3.org/2000/svg"', "")
    assert "https://" not in page and page.count("<svg") == 3
