"""Long paths: the loop on LOOP_STEPS of the steps, the fit on all of them, the pool's cap."""

from __future__ import annotations

import numpy as np
import pytest

from app.domain.study import SPEC_STUDY, Study
from app.domain.uncertainty import sample_dh
from app.learning.config import load_config
from app.learning.long_paths import LOOP_STEPS, POOL_MAX_VALUES, candidate_pool_size, loop_steps
from app.learning.model import ATGPRegressor
from app.runs.train import run_training


def _long(steps: int) -> Study:
    doc = SPEC_STUDY.to_dict() | {"name": "seam"}
    doc["path"] = {"from": [90, -28.4, 89.82, 58.67, -90, -179.99], "to": [60, -40, 100, 50, 90, -150], "steps": steps}
    doc["uncertainty"] = doc["uncertainty"] | {"theta2": {"dist": "uniform", "std": 0.0183}}
    return Study.from_dict(doc)


def test_the_loop_steps_and_the_pool_cap() -> None:
    assert np.array_equal(loop_steps(10), np.arange(10)) and np.array_equal(loop_steps(LOOP_STEPS), np.arange(LOOP_STEPS))
    steps = loop_steps(1000)
    assert len(steps) == LOOP_STEPS and steps[0] == 0 and steps[-1] == 999 and np.all(np.diff(steps) > 0)
    config = load_config("default")
    assert candidate_pool_size(config, SPEC_STUDY) == config.pool_size  # a short path keeps its pool
    assert candidate_pool_size(load_config("paper"), SPEC_STUDY) == 82_500
    long = _long(1000)
    assert candidate_pool_size(config, long) == POOL_MAX_VALUES // (1000 * long.n_columns)


def test_a_long_path_is_learnt_on_every_step_from_the_loops_labels() -> None:
    study = _long(80)
    trained = run_training(load_config("default", pool_size=600), study=study)
    model, t = trained.result.model, trained.manifest["training"]
    assert len(model.regressors_) == 3 * 80 and model.study == study
    assert t["target_labels"] <= 30 and t["stopped"] == "target"
    assert all(len(it) for it in t["history"])
    dh = sample_dh(400, 9, study=study)
    mean, std = model.predict(dh, return_std=True)
    error = np.abs(mean - study.forward_kinematics(dh))
    assert error.max() < 1e-3 and 0.85 < np.mean(error <= 1.96 * std) <= 1.0
    assert bool(model.determined_.all())


def test_fitted_sees_models_of_every_step_of_a_long_path() -> None:
    """What a campaign keeps (``fitted``): the final model, and, when a label is not to be had,
    the model of the labels so far, both on all T steps (never the loop's 32-step ones)."""
    from app.learning.active import run_active_loop

    study, config = _long(40), load_config("default", pool_size=400)
    pool = sample_dh(400, 3, study=study)
    seen: list[ATGPRegressor] = []

    def label(indices: np.ndarray) -> np.ndarray:
        return study.forward_kinematics(pool[indices])

    result = run_active_loop(config, pool, label, study=study, fitted=seen.append)
    assert seen == [result.model] and result.model.study == study

    class Unmeasured(Exception):
        pass

    asked: list[int] = []

    def label_some(indices: np.ndarray) -> np.ndarray:
        if len(asked) + len(indices) > config.initial_samples + 2:
            raise Unmeasured
        asked.extend(int(i) for i in indices)
        return label(indices)

    seen.clear()
    with pytest.raises(Unmeasured):
        run_active_loop(config, pool, label_some, study=study, fitted=seen.append)
    (model,) = seen
    assert model.study == study and len(model.regressors_) == 3 * 40
    assert model.n_target_labels_ == len(asked) == config.initial_samples + 2
    assert model.predict(pool[:5]).shape == (5, 40, 3)
