"""The evaluator: crude Monte Carlo against the surrogate on one seeded population.

:func:`evaluate` streams the evaluation set chunk by chunk (never all of it at once). For
each chunk the truth comes from the exact forward kinematics and its pass/fail from the
tolerance (crude Monte Carlo, paper Table 4's "MCS"); the surrogate's comes from
:func:`app.scoring.score`, the path the service uses. Only accumulators are kept, plus a
few trajectories for the figures: the first :data:`FIGURE_SAMPLES` of the set and the one
with the largest error.

Sums are taken over fixed blocks of :data:`BLOCK` trajectories aligned to the start of the
set, in float64, and the blocks' sums are combined in order (the standard deviation by
Chan's pairwise update of mean and M2, not from ``Σe²`` − ``(Σe)²``). The surrogate's
output for a trajectory does not depend on the chunk it was scored in, so the report is
the same, bit for bit, whatever ``chunk`` is, apart from the timings.

:func:`write_report` writes ``report.json``, ``reliability.md`` and ``report.html``
(:mod:`app.analysis.html`) atomically and, when matplotlib is installed, the PNG figures of
:mod:`app.analysis.figures`, which the page embeds. The report also holds crude-MC Pf
against tolerance on the same set, exact FK and surrogate (``curve``). (~450 lines: the
evaluator's accumulators, its report and the report's writers belong together.)
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.analysis import figures as fig
from app.analysis import html
from app.analysis.curve import default_tolerances, mc_point
from app.atomic import write_atomic
from app.domain.failure import FailureEstimate, step_pass
from app.domain.kinematics import OUTPUT_COLUMNS
from app.domain.uncertainty import iter_dh
from app.scoring import ServedModel, score

__all__ = [
    "BLOCK",
    "FIGURE_SAMPLES",
    "RELIABILITY_MD",
    "REPORT_HTML",
    "REPORT_JSON",
    "Z95",
    "evaluate",
    "write_report",
]

REPORT_JSON = "report.json"
REPORT_HTML = "report.html"
RELIABILITY_MD = "reliability.md"
BLOCK = 8192  # trajectories per accumulation block (fixed: keeps the sums chunk-independent)
FIGURE_SAMPLES = 3  # the first trajectories of the set kept for the trajectory figure
Z95 = 1.959963984540054  # two-sided 95 % normal quantile ("1.96")

# Paper Table 4 (550,000 trajectories; its tolerance is not stated).
PAPER: dict[str, Any] = {
    "samples": 550_000,
    "mcs": {"failures": 7410, "pf": 0.0135, "reliability": 0.9865},
    "atgp": {"failures": 11_175, "pf": 0.0204, "reliability": 0.9796, "prediction_seconds": 13 * 60},
}


class _Moments:
    """Per (step, axis) cell: count, Σ|e|, Σe², and mean and M2 of e (Chan's update)."""

    def __init__(self, steps: int) -> None:
        self.n = 0
        self.abs_sum = np.zeros((steps, 3))
        self.sq_sum = np.zeros((steps, 3))
        self.mean = np.zeros((steps, 3))
        self.m2 = np.zeros((steps, 3))

    def add_block(self, e: NDArray[np.float64]) -> None:
        m = len(e)
        if m == 0:
            return
        self.abs_sum += np.abs(e).sum(axis=0)
        self.sq_sum += np.square(e).sum(axis=0)
        block_mean = e.sum(axis=0) / m
        block_m2 = np.square(e - block_mean).sum(axis=0)
        n = self.n + m
        delta = block_mean - self.mean
        self.mean = self.mean + delta * (m / n)
        self.m2 = self.m2 + block_m2 + np.square(delta) * (self.n * m / n)
        self.n = n


class _Blocks:
    """Cuts a stream of per-trajectory errors into blocks of BLOCK aligned to the set's start."""

    def __init__(self, moments: _Moments) -> None:
        self.moments = moments
        self.empty: NDArray[np.float64] = np.empty((0, *moments.mean.shape))
        self.pending = self.empty

    def feed(self, e: NDArray[np.float64]) -> None:
        if len(self.pending):
            take = min(BLOCK - len(self.pending), len(e))
            self.pending = np.concatenate([self.pending, e[:take]])
            e = e[take:]
            if len(self.pending) < BLOCK:
                return
            self.moments.add_block(self.pending)
            self.pending = self.empty
        full = len(e) - len(e) % BLOCK
        for start in range(0, full, BLOCK):
            self.moments.add_block(np.ascontiguousarray(e[start : start + BLOCK]))
        if full < len(e):
            self.pending = np.array(e[full:])

    def finish(self) -> None:
        self.moments.add_block(self.pending)
        self.pending = self.empty


def _pooled(n: int, mean: NDArray[np.float64], m2: NDArray[np.float64]) -> float:
    """Population std over cells that each hold ``n`` values with the given means and M2s."""
    cells = mean.size
    grand = float(mean.mean())
    total_m2 = float(m2.sum() + n * np.square(mean - grand).sum())
    return float(np.sqrt(total_m2 / (n * cells)))


def _error_summary(mom: _Moments, max_abs: float) -> dict[str, Any]:
    n, steps = mom.n, len(mom.mean)
    per_axis = {
        axis: {
            "mae": float(mom.abs_sum[:, k].sum() / (n * steps)),
            "rmse": float(np.sqrt(mom.sq_sum[:, k].sum() / (n * steps))),
            "std": _pooled(n, mom.mean[:, k], mom.m2[:, k]),
            "bias": float(mom.mean[:, k].mean()),
        }
        for k, axis in enumerate(OUTPUT_COLUMNS)
    }
    per_step = [
        {
            "step": t + 1,
            "mae": float(mom.abs_sum[t].sum() / (3 * n)),
            "rmse": float(np.sqrt(mom.sq_sum[t].sum() / (3 * n))),
            "mae_per_axis": {axis: float(mom.abs_sum[t, k] / n) for k, axis in enumerate(OUTPUT_COLUMNS)},
        }
        for t in range(steps)
    ]
    return {
        "mae": float(mom.abs_sum.sum() / (3 * steps * n)),
        "rmse": float(np.sqrt(mom.sq_sum.sum() / (3 * steps * n))),
        "max": max_abs,
        "std": _pooled(n, mom.mean, mom.m2),
        "bias": float(mom.mean.mean()),
        "per_axis": per_axis,
        "per_step": per_step,
    }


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


def evaluate(
    model: ServedModel,
    samples: int,
    seed: int,
    tolerance_mm: float | None = None,
    chunk: int = 65536,
    progress: Callable[[int, int], None] | None = None,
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
    chunk : int
        Trajectories per chunk; changes memory and timings only.
    progress : callable, optional
        Called with ``(done, total)`` after every chunk.

    Returns
    -------
    report : dict
        JSON-serialisable (plain ints, floats, lists): see the module docs and the README.
    """
    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    training_seed = model.manifest.get("seed")
    if training_seed is not None and int(seed) == int(training_seed):
        raise ValueError(
            f"evaluation seed {seed} is the training seed of {model.name}/{model.version}; "
            "choose another seed so the evaluation set is independent of the training pool"
        )
    tol = model.tolerance_mm if tolerance_mm is None else float(tolerance_mm)
    if not tol > 0:
        raise ValueError(f"tolerance_mm must be > 0, got {tolerance_mm}")

    study = model.study
    moments = _Moments(study.n_steps)
    blocks = _Blocks(moments)
    seconds = {"sampling": 0.0, "mcs": 0.0, "surrogate": 0.0}
    mcs_failures = surrogate_failures = false_pass = false_fail = out_of_domain = 0
    covered = np.zeros(3, dtype=np.int64)
    max_abs = -1.0
    first: list[dict[str, Any]] = []
    worst: dict[str, Any] | None = None
    done = 0
    grid = np.array(default_tolerances(tol))
    exceed = {"mcs": np.zeros(len(grid), np.int64), "surrogate": np.zeros(len(grid), np.int64)}
    start_all = time.perf_counter()
    iterator = iter_dh(samples, seed, chunk, study)
    while True:
        t0 = time.perf_counter()
        dh = next(iterator, None)
        t1 = time.perf_counter()
        seconds["sampling"] += t1 - t0
        if dh is None:
            break
        truth = study.forward_kinematics(dh)
        truth_pass: NDArray[np.bool_] = np.asarray(step_pass(truth, model.nominal_mm, tol).all(axis=1))
        t2 = time.perf_counter()
        scores = score(model, dh, tol)
        t3 = time.perf_counter()
        seconds["mcs"] += t2 - t1
        seconds["surrogate"] += t3 - t2

        surrogate_pass = scores.trajectory_pass
        mcs_failures += int(np.count_nonzero(~truth_pass))
        surrogate_failures += int(np.count_nonzero(~surrogate_pass))
        false_pass += int(np.count_nonzero(surrogate_pass & ~truth_pass))
        false_fail += int(np.count_nonzero(~surrogate_pass & truth_pass))
        out_of_domain += int(np.count_nonzero(scores.out_of_domain))

        for key, dev in (
            ("mcs", np.linalg.norm(truth - model.nominal_mm, axis=-1)),
            ("surrogate", scores.deviation_mm),
        ):
            exceed[key] += len(dev) - np.searchsorted(np.sort(dev.max(axis=1)), grid, side="right")
        e = scores.mean_mm - truth
        abs_e = np.abs(e)
        covered += np.count_nonzero(abs_e <= Z95 * scores.std_mm, axis=(0, 1))
        blocks.feed(e)
        per_traj = abs_e.reshape(len(e), -1).max(axis=1)
        i = int(np.argmax(per_traj))
        if float(per_traj[i]) > max_abs:
            max_abs = float(per_traj[i])
            worst = _trajectory(
                done + i,
                "largest error",
                truth[i],
                scores.mean_mm[i],
                scores.std_mm[i],
                bool(truth_pass[i]),
                bool(surrogate_pass[i]),
            )
        for i in range(min(FIGURE_SAMPLES - len(first), len(e))):
            first.append(
                _trajectory(
                    done + i,
                    "sample",
                    truth[i],
                    scores.mean_mm[i],
                    scores.std_mm[i],
                    bool(truth_pass[i]),
                    bool(surrogate_pass[i]),
                )
            )
        done += len(dh)
        if progress is not None:
            progress(done, samples)
    blocks.finish()

    mcs = FailureEstimate(samples, mcs_failures)
    surrogate = FailureEstimate(samples, surrogate_failures)
    training = model.manifest.get("training", {})
    outputs = 3 * study.n_steps * samples
    trajectories = first + ([worst] if worst is not None and worst["index"] >= len(first) else [])
    return {
        "samples": samples,
        "tolerance_mm": tol,
        "seed": int(seed),
        "model": {"name": model.name, "version": model.version},
        "mcs": _estimate(mcs, seconds["mcs"]),
        "surrogate": _estimate(surrogate, seconds["surrogate"]),
        "misclassified": false_pass + false_fail,
        "misclassified_breakdown": {"false_pass": false_pass, "false_fail": false_fail},
        "pf_relative_error": abs(surrogate.pf - mcs.pf) / mcs.pf if mcs.failures else None,
        "errors_mm": _error_summary(moments, max_abs),
        "interval_coverage_95": float(covered.sum() / outputs),
        "interval_coverage_95_per_axis": {
            axis: float(covered[k] / (outputs // 3)) for k, axis in enumerate(OUTPUT_COLUMNS)
        },
        "out_of_domain": out_of_domain,
        "training": {
            key: training.get(key)
            for key in (
                "preset",
                "target_labels",
                "source_samples",
                "seconds",
                "label_calls",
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


# -- writing ----------------------------------------------------------------------------


def _pct(p: float | None, digits: int = 3) -> str:
    return "n/a" if p is None else f"{100 * p:.{digits}f} %"


def reliability_markdown(report: dict[str, Any]) -> str:
    """Paper Table 4 with this evaluation's crude MC and surrogate beside the paper's figures."""
    mcs, sur = report["mcs"], report["surrogate"]
    paper_mcs, paper_atgp = PAPER["mcs"], PAPER["atgp"]
    paper_rel = abs(paper_atgp["failures"] - paper_mcs["failures"]) / paper_mcs["failures"]
    n = report["samples"]

    def ci(est: dict[str, Any]) -> str:
        lo, hi = est["pf_ci95"]
        return f"[{_pct(lo)}, {_pct(hi)}]"

    rows = [
        ("method", "failures", "Pf", "Pf 95 % CI", "R", "relative error vs MCS", "seconds"),
        (
            "crude MCS (ours)",
            f"{mcs['failures']:,}",
            _pct(mcs["pf"]),
            ci(mcs),
            _pct(mcs["reliability"]),
            "reference",
            f"{mcs['seconds']:.2f}",
        ),
        (
            "this surrogate (ours)",
            f"{sur['failures']:,}",
            _pct(sur["pf"]),
            ci(sur),
            _pct(sur["reliability"]),
            _pct(report["pf_relative_error"], 2),
            f"{sur['seconds']:.2f}",
        ),
        (
            "MCS (paper)",
            f"{paper_mcs['failures']:,}",
            _pct(paper_mcs["pf"], 2),
            "not reported",
            _pct(paper_mcs["reliability"], 2),
            "reference",
            "not reported",
        ),
        (
            "ATGP (paper)",
            f"{paper_atgp['failures']:,}",
            _pct(paper_atgp["pf"], 2),
            "not reported",
            _pct(paper_atgp["reliability"], 2),
            f"{_pct(paper_rel, 1)} (printed as 0.51 %)",
            f"~{paper_atgp['prediction_seconds']} (~13 min, prediction)",
        ),
    ]
    table = [f"| {' | '.join(r)} |" for r in rows]
    table.insert(1, "|" + "---|" * len(rows[0]))
    br = report["misclassified_breakdown"]
    model = report["model"]
    lines = [
        "# Reliability: crude Monte Carlo vs the surrogate (paper Table 4)",
        "",
        f"Tolerance {report['tolerance_mm']:g} mm; {n:,} trajectories of seed {report['seed']}; "
        f"model {model['name']}/{model['version']}; misclassified trajectories "
        f"{report['misclassified']:,} ({br['false_pass']:,} false pass, {br['false_fail']:,} false fail); "
        f"out of domain {report['out_of_domain']:,}.",
        "",
        *table,
        "",
        "Ours: both rows classify the same trajectories (same population, same tolerance); the 95 % "
        "interval is the Wilson score interval of crude Monte Carlo. Seconds: MCS = exact forward "
        "kinematics + classification, surrogate = prediction + classification, sampling excluded.",
        f"Paper: {PAPER['samples']:,} trajectories at an unstated tolerance, so its rows are not on "
        "the same footing as ours. Its relative error is computed here from its failure counts; "
        "its 11,175 failures equal the number of outliers it reports removing from the 550,000 samples.",
        "",
    ]
    return "\n".join(lines)


def write_report(
    report: dict[str, Any], out_dir: Path, model: ServedModel, figures: bool = True
) -> list[Path]:
    """Write ``report.json``, ``reliability.md``, (matplotlib permitting) the PNG figures
    and ``report.html`` (:mod:`app.analysis.html`), which embeds them.

    Every file is written atomically. Returns the written paths; the PNG figures are
    skipped when ``figures`` is false or matplotlib is not installed (``figures.available()``).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    text = json.dumps(report, indent=2, allow_nan=False) + "\n"
    written = [out_dir / REPORT_JSON, out_dir / RELIABILITY_MD]
    write_atomic(written[0], text.encode("utf-8"))
    write_atomic(written[1], reliability_markdown(report).encode("utf-8"))
    pngs: list[Path] = []
    if figures and fig.available():
        pngs = fig.write_figures(report, out_dir, model)
        written += pngs
    page = html.evaluation_page(report, model, pngs)
    write_atomic(out_dir / REPORT_HTML, page.encode("utf-8"))
    return [*written, out_dir / REPORT_HTML]
