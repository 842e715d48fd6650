"""Offline training: the published manifest, bit-for-bit reproducibility, user-supplied pools."""

from __future__ import annotations

import importlib.metadata
import re
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.bundles import store
from app.bundles.convert import estimator
from app.bundles.load import read_state
from app.cli import main
from app.domain.kinematics import forward_kinematics
from app.domain.study import SPEC_STUDY, Study
from app.domain.uncertainty import sample_dh
from app.errors import BadInput
from app.learning.config import TrainConfig, load_config
from app.learning.model import ATGPRegressor
from app.runs.train import train

# SPEC "Inputs and outputs": the API contract, never reordered.
SPEC_COLUMNS = [
    "theta1", "theta2", "theta3", "theta4", "theta5", "theta6",
    "d1", "d4", "d5", "d6", "a2", "a3", "alpha1", "alpha4", "alpha5",
]  # fmt: skip


def _model(bundle: store.Bundle) -> ATGPRegressor:
    return estimator(bundle)


def test_manifest(default_bundle: store.Bundle, default_config: TrainConfig, default_store: Path) -> None:
    m = default_bundle.manifest
    assert store.load(default_store).manifest == m  # what is on disk
    assert m.name == "default" == default_bundle.name
    assert re.fullmatch(r"\d{8}T\d{12}Z", m.version) and m.version == default_bundle.version
    m = m.to_dict()
    assert m["created"].endswith("Z") and datetime.fromisoformat(m["created"]).tzinfo is not None
    for lib in ("numpy", "scipy", "scikit-learn", "joblib"):
        assert m["libraries"][lib] == importlib.metadata.version(lib)
    assert m["config"] == default_config.model_dump()
    assert m["seed"] == default_config.seed == 0
    c = default_config  # the estimator's parameters are the config's choices, "auto" resolved
    assert m["model"] == {
        "features": m["training"]["structure"]["kind"] if c.features == "auto" else c.features,
        "kernel": c.kernel,
        "angle_squares": c.angle_squares,
        "n_restarts_optimizer": c.n_restarts_optimizer,
        "weight_source": c.weight_source,
        "random_state": c.seed,
        "prior": "none" if c.prior == "auto" else c.prior,  # auto: the study's own FK labels → none
        "target": "position_mm",
    }
    assert set(m["artifacts"]) == {"surrogate.json", "surrogate.npz"}
    assert "rotation" not in read_state(default_bundle)[0]  # no orientation tolerance: no rotation model
    assert "rotation_structure" not in m["training"]
    assert m["fallback_std_mm"] == [1e-6] * 3  # exact labels: the floor
    assert (m["model"]["features"], m["model"]["kernel"], m["model"]["angle_squares"]) == (
        "kinematic",  # what auto derives for SPEC's study: today's 8 inputs, 12 products, theta1²
        "linear",
        "largest",
    )
    assert m["study"] == SPEC_STUDY.to_dict()
    assert m["training"]["structure"]["inputs"] == ["a2", "a3", "d1", "d4", "d5", "d6", "theta1", "theta5"]
    assert m["training"]["structure"]["features"][-1] == "theta1*theta1"
    # Schema: 15 columns in SPEC order with units; 3 outputs in mm.
    schema = m["schema"]
    assert schema["input"]["columns"] == SPEC_COLUMNS and schema["input"]["shape"] == [10, 15]
    units = schema["input"]["units"]
    assert {c for c in SPEC_COLUMNS if units[c] == "deg"} == {
        c for c in SPEC_COLUMNS if c.startswith(("theta", "alpha"))
    }
    assert {c for c in SPEC_COLUMNS if units[c] == "mm"} == {"d1", "d4", "d5", "d6", "a2", "a3"}
    assert schema["output"]["columns"] == ["x", "y", "z"] and schema["output"]["shape"] == [10, 3]
    assert schema["output"]["units"] == "mm"
    # Nominal trajectory: FK of the nominal matrix; SPEC quotes its ends.
    nominal = np.array(m["nominal_mm"])
    assert nominal.shape == (10, 3)
    np.testing.assert_array_equal(nominal, forward_kinematics(SPEC_STUDY.nominal_dh()))
    np.testing.assert_allclose(nominal[0], [109.4, 602.0, 350.2], atol=0.1)
    np.testing.assert_allclose(nominal[-1], [109.4, 684.7, 207.4], atol=0.1)
    assert m["tolerance_mm"] == 1.35
    t = m["training"]
    assert 10 <= t["target_labels"] <= default_config.max_labels
    assert t["source_samples"] == 100 and t["oracle"] is False
    assert [h["labels"] for h in t["history"]] == list(range(10, t["target_labels"] + 1))
    assert t["stopped"] in ("target", "budget") and t["seconds"] > 0
    # labels from the study's own FK: today's rule, the largest std against stop_std_mm
    assert t["stop"] == {
        "reason": t["stopped"],
        "labels": t["target_labels"],
        "rule": "max_std",
        "criterion": {"max_std_mm": t["history"][-1]["criterion"]},
        "threshold": {"max_std_mm": default_config.stop_std_mm},
    }
    assert t["pool"] == {"size": 3000, "source": "simulated, seed 0"}
    assert 15 <= t["pca_components"] <= 25


@pytest.fixture(scope="module")
def small() -> TrainConfig:
    return load_config("default", pool_size=300, name="small")


def _fresh_predictions(bundle: store.Bundle) -> tuple[np.ndarray, np.ndarray]:
    result: tuple[np.ndarray, np.ndarray] = _model(bundle).predict(sample_dh(500, 4242, study=SPEC_STUDY), return_std=True)
    return result


def _without_timings(training: dict[str, Any]) -> dict[str, Any]:
    out = {k: v for k, v in training.items() if k != "seconds"}
    out["history"] = [{k: v for k, v in h.items() if k != "seconds"} for h in training["history"]]
    return out


def test_same_seed_and_config_give_identical_models(tmp_path: Path, small: TrainConfig) -> None:
    a = train(small, tmp_path / "a", study=SPEC_STUDY)
    b = train(small, tmp_path / "b", study=SPEC_STUDY)
    (ma, sa), (mb, sb) = _fresh_predictions(a), _fresh_predictions(b)
    np.testing.assert_array_equal(ma, mb)  # bit for bit
    np.testing.assert_array_equal(sa, sb)
    assert _without_timings(a.manifest.training) == _without_timings(b.manifest.training)
    assert a.files["surrogate.npz"] == b.files["surrogate.npz"]  # the arrays, byte for byte
    # ...and a different seed gives a different model (the comparison can fail).
    c = train(small.model_copy(update={"seed": 1}), tmp_path / "c", study=SPEC_STUDY)
    assert not np.array_equal(_fresh_predictions(c)[0], ma)


def test_training_from_target_data_picks_only_from_that_pool(tmp_path: Path, small: TrainConfig) -> None:
    path = tmp_path / "pool.npz"
    assert main(["simulate", "--samples", "250", "--seed", "31", "--out", str(path), "--quiet"]) == 0
    with np.load(path) as f:
        pool_dh = f["dh"]
    bundle = train(small, tmp_path / "store", target_data=path, study=SPEC_STUDY)
    t = bundle.manifest.training
    assert t["pool"] == {"size": 250, "source": "file"}
    assert bundle.manifest.provenance == {"target_data": str(path)}  # admin only: a local path
    model = _model(bundle)
    # Inputs the regressors were trained on: every target row is a row of the file's pool.
    features = model.regressor_inputs(pool_dh)
    simulated = model.regressor_inputs(sample_dh(small.pool_size, small.seed, study=SPEC_STUDY))
    for j, gpr in enumerate(model.regressors_):
        if j % 3:
            continue
        step = j // 3
        rows = {r.tobytes() for r in features[:, step]}
        target = gpr.X_train_[: t["target_labels"]]
        assert all(r.tobytes() in rows for r in target)
        assert not {r.tobytes() for r in simulated[:, step]} & {r.tobytes() for r in target}
    chosen = [h["chosen"] for h in t["history"] if h["chosen"] is not None]
    assert chosen and all(0 <= i < 250 for i in chosen)


def test_target_data_smaller_than_the_budget_is_refused(tmp_path: Path, small: TrainConfig) -> None:
    path = tmp_path / "few.npz"
    assert main(["simulate", "--samples", "12", "--seed", "3", "--out", str(path), "--quiet"]) == 0
    with pytest.raises(ValueError, match="fewer than max_labels=30"):
        train(small, tmp_path / "store", target_data=path, study=SPEC_STUDY)
    assert not (tmp_path / "store").exists() or not store.list_bundles(tmp_path / "store")


def test_a_study_with_no_uncertain_column_is_refused_before_training(tmp_path: Path, small: TrainConfig) -> None:
    fixed = Study.from_dict({**SPEC_STUDY.to_dict(), "name": "fixed", "uncertainty": {}})
    with pytest.raises(BadInput, match="study fixed has no uncertain column: there is nothing to learn"):
        train(small, tmp_path / "store", study=fixed)
    assert not (tmp_path / "store").exists()


class _Offset:
    """A label source: the study's FK plus a fixed offset, keeping every call's matrices."""

    def __init__(self, offset_mm: float) -> None:
        self.offset_mm = offset_mm
        self.asked: list[np.ndarray] = []

    def describe(self) -> dict[str, Any]:
        return {"source": "offset", "offset_mm": self.offset_mm}

    def measure(self, dh: np.ndarray) -> np.ndarray:
        self.asked.append(dh.copy())
        return SPEC_STUDY.forward_kinematics(dh) + self.offset_mm


def test_a_label_source_measures_the_simulated_candidates_the_loop_picks(
    tmp_path: Path, small: TrainConfig
) -> None:
    labels = _Offset(0.4)
    bundle = train(small, tmp_path / "store", labels=labels, study=SPEC_STUDY)
    t = bundle.manifest.training
    calls = [len(a) for a in labels.asked]
    assert calls == [small.initial_samples] + [1] * (len(calls) - 1)
    assert t["labels"] == {"source": "offset", "measured": sum(calls), "calls": calls}
    assert bundle.manifest.provenance["labels"] == {"source": "offset", "offset_mm": 0.4}
    assert t["target_labels"] == sum(calls)  # every measured trajectory is trained on
    # measured labels: the settled rule stopped the loop before its budget, and says at what figures
    stop = t["stop"]
    assert stop["reason"] == "target" and stop["rule"] == "settled" and stop["labels"] == sum(calls) < small.max_labels
    assert set(stop["criterion"]) == set(stop["threshold"]) == {"std_to_noise", "flips", "pf_shift"}
    assert all(stop["criterion"][k] <= stop["threshold"][k] for k in stop["threshold"])
    assert stop["criterion"] == t["history"][-1]["figures"]
    assert t["pool"] == {"size": small.pool_size, "source": "simulated, seed 0"}
    # every measured matrix is a candidate of the seed's pool, and the model learned the offset
    pool = {m.tobytes() for m in sample_dh(small.pool_size, small.seed, study=SPEC_STUDY)}
    assert all(m.tobytes() in pool for a in labels.asked for m in a)
    fresh = sample_dh(200, 4242, study=SPEC_STUDY)
    mean = _model(bundle).predict(fresh)
    np.testing.assert_allclose(mean, SPEC_STUDY.forward_kinematics(fresh) + 0.4, atol=1e-3)


def test_without_a_label_source_the_manifest_is_as_before(default_bundle: store.Bundle) -> None:
    assert "labels" not in default_bundle.manifest.training and default_bundle.manifest.provenance == {}


def test_label_source_conflicts_are_refused_before_any_call(tmp_path: Path, small: TrainConfig) -> None:
    labels = _Offset(0.0)
    with pytest.raises(ValueError, match="selection max_error needs every candidate's true position"):
        train(small.model_copy(update={"selection": "max_error"}), tmp_path / "s", labels=labels, study=SPEC_STUDY)
    with pytest.raises(ValueError, match="either target data or a label source"):
        train(small, tmp_path / "s", target_data=tmp_path / "pool.npz", labels=labels, study=SPEC_STUDY)
    assert labels.asked == [] and not (tmp_path / "s").exists()


def test_a_failing_label_source_publishes_nothing(tmp_path: Path, small: TrainConfig) -> None:
    from app.runs.labels import LabelError

    class Broken(_Offset):
        def measure(self, dh: np.ndarray) -> np.ndarray:
            if self.asked:
                raise LabelError("tracker lost the target")
            return super().measure(dh)

    with pytest.raises(LabelError, match="tracker lost the target"):
        train(small, tmp_path / "store", labels=Broken(0.0), study=SPEC_STUDY)
    assert not store.list_bundles(tmp_path / "store")

    class Wrong(_Offset):
        def measure(self, dh: np.ndarray) -> np.ndarray:
            return super().measure(dh)[:, :5]

    with pytest.raises(LabelError, match=r"label source: expected shape \(10, 10, 3\)"):
        train(small, tmp_path / "store", labels=Wrong(0.0), study=SPEC_STUDY)
    assert not store.list_bundles(tmp_path / "store")
