"""The active loop on a tiny pool: each rule picks the candidate it should, labels are counted."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import simulate
from app.learning.active import Iteration, LoopResult, resolve_prior, run_active_loop, selection_scores
from app.learning.config import TrainConfig, load_config
from app.learning.model import ATGPRegressor
from app.learning.preprocessing import PreprocessingChain
from app.learning.source_domain import synthetic_source

POOL = 80


@pytest.fixture(scope="module")
def pool() -> tuple[np.ndarray, np.ndarray]:
    return simulate(POOL, 5, study=SPEC_STUDY)


def _config(**changes: Any) -> TrainConfig:
    base = load_config("default").model_dump()
    base |= {
        "pool_size": POOL,
        "max_labels": 14,
        "initial_samples": 10,
        "source_samples": 20,
        "stop_std_mm": None,
        "features": "kinematic",  # what auto picks with the default's 30 labels; 14 would give taylor
    }
    return TrainConfig(**(base | changes))


class Spy:
    """A labeller that records every call."""

    def __init__(self, truth: np.ndarray) -> None:
        self.truth = truth
        self.calls: list[list[int]] = []

    def __call__(self, indices: np.ndarray) -> np.ndarray:
        self.calls.append([int(i) for i in indices])
        return self.truth[indices]

    @property
    def labelled(self) -> list[int]:
        return [i for call in self.calls for i in call]


def _run(config: TrainConfig, pool: tuple[np.ndarray, np.ndarray]) -> tuple[LoopResult, Spy, list[Iteration]]:
    dh, truth = pool
    spy = Spy(truth)
    seen: list[Iteration] = []
    oracle = truth if config.selection == "max_error" else None
    result = run_active_loop(config, dh, spy, oracle, progress=seen.append, study=SPEC_STUDY)
    return result, spy, seen


def _independent_choice(
    config: TrainConfig, pool: tuple[np.ndarray, np.ndarray], labelled: list[int]
) -> tuple[int, float]:
    """Refit the model the loop fits at this point and apply the rule's definition directly."""
    dh, truth = pool
    oracle = truth if config.selection == "max_error" else None
    chain = PreprocessingChain(config.z_threshold, config.variance_share).fit(dh, oracle)
    source = synthetic_source(chain, config.source_samples, config.source_noise_std_mm, config.seed, study=SPEC_STUDY)
    model = ATGPRegressor(
        chain=chain,
        features=config.features,
        kernel=config.kernel,
        angle_squares=config.angle_squares,
        weight_source=config.weight_source,
        random_state=config.seed,
        study=SPEC_STUDY,
            ).fit(dh[labelled], truth[labelled], *source)
    candidates = np.flatnonzero(chain.inlier_mask(dh, oracle))
    remaining = np.array([i for i in candidates if i not in set(labelled)])
    mean, std = model.predict(dh[remaining], return_std=True)
    if config.selection == "max_error":
        error = np.sqrt(((mean - truth[remaining]) ** 2).sum(axis=(1, 2)))
        k = int(np.argmax(error))
        return int(remaining[k]), float(error[k])
    if config.selection == "max_std":
        worst = std.max(axis=(1, 2))
        k = int(np.argmax(worst))
        return int(remaining[k]), float(worst[k])
    # U = |tolerance − deviation| / σ_deviation with σ² = Σ_k (∂dev/∂p_k)² std_k², min over steps.
    offset = mean - SPEC_STUDY.nominal_trajectory_mm()
    dev = np.sqrt((offset**2).sum(axis=-1))
    sigma = np.sqrt((((offset / dev[..., None]) * std) ** 2).sum(axis=-1))
    u = (np.abs(SPEC_STUDY.tolerance_mm - dev) / sigma).min(axis=1)
    k = int(np.argmin(u))
    return int(remaining[k]), float(u[k])


@pytest.mark.parametrize("rule", ["max_error", "max_std", "u"])
def test_each_rule_picks_its_candidate_and_stops_at_the_budget(
    rule: str, pool: tuple[np.ndarray, np.ndarray]
) -> None:
    config = _config(selection=rule)
    result, spy, seen = _run(config, pool)
    history = result.history
    assert seen == history
    assert result.stopped == "budget"
    assert len(result.labelled) == config.max_labels
    assert [it.labels for it in history] == list(range(config.initial_samples, config.max_labels + 1))
    assert history[-1].chosen is None and all(it.chosen is not None for it in history[:-1])
    # The labeller: once with the initial sample, then once per chosen candidate, nothing else.
    assert len(spy.calls[0]) == config.initial_samples and spy.calls[0] == sorted(spy.calls[0])
    assert spy.calls[1:] == [[it.chosen] for it in history[:-1]]
    assert spy.labelled == result.labelled.tolist()
    assert len(set(spy.labelled)) == config.max_labels
    # Every choice is the rule's own, computed from a refit of the same training set.
    labelled = list(spy.calls[0])
    for it in history[:-1]:
        expected, criterion = _independent_choice(config, pool, labelled)
        assert it.chosen == expected
        assert it.criterion == pytest.approx(criterion, rel=1e-9)
        labelled.append(expected)
    # The returned model is the last fit: trained on exactly the labelled samples + source.
    assert result.model.n_target_labels_ == config.max_labels and result.model.n_source_ == config.source_samples


def test_an_undetermined_model_never_meets_the_target(pool: tuple[np.ndarray, np.ndarray]) -> None:
    """22 kinematic coefficients: with fewer labels the std is a prior's, not an estimate."""
    config = _config(stop_std_mm=1e9, max_labels=30)
    result, _, history = _run(config, pool)
    assert result.stopped == "target" and len(result.labelled) == 23  # the first determined fit
    assert all(it.chosen is not None for it in history[:-1])
    assert result.model.determined_.all()


def test_initial_sample_is_seeded(pool: tuple[np.ndarray, np.ndarray]) -> None:
    a = _run(_config(max_labels=10), pool)[1].calls
    b = _run(_config(max_labels=10), pool)[1].calls
    c = _run(_config(max_labels=10, seed=1), pool)[1].calls
    assert a == b and a != c
    assert len(a) == 1 and len(a[0]) == 10


@pytest.mark.parametrize(("rule", "stop"), [("max_std", {"stop_std_mm": 1e9}), ("u", {"stop_u": 1e-9})])
def test_stops_early_when_the_target_is_met(
    rule: str, stop: dict[str, float], pool: tuple[np.ndarray, np.ndarray]
) -> None:
    config = _config(selection=rule, features="linear", **stop)  # 9 coefficients: 10 labels determine it
    result, spy, _ = _run(config, pool)
    assert result.stopped == "target"
    assert len(result.history) == 1 and result.history[0].chosen is None
    assert len(result.labelled) == config.initial_samples
    assert len(spy.calls) == 1 and len(spy.calls[0]) == config.initial_samples
    summary = result.summary()
    assert summary["target_labels"] == config.initial_samples and summary["stopped"] == "target"


def test_std_target_stops_at_the_first_fit_below_it(pool: tuple[np.ndarray, np.ndarray]) -> None:
    # A target between the criteria of two iterations stops exactly where it is first met.
    # linear features (9 coefficients) are determined from the first fit on
    budget = _run(_config(max_labels=14, features="linear"), pool)[0].history
    criteria = [it.criterion for it in budget]
    k = next(i for i in range(1, len(criteria)) if criteria[i] < min(criteria[:i]))
    target = (criteria[k] + min(criteria[:k])) / 2
    result = _run(_config(max_labels=14, stop_std_mm=target, features="linear"), pool)[0]
    assert result.stopped == "target"
    assert len(result.history) == k + 1
    assert result.history[-1].criterion < target <= min(it.criterion for it in result.history[:-1])


def test_max_error_needs_the_truth(pool: tuple[np.ndarray, np.ndarray]) -> None:
    dh, truth = pool
    chain = PreprocessingChain().fit(dh)
    model = ATGPRegressor(chain=chain, study=SPEC_STUDY).fit(dh[:12], truth[:12])
    with pytest.raises(ValueError, match="true positions"):
        selection_scores(model, dh[12:], "max_error", 1.35)
    scores = selection_scores(model, dh[12:], "max_std", 1.35)
    _, std = model.predict(dh[12:], return_std=True)
    np.testing.assert_array_equal(scores, std.reshape(len(std), -1).max(axis=1))


def test_auto_prior_tells_the_studys_simulator_from_measurements(pool: tuple[np.ndarray, np.ndarray]) -> None:
    dh, truth = pool
    assert resolve_prior("auto", truth[:10], SPEC_STUDY.forward_kinematics(dh[:10])) == "none"
    assert resolve_prior("auto", truth[:10] + 1e-6, SPEC_STUDY.forward_kinematics(dh[:10])) == "dh"
    assert resolve_prior("dh", truth[:10], truth[:10]) == "dh"
    assert resolve_prior("none", truth[:10] + 1.0, truth[:10]) == "none"
    # measured labels: the loop learns the discrepancy with linear features and no synthetic source
    config = _config(features="auto", prior="auto", max_labels=12)
    measured = truth + 0.2
    result = run_active_loop(config, dh, lambda idx: measured[idx], None, study=SPEC_STUDY)
    assert (result.model.prior, result.model.features, result.source_samples) == ("dh", "linear", 0)
    assert result.model.n_source_ == 0


def _measured(pool: tuple[np.ndarray, np.ndarray], noise_mm: float = 0.005) -> Any:
    """Labels of a real arm: an offset the DH model does not hold, and tracker noise."""
    truth = pool[1]
    measured = truth + 0.2 + np.random.default_rng(4).normal(0.0, noise_mm, truth.shape)
    return lambda idx: measured[idx]


def test_measured_labels_stop_on_the_settled_rule_and_record_it(pool: tuple[np.ndarray, np.ndarray]) -> None:
    config = _config(features="auto", prior="auto", max_labels=30, stop_std_mm=1e-4)
    result = run_active_loop(config, pool[0], _measured(pool), None, study=SPEC_STUDY)
    stop = result.stop
    assert result.reason == "target" == stop["reason"] and result.stopped == "target"
    assert stop["rule"] == "settled" and stop["labels"] == len(result.labelled) < config.max_labels
    last = result.history[-1]
    assert last.check is not None and last.check.met and stop["criterion"] == last.check.figures
    assert all(stop["criterion"][k] <= stop["threshold"][k] for k in stop["threshold"])
    # every earlier fit missed at least one threshold, and its figures are in the history
    for it in result.history[:-1]:
        assert it.check is not None and not it.check.met and it.criterion > 1
        assert it.as_dict()["figures"] == it.check.figures
    assert result.summary()["stop"] == stop


def test_min_labels_is_a_floor_under_the_rule(pool: tuple[np.ndarray, np.ndarray]) -> None:
    config = _config(features="auto", prior="auto", max_labels=30)
    free = run_active_loop(config, pool[0], _measured(pool), None, study=SPEC_STUDY)
    floor = len(free.labelled) + 3
    held = run_active_loop(config.model_copy(update={"min_labels": floor}), pool[0], _measured(pool), None, study=SPEC_STUDY)
    assert len(held.labelled) == floor and held.reason == "target"  # met all along, applied from the floor
    assert [it.chosen for it in held.history[: len(free.history) - 1]] == [it.chosen for it in free.history[:-1]]
    capped = run_active_loop(config.model_copy(update={"max_labels": floor - 5}), pool[0], _measured(pool), None, study=SPEC_STUDY)
    assert len(capped.labelled) == floor - 5 and capped.reason == "budget" and capped.stop["rule"] == "settled"
    assert capped.stop["labels"] == floor - 5 and not capped.history[-1].check.met  # type: ignore[union-attr]


def test_the_stop_record_of_the_studys_own_fk(pool: tuple[np.ndarray, np.ndarray]) -> None:
    result, _, _ = _run(_config(stop_std_mm=1e9, max_labels=30), pool)
    assert result.stop == {
        "reason": "target",
        "labels": 23,  # the first determined fit (22 kinematic coefficients)
        "rule": "max_std",
        "criterion": {"max_std_mm": result.history[-1].criterion},
        "threshold": {"max_std_mm": 1e9},
    }
    assert "figures" not in result.summary()["history"][-1]  # the history as before the settled rule
    # a pool (a user's labelled one) with fewer candidates than the budget: every candidate labelled
    config = _config(pool_size=20, max_labels=20, features="linear")
    exhausted = run_active_loop(config, pool[0][:15], Spy(pool[1][:15]), None, study=SPEC_STUDY)
    assert exhausted.candidates == 15 == exhausted.stop["labels"]
    assert exhausted.stop["reason"] == "pool" and exhausted.stopped == "budget"
