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
from app.scoring import OUTPUTS, Scores, ServedModel, outputs_of, score


@pytest.fixture(scope="module")
def served() -> ServedModel:
    dh, pos = simulate(300, 3, study=SPEC_STUDY)
    model = ATGPRegressor(chain=PreprocessingChain().fit(dh), angle_squares="largest", study=SPEC_STUDY).fit(dh[:25], pos[:25])
    return ServedModel("m", "v", model, SPEC_STUDY.nominal_trajectory_mm(), 1.35, {}, study=SPEC_STUDY)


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
    """Every output of the table is a Scores attribute of its dtype and shape, and the other way
    round; a study without an orientation tolerance has none of the orientation outputs."""
    fields = {f.name for f in dataclasses.fields(Scores)} - {"tolerance_mm", "orientation_tolerance_deg"}
    assert {o.name for o in OUTPUTS} == fields
    assert [o.name for o in outputs_of(SPEC_STUDY)] == [o.name for o in OUTPUTS if not o.orientation]
    assert [o.name for o in OUTPUTS if o.orientation] == ["rotvec_deg", "rotvec_std_deg", "rotation_deg"]
    s = score(served, sample_dh(4, 1, study=SPEC_STUDY))
    for output in outputs_of(SPEC_STUDY):
        value = getattr(s, output.name)
        assert value.dtype == output.numpy_dtype and value.shape == output.shape(4, SPEC_STUDY.n_steps)
    assert s.rotvec_deg is None and s.rotation_deg is None and s.orientation_tolerance_deg is None


def test_one_trajectory_is_scored_as_the_general_path_scores_it(
    served: ServedModel, monkeypatch: pytest.MonkeyPatch
) -> None:
    """score() on one trajectory takes the cheap path (predict_one, p_fail's quick exit): the
    same numbers, bit for bit, as with both switched off."""
    from app.domain import pfail

    dh = sample_dh(200, 7, study=SPEC_STUDY)
    dh[3, :, COLUMNS.index("theta2")] += 5.0  # one out of domain: the fallback
    cheap = [score(served, dh[i : i + 1], tol) for i in range(len(dh)) for tol in (None, 0.4)]
    with monkeypatch.context() as patch:
        patch.setattr(type(served.surrogate), "predict_one", None)
        patch.setattr(pfail, "_QUICK_STEPS", 0)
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
    dh = np.concatenate([sample_dh(300, 99, study=SPEC_STUDY), sample_dh(20, 100, study=SPEC_STUDY) * 1.001])  # in and a little out of domain
    s = score(model, dh)
    digest = hashlib.sha256()
    for name in ("mean_mm", "std_mm", "deviation_mm", "p_fail", "step_pass", "trajectory_pass", "out_of_domain"):
        digest.update(np.ascontiguousarray(getattr(s, name)).tobytes())
    assert digest.hexdigest() == PINNED_DEFAULT_SCORES
    one = score(model, dh[:1])
    single = np.ascontiguousarray(one.mean_mm).tobytes() + np.ascontiguousarray(one.std_mm).tobytes()
    assert hashlib.sha256(single).hexdigest() == PINNED_DEFAULT_SINGLE


# --- orientation ----------------------------------------------------------------------------------


def test_an_orientation_study_scores_its_rotations(orientation_store: Path) -> None:
    from app.bundles.load import load_served_model

    model = load_served_model(orientation_store)
    study = model.study
    dh = sample_dh(3000, 11, study=study)
    position, rotvec = study.exact(dh)
    assert rotvec is not None
    s = score(model, dh)
    for output in outputs_of(study):
        value = getattr(s, output.name)
        assert value.dtype == output.numpy_dtype and value.shape == output.shape(3000, study.n_steps)
    assert s.rotvec_deg is not None and s.rotvec_std_deg is not None and s.rotation_deg is not None
    assert np.abs(s.rotvec_deg - rotvec).max() < 1e-4 and np.abs(s.mean_mm - position).max() < 1e-3
    np.testing.assert_array_equal(s.rotation_deg, np.linalg.norm(s.rotvec_deg, axis=-1))
    assert s.orientation_tolerance_deg == study.orientation_tolerance_deg
    # a step passes when its position and its orientation do
    by_position = s.deviation_mm <= s.tolerance_mm
    by_angle = s.rotation_deg <= study.orientation_tolerance_deg
    np.testing.assert_array_equal(s.step_pass, by_position & by_angle)
    assert (~by_angle).any() and (~by_position).any() and (by_position & ~by_angle).any()
    truth = (np.linalg.norm(position - study.nominal_trajectory_mm(), axis=-1) <= study.tolerance_mm) & (
        np.linalg.norm(rotvec, axis=-1) <= study.orientation_tolerance_deg
    )
    assert np.count_nonzero(truth.all(axis=1) != s.trajectory_pass) <= 3
    one = score(model, dh[:1])  # the single path gives the batch's numbers (to BLAS's rounding)
    for output in outputs_of(study):
        np.testing.assert_allclose(getattr(one, output.name)[0], getattr(s, output.name)[0], rtol=1e-12, atol=0)


class _Fixed:
    """A surrogate that predicts given Gaussians (positions and rotation vectors)."""

    def __init__(self, mean: np.ndarray, std: np.ndarray, rot_mean: np.ndarray, rot_std: np.ndarray) -> None:
        self.values = mean, std, rot_mean, rot_std

    def predict(self, dh: np.ndarray, return_std: bool = False) -> tuple[np.ndarray, np.ndarray]:
        return self.values[0].copy(), self.values[1].copy()

    def predict_rotation(self, dh: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.values[2].copy(), self.values[3].copy()

    def out_of_domain(self, dh: np.ndarray) -> np.ndarray:
        return np.zeros(len(dh), dtype=bool)

    def fallback(self, dh: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise AssertionError("nothing is out of domain")

    fallback_rotation = fallback


def test_p_fail_of_position_or_orientation_is_crude_monte_carlos() -> None:
    """p_fail = P(position out or orientation out) for independent Gaussian predictions,
    against crude Monte Carlo of those Gaussians (1e6 draws a step), at steps where either,
    both or neither is likely to fail."""
    from conftest import ORIENTATION_STUDY

    from app.domain.study import Study

    study = Study.from_dict(ORIENTATION_STUDY)
    steps, tol, angle = study.n_steps, study.tolerance_mm, float(study.orientation_tolerance_deg or 0)
    rng = np.random.default_rng(3)
    nominal = study.nominal_trajectory_mm()
    offset = rng.normal(0.0, 1.0, (1, steps, 3))
    offset *= np.linspace(0.3, 1.2, steps)[None, :, None] * tol / np.linalg.norm(offset, axis=-1, keepdims=True)
    std = np.full((1, steps, 3), 0.25 * tol)
    rot = rng.normal(0.0, 1.0, (1, steps, 3))
    rot *= np.linspace(1.2, 0.3, steps)[None, :, None] * angle / np.linalg.norm(rot, axis=-1, keepdims=True)
    rot_std = np.full((1, steps, 3), 0.2 * angle)
    model = ServedModel("m", "v", _Fixed(nominal + offset, std, rot, rot_std), nominal, tol, {}, study=study)  # type: ignore[arg-type]
    s = score(model, study.nominal_dh()[None])
    draws = 1_000_000
    for t in range(steps):
        p = nominal[t] + offset[0, t] + std[0, t] * rng.standard_normal((draws, 3))
        r = rot[0, t] + rot_std[0, t] * rng.standard_normal((draws, 3))
        out = (np.linalg.norm(p - nominal[t], axis=1) > tol) | (np.linalg.norm(r, axis=1) > angle)
        mc = out.mean()
        assert abs(s.p_fail[0, t] - mc) <= 4 * np.sqrt(mc * (1 - mc) / draws) + 2e-4, (t, s.p_fail[0, t], mc)
    assert s.p_fail[0].min() > 0.05 and s.p_fail[0].max() < 0.999  # no step decided by one side alone
