"""Long paths: a study of hundreds of steps trained at the cost of a few dozen.

A study's regressors are per step, and adjacent steps of a path are nearly the same
problem: the same inputs move the position in nearly the same way. So the active loop of a
study with more than :data:`LOOP_STEPS` steps runs on :data:`LOOP_STEPS` steps evenly spaced
along the path, both ends included (:func:`loop_steps`): its selection, its stop rule and
its label count do not depend on T. The trajectories it labels are then fitted once on
every step (:func:`fit_every_step`), with the labels' full T rows. A study of at most
:data:`LOOP_STEPS` steps is trained exactly as before.

The candidate pool of a long path is capped at :data:`POOL_MAX_VALUES` DH values (64 MiB of
float64): ``pool_size`` trajectories, or fewer when T·C is large (:func:`candidate_pool_size`),
so that the pool, its preprocessing (whose PCA costs ``n² · T·C`` for n < T·C, which the cap
makes *fall* with T) and the candidates' designs stay within memory and time whatever T is.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from app.domain.study import Study
from app.learning.config import TrainConfig
from app.learning.model import ATGPRegressor, Features
from app.learning.preprocessing import PreprocessingChain
from app.learning.source_domain import synthetic_source

__all__ = ["LOOP_STEPS", "POOL_MAX_VALUES", "candidate_pool_size", "fit_every_step", "loop_steps"]

LOOP_STEPS = 32
POOL_MAX_VALUES = 1 << 23


def candidate_pool_size(config: TrainConfig, study: Study) -> int:
    """``config.pool_size``; for a long path (more than :data:`LOOP_STEPS` steps), fewer
    trajectories when that many would hold more than :data:`POOL_MAX_VALUES` values (never
    fewer than the label budget)."""
    if study.n_steps <= LOOP_STEPS:
        return config.pool_size
    per_trajectory = study.n_steps * study.n_columns
    return max(config.max_labels, min(config.pool_size, POOL_MAX_VALUES // per_trajectory))


def loop_steps(n_steps: int) -> NDArray[np.intp]:
    """The steps the active loop looks at: all of them up to :data:`LOOP_STEPS`, else
    :data:`LOOP_STEPS` evenly spaced, the first and the last among them."""
    if n_steps <= LOOP_STEPS:
        return np.arange(n_steps, dtype=np.intp)
    return np.unique(np.round(np.linspace(0, n_steps - 1, LOOP_STEPS)).astype(np.intp))


def fit_every_step(
    config: TrainConfig,
    loop_model: ATGPRegressor,
    pool_dh: NDArray[np.float64],
    pool_truth_mm: NDArray[np.float64] | None,
    labelled_dh: NDArray[np.float64],
    labels: NDArray[np.float64],
    *,
    study: Study,
    rotation: tuple[NDArray[np.float64], Features] | None = None,
) -> ATGPRegressor:
    """The loop's model, refitted on every step of ``study``: its settings, a chain fitted on
    the whole pool, the labelled trajectories' full labels (n, T, 3) and, with an orientation
    tolerance, their rotation vectors and the rotation model's features."""
    chain = PreprocessingChain(config.z_threshold, config.variance_share).fit(pool_dh, pool_truth_mm)
    source_dh = source_mm = None
    if config.source_samples and loop_model.prior == "none":
        source_dh, source_mm = synthetic_source(chain, config.source_samples, config.source_noise_std_mm, config.seed, study=study)
    model = ATGPRegressor(chain=chain, study=study, **loop_model.get_model_params())
    model.fit(labelled_dh, labels, source_dh, source_mm)
    if rotation is not None:
        model.fit_rotation(labelled_dh, rotation[0], rotation[1])
    return model
