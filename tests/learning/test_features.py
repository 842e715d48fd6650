"""Structures derived from a study and its pool: inputs, feature kinds, auto, the taylor forms."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from app.domain.study import SPEC_STUDY, Study
from app.domain.uncertainty import sample_dh, simulate
from app.learning.features import choose_features, derive_structure
from app.learning.model import ATGPRegressor
from app.learning.preprocessing import PreprocessingChain
from app.learning.reference import predict_one_by_one

# A UR10e with encoder noise on every joint, length spreads and a twist: the kind users bring.
ALL_JOINTS = Study.from_dict(
    {
        "name": "ur10e-all",
        "robot": "UR10e",
        "path": {"from": [0, -100, 80, -70, -90, 0], "to": [60, -60, 110, -120, -60, 90], "steps": 8},
        "uncertainty": {
            **{f"theta{i}": {"dist": "normal", "std": 0.02} for i in range(1, 7)},
            **{c: {"dist": "normal", "rel_std": 0.001} for c in ("d1", "d4", "d5", "d6", "a2", "a3")},
            "alpha2": {"dist": "normal", "std": 0.01},
        },
        "tolerance_mm": 2.0,
    }
)


@pytest.fixture(scope="module")
def pool() -> dict[str, Any]:
    dh, pos = simulate(2000, 3, study=ALL_JOINTS)
    return {"dh": dh, "pos": pos, "chain": PreprocessingChain().fit(dh, pos)}


def test_inputs_are_what_varies_and_moves(pool: dict[str, Any]) -> None:
    structure = derive_structure("taylor", pool["chain"], ALL_JOINTS)
    # theta6 varies but cannot move the tool origin (it lies on joint 6's axis): pruned.
    assert structure.inputs == ("a2", "a3", "d1", "d4", "d5", "d6", "alpha2", "theta1", "theta2", "theta3", "theta4", "theta5")
    assert structure.n_lengths == 6 and structure.n_features == 12 + 3
    # For a discrepancy (prior dh) nothing is pruned: a real arm may depend on theta6.
    linear = derive_structure("linear", pool["chain"], ALL_JOINTS)
    assert "theta6" in linear.inputs and linear.n_features == 13


def test_auto_is_kinematic_for_spec_and_taylor_for_the_all_joints_arm(pool: dict[str, Any]) -> None:
    dh, pos = simulate(1000, 1, study=SPEC_STUDY)
    spec_chain = PreprocessingChain().fit(dh, pos)
    assert derive_structure("kinematic", spec_chain, SPEC_STUDY, "largest").n_features + 1 == 22
    assert choose_features(spec_chain, SPEC_STUDY, "largest", max_labels=30) == "kinematic"  # 22 ≤ 30 − 8
    assert choose_features(spec_chain, SPEC_STUDY, "largest", max_labels=29) == "taylor"
    # 6 lengths × 7 angles of products alone outgrow a 30-label budget.
    assert derive_structure("kinematic", pool["chain"], ALL_JOINTS, "largest").n_features > 30
    assert choose_features(pool["chain"], ALL_JOINTS, "largest", max_labels=30) == "taylor"


def test_taylor_forms_are_the_dh_models_hessian(pool: dict[str, Any]) -> None:
    """The stored forms are ½ H / (½‖H‖_F) per (step, axis), H the DH model's Hessian in
    IQR units at the pool's median: checked against a Hessian computed here independently
    (central differences a tenth of an IQR apart, one entry at a time)."""
    chain = pool["chain"]
    structure = derive_structure("taylor", chain, ALL_JOINTS)
    steps, width, m = ALL_JOINTS.n_steps, ALL_JOINTS.n_columns, structure.n_inputs
    x0 = chain.scaler_.center_.reshape(steps, width)

    def fk(offsets: dict[int, float]) -> np.ndarray:
        x = x0.copy()
        for i, units in offsets.items():
            x[:, structure.index[i]] += units * structure.scale[:, i]
        return ALL_JOINTS.forward_kinematics(x)

    h = 0.1
    hess = np.empty((steps, 3, m, m))
    for i in range(m):
        for j in range(m):
            if i == j:
                hess[:, :, i, i] = (fk({i: h}) - 2 * fk({}) + fk({i: -h})) / h**2
            else:
                hess[:, :, i, j] = (fk({i: h, j: h}) - fk({i: h, j: -h}) - fk({i: -h, j: h}) + fk({i: -h, j: -h})) / (4 * h * h)
    norm = 0.5 * np.sqrt((hess**2).sum(axis=(2, 3)))
    expected = 0.5 * hess / norm[..., None, None]
    np.testing.assert_allclose(structure.hessian.reshape(steps, 3, m, m), expected, rtol=0, atol=1e-5)  # type: ignore[union-attr]
    # and on real inputs the forms are O(1): normalised as the docstring says
    q = structure.row_features(pool["dh"].reshape(len(pool["dh"]), -1))[..., -3:]
    assert 0.05 < float(np.median(np.abs(q))) < 20


def test_taylor_model_fused_equals_one_by_one_and_is_accurate(pool: dict[str, Any]) -> None:
    model = ATGPRegressor(chain=pool["chain"], study=ALL_JOINTS, features="taylor").fit(pool["dh"][:30], pool["pos"][:30])
    test_dh, test_mm = simulate(500, 9, study=ALL_JOINTS)
    mean, std = model.predict(test_dh, return_std=True)
    ref_mean, ref_std = predict_one_by_one(model, test_dh)
    np.testing.assert_allclose(mean, ref_mean, rtol=0, atol=1e-8)
    # variances: the prior k(x, x) minus the explained part, two forms; their cancellation
    # costs a few hundred ulps of k(x, x) (as for the kinematic features, test_model.py)
    inputs = model.regressor_inputs(test_dh)
    prior = np.stack(
        [g.kernel_.diag(model.step_inputs(inputs, j)) * g._y_train_std**2 for j, g in enumerate(model.regressors_)], -1
    ).reshape(len(test_dh), -1, 3)
    assert np.all(np.abs(std**2 - ref_std**2) <= 1e3 * np.finfo(float).eps * prior)
    design = model.structure_.design(test_dh.reshape(len(test_dh), -1), 1.0)
    np.testing.assert_allclose(design[:, 1:].transpose(2, 0, 1), model.regressor_inputs(test_dh), rtol=1e-13, atol=1e-13)
    # 30 random labels: the DH model's second-order shape leaves third-order terms (~1e-6 mm)
    assert np.abs(mean - test_mm).mean() < 1e-5
    assert np.abs(mean - test_mm).max() < 1e-3


def test_structure_needs_angles_only_where_they_exist() -> None:
    lengths_only = Study.from_dict(
        {**SPEC_STUDY.to_dict(), "uncertainty": {"a2": {"dist": "normal", "rel_std": 0.001}}}
    )
    dh = sample_dh(300, 1, study=lengths_only)
    chain = PreprocessingChain().fit(dh)
    for kind in ("kinematic", "taylor", "linear"):
        s = derive_structure(kind, chain, lengths_only, "largest")  # type: ignore[arg-type]
        assert s.inputs == ("a2",) and s.pairs == ()
    # the FK is affine in a length: its second-order form is zero, and stays finite
    taylor = derive_structure("taylor", chain, lengths_only)
    assert np.all(np.isfinite(taylor.row_features(dh.reshape(len(dh), -1))))
