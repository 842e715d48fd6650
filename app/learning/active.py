"""The active enrichment loop (SPEC pipeline step 4) and its selection rules.

Start from a few labelled target samples; fit; score every remaining candidate; label the
best one with the true FK; refit; stop at the label budget or when the rule's accuracy
target is met. Rules:

``max_error`` (the paper's)
    the candidate whose prediction is furthest from its true position. This is an oracle:
    it needs the true FK of every candidate at every iteration, so it suits simulated data
    only, and "labels used" then counts training samples, not FK calls.
``max_std``
    the candidate with the largest predictive std over its 3T outputs; stop when that is
    below ``stop_std_mm``. Only the chosen point is labelled.
``u``
    AK-MCS's learning function on the failure margin: ``U = |tolerance − deviation| / σ``
    per step (σ: predictive std of the deviation, to first order), the smallest over the
    steps per trajectory; label the smallest U; stop when every U is above ``stop_u``.

Those targets are for labels from the study's own FK. With measured labels (``prior: dh``)
the loop stops on :mod:`app.learning.stopping`'s ``settled`` rule instead, whatever the
selection. Either way it never stops by its rule below ``min_labels`` and always at
``max_labels``; :attr:`LoopResult.stop` records why it stopped and at what figures.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.domain.failure import deviation_mm
from app.domain.study import Study
from app.learning.blas import single_threaded_blas
from app.learning.config import TrainConfig
from app.learning.features import choose_features
from app.learning.long_paths import LOOP_STEPS, fit_every_step, loop_steps
from app.learning.model import ATGPRegressor, Features, Prior
from app.learning.prepared import Prepared, predict_prepared, prepare
from app.learning.preprocessing import PreprocessingChain
from app.learning.source_domain import synthetic_source
from app.learning.stopping import StopCheck, check_selection_target, check_settled, stop_rule

__all__ = ["Iteration", "LoopResult", "resolve_prior", "run_active_loop", "selection_scores"]

Labeller = Callable[[NDArray[np.intp]], NDArray[np.float64]]


@dataclass(frozen=True)
class Iteration:
    labels: int  # target samples in the training set at this fit
    criterion: float  # the stop rule's figure (mm, U, or for settled its largest figure/threshold)
    chosen: int | None  # pool index labelled next (None: stopped)
    seconds: float  # since the loop started
    check: StopCheck | None = None  # the stop rule's figures and thresholds at this fit

    def as_dict(self) -> dict[str, Any]:
        """The manifest's history entry; the settled rule's figures where it applies."""
        out = {k: v for k, v in asdict(self).items() if k != "check"}
        if self.check is not None and self.check.rule == "settled":
            out["figures"] = dict(self.check.figures)
        return out


@dataclass
class LoopResult:
    model: ATGPRegressor
    labelled: NDArray[np.intp]
    history: list[Iteration] = field(default_factory=list)
    stopped: str = "budget"  # "target" (the rule) or "budget" (the ceiling or an exhausted pool)
    source_samples: int = 0
    candidates: int = 0
    reason: str = "budget"  # why it stopped: "target" (the rule is met), "budget", "pool" (all labelled)

    @property
    def stop(self) -> dict[str, Any]:
        """Why the loop stopped, after how many labels, and the rule's figures and thresholds there."""
        check = self.history[-1].check if self.history else None
        return {
            "reason": self.reason,
            "labels": len(self.labelled),
            "rule": None if check is None else check.rule,
            "criterion": {} if check is None else dict(check.figures),
            "threshold": {} if check is None else dict(check.thresholds),
        }

    def summary(self) -> dict[str, Any]:
        return {
            "target_labels": len(self.labelled),
            "source_samples": self.source_samples,
            "candidates": self.candidates,
            "stopped": self.stopped,
            "stop": self.stop,
            "history": [it.as_dict() for it in self.history],
            "seconds": self.history[-1].seconds if self.history else 0.0,
        }


def selection_scores(
    model: ATGPRegressor,
    dh: NDArray[np.float64],
    rule: str,
    tolerance_mm: float,
    truth_mm: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """Per-candidate score, larger = more worth labelling (U is negated)."""
    if rule == "max_error" and truth_mm is None:
        raise ValueError("max_error selection needs the candidates' true positions")
    return _prepared_scores(model, prepare(model, dh), rule, tolerance_mm, truth_mm)


def _prepared_scores(
    model: ATGPRegressor,
    prepared: Prepared,
    rule: str,
    tolerance_mm: float,
    truth_mm: NDArray[np.float64] | None,
) -> NDArray[np.float64]:
    """:func:`selection_scores` of inputs built once; predicts only what the rule reads."""
    n = prepared.n
    if rule == "max_error":
        if truth_mm is None:
            raise ValueError("max_error selection needs the candidates' true positions")
        mean, _ = predict_prepared(model, prepared, mean=True, std=False)
        assert mean is not None
        return np.asarray(np.linalg.norm((mean - truth_mm).reshape(n, -1), axis=1))
    if rule == "max_std":
        _, std = predict_prepared(model, prepared, mean=False, std=True)
        assert std is not None
        return np.asarray(std.reshape(n, -1).max(axis=1))
    mean, std = predict_prepared(model, prepared, mean=True, std=True)
    assert mean is not None and std is not None
    nominal = model.study.nominal_trajectory_mm()
    offset = mean - nominal
    dev = deviation_mm(mean, nominal)
    sigma = np.sqrt(np.sum(np.square(offset * std), axis=-1)) / np.maximum(dev, 1e-12)
    u = np.abs(tolerance_mm - dev) / np.maximum(sigma, 1e-300)
    return np.asarray(-u.min(axis=1))


# Labels within this of the DH model's FK are the study's own simulator's (FK rounding is
# ~1e-13 mm; any measurement is noisier by orders of magnitude).
_SIMULATED_MM = 1e-9


def resolve_prior(prior: str, labels: NDArray[np.float64], physics_mm: NDArray[np.float64]) -> Prior:
    """``auto``: ``none`` when the labels are the DH model's own FK, else ``dh``."""
    if prior != "auto":
        return prior  # type: ignore[return-value]
    return "none" if float(np.abs(labels - physics_mm).max(initial=0.0)) <= _SIMULATED_MM else "dh"


def run_active_loop(
    config: TrainConfig,
    pool_dh: NDArray[np.float64],
    label: Labeller,
    pool_truth_mm: NDArray[np.float64] | None = None,
    progress: Callable[[Iteration], None] | None = None,
    *,
    study: Study,
    fitted: Callable[[ATGPRegressor], None] | None = None,
    label_rotation: Labeller | None = None,
) -> LoopResult:
    """Train an :class:`ATGPRegressor` by active enrichment from a candidate pool.

    ``label(indices)`` returns the true positions (n, T, 3) of pool samples of ``study``;
    it is called once for the initial design, then once per labelled sample.
    ``pool_truth_mm`` is needed by the ``max_error`` rule only. ``features: auto`` is
    resolved here, once the chain is fitted (:func:`app.learning.features.choose_features`).
    ``fitted`` sees every fitted model, before its iteration reaches ``progress``: the model
    of the labels so far, when ``label`` then fails (a campaign asking for what it has not
    measured).

    The chain is fitted once and fixed, so the candidates' model inputs are built once
    (:func:`app.learning.prepared.prepare`) and every iteration scores all candidates, the
    labelled ones masked out: the same picks as scoring ``setdiff1d(candidates, labelled)``
    (the first maximum in candidate order) without rebuilding inputs or index sets. BLAS
    runs single-threaded throughout (see :mod:`app.learning.blas`).

    A study with an orientation tolerance also needs ``label_rotation(indices)``, the true
    rotation vectors (n, T, 3) of pool samples: the rotation model
    (:meth:`ATGPRegressor.fit_rotation`) is fitted on the labelled trajectories once the
    position model would stop, and the loop stops only when the targets determine both.
    Selection reads the positions alone: the rotation depends on the angles, a subset of
    the positions' inputs, so a design that determines the positions determines it too.

    A study of more than :data:`app.learning.long_paths.LOOP_STEPS` steps runs the loop on
    that many of them and fits the labelled trajectories on every step at the end
    (:mod:`app.learning.long_paths`); ``fitted`` then sees models of every step only: the
    final one, or the one of the labels so far when ``label`` fails.
    """
    if study.orientation and label_rotation is None:
        raise ValueError(f"study {study.name} has an orientation tolerance: the loop needs the labels' rotation vectors")
    with single_threaded_blas():
        if study.n_steps <= LOOP_STEPS:
            return _run_active_loop(config, pool_dh, label, pool_truth_mm, progress, study, fitted, label_rotation)
        return _run_on_loop_steps(config, pool_dh, label, pool_truth_mm, progress, study, fitted, label_rotation)


class _Asked:
    """A labeller whose answers are kept: each pool index is asked once, all T steps."""

    def __init__(self, label: Labeller) -> None:
        self.label = label
        self.known: dict[int, NDArray[np.float64]] = {}

    def __call__(self, indices: NDArray[np.intp]) -> NDArray[np.float64]:
        new = [int(i) for i in indices if int(i) not in self.known]
        if new:
            self.known.update(zip(new, self.label(np.array(new, dtype=np.intp)), strict=True))
        return np.stack([self.known[int(i)] for i in indices])

    def at(self, steps: NDArray[np.intp]) -> Labeller:
        return lambda indices: self(indices)[:, steps]


def _run_on_loop_steps(
    config: TrainConfig,
    pool_dh: NDArray[np.float64],
    label: Labeller,
    pool_truth_mm: NDArray[np.float64] | None,
    progress: Callable[[Iteration], None] | None,
    study: Study,
    fitted: Callable[[ATGPRegressor], None] | None,
    label_rotation: Labeller | None,
) -> LoopResult:
    """The loop on :func:`loop_steps`' rows of a long path, then its labelled trajectories
    fitted on every step (:func:`fit_every_step`).

    The loop's own models are of those rows only, so ``fitted`` sees models of every step:
    the final one, or, when ``label`` fails, the one of the labels so far."""
    steps = loop_steps(study.n_steps)
    asked, asked_rotation = _Asked(label), None if label_rotation is None else _Asked(label_rotation)
    last: list[ATGPRegressor] = []  # the loop's latest model, when ``fitted`` wants one

    def keep(model: ATGPRegressor) -> None:
        last[:] = [model]

    try:
        result = _run_active_loop(
            config,
            pool_dh[:, steps],
            asked.at(steps),
            None if pool_truth_mm is None else pool_truth_mm[:, steps],
            progress,
            study.at_steps(steps),
            None if fitted is None else keep,
            None if asked_rotation is None else asked_rotation.at(steps),
        )
    except Exception:
        if fitted is not None and last:  # the labels asked so far, answered: those of the latest fit
            labelled = np.array(list(asked.known), dtype=np.intp)
            fitted(fit_every_step(config, last[-1], pool_dh, pool_truth_mm, pool_dh[labelled], asked(labelled), study=study))
        raise
    loop_model = result.model
    rotation = None
    if asked_rotation is not None and loop_model.rotation_ is not None:
        rotation = (asked_rotation(result.labelled), loop_model.rotation_.features)
    result.model = fit_every_step(
        config, loop_model, pool_dh, pool_truth_mm, pool_dh[result.labelled], asked(result.labelled),
        study=study, rotation=rotation,
    )  # fmt: skip
    if fitted is not None:
        fitted(result.model)
    return result


class _RotationLabels:
    """The rotation vectors of the labelled trajectories, asked once each, and the rotation
    model's features (``auto`` resolved for the rotation vectors as for the positions)."""

    def __init__(
        self, config: TrainConfig, chain: PreprocessingChain, study: Study, prior: Prior, label: Labeller | None
    ) -> None:
        self.label = label
        self.known = np.empty(0, dtype=np.intp)
        self.values = np.empty((0, study.n_steps, 3))
        self.features: Features = config.features if config.features != "auto" else (
            "linear" if prior == "dh" else choose_features(chain, study, config.angle_squares, config.max_labels, "rotvec_deg")
        )  # fmt: skip

    def fit(self, model: ATGPRegressor, pool_dh: NDArray[np.float64], labelled: NDArray[np.intp]) -> bool:
        """Fit ``model``'s rotation model on ``labelled``; True when the targets determine it."""
        assert self.label is not None
        new = labelled[len(self.known) :]
        if len(new):
            self.values = np.concatenate([self.values, self.label(new)])
            self.known = labelled.copy()
        return bool(model.fit_rotation(pool_dh[labelled], self.values, self.features).determined_.all())


def _run_active_loop(
    config: TrainConfig,
    pool_dh: NDArray[np.float64],
    label: Labeller,
    pool_truth_mm: NDArray[np.float64] | None,
    progress: Callable[[Iteration], None] | None,
    study: Study,
    fitted: Callable[[ATGPRegressor], None] | None,
    label_rotation: Labeller | None,
) -> LoopResult:
    start = time.perf_counter()
    chain = PreprocessingChain(config.z_threshold, config.variance_share).fit(pool_dh, pool_truth_mm)
    candidates = np.flatnonzero(chain.inlier_mask(pool_dh, pool_truth_mm))
    rng = np.random.default_rng(np.random.SeedSequence(config.seed, spawn_key=(2,)))
    labelled = np.sort(rng.choice(candidates, config.initial_samples, replace=False))
    labels = label(labelled)
    prior = resolve_prior(config.prior, labels, study.forward_kinematics(pool_dh[labelled]))
    source_dh, source_mm = (None, None)
    if config.source_samples and prior == "none":  # with the DH model as prior, it is the source
        source_dh, source_mm = synthetic_source(
            chain, config.source_samples, config.source_noise_std_mm, config.seed, study=study
        )
    features: Features
    if config.features != "auto":
        features = config.features
    elif prior == "dh":  # the discrepancy from the DH model is nearly affine over the spreads
        features = "linear"
    else:
        features = choose_features(chain, study, config.angle_squares, config.max_labels)
    rotation = _RotationLabels(config, chain, study, prior, label_rotation)
    result = LoopResult(
        model=ATGPRegressor(chain=chain, study=study),
        labelled=labelled,
        source_samples=0 if source_dh is None else len(source_dh),
        candidates=len(candidates),
    )
    truth = pool_truth_mm[candidates] if pool_truth_mm is not None else None
    is_labelled = np.isin(candidates, labelled)  # labelled ⊂ candidates, no repeats
    prepared: Prepared | None = None
    while True:
        model = ATGPRegressor(
            chain=chain,
            study=study,
            features=features,
            kernel=config.kernel,
            angle_squares=config.angle_squares,
            n_restarts_optimizer=config.n_restarts_optimizer,
            weight_source=config.weight_source,
            random_state=config.seed,
            prior=prior,
        ).fit(pool_dh[labelled], labels, source_dh, source_mm)
        if prepared is None:
            prepared = prepare(model, pool_dh[candidates])
        if fitted is not None:
            fitted(model)
        n_remaining = len(candidates) - len(labelled)
        scores = _prepared_scores(model, prepared, config.selection, study.tolerance_mm, truth)
        scores[is_labelled] = -np.inf
        best = int(np.argmax(scores)) if n_remaining else -1
        if n_remaining == 0:
            criterion = float("nan")
        else:
            criterion = float(-scores[best]) if config.selection == "u" else float(scores[best])
        # A target is met only by a model the targets determine: an undetermined
        # regressor's std is a prior's (or, for taylor's, the float64 floor), not an estimate.
        determined = bool(model.determined_.all())
        if stop_rule(config, model) == "settled":
            check = check_settled(config, model, prepared, study, best if n_remaining else None, determined)
        else:
            check = check_selection_target(config, criterion, determined)
        met = check.met and len(labelled) >= (config.min_labels or 0)
        if study.orientation and (met or len(labelled) >= config.max_labels or n_remaining == 0):
            met = rotation.fit(model, pool_dh, labelled) and met  # and the rotation model, determined
        done = met or len(labelled) >= config.max_labels or n_remaining == 0
        chosen = None if done else int(candidates[best])
        iteration = Iteration(len(labelled), check.criterion, chosen, time.perf_counter() - start, check)
        result.history.append(iteration)
        if progress is not None:
            progress(iteration)
        if done:
            result.model, result.labelled = model, labelled
            result.stopped = "target" if met else "budget"
            result.reason = "target" if met else ("budget" if len(labelled) >= config.max_labels else "pool")
            return result
        assert chosen is not None
        is_labelled[best] = True
        labelled = np.append(labelled, chosen)
        labels = np.concatenate([labels, label(np.array([chosen]))])
