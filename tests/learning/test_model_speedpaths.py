"""The fast paths of app.learning.model and app.learning.active against the implementations they replaced.

Each reference below is the replaced code, verbatim in substance (commit 5d368e1): the
row-major weight-space predict on SPEC's hand-written kinematic features, the
``np.where`` domain test, and the active loop that rebuilt inputs and
``setdiff1d(candidates, labelled)`` every iteration. The fast paths must give the same
numbers (1e-12 relative; most are bit-identical) and the loop the same picks and model.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from threadpoolctl import threadpool_info, threadpool_limits

import app.learning.served as served_module
from app.domain.failure import deviation_mm
from app.domain.kinematics import COLUMNS, forward_kinematics
from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import sample_dh, simulate
from app.learning.active import run_active_loop, selection_scores
from app.learning.blas import single_threaded_blas
from app.learning.config import TrainConfig, load_config
from app.learning.model import ATGPRegressor
from app.learning.prepared import predict_prepared, prepare
from app.learning.preprocessing import PreprocessingChain, flatten
from app.learning.reference import predict_row_major
from app.learning.source_domain import synthetic_source

REL = 1e-12


# -- the replaced implementations ---------------------------------------------------------
_LENGTHS = [COLUMNS.index(c) for c in ("a2", "a3", "d1", "d4", "d5", "d6")]
_ANGLES = [COLUMNS.index(c) for c in ("theta1", "theta5")]


def _kinematic_features(scaled: np.ndarray, angle_squares: str) -> np.ndarray:
    """SPEC's kinematic features as first written, by hand for its 6 lengths and 2 angles:
    (n, 150) robust-scaled → (n, 10, p); "largest" was "theta1" then."""
    x = scaled.reshape(len(scaled), SPEC_STUDY.n_steps, 15)
    lengths, angles = x[..., _LENGTHS], x[..., _ANGLES]
    parts = [lengths, angles, (lengths[..., :, None] * angles[..., None, :]).reshape(*lengths.shape[:-1], -1)]
    a, b = angles[..., 0], angles[..., 1]
    if angle_squares == "largest":
        parts.append((a * a)[..., None])
    elif angle_squares == "all":
        parts.append(np.stack([a * a, b * b, a * b], axis=-1))
    return np.concatenate(parts, axis=-1)


def _reference_inputs(model: ATGPRegressor, dh: np.ndarray) -> np.ndarray:
    if model.features == "pca":
        return model.chain_.transform(dh)[:, None, :]
    return _kinematic_features(model.chain_.scale(dh), model.angle_squares)


def _reference_linear(model: ATGPRegressor, inputs: np.ndarray, mean: np.ndarray, std: np.ndarray) -> None:
    plan = model.plan_
    assert plan is not None
    p = plan.p
    psi = np.concatenate([np.full((*inputs.shape[:2], 1), plan.sigma0), inputs], axis=-1)
    for t in range(SPEC_STUDY.n_steps):
        step = psi[:, min(t, psi.shape[1] - 1)]
        mean[:, t] = step @ plan.w[t].T * plan.y_std[t, :, 0] + plan.y_mean[t, :, 0]
        r = plan.r[t].reshape(3, p, p).transpose(0, 2, 1)  # axis a's R, (p, p)
        proj = step @ r.transpose(1, 0, 2).reshape(p, -1)
        var = np.square(proj).reshape(len(psi), 3, -1).sum(axis=-1) + plan.noise[t, :, 0]
        std[:, t] = np.sqrt(var) * plan.y_std[t, :, 0]


def _reference_predict(model: ATGPRegressor, dh: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    dh = np.asarray(dh, dtype=np.float64)
    n = len(dh)
    mean, std = np.empty((n, SPEC_STUDY.n_steps, 3)), np.empty((n, SPEC_STUDY.n_steps, 3))
    for start in range(0, n, 16384):
        part = slice(start, min(start + 16384, n))
        inputs = _reference_inputs(model, dh[part])
        if model.plan_ is not None:
            _reference_linear(model, inputs, mean[part], std[part])
        else:
            for j, gpr in enumerate(model.regressors_):
                X = model.step_inputs(inputs, j)
                mean[part, j // 3, j % 3], std[part, j // 3, j % 3] = gpr.predict(X, return_std=True)
    return mean, std


def _reference_out_of_domain(model: ATGPRegressor, dh: np.ndarray) -> np.ndarray:
    scaler = model.chain_.scaler_
    X = flatten(dh)
    varying = model.chain_.input_filter_.mad_ > 0
    far = np.where(
        varying,
        np.abs(X - scaler.center_) > served_module._DOMAIN_IQRS * scaler.scale_,
        np.abs(X - scaler.center_) > served_module._FIXED_ATOL + served_module._FIXED_RTOL * np.abs(scaler.center_),
    )
    return np.asarray(far.any(axis=1))


def _reference_scores(
    model: ATGPRegressor, dh: np.ndarray, rule: str, tolerance_mm: float, truth: np.ndarray | None
) -> np.ndarray:
    mean, std = _reference_predict(model, dh)
    if rule == "max_error":
        assert truth is not None
        return np.asarray(np.linalg.norm((mean - truth).reshape(len(dh), -1), axis=1))
    if rule == "max_std":
        return np.asarray(std.reshape(len(dh), -1).max(axis=1))
    offset = mean - SPEC_STUDY.nominal_trajectory_mm()
    dev = deviation_mm(mean, SPEC_STUDY.nominal_trajectory_mm())
    sigma = np.sqrt(np.sum(np.square(offset * std), axis=-1)) / np.maximum(dev, 1e-12)
    u = np.abs(tolerance_mm - dev) / np.maximum(sigma, 1e-300)
    return np.asarray(-u.min(axis=1))


def _reference_loop(
    config: TrainConfig,
    pool_dh: np.ndarray,
    label: Callable[[np.ndarray], np.ndarray],
    pool_truth_mm: np.ndarray | None,
) -> dict[str, Any]:
    chain = PreprocessingChain(config.z_threshold, config.variance_share).fit(pool_dh, pool_truth_mm)
    candidates = np.flatnonzero(chain.inlier_mask(pool_dh, pool_truth_mm))
    rng = np.random.default_rng(np.random.SeedSequence(config.seed, spawn_key=(2,)))
    labelled = np.sort(rng.choice(candidates, config.initial_samples, replace=False))
    labels = label(labelled)
    source_dh, source_mm = (None, None)
    if config.source_samples:
        source_dh, source_mm = synthetic_source(
            chain, config.source_samples, config.source_noise_std_mm, config.seed, study=SPEC_STUDY
        )
    criteria, chosen_all = [], []
    while True:
        model = ATGPRegressor(
            chain=chain,
            features=config.features,
            kernel=config.kernel,
            angle_squares=config.angle_squares,
            n_restarts_optimizer=config.n_restarts_optimizer,
            weight_source=config.weight_source,
            random_state=config.seed,
            study=SPEC_STUDY,
                ).fit(pool_dh[labelled], labels, source_dh, source_mm)
        remaining = np.setdiff1d(candidates, labelled)
        truth = pool_truth_mm[remaining] if pool_truth_mm is not None else None
        scores = _reference_scores(model, pool_dh[remaining], config.selection, SPEC_STUDY.tolerance_mm, truth)
        best = int(np.argmax(scores))
        criterion = float(-scores[best]) if config.selection == "u" else float(scores[best])
        met = (
            config.selection == "max_std" and config.stop_std_mm is not None and criterion < config.stop_std_mm
        ) or (config.selection == "u" and config.stop_u is not None and criterion > config.stop_u)
        done = met or len(labelled) >= config.max_labels or len(remaining) == 0
        chosen = None if done else int(remaining[best])
        criteria.append(criterion)
        chosen_all.append(chosen)
        if done:
            return {"model": model, "labelled": labelled, "criteria": criteria, "chosen": chosen_all}
        labelled = np.append(labelled, chosen)
        labels = np.concatenate([labels, label(np.array([chosen]))])


# -- fixtures --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small() -> dict[str, Any]:
    dh, pos = simulate(400, 3, study=SPEC_STUDY)
    chain = PreprocessingChain().fit(dh, pos)
    return {"dh": dh, "pos": pos, "chain": chain, "source": synthetic_source(chain, 30, 0.1, seed=0, study=SPEC_STUDY)}


def _fit(small: dict[str, Any], n: int, **params: Any) -> ATGPRegressor:
    return ATGPRegressor(chain=small["chain"], **{"study": SPEC_STUDY, **params}).fit(small["dh"][:n], small["pos"][:n], *small["source"])


def _assert_close(actual: np.ndarray, expected: np.ndarray, rel: float = REL) -> None:
    assert actual.shape == expected.shape
    assert np.all(np.abs(actual - expected) <= rel * np.abs(expected)), float(
        np.max(np.abs(actual - expected) / np.abs(expected))
    )


# -- predict ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("n", "features", "squares"),
    [
        (12, "kinematic", "none"),
        (25, "kinematic", "largest"),  # the default preset's encoding, ill-conditioned kernel
        (25, "kinematic", "all"),
        (25, "pca", "none"),
    ],
)
def test_fast_predict_equals_the_replaced_predict(small: dict[str, Any], n: int, features: str, squares: str) -> None:
    model = _fit(small, n, features=features, angle_squares=squares)
    # Crosses a chunk boundary of the fast path, with a partial last chunk.
    dh = sample_dh(served_module.FAST_CHUNK + 37, 21, study=SPEC_STUDY)
    mean, std = model.predict(dh, return_std=True)
    ref_mean, ref_std = _reference_predict(model, dh)
    _assert_close(mean, ref_mean)
    _assert_close(std, ref_std)
    np.testing.assert_array_equal(model.predict(dh), mean)
    # Row-major inputs through the weight space give the same numbers too.
    lin_mean, lin_std = predict_row_major(model, model.regressor_inputs(dh[:300]))
    _assert_close(lin_mean, ref_mean[:300])
    _assert_close(lin_std, ref_std[:300])


def test_fast_inputs_are_bit_identical(small: dict[str, Any]) -> None:
    dh = sample_dh(500, 4, study=SPEC_STUDY)
    for squares in ("none", "largest", "all"):
        model = _fit(small, 12, angle_squares=squares)
        np.testing.assert_array_equal(model.regressor_inputs(dh), _reference_inputs(model, dh))


def test_empty_and_single_inputs(small: dict[str, Any]) -> None:
    model = _fit(small, 25, angle_squares="largest")
    mean, std = model.predict(sample_dh(0, 1, study=SPEC_STUDY), return_std=True)
    assert mean.shape == std.shape == (0, SPEC_STUDY.n_steps, 3)
    one = sample_dh(1, 2, study=SPEC_STUDY)
    ref_mean, ref_std = _reference_predict(model, one)
    mean, std = model.predict(one, return_std=True)
    _assert_close(mean, ref_mean)
    _assert_close(std, ref_std)
    with pytest.raises(ValueError, match="DH matrices"):
        model.predict(one[:, :, :14])


@pytest.mark.parametrize(
    ("features", "squares", "prior"),
    [
        ("kinematic", "largest", "none"),
        ("kinematic", "all", "none"),
        ("taylor", "none", "none"),
        ("linear", "none", "dh"),
        ("pca", "none", "none"),
    ],
)
def test_predict_one_is_predict_bit_for_bit(small: dict[str, Any], features: str, squares: str, prior: str) -> None:
    """The single-trajectory path (all steps in one stacked product) gives predict's numbers."""
    model = _fit(small, 25, features=features, angle_squares=squares, prior=prior)
    dh = sample_dh(300, 8, study=SPEC_STUDY)
    for i in range(len(dh)):
        mean, std = model.predict(dh[i : i + 1], return_std=True)
        one_mean, one_std = model.predict_one(dh[i : i + 1])
        np.testing.assert_array_equal(one_mean, mean)
        np.testing.assert_array_equal(one_std, std)


def test_non_linear_kernel_is_unchanged(small: dict[str, Any]) -> None:
    model = _fit(small, 12, features="pca", kernel="rbf")
    dh = sample_dh(300, 6, study=SPEC_STUDY)
    mean, std = model.predict(dh, return_std=True)
    ref_mean, ref_std = _reference_predict(model, dh)
    np.testing.assert_array_equal(mean, ref_mean)
    np.testing.assert_array_equal(std, ref_std)


def test_prepared_inputs_give_predict_numbers(small: dict[str, Any]) -> None:
    model = _fit(small, 25, angle_squares="largest")
    dh = sample_dh(served_module.FAST_CHUNK + 5, 8, study=SPEC_STUDY)
    prepared = prepare(model, dh)
    mean, std = model.predict(dh, return_std=True)
    p_mean, p_std = predict_prepared(model, prepared)
    assert p_mean is not None and p_std is not None
    np.testing.assert_array_equal(p_mean, mean)
    np.testing.assert_array_equal(p_std, std)
    only_std = predict_prepared(model, prepared, mean=False)[1]
    assert only_std is not None
    np.testing.assert_array_equal(only_std, std)
    other = _fit(small, 25, angle_squares="all")
    with pytest.raises(ValueError, match="prepared"):
        predict_prepared(other, prepared)


# -- domain ----------------------------------------------------------------------------------
def test_out_of_domain_equals_the_replaced_test(small: dict[str, Any]) -> None:
    model = _fit(small, 12)
    dh = sample_dh(served_module._OOD_CHUNK + 300, 5, study=SPEC_STUDY)
    dh[::7, 3, 6] += 0.5  # a length 5.6 sd away: inside 6 IQR for some, outside for others
    dh[::11, 2, 1] += 2e-6  # a fixed joint moved beyond 1e-6
    dh[::13, 4, 12] += 5e-7  # a fixed twist moved within 1e-6
    dh[5, 0, 0] = np.nan
    far = model.out_of_domain(dh)
    ref = _reference_out_of_domain(model, dh)
    np.testing.assert_array_equal(far, ref)
    assert 0 < far.sum() < len(far)
    # One trajectory at a time (the single request's path): the same flags.
    picked = np.concatenate([np.flatnonzero(ref)[:20], np.flatnonzero(~ref)[:20]])
    one = [model.out_of_domain(dh[i : i + 1]) for i in picked]
    assert all(f.shape == (1,) and f.dtype == np.bool_ for f in one)
    np.testing.assert_array_equal(np.concatenate(one), ref[picked])


def test_out_of_domain_of_a_batch_decided_by_its_extremes_is_the_replaced_test(small: dict[str, Any]) -> None:
    """A batch none of whose columns' extremes is far is in domain at once: one entry at,
    just past or beyond a limit, anywhere in the batch, is still the one trajectory flagged."""
    model = _fit(small, 12)
    clean = sample_dh(400, 6, study=SPEC_STUDY)
    assert not model.out_of_domain(clean).any() and not _reference_out_of_domain(model, clean).any()
    center = model.chain_.scaler_.center_
    varying = model.chain_.input_filter_.mad_ > 0
    limit = np.where(
        varying,
        served_module._DOMAIN_IQRS * model.chain_.scaler_.scale_,
        served_module._FIXED_ATOL + served_module._FIXED_RTOL * np.abs(center),
    )
    flagged = 0
    for i, t, j in ((0, 0, 0), (399, 9, 14), (200, 3, 6), (17, 2, 1), (123, 4, 12), (321, 9, 9)):
        c, lim = center[t * 15 + j], limit[t * 15 + j]
        for edge in (c + lim, c - lim):
            for value in (edge, np.nextafter(edge, np.inf), np.nextafter(edge, -np.inf), edge + (edge - c)):
                moved = clean.copy()
                moved[i, t, j] = value
                ref = _reference_out_of_domain(model, moved)
                np.testing.assert_array_equal(model.out_of_domain(moved), ref)
                assert not ref[np.arange(400) != i].any()
                flagged += int(ref[i])
    assert 0 < flagged < 6 * 2 * 4


# -- the active loop -------------------------------------------------------------------------
@pytest.mark.parametrize(
    "overrides",
    [
        # the default's max_std and linear kernel, with the kinematic features auto picks for SPEC
        {"pool_size": 1500, "max_labels": 16, "features": "kinematic"},
        {"pool_size": 1500, "max_labels": 14, "selection": "u", "features": "kinematic"},
        {"pool_size": 1500, "max_labels": 30, "stop_std_mm": 3e-4, "features": "kinematic"},  # stops on target
        {"pool_size": 300, "max_labels": 12, "features": "pca", "kernel": "rbf", "selection": "max_error"},
    ],
)
def test_active_loop_makes_the_same_picks_and_model(overrides: dict[str, Any]) -> None:
    config = load_config("default", **overrides)
    pool = sample_dh(config.pool_size, config.seed, study=SPEC_STUDY)
    truth = forward_kinematics(pool) if config.selection == "max_error" else None

    def label(indices: np.ndarray) -> np.ndarray:
        return np.asarray(forward_kinematics(pool[indices]))

    result = run_active_loop(config, pool, label, truth, study=SPEC_STUDY)
    ref = _reference_loop(config, pool, label, truth)
    np.testing.assert_array_equal(result.labelled, ref["labelled"])
    assert [it.chosen for it in result.history] == ref["chosen"]
    np.testing.assert_allclose([it.criterion for it in result.history], ref["criteria"], rtol=REL, atol=0)
    for fast, slow in zip(result.model.regressors_, ref["model"].regressors_, strict=True):
        np.testing.assert_array_equal(fast.alpha_, slow.alpha_)
        np.testing.assert_array_equal(fast.X_train_, slow.X_train_)
    dh = sample_dh(200, 12, study=SPEC_STUDY)
    ref_mean, ref_std = _reference_predict(ref["model"], dh)
    mean, std = result.model.predict(dh, return_std=True)
    _assert_close(mean, ref_mean)
    _assert_close(std, ref_std)


def test_selection_scores_equal_the_replaced_scores(small: dict[str, Any]) -> None:
    model = _fit(small, 25, angle_squares="largest")
    dh, truth = simulate(600, 13, study=SPEC_STUDY)
    for rule in ("max_std", "u"):
        scores = selection_scores(model, dh, rule, 1.35, truth)
        _assert_close(scores, _reference_scores(model, dh, rule, 1.35, truth), rel=1e-10)
    # max_error is ‖mean − truth‖ of two ~10^3 mm numbers that agree to ~10^-4 mm: the two
    # paths' means agree to REL of the positions (the predict tests above), so the score's
    # bound is that, over the 3T coordinates, not a share of the small difference itself
    # (whose relative size depends on the BLAS's summation order: 1.6e-10 with numpy 2.4).
    scores = selection_scores(model, dh, "max_error", 1.35, truth)
    bound = REL * float(np.abs(truth).max()) * np.sqrt(truth[0].size)
    np.testing.assert_allclose(scores, _reference_scores(model, dh, "max_error", 1.35, truth), rtol=0, atol=bound)


# -- BLAS threads ----------------------------------------------------------------------------
def _blas_threads() -> set[int]:
    return {int(lib["num_threads"]) for lib in threadpool_info() if lib["user_api"] == "blas"}


def test_single_threaded_blas_nests_and_restores() -> None:
    with threadpool_limits(limits=2, user_api="blas"):
        before = _blas_threads()
        with single_threaded_blas():
            assert _blas_threads() == {1}
            with single_threaded_blas():
                assert _blas_threads() == {1}
            assert _blas_threads() == {1}
        assert _blas_threads() == before


def test_single_threaded_blas_holds_until_the_last_thread_leaves() -> None:
    import threading

    entered = [threading.Event(), threading.Event()]
    release = [threading.Event(), threading.Event()]

    def worker(k: int) -> None:
        with single_threaded_blas():
            entered[k].set()
            release[k].wait(10)

    with threadpool_limits(limits=2, user_api="blas"):
        before = _blas_threads()
        threads = [threading.Thread(target=worker, args=(k,)) for k in range(2)]
        threads[0].start()
        assert entered[0].wait(10)
        threads[1].start()
        assert entered[1].wait(10)
        release[0].set()  # the first to enter leaves first: the limit must stay
        threads[0].join(10)
        assert _blas_threads() == {1}
        release[1].set()
        threads[1].join(10)
        assert _blas_threads() == before
