"""The 30-output ATGP model: fused predict vs scikit-learn's, encodings, domain, and quality."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from app.bundles.store import Bundle
from app.domain.failure import deviation_mm
from app.domain.kinematics import COLUMNS
from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import LENGTH_REL_STD, UNCERTAIN_LENGTHS, sample_dh, simulate
from app.learning.features import derive_structure
from app.learning.model import ATGPRegressor
from app.learning.rebuild import estimator_from_parts
from app.learning.reference import predict_one_by_one

EPS = np.finfo(np.float64).eps
TOLERANCE_MM = 1.35


def _fit(tiny: dict[str, Any], n: int, **params: Any) -> ATGPRegressor:
    return ATGPRegressor(chain=tiny["chain"], **{"study": SPEC_STUDY, **params}).fit(tiny["dh"][:n], tiny["pos"][:n], *tiny["source"])


def _prior_variance_mm2(model: ATGPRegressor, dh: np.ndarray) -> np.ndarray:
    """k(x, x) of every regressor in mm²: the scale both forms subtract the explained variance from."""
    inputs = model.regressor_inputs(dh)
    out = np.empty((len(dh), 10, 3))
    for j, gpr in enumerate(model.regressors_):
        out[:, j // 3, j % 3] = gpr.kernel_.diag(model.step_inputs(inputs, j)) * gpr._y_train_std**2
    return out


def _mean_rounding_bound_mm(model: ATGPRegressor, dh: np.ndarray) -> np.ndarray:
    """Both means evaluate the bilinear form c ψ(x)ᵀ Ψᵀ α with the same α, in two association
    orders; each has rounding error ≤ (n + p + 2) eps c |ψ|ᵀ |Ψ|ᵀ |α| (times y_std, in mm)."""
    inputs = model.regressor_inputs(dh)
    out = np.empty((len(dh), 10, 3))
    for j, gpr in enumerate(model.regressors_):
        p = gpr.kernel_.get_params()
        c, s0 = p["k1__k1__constant_value"], p["k1__k2__sigma_0"]
        X = model.step_inputs(inputs, j)
        psi = np.abs(np.column_stack([np.full(len(X), s0), X]))
        Psi = np.abs(np.column_stack([np.full(len(gpr.X_train_), s0), gpr.X_train_]))
        n_terms = Psi.shape[0] + Psi.shape[1] + 2
        out[:, j // 3, j % 3] = 2 * n_terms * EPS * c * psi @ (Psi.T @ np.abs(gpr.alpha_)) * gpr._y_train_std
    return out + 4 * EPS * np.abs(SPEC_STUDY.nominal_trajectory_mm()).max()


# -- fused predict ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("n", "features", "squares"),
    [
        (12, "kinematic", "none"),  # fewer target samples than features: noise at the floor
        (12, "kinematic", "largest"),
        (25, "kinematic", "largest"),  # noise estimated at ~1e-12: ill-conditioned kernel matrix
        (25, "kinematic", "all"),
        (25, "pca", "none"),
    ],
)
def test_fused_predict_equals_one_by_one(tiny: dict[str, Any], n: int, features: str, squares: str) -> None:
    model = _fit(tiny, n, features=features, angle_squares=squares)
    dh = tiny["test"][0]
    mean, std = model.predict(dh, return_std=True)
    ref_mean, ref_std = predict_one_by_one(model, dh)
    assert mean.shape == std.shape == (len(dh), 10, 3)
    # Measured max |Δmean| ≤ 7e-10 mm (1e-13 for n = 12) on positions of ~700 mm.
    assert np.abs(mean - ref_mean).max() <= 1e-9
    np.testing.assert_array_equal(model.predict(dh), mean)
    # Variances: prior k(x, x) minus explained variance, in two forms; the cancellation
    # costs a few hundred ulps of k(x, x) (measured ≤ 292 ulps, std ≤ 6.4e-9 mm apart).
    prior = _prior_variance_mm2(model, dh)
    assert np.all(np.abs(std**2 - ref_std**2) <= 1e3 * EPS * prior)
    assert np.all(std > 0)


def test_fused_predict_matches_on_the_trained_default_model(default_bundle: Bundle) -> None:
    model = _served(default_bundle)
    dh = sample_dh(2000, 77, study=SPEC_STUDY)
    mean, std = model.predict(dh, return_std=True)
    ref_mean, ref_std = predict_one_by_one(model, dh)
    # Measured ~1.5e-9 mm: the ill-conditioned weights make 1e-9 too tight here, but the
    # difference stays within the rounding bound of the two evaluation orders.
    assert np.all(np.abs(mean - ref_mean) <= _mean_rounding_bound_mm(model, dh))
    assert np.abs(mean - ref_mean).max() <= 1e-8
    assert np.all(np.abs(std**2 - ref_std**2) <= 1e3 * EPS * _prior_variance_mm2(model, dh))


# -- encodings and kernels ----------------------------------------------------------------------
@pytest.mark.parametrize(
    ("features", "kernel"), [("kinematic", "linear"), ("pca", "linear"), ("kinematic", "rbf"), ("pca", "rbf")]
)
def test_every_encoding_and_kernel_fits_and_predicts(
    tiny: dict[str, Any], features: str, kernel: str
) -> None:
    model = _fit(tiny, 12, features=features, kernel=kernel)
    assert len(model.regressors_) == 30
    dh = tiny["test"][0][:50]
    mean, std = model.predict(dh, return_std=True)
    assert mean.shape == std.shape == (50, 10, 3)
    assert np.isfinite(mean).all() and np.all(std > 0)
    np.testing.assert_array_equal(model.predict(dh), mean)
    ref_mean, ref_std = predict_one_by_one(model, dh)
    np.testing.assert_allclose(mean, ref_mean, rtol=0, atol=1e-9)
    np.testing.assert_allclose(std, ref_std, rtol=1e-6)
    # Every regressor of the same step sees the same inputs of the right width.
    width = {"kinematic": 8 + 12, "pca": tiny["chain"].n_components_}[features]
    assert {g.X_train_.shape for g in model.regressors_} == {(12 + 30, width)}
    # Coarse sanity: within a few mm of the truth (the lengths alone move it by ~1 mm).
    assert np.abs(mean - tiny["test"][1][:50]).max() < 5.0


def test_kinematic_features_layout(tiny: dict[str, Any]) -> None:
    """SPEC's derived structure: the six lengths and theta1, theta5; every length × angle
    product; "largest" is theta1² (rotation about the base at ~600 mm), "all" adds theta5²
    and theta1·theta5."""
    chain = tiny["chain"]
    dh = tiny["test"][0][:2]
    scaled = chain.scale(dh).reshape(2, 10, 15)
    lengths = scaled[..., [COLUMNS.index(c) for c in ("a2", "a3", "d1", "d4", "d5", "d6")]]
    t1, t5 = scaled[..., COLUMNS.index("theta1")], scaled[..., COLUMNS.index("theta5")]
    for squares, extra in [("none", 0), ("largest", 1), ("all", 3)]:
        structure = derive_structure("kinematic", chain, SPEC_STUDY, squares)  # type: ignore[arg-type]
        assert structure.inputs == ("a2", "a3", "d1", "d4", "d5", "d6", "theta1", "theta5")
        f = structure.row_features(dh.reshape(2, -1))
        assert f.shape == (2, 10, 20 + extra) and structure.n_features == 20 + extra
        np.testing.assert_array_equal(f[..., :6], lengths)
        np.testing.assert_array_equal(f[..., 6], t1)
        np.testing.assert_array_equal(f[..., 7], t5)
        np.testing.assert_array_equal(f[..., 8], lengths[..., 0] * t1)  # a2 · theta1
        np.testing.assert_array_equal(f[..., 19], lengths[..., 5] * t5)  # d6 · theta5
        design = structure.design(dh.reshape(2, -1), 1.0)  # feature-major, the same numbers
        np.testing.assert_array_equal(design[:, 1:].transpose(2, 0, 1), f)
    largest = derive_structure("kinematic", chain, SPEC_STUDY, "largest")
    np.testing.assert_array_equal(largest.row_features(dh.reshape(2, -1))[..., 20], t1 * t1)
    every = derive_structure("kinematic", chain, SPEC_STUDY, "all").row_features(dh.reshape(2, -1))
    np.testing.assert_array_equal(every[..., 20:], np.stack([t1 * t1, t5 * t5, t1 * t5], -1))


# -- the trained default model ------------------------------------------------------------------
def _served(bundle: Bundle) -> ATGPRegressor:
    """The bundle's estimator, its scikit-learn regressors rebuilt from its arrays."""
    from app.bundles.convert import estimator

    return estimator(bundle)


@pytest.fixture(scope="module")
def fresh() -> tuple[np.ndarray, np.ndarray]:
    return simulate(20_000, 12_345, study=SPEC_STUDY)  # the training pool is seed 0


def test_out_of_domain(default_bundle: Bundle, fresh: tuple[np.ndarray, np.ndarray]) -> None:
    model = _served(default_bundle)
    dh = fresh[0]
    assert not model.out_of_domain(dh).any()

    def moved(column: str, delta: float, rows: slice | int = slice(None)) -> np.ndarray:
        out = np.repeat(SPEC_STUDY.nominal_dh()[None], 3, axis=0)
        out[1, rows, COLUMNS.index(column)] += delta
        return model.out_of_domain(out)

    assert moved("theta2", 1.0, 4).tolist() == [False, True, False]
    assert moved("theta2", 1e-5, 4).tolist() == [False, True, False]  # fixed joints: 1e-6
    assert moved("theta2", 1e-7).tolist() == [False, False, False]
    assert moved("a2", 50.0).tolist() == [False, True, False]
    assert moved("alpha4", -0.5).tolist() == [False, True, False]
    # Varying inputs: 6 IQRs ≈ 8.1 σ of a Gaussian length.
    sigma_a2 = LENGTH_REL_STD * 425.0
    assert moved("a2", 7 * sigma_a2).tolist() == [False, False, False]
    assert moved("a2", -9.5 * sigma_a2).tolist() == [False, True, False]
    for sign in (1.0, -1.0):
        at3 = np.repeat(SPEC_STUDY.nominal_dh()[None], 1, axis=0)
        for name in UNCERTAIN_LENGTHS:
            i = COLUMNS.index(name)
            at3[..., i] += sign * 3 * LENGTH_REL_STD * at3[..., i]
        half = 0.0183 * np.sqrt(3.0)
        at3[..., COLUMNS.index("theta1")] += sign * half
        at3[..., COLUMNS.index("theta5")] -= sign * half
        assert not model.out_of_domain(at3)[0]


def test_default_preset_quality_on_fresh_samples(
    default_bundle: Bundle, fresh: tuple[np.ndarray, np.ndarray]
) -> None:
    model = _served(default_bundle)
    dh, truth = fresh
    mean, std = model.predict(dh, return_std=True)
    nominal = SPEC_STUDY.nominal_trajectory_mm()
    true_pass = (deviation_mm(truth, nominal) <= TOLERANCE_MM).all(axis=1)
    predicted_pass = (deviation_mm(mean, nominal) <= TOLERANCE_MM).all(axis=1)
    assert (~true_pass).sum() > 150  # SPEC: Pf ≈ 1.4 %, so the comparison is not vacuous
    assert int((true_pass != predicted_pass).sum()) == 0
    error = np.abs(mean - truth)
    assert error.mean() <= 1e-3  # measured 5.3e-6 mm
    assert error.max() <= 1e-2  # measured 1.1e-4 mm
    coverage = float(np.mean(error <= 1.959963984540054 * std))
    assert 0.90 <= coverage <= 0.99  # measured 0.967


# -- the DH model as prior, and the fallback out of domain -----------------------------------
def _arm(dh: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
    """A 'real' UR5: a2 0.3 mm long, the tool 0.4 mm further out, joint 2 sagging by
    0.03 deg · cos(theta2); tracker noise 0.005 mm when ``rng`` is given."""
    x = np.array(dh, dtype=np.float64)
    x[..., COLUMNS.index("a2")] += 0.3
    x[..., COLUMNS.index("d6")] += 0.4
    x[..., COLUMNS.index("theta2")] += 0.03 * np.cos(np.deg2rad(x[..., COLUMNS.index("theta2")]))
    pos = SPEC_STUDY.forward_kinematics(x)
    return pos if rng is None else pos + rng.normal(0.0, 0.005, pos.shape)


def test_prior_dh_learns_the_discrepancy_and_its_std_is_the_true_positions(tiny: dict[str, Any]) -> None:
    dh = tiny["dh"][:30]
    measured = _arm(dh, np.random.default_rng(7))
    model = ATGPRegressor(chain=tiny["chain"], study=SPEC_STUDY, features="linear", prior="dh").fit(dh, measured)
    test_dh = sample_dh(4000, 99, study=SPEC_STUDY)
    truth = _arm(test_dh)
    mean, std = model.predict(test_dh, return_std=True)
    ref_mean, ref_std = predict_one_by_one(model, test_dh)
    np.testing.assert_allclose(mean, ref_mean, rtol=0, atol=1e-9)
    np.testing.assert_allclose(std, ref_std, rtol=1e-6)
    error = np.abs(mean - truth)
    dh_alone = np.abs(SPEC_STUDY.forward_kinematics(test_dh) - truth)
    assert dh_alone.mean() > 0.1 and error.mean() < 0.005  # what the transfer buys
    # the std is the true position's, without the tracker's 0.005 mm: intervals hold the
    # noiseless truth about 95 % of the time
    assert float(np.median(std)) < 0.005
    assert 0.90 <= float(np.mean(error <= 1.96 * std)) <= 0.99
    # the fallback std: twice the largest discrepancy the labels showed
    largest = np.abs(measured - SPEC_STUDY.forward_kinematics(dh)).max(axis=(0, 1))
    np.testing.assert_allclose(model.fallback_std_mm_, 2 * largest)


def test_fallback_is_the_dh_model_with_the_fitted_std(tiny: dict[str, Any]) -> None:
    model = _fit(tiny, 25, angle_squares="largest")
    np.testing.assert_array_equal(model.fallback_std_mm_, [1e-6] * 3)  # exact labels: the floor
    far = SPEC_STUDY.nominal_dh()[None].copy()
    far[0, :, COLUMNS.index("theta2")] += 5.0
    assert model.out_of_domain(far).all()
    mean, std = model.fallback(far)
    np.testing.assert_array_equal(mean, SPEC_STUDY.forward_kinematics(far))
    assert std.shape == mean.shape and np.all(std == 1e-6)
    params = model.get_model_params()
    rebuilt = estimator_from_parts(params, model.chain_, model.regressors_, study=SPEC_STUDY, fallback_std_mm=[0.1, 0.2, 0.3])
    np.testing.assert_array_equal(rebuilt.fallback(far)[1][0, 0], [0.1, 0.2, 0.3])
    for bad in ([0.1, 0.2], [0.1, -1.0, 0.3], [np.nan, 1.0, 1.0]):
        with pytest.raises(ValueError, match="fallback_std_mm"):
            estimator_from_parts(params, model.chain_, model.regressors_, study=SPEC_STUDY, fallback_std_mm=bad)


def test_float32_inputs_stay_in_domain(tiny: dict[str, Any]) -> None:
    """A client's float32 matrix rounds the fixed parameters by up to 6e-8 of their value
    (89.2 mm → 89.19999695): still the training domain; a real move of 1e-3 is not."""
    model = _fit(tiny, 25, angle_squares="largest")
    dh = tiny["test"][0][:200]
    assert not model.out_of_domain(dh.astype(np.float32).astype(np.float64)).any()
    moved = dh.copy()
    moved[:, :, COLUMNS.index("theta2")] += 1e-3
    assert model.out_of_domain(moved).all()
