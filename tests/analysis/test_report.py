"""The evaluator against direct computation on the same population."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from app.analysis.report import evaluate
from app.domain.failure import Z95, FailureEstimate, step_pass
from app.domain.kinematics import OUTPUT_COLUMNS, forward_kinematics
from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import sample_dh
from app.scoring import Scores, ServedModel, score

from analysis.helpers import SEED, N


@dataclass(frozen=True)
class Direct:
    """Everything computed at once on the whole population, without the evaluator."""

    dh: NDArray[np.float64]
    truth: NDArray[np.float64]
    truth_pass: NDArray[np.bool_]
    scores: Scores

    @property
    def error(self) -> NDArray[np.float64]:
        return self.scores.mean_mm - self.truth


@pytest.fixture(scope="module")
def direct(model: ServedModel) -> Direct:
    dh = sample_dh(N, SEED, study=SPEC_STUDY)
    truth = forward_kinematics(dh)
    truth_pass = np.asarray(step_pass(truth, model.nominal_mm, model.tolerance_mm).all(axis=1))
    return Direct(dh, truth, truth_pass, score(model, dh))


def _without_seconds(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _without_seconds(v) for k, v in value.items() if k != "seconds"}
    if isinstance(value, list):
        return [_without_seconds(v) for v in value]
    return value


def _plain_types(value: Any, where: str = "report") -> Iterator[str]:
    """Paths of values that are not plain JSON types (numpy scalars, tuples, NaN, ...)."""
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, str):
                yield f"{where}: key {k!r}"
            yield from _plain_types(v, f"{where}.{k}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _plain_types(v, f"{where}[{i}]")
    elif isinstance(value, float):
        if not math.isfinite(value):
            yield f"{where}: {value}"
    elif value is not None and type(value) not in (int, str, bool):
        yield f"{where}: {type(value).__name__}"


# -- layout ----------------------------------------------------------------------------------


def test_report_keys_and_types(report: dict[str, Any], model: ServedModel) -> None:
    assert list(_plain_types(report)) == []
    assert json.loads(json.dumps(report, allow_nan=False)) == report
    assert report["samples"] == N and report["seed"] == SEED
    assert report["tolerance_mm"] == model.tolerance_mm
    assert report["model"] == {"name": model.name, "version": model.version}
    for method in ("mcs", "surrogate"):
        est = report[method]
        assert set(est) == {"failures", "pf", "reliability", "pf_ci95", "seconds"}
        assert isinstance(est["failures"], int) and isinstance(est["pf"], float)
        assert len(est["pf_ci95"]) == 2 and est["seconds"] > 0
    assert set(report["misclassified_breakdown"]) == {"false_pass", "false_fail"}
    errors = report["errors_mm"]
    assert {"mae", "rmse", "max", "std"} <= set(errors)
    assert set(errors["per_axis"]) == set(OUTPUT_COLUMNS)
    for axis in OUTPUT_COLUMNS:
        assert {"mae", "rmse", "std"} <= set(errors["per_axis"][axis])
    assert len(errors["per_step"]) == 10
    assert all({"mae", "rmse"} <= set(s) for s in errors["per_step"])
    assert isinstance(report["interval_coverage_95"], float)
    assert isinstance(report["out_of_domain"], int)
    assert set(report["training"]) == {
        "preset",
        "target_labels",
        "source_samples",
        "seconds",
        "pca_components",
    }
    t = model.manifest["training"]
    assert report["training"]["preset"] == "default"
    assert report["training"]["target_labels"] == t["target_labels"]
    assert report["training"]["pca_components"] == t["pca_components"]


def test_progress_after_every_chunk(report: dict[str, Any], progress_calls: list[tuple[int, int]]) -> None:
    assert progress_calls == [(7_000, N), (14_000, N), (20_000, N)]


# -- accounting --------------------------------------------------------------------------------


def test_accounting_identities(report: dict[str, Any]) -> None:
    for method in ("mcs", "surrogate"):
        est = report[method]
        assert 0 <= est["failures"] <= N
        assert est["pf"] == est["failures"] / N
        assert est["reliability"] == 1 - est["pf"]
        lo, hi = est["pf_ci95"]
        assert 0 <= lo <= est["pf"] <= hi <= 1
    br = report["misclassified_breakdown"]
    assert report["misclassified"] == br["false_pass"] + br["false_fail"]
    # failures differ by exactly the misclassifications that point each way
    assert report["surrogate"]["failures"] - report["mcs"]["failures"] == br["false_fail"] - br["false_pass"]
    pf_m, pf_s = report["mcs"]["pf"], report["surrogate"]["pf"]
    assert report["pf_relative_error"] == pytest.approx(abs(pf_s - pf_m) / pf_m, rel=1e-12)


def test_mcs_equals_direct_computation(report: dict[str, Any], direct: Direct) -> None:
    failures = int(np.count_nonzero(~direct.truth_pass))
    assert failures > 0  # the population has failures to count at 1.35 mm
    expected = FailureEstimate(N, failures)
    assert report["mcs"]["failures"] == failures
    assert report["mcs"]["pf"] == expected.pf
    assert report["mcs"]["pf_ci95"] == list(expected.pf_ci95)


def test_surrogate_classification_equals_score(report: dict[str, Any], direct: Direct) -> None:
    s = direct.scores
    assert report["surrogate"]["failures"] == int(np.count_nonzero(~s.trajectory_pass))
    fp = int(np.count_nonzero(s.trajectory_pass & ~direct.truth_pass))
    ff = int(np.count_nonzero(~s.trajectory_pass & direct.truth_pass))
    assert report["misclassified_breakdown"] == {"false_pass": fp, "false_fail": ff}
    assert report["out_of_domain"] == int(np.count_nonzero(s.out_of_domain))


def test_errors_equal_direct_computation(report: dict[str, Any], direct: Direct) -> None:
    e = direct.error
    got = report["errors_mm"]
    assert got["mae"] == pytest.approx(np.abs(e).mean(), rel=1e-10)
    assert got["rmse"] == pytest.approx(np.sqrt(np.square(e).mean()), rel=1e-10)
    assert got["max"] == float(np.abs(e).max())
    assert got["std"] == pytest.approx(e.std(), rel=1e-9)
    for k, axis in enumerate(OUTPUT_COLUMNS):
        ek = e[..., k]
        assert got["per_axis"][axis]["mae"] == pytest.approx(np.abs(ek).mean(), rel=1e-10)
        assert got["per_axis"][axis]["rmse"] == pytest.approx(np.sqrt(np.square(ek).mean()), rel=1e-10)
        assert got["per_axis"][axis]["std"] == pytest.approx(ek.std(), rel=1e-9)
    for t, step in enumerate(got["per_step"]):
        assert step["step"] == t + 1
        assert step["mae"] == pytest.approx(np.abs(e[:, t]).mean(), rel=1e-10)
        assert step["rmse"] == pytest.approx(np.sqrt(np.square(e[:, t]).mean()), rel=1e-10)
    covered = np.abs(e) <= Z95 * direct.scores.std_mm
    assert report["interval_coverage_95"] == int(covered.sum()) / covered.size


def test_error_summaries_are_consistent(report: dict[str, Any]) -> None:
    errors = report["errors_mm"]
    axes = [errors["per_axis"][a] for a in OUTPUT_COLUMNS]
    steps = errors["per_step"]
    assert errors["mae"] == pytest.approx(np.mean([a["mae"] for a in axes]), rel=1e-12)
    assert errors["mae"] == pytest.approx(np.mean([s["mae"] for s in steps]), rel=1e-12)
    assert errors["rmse"] ** 2 == pytest.approx(np.mean([a["rmse"] ** 2 for a in axes]), rel=1e-12)
    assert errors["rmse"] ** 2 == pytest.approx(np.mean([s["rmse"] ** 2 for s in steps]), rel=1e-12)
    for a in OUTPUT_COLUMNS:
        assert errors["per_axis"][a]["mae"] == pytest.approx(
            np.mean([s["mae_per_axis"][a] for s in steps]), rel=1e-12
        )
    for a in axes:
        assert a["std"] <= a["rmse"] * (1 + 1e-12)  # rmse² = std² + bias²
        assert a["mae"] <= a["rmse"] * (1 + 1e-12)
    assert errors["mae"] <= errors["rmse"] <= errors["max"]
    cov = report["interval_coverage_95_per_axis"]
    assert report["interval_coverage_95"] == pytest.approx(
        np.mean([cov[a] for a in OUTPUT_COLUMNS]), rel=1e-12
    )


def test_sample_trajectories_are_the_population_s(
    report: dict[str, Any], direct: Direct, model: ServedModel
) -> None:
    trajectories = report["trajectories"]
    assert [t["index"] for t in trajectories[:3]] == [0, 1, 2]
    worst = int(np.argmax(np.abs(direct.error).reshape(N, -1).max(axis=1)))
    assert trajectories[-1]["index"] == worst and trajectories[-1]["label"] == "largest error"
    for t in trajectories:
        i = t["index"]
        assert np.array_equal(t["truth_mm"], direct.truth[i])
        assert np.array_equal(t["mean_mm"], direct.scores.mean_mm[i])
        assert np.array_equal(t["std_mm"], direct.scores.std_mm[i])
        assert t["truth_pass"] == bool(direct.truth_pass[i])
    assert np.array_equal(report["nominal_mm"], model.nominal_mm)


@pytest.mark.parametrize("chunk", [N, 3_333, 8_192])
def test_chunk_size_does_not_change_the_report(
    model: ServedModel, report: dict[str, Any], chunk: int
) -> None:
    other = evaluate(model, N, SEED, chunk=chunk)
    assert _without_seconds(other) == _without_seconds(report)


# -- the default model's quality on a small population ------------------------------------------


def test_default_model_classifies_every_trajectory_right(report: dict[str, Any]) -> None:
    assert report["mcs"]["failures"] > 100  # enough failures for this to mean something
    assert report["misclassified"] == 0
    assert report["pf_relative_error"] == 0.0


def test_default_model_interval_coverage(report: dict[str, Any]) -> None:
    assert 0.90 <= report["interval_coverage_95"] <= 0.99


# -- arguments ------------------------------------------------------------------------------------


def test_training_seed_is_refused(model: ServedModel) -> None:
    with pytest.raises(ValueError, match="training seed") as info:
        evaluate(model, 100, model.manifest["seed"])
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"samples": 0}, "samples"),
        ({"chunk": 0}, "chunk"),
        ({"tolerance_mm": 0.0}, "tolerance"),
        ({"tolerance_mm": -1.0}, "tolerance"),
    ],
)
def test_bad_arguments_are_refused(model: ServedModel, kwargs: dict[str, Any], match: str) -> None:
    args: dict[str, Any] = {"samples": 100, "seed": SEED} | kwargs
    with pytest.raises(ValueError, match=match):
        evaluate(model, **args)


def test_tolerance_override(model: ServedModel, direct: Direct) -> None:
    n, tol = 5_000, 1.0
    got = evaluate(model, n, SEED, tolerance_mm=tol, chunk=2_000)
    truth_pass = step_pass(direct.truth[:n], model.nominal_mm, tol).all(axis=1)
    s = score(model, direct.dh[:n], tol)
    assert got["tolerance_mm"] == tol
    assert got["mcs"]["failures"] == int(np.count_nonzero(~truth_pass))
    assert got["mcs"]["failures"] > int(np.count_nonzero(~direct.truth_pass[:n]))  # tighter: more failures
    assert got["surrogate"]["failures"] == int(np.count_nonzero(~s.trajectory_pass))


def test_curve_counts_every_grid_tolerance(report: dict[str, Any], model: ServedModel, direct: Direct) -> None:
    """Pf against tolerance from the same set: exact FK and surrogate counts at each tolerance."""
    truth_y = np.linalg.norm(direct.truth - model.nominal_mm, axis=-1).max(axis=1)
    surrogate_y = direct.scores.deviation_mm.max(axis=1)
    tolerances = [p["tolerance_mm"] for p in report["curve"]["mcs"]]
    assert model.tolerance_mm in tolerances and len(tolerances) >= 25
    for key, y in (("mcs", truth_y), ("surrogate", surrogate_y)):
        for point in report["curve"][key]:
            failures = int(np.count_nonzero(y > point["tolerance_mm"]))
            assert point["pf"] == failures / N, (key, point)
            assert point["pf_ci95"] == list(FailureEstimate(N, failures).pf_ci95)
            assert point["method"] == "mc" and point["evaluations"] == N
    at_study = tolerances.index(model.tolerance_mm)
    assert report["curve"]["mcs"][at_study]["pf"] == report["mcs"]["pf"]
    assert report["curve"]["surrogate"][at_study]["pf"] == report["surrogate"]["pf"]


def test_no_mcs_failure_gives_null_relative_error(model: ServedModel) -> None:
    got = evaluate(model, 2_000, SEED, tolerance_mm=50.0)
    assert got["mcs"]["failures"] == 0 and got["surrogate"]["failures"] == 0
    assert got["pf_relative_error"] is None
    json.dumps(got, allow_nan=False)
