"""The stop rules: settled for measured labels (positions against the learnt noise, verdicts
and Pf one more measurement would change), the selection's own target for the study's FK."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from app.domain.failure import FailureEstimate, deviation_mm
from app.domain.kinematics import COLUMNS
from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import sample_dh
from app.learning.config import TrainConfig, load_config
from app.learning.model import ATGPRegressor
from app.learning.prepared import noise_std_mm, one_more_label, predict_prepared, prepare
from app.learning.preprocessing import PreprocessingChain
from app.learning.stopping import _flip_probability, check_selection_target, check_settled, stop_rule

POOL = 3000


def _arm(dh: np.ndarray, noise_mm: float, seed: int = 0) -> np.ndarray:
    """A real arm: two lengths off by tenths of a mm (no DH table of the study holds them), and noise."""
    x = dh.copy()
    x[..., COLUMNS.index("a2")] += 0.3
    x[..., COLUMNS.index("d6")] += 0.4
    pos = SPEC_STUDY.forward_kinematics(x)
    return pos + np.random.default_rng(seed).normal(0.0, noise_mm, pos.shape)


@pytest.fixture(scope="module")
def pool() -> dict[str, Any]:
    dh = sample_dh(POOL, 12, study=SPEC_STUDY)
    return {"dh": dh, "chain": PreprocessingChain().fit(dh)}


def _settled(pool: dict[str, Any], n: int, noise_mm: float = 0.005, **config: Any) -> Any:
    dh = pool["dh"]
    model = ATGPRegressor(chain=pool["chain"], study=SPEC_STUDY, features="linear", prior="dh").fit(dh[:n], _arm(dh[:n], noise_mm))
    prepared = prepare(model, dh)
    return check_settled(
        load_config("default", **config), model, prepared, SPEC_STUDY, n, bool(model.determined_.all())
    ), model, prepared


def test_it_stops_on_a_noise_dominated_model(pool: dict[str, Any]) -> None:
    """With three times the labels the inputs need, what is left is the tracker's noise averaged
    over them: the model's std is below the noise it learnt, and one more label changes little."""
    check, model, _ = _settled(pool, 30)
    assert check.rule == "settled" and check.met
    assert check.figures["std_to_noise"] < 1.0 and check.figures["flips"] < 0.0025
    assert 0.003 < float(np.median(noise_std_mm(model))) < 0.007  # it learnt the tracker's 0.005 mm
    assert check.criterion == max(check.figures[k] / check.thresholds[k] for k in check.thresholds) <= 1


def test_it_does_not_stop_on_an_undetermined_model(pool: dict[str, Any]) -> None:
    # 10 labels, 9 coefficients: one residual degree of freedom, so the noise is barely known
    # and the Student-t interval is 6.5 times the normal one: the model does not know yet
    check, _, _ = _settled(pool, 10)
    assert not check.met and check.figures["std_to_noise"] > 5
    # fewer labels than coefficients: undetermined, never met whatever the thresholds
    check, model, _ = _settled(pool, 8, stop_std_to_noise=1e9, stop_flips=1.0, stop_pf_shift=1e9)
    assert not model.determined_.all() and not check.met


def test_a_noisier_tracker_needs_more_labels_for_the_same_verdicts(pool: dict[str, Any]) -> None:
    """The std ratio is the design's (noise cancels in it); the verdicts one more label flips
    grow with the noise: that part decides for a noisy tracker."""
    quiet, _, _ = _settled(pool, 20, noise_mm=0.005)
    noisy, _, _ = _settled(pool, 20, noise_mm=0.05)
    assert noisy.figures["std_to_noise"] == pytest.approx(quiet.figures["std_to_noise"], rel=0.05)
    assert noisy.figures["flips"] > 3 * quiet.figures["flips"]
    assert quiet.met and not noisy.met


def test_the_pf_threshold_is_a_share_of_the_pools_interval(pool: dict[str, Any]) -> None:
    check, model, prepared = _settled(pool, 20, stop_pf_shift=0.25)
    mean, _ = predict_prepared(model, prepared, std=False)
    passing = (deviation_mm(mean, SPEC_STUDY.nominal_trajectory_mm()) <= SPEC_STUDY.tolerance_mm).all(axis=1)
    lo, hi = FailureEstimate(POOL, int((~passing).sum())).pf_ci95
    assert check.thresholds["pf_shift"] == pytest.approx(0.25 * (hi - lo) / 2)
    assert check.figures["pf_shift"] == check.figures["flips"]  # every flip the same way bounds Pf's move
    assert 0 < check.figures["flips"] < 1


def test_flip_probability_against_sampled_moves(pool: dict[str, Any]) -> None:
    """The closed form (steps independent, first order in the move) against moves drawn
    from its own normals and the verdicts recomputed exactly."""
    _, model, prepared = _settled(pool, 12, noise_mm=0.02)
    mean, _ = predict_prepared(model, prepared, std=False)
    assert mean is not None
    move = one_more_label(model, prepared, 12)
    nominal, tol = SPEC_STUDY.nominal_trajectory_mm(), SPEC_STUDY.tolerance_mm
    dev = deviation_mm(mean, nominal)
    passing = (dev <= tol).all(axis=1)
    expected = _flip_probability(mean - nominal, dev, move, tol, passing)
    rng = np.random.default_rng(5)
    draws = 400
    flips = np.zeros(len(mean))
    for _ in range(draws):  # one normal per regressor (step, axis): the label's innovation
        moved = mean + move * rng.standard_normal((1, 10, 3))
        flips += (deviation_mm(moved, nominal) <= tol).all(axis=1) != passing
    share, predicted = flips.sum() / (draws * len(mean)), float(expected.mean())
    assert predicted > 1e-3  # enough flips for the comparison to mean something
    assert share == pytest.approx(predicted, rel=0.1)
    # per trajectory too, where it is uncertain
    uncertain = expected > 0.05
    assert uncertain.sum() >= 5
    np.testing.assert_allclose(flips[uncertain] / draws, expected[uncertain], atol=0.1)


def test_which_rule_applies(pool: dict[str, Any]) -> None:
    dh = pool["dh"][:20]
    config = load_config("default")
    measured = ATGPRegressor(chain=pool["chain"], study=SPEC_STUDY, features="linear", prior="dh").fit(dh, _arm(dh, 0.005))
    exact = ATGPRegressor(chain=pool["chain"], study=SPEC_STUDY, features="linear").fit(dh, SPEC_STUDY.forward_kinematics(dh))
    rbf = ATGPRegressor(chain=pool["chain"], study=SPEC_STUDY, features="linear", kernel="rbf", prior="dh").fit(dh, _arm(dh, 0.005))
    assert stop_rule(config, measured) == "settled"
    assert stop_rule(config, exact) == "max_std"  # the study's own FK: today's target
    assert stop_rule(config.model_copy(update={"selection": "u"}), exact) == "u"
    assert stop_rule(config, rbf) == "max_std"  # no weight-space form: no look-ahead


@pytest.mark.parametrize(
    ("changes", "criterion", "figures", "thresholds", "met"),
    [
        ({}, 5e-5, {"max_std_mm": 5e-5}, {"max_std_mm": 1e-4}, True),
        ({}, 2e-4, {"max_std_mm": 2e-4}, {"max_std_mm": 1e-4}, False),
        ({"stop_std_mm": None}, 1e-9, {"max_std_mm": 1e-9}, {}, False),
        ({"selection": "u", "stop_u": 2.0}, 2.5, {"min_u": 2.5}, {"min_u": 2.0}, True),
        ({"selection": "u", "stop_u": 2.0}, 1.5, {"min_u": 1.5}, {"min_u": 2.0}, False),
        ({"selection": "max_error"}, 0.1, {"max_error_mm": 0.1}, {}, False),
    ],
)
def test_the_selections_own_target(
    changes: dict[str, Any], criterion: float, figures: dict[str, float], thresholds: dict[str, float], met: bool
) -> None:
    config = TrainConfig(**(load_config("default").model_dump() | changes))
    check = check_selection_target(config, criterion, determined=True)
    assert (check.figures, check.thresholds, check.met, check.criterion) == (figures, thresholds, met, criterion)
    assert not check_selection_target(config, criterion, determined=False).met
