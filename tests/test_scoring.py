"""score(): the one scoring path; out of the training domain it gives the DH model's verdict;
one trajectory costs little and gives the same numbers; the outputs table is the Scores."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from app.domain.kinematics import COLUMNS
from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import sample_dh, simulate
from app.learning.model import ATGPRegressor
from app.learning.preprocessing import PreprocessingChain
from app.scoring import OUTPUTS, Scores, ServedModel, score


@pytest.fixture(scope="module")
def served() -> ServedModel:
    dh, pos = simulate(300, 3)
    model = ATGPRegressor(chain=PreprocessingChain().fit(dh), angle_squares="largest").fit(dh[:25], pos[:25])
    return ServedModel("m", "v", model, SPEC_STUDY.nominal_trajectory_mm(), 1.35, {}, SPEC_STUDY)


def test_out_of_domain_falls_back_to_the_dh_model(served: ServedModel) -> None:
    """SPEC's nominal with theta2 moved by 5 deg: the arm is tens of mm away. The regressors
    never saw theta2 move (it was fixed in training) and would say ~0 mm; the fallback says
    what the DH model says, and the verdict is a failure."""
    dh = np.repeat(SPEC_STUDY.nominal_dh()[None], 2, axis=0)
    dh[1, :, COLUMNS.index("theta2")] += 5.0
    s = score(served, dh)
    assert s.out_of_domain.tolist() == [False, True]
    np.testing.assert_array_equal(s.mean_mm[1], SPEC_STUDY.forward_kinematics(dh[1]))
    assert s.deviation_mm[1].min() > 40 and not s.trajectory_pass[1] and np.all(s.p_fail[1] == 1.0)
    raw_mean, _ = served.surrogate.predict(dh[1:], return_std=True)
    assert np.abs(raw_mean[0] - SPEC_STUDY.nominal_trajectory_mm()).max() < 1.0  # what it would have said
    assert s.trajectory_pass[0] and s.deviation_mm[0].max() < 1e-3  # in domain: the surrogate


def test_shape_is_the_studys(served: ServedModel) -> None:
    with pytest.raises(ValueError, match=r"shape \(n, 10, 15\)"):
        score(served, np.zeros((1, 10, 14)))
    with pytest.raises(ValueError, match="tolerance_mm"):
        score(served, SPEC_STUDY.nominal_dh()[None], tolerance_mm=0.0)


def test_the_outputs_table_is_the_scores(served: ServedModel) -> None:
    """Every output of the table is a Scores attribute of its dtype and shape, and the other way round."""
    fields = {f.name for f in dataclasses.fields(Scores)} - {"tolerance_mm"}
    assert [o.name for o in OUTPUTS] == [f.name for f in dataclasses.fields(Scores) if f.name in fields]
    s = score(served, sample_dh(4, 1))
    for output in OUTPUTS:
        value = getattr(s, output.name)
        assert value.dtype == output.numpy_dtype and value.shape == output.shape(4, SPEC_STUDY.n_steps)


def test_one_trajectory_is_scored_as_the_general_path_scores_it(
    served: ServedModel, monkeypatch: pytest.MonkeyPatch
) -> None:
    """score() on one trajectory takes the cheap path (predict_one, p_fail's quick exit): the
    same numbers, bit for bit, as with both switched off."""
    from app.domain import failure

    dh = sample_dh(200, 7)
    dh[3, :, COLUMNS.index("theta2")] += 5.0  # one out of domain: the fallback
    cheap = [score(served, dh[i : i + 1], tol) for i in range(len(dh)) for tol in (None, 0.4)]
    with monkeypatch.context() as patch:
        patch.setattr(type(served.surrogate), "predict_one", None)
        patch.setattr(failure, "_QUICK_STEPS", 0)
        general = [score(served, dh[i : i + 1], tol) for i in range(len(dh)) for tol in (None, 0.4)]
    for a, b in zip(cheap, general, strict=True):
        for output in OUTPUTS:
            np.testing.assert_array_equal(getattr(a, output.name), getattr(b, output.name))


# SHA-256 of the default bundle's scores (the session's default_bundle: the default preset on a
# 3,000-trajectory pool, seed 0) on 300 + 20 fixed trajectories, every output in OUTPUTS order
# as native float64/bool bytes, and of one trajectory's mean and std; computed before studies
# could have a tool, an orientation or a URDF (commit fb1365f). They must not move.
PINNED_DEFAULT_SCORES = "0097d32e0138f3a9730e252826e3421d20a688049f64764003c9315125a3d482"
PINNED_DEFAULT_SINGLE = "d7f411895a316b0964fb3bd2734d2b3acfe96a9484e5441bc00743cbf1997acf"


def test_the_default_bundles_scores_are_pinned_bit_for_bit(default_store: Path) -> None:
    import hashlib

    from app.bundles.load import load_served_model

    model = load_served_model(default_store)
    dh = np.concatenate([sample_dh(300, 99), sample_dh(20, 100) * 1.001])  # in and a little out of domain
    s = score(model, dh)
    digest = hashlib.sha256()
    for name in ("mean_mm", "std_mm", "deviation_mm", "p_fail", "step_pass", "trajectory_pass", "out_of_domain"):
        digest.update(np.ascontiguousarray(getattr(s, name)).tobytes())
    assert digest.hexdigest() == PINNED_DEFAULT_SCORES
    one = score(model, dh[:1])
    single = np.ascontiguousarray(one.mean_mm).tobytes() + np.ascontiguousarray(one.std_mm).tobytes()
    assert hashlib.sha256(single).hexdigest() == PINNED_DEFAULT_SINGLE
