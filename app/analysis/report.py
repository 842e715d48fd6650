"""The evaluator: crude Monte Carlo against the surrogate on one seeded population.

:func:`evaluate` streams the evaluation set chunk by chunk (never all of it at once). For
each chunk the truth comes from the exact forward kinematics and its pass/fail from the
tolerance (crude Monte Carlo, paper Table 4's "MCS"); the surrogate's comes from
:func:`app.scoring.score`, the path the service uses. Only accumulators are kept, plus a
few trajectories for the figures: the first :data:`FIGURE_SAMPLES` of the set and the one
with the largest error.

The errors' statistics are taken over fixed blocks of the set (:mod:`app.analysis.moments`).
The surrogate's output for a trajectory does not depend on the chunk it was scored in, so
the report is the same, bit for bit, whatever ``chunk`` is, apart from the timings.

The work of a chunk is :func:`evaluate_chunk`, which draws its own trajectories
(:func:`app.domain.uncertainty.sample_dh_range`) and returns counts, the statistics of the
blocks that lie wholly in it and the errors of the pieces of blocks it shares with its
neighbours; an :class:`app.runs.cluster.Runner` maps it, in this process or on a cluster's
workers, and the results are reduced in chunk order, block by block, a shared block's
pieces joined first. So a cluster gives the report of one process with the same ``chunk``,
bit for bit, apart from the timings, which are then the sums of the workers' seconds.

The report also holds crude-MC Pf against tolerance on the same set, exact FK and
surrogate (``curve``); :mod:`app.analysis.report_files` writes it as files.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.analysis import orientation
from app.analysis.curve import default_tolerances, mc_point
from app.analysis.moments import BLOCK, BlockStats, Moments, block_stats, cut_blocks, error_summary
from app.domain.failure import Z95, FailureEstimate, step_pass
from app.domain.kinematics import OUTPUT_COLUMNS
from app.domain.uncertainty import sample_dh_range
from app.errors import BadInput
from app.runs.cluster import Chunk, InProcess, Runner, chunks
from app.scoring import ServedModel, score

__all__ = ["FIGURE_SAMPLES", "ChunkResult", "evaluate", "evaluate_chunk"]

FIGURE_SAMPLES = 3  # the first trajectories of the set kept for the trajectory figure


def _estimate(est: FailureEstimate, seconds: float) -> dict[str, Any]:
    lo, hi = est.pf_ci95
    return {
        "failures": est.failures,
        "pf": est.pf,
        "reliability": est.reliability,
        "pf_ci95": [lo, hi],
        "seconds": seconds,
    }


def _trajectory(
    index: int,
    label: str,
    truth: NDArray[np.float64],
    mean: NDArray[np.float64],
    std: NDArray[np.float64],
    truth_pass: bool,
    surrogate_pass: bool,
) -> dict[str, Any]:
    return {
        "index": index,
        "label": label,
        "truth_mm": truth.tolist(),
        "mean_mm": mean.tolist(),
        "std_mm": std.tolist(),
        "truth_pass": truth_pass,
        "surrogate_pass": surrogate_pass,
    }


@dataclass
class ChunkResult:
    """What :func:`evaluate` keeps of one chunk."""

    n: int
    mcs_failures: int
    surrogate_failures: int
    false_pass: int
    false_fail: int
    out_of_domain: int
    covered: NDArray[np.int64]  # (3,)
    blocks: list[BlockStats | NDArray[np.float64]]  # a whole block's statistics, or a piece's errors
    max_abs: float
    worst: dict[str, Any]
    first: list[dict[str, Any]]
    seconds: dict[str, float]
    exceed: dict[str, NDArray[np.int64]]  # per tolerance of the grid: trajectories beyond it
    orientation: dict[str, Any] | None = None  # a study with an orientation tolerance: app.analysis.orientation's


def evaluate_chunk(
    model: ServedModel,
    chunk: Chunk,
    seed: int,
    tol: float,
    grid: NDArray[np.float64],
    angle_grid: NDArray[np.float64] | None = None,
) -> ChunkResult:
    """Crude MC and the surrogate on trajectories ``chunk.start`` to ``chunk.stop`` of ``seed``
    (with an orientation tolerance, also on ``angle_grid``, deg, at the distance ``tol``)."""
    study = model.study
    t0 = time.perf_counter()
    dh = sample_dh_range(chunk.start, chunk.stop, seed, study=study)
    t1 = time.perf_counter()
    truth, truth_rotvec = study.exact(dh)
    truth_step = step_pass(truth, model.nominal_mm, tol)
    angle = study.orientation_tolerance_deg
    if truth_rotvec is not None and angle is not None:
        truth_step &= np.linalg.norm(truth_rotvec, axis=-1) <= angle
    truth_pass: NDArray[np.bool_] = np.asarray(truth_step.all(axis=1))
    t2 = time.perf_counter()
    scores = score(model, dh, tol)
    t3 = time.perf_counter()
    surrogate_pass = scores.trajectory_pass
    e = scores.mean_mm - truth
    abs_e = np.abs(e)
    per_traj = abs_e.reshape(len(e), -1).max(axis=1)

    def shown(i: int, label: str) -> dict[str, Any]:
        return _trajectory(
            chunk.start + i,
            label,
            truth[i],
            scores.mean_mm[i],
            scores.std_mm[i],
            bool(truth_pass[i]),
            bool(surrogate_pass[i]),
        )

    i = int(np.argmax(per_traj))
    deviations = {"mcs": np.linalg.norm(truth - model.nominal_mm, axis=-1), "surrogate": scores.deviation_mm}
    rotation_stats = None
    if truth_rotvec is not None and angle is not None and angle_grid is not None:
        assert scores.rotvec_deg is not None and scores.rotvec_std_deg is not None and scores.rotation_deg is not None
        rotation_stats = orientation.chunk_stats(
            deviations["mcs"], truth_rotvec, scores.deviation_mm, scores.rotvec_deg, scores.rotvec_std_deg, tol, angle_grid
        )
        angles = {"mcs": np.linalg.norm(truth_rotvec, axis=-1), "surrogate": scores.rotation_deg}
        largest = {k: orientation.largest(dev, angles[k], angle) for k, dev in deviations.items()}
    else:
        largest = {k: dev.max(axis=1) for k, dev in deviations.items()}
    return ChunkResult(
        n=len(dh),
        mcs_failures=int(np.count_nonzero(~truth_pass)),
        surrogate_failures=int(np.count_nonzero(~surrogate_pass)),
        false_pass=int(np.count_nonzero(surrogate_pass & ~truth_pass)),
        false_fail=int(np.count_nonzero(~surrogate_pass & truth_pass)),
        out_of_domain=int(np.count_nonzero(scores.out_of_domain)),
        covered=np.count_nonzero(abs_e <= Z95 * scores.std_mm, axis=(0, 1)).astype(np.int64),
        blocks=cut_blocks(e, chunk.start),
        max_abs=float(per_traj[i]),
        worst=shown(i, "largest error"),
        first=[shown(k, "sample") for k in range(max(0, min(FIGURE_SAMPLES - chunk.start, len(e))))],
        seconds={"sampling": t1 - t0, "mcs": t2 - t1, "surrogate": t3 - t2},
        exceed={key: len(y) - np.searchsorted(np.sort(y), grid, side="right") for key, y in largest.items()},
        orientation=rotation_stats,
    )




class _Totals:
    """The chunks' results reduced in chunk order."""

    def __init__(self, steps: int, grid_points: int) -> None:
        self.moments = Moments(steps)
        self.exceed = {key: np.zeros(grid_points, np.int64) for key in ("mcs", "surrogate")}
        self.counts = dict.fromkeys(("mcs_failures", "surrogate_failures", "false_pass", "false_fail", "out_of_domain"), 0)
        self.covered = np.zeros(3, dtype=np.int64)
        self.seconds = {"sampling": 0.0, "mcs": 0.0, "surrogate": 0.0}
        self.max_abs = -1.0
        self.worst: dict[str, Any] | None = None
        self.first: list[dict[str, Any]] = []
        self.pending: list[NDArray[np.float64]] = []  # pieces of the block being joined
        self.pending_rows = 0
        self.orientation: dict[str, Any] | None = None

    def add(self, r: ChunkResult) -> _Totals:
        for key in self.counts:
            self.counts[key] += getattr(r, key)
        self.covered += r.covered
        for key, counts in r.exceed.items():
            self.exceed[key] += counts
        for piece in r.blocks:
            if isinstance(piece, tuple):
                self.moments.merge(piece)
                continue
            self.pending.append(piece)
            self.pending_rows += len(piece)
            if self.pending_rows == BLOCK:
                self.finish()
        for key, value in r.seconds.items():
            self.seconds[key] += value
        if r.max_abs > self.max_abs:
            self.max_abs, self.worst = r.max_abs, r.worst
        self.first += r.first[: FIGURE_SAMPLES - len(self.first)]
        if r.orientation is not None:
            self.orientation = orientation.merge(self.orientation, r.orientation)
        return self


    def finish(self) -> None:
        """Merge the block being joined (the set's last may be short)."""
        if self.pending:
            self.moments.merge(block_stats(np.concatenate(self.pending)))
            self.pending, self.pending_rows = [], 0


def _reduce(totals: _Totals, result: ChunkResult) -> _Totals:
    return totals.add(result)


def evaluate(
    model: ServedModel,
    samples: int,
    seed: int,
    tolerance_mm: float | None = None,
    chunk: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    runner: Runner | None = None,
) -> dict[str, Any]:
    """Crude Monte Carlo and the surrogate on ``samples`` trajectories of ``seed``.

    Parameters
    ----------
    model : ServedModel
    samples : int
        Size of the evaluation set (the paper's is 550,000); >= 1.
    seed : int
        Seed of the evaluation set; must differ from the bundle's training seed.
    tolerance_mm : float, optional
        Failure tolerance; the model's default when omitted. Must be > 0.
    chunk : int, optional
        Trajectories per chunk (default 65536, fewer for a long path: :meth:`Study.chunk`);
        changes memory and timings only.
    progress : callable, optional
        Called with ``(done, total)`` after every chunk.
    runner : app.runs.cluster.Runner, optional
        Where the chunks run (default: this process); the report is the same on any.

    Returns
    -------
    report : dict
        JSON-serialisable (plain ints, floats, lists): see the module docs and docs/cli.md.
    """
    if samples < 1:
        raise BadInput(f"samples must be >= 1, got {samples}")
    chunk = model.study.chunk(65536) if chunk is None else chunk
    if chunk < 1:
        raise BadInput(f"chunk must be >= 1, got {chunk}")
    training_seed = model.manifest.get("seed")
    if training_seed is not None and int(seed) == int(training_seed):
        raise BadInput(
            f"evaluation seed {seed} is the training seed of {model.name}/{model.version}; "
            "choose another seed so the evaluation set is independent of the training pool"
        )
    tol = model.tolerance_mm if tolerance_mm is None else float(tolerance_mm)
    if not tol > 0:
        raise BadInput(f"tolerance_mm must be > 0, got {tolerance_mm}")

    study = model.study
    runner = runner or InProcess(model)
    grid = np.array(default_tolerances(tol))
    angle = study.orientation_tolerance_deg
    angle_grid = None if angle is None else np.array(default_tolerances(angle))
    start_all = time.perf_counter()
    totals = runner.map_reduce(
        evaluate_chunk,
        chunks(samples, chunk),
        _reduce,
        _Totals(study.n_steps, len(grid)),
        int(seed),
        tol,
        grid,
        angle_grid,
        progress=None if progress is None else lambda done: progress(done, samples),
    )
    totals.finish()
    counts, seconds, covered, first, worst = totals.counts, totals.seconds, totals.covered, totals.first, totals.worst
    exceed = totals.exceed
    mcs = FailureEstimate(samples, counts["mcs_failures"])
    surrogate = FailureEstimate(samples, counts["surrogate_failures"])
    training = model.manifest.get("training", {})
    outputs = 3 * study.n_steps * samples
    trajectories = first + ([worst] if worst is not None and worst["index"] >= len(first) else [])
    report: dict[str, Any] = {
        "samples": samples,
        "tolerance_mm": tol,
        "seed": int(seed),
        "model": {"name": model.name, "version": model.version},
        "mcs": _estimate(mcs, seconds["mcs"]),
        "surrogate": _estimate(surrogate, seconds["surrogate"]),
        "misclassified": counts["false_pass"] + counts["false_fail"],
        "misclassified_breakdown": {"false_pass": counts["false_pass"], "false_fail": counts["false_fail"]},
        "pf_relative_error": abs(surrogate.pf - mcs.pf) / mcs.pf if mcs.failures else None,
        "errors_mm": error_summary(totals.moments, totals.max_abs),
        "interval_coverage_95": float(covered.sum() / outputs),
        "interval_coverage_95_per_axis": {
            axis: float(covered[k] / (outputs // 3)) for k, axis in enumerate(OUTPUT_COLUMNS)
        },
        "out_of_domain": counts["out_of_domain"],
        "training": {
            key: training.get(key)
            for key in (
                "preset",
                "target_labels",
                "source_samples",
                "seconds",
                "pca_components",
            )
        },
        "seconds": {"sampling": seconds["sampling"], "total": time.perf_counter() - start_all},
        "nominal_mm": np.asarray(model.nominal_mm, dtype=np.float64).tolist(),
        "trajectories": trajectories,
        # Pf against tolerance on the same set: crude MC, exact FK and surrogate
        "curve": {
            key: [mc_point(float(t), samples, int(k)).as_dict() for t, k in zip(grid, counts, strict=True)]
            for key, counts in exceed.items()
        },
    }
    if totals.orientation is not None and angle is not None and angle_grid is not None:
        report["orientation"] = orientation.summary(totals.orientation, samples, study.n_steps, angle, tol, angle_grid)
    return report
